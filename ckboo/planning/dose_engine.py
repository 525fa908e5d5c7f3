"""Beamlet pencil-beam dose engine for 6 MV photons (numpy/scipy, vectorized per beam).

For a voxel at axial distance t from the source (along the beam's central axis) and projected
iso-plane coordinates (u, v) = lateral offsets x SAD / t, the dose from a beamlet covering the
iso-plane rectangle [u0, u1] x [v0, v1] at 1 MU is

    D = N0 (SAD / t)^2 T(d) [ P(u, v; sigma(rho)) + w_s P_beam(u, v; sigma_s) ] / (1 + w_s)

- d: radiological depth (g/cm^2 as water-equivalent mm) from ray tracing through the density
  grid: per beam, rays on a 3 mm beam's-eye-view lattice are sampled every 3 mm with trilinear
  interpolation and integrated; each voxel then interpolates its own depth in that ray bundle.
- T(d) = (1 - exp(-d / b)) exp(-mu d): build-up with b = 3.5 mm (depth of maximum ~16 mm, the
  published 6 MV d_max of 15 mm) and an effective attenuation mu = 0.0030 / mm, which gives
  PDD(10 cm) = 66 % for a 10 x 10 cm field at 100 cm SSD (BJR Supplement 25, 6 MV: 66.7 %);
  the narrow-beam coefficient (NIST XCOM mu/rho at the 6 MV mean energy ~2 MeV: 0.049 cm^2/g)
  is higher because the effective value folds in the scatter build-up with depth.
- P: the beamlet's lateral profile, a rectangle blurred by a Gaussian (a product of erf
  differences) with sigma = 3.0 mm in water (80-20 % penumbra 1.68 sigma = 5 mm, typical for
  6 MV small fields) growing as rho^-1/2 in low density (lateral electron disequilibrium in
  lung), evaluated up to ``primary_cutoff_mm`` beyond the beamlet's edge.
- Scatter: two low-weight broad Gaussians of the beam's whole aperture (w = 0.12 at
  sigma = 20 mm and w = 0.05 at sigma = 80 mm, evaluated up to 200 mm from the field), so that
  organs off the beam axis receive a realistic low dose (about 1-3 % of the axis dose at 3-5 cm
  from the field edge, a few tenths of a percent at 10 cm). It is computed once per beam and
  shared equally by the beam's beamlets (a rank-one term per beam: the scatter of a 5 cm field
  barely changes with the fluence inside it). :class:`DoseMatrix` keeps it factored;
  ``matrix()`` materializes it.
- N0 makes 1 MU = 1 cGy at 800 mm SAD and 15 mm depth in water for a 60 mm field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.special import erf

SQRT2 = np.sqrt(2.0)


@dataclass(frozen=True)
class BeamModel:
    sad_mm: float = 800.0
    mu_per_mm: float = 0.0030
    buildup_mm: float = 3.5
    sigma_water_mm: float = 3.0
    density_exponent: float = 0.5
    primary_cutoff_mm: float = 12.0
    scatter: tuple[tuple[float, float], ...] = ((0.12, 20.0), (0.05, 80.0))  # (weight, sigma)
    scatter_cutoff_mm: float = 200.0
    ray_step_mm: float = 3.0
    ray_spacing_mm: float = 4.0
    ref_depth_mm: float = 15.0
    ref_field_mm: float = 60.0

    def depth_dose(self, d: np.ndarray) -> np.ndarray:
        return (1.0 - np.exp(-d / self.buildup_mm)) * np.exp(-self.mu_per_mm * d)

    @property
    def scatter_total(self) -> float:
        return float(sum(w for w, _ in self.scatter))

    @property
    def n0(self) -> float:
        """Output factor: 1 cGy per MU at the reference point (60 mm field, 15 mm deep)."""
        h = self.ref_field_mm / 2
        p = erf(h / (SQRT2 * self.sigma_water_mm)) ** 2
        s = sum(w * erf(h / (SQRT2 * sig)) ** 2 for w, sig in self.scatter)
        return float((1.0 + self.scatter_total)
                     / (self.depth_dose(np.array(self.ref_depth_mm)) * (p + s)))


@dataclass(frozen=True)
class DensityGrid:
    density: np.ndarray  # (nx, ny, nz), g/cc
    origin: np.ndarray  # centre of voxel (0, 0, 0), mm
    spacing: float

    def sample(self, points: np.ndarray) -> np.ndarray:
        idx = ((points - self.origin) / self.spacing).T
        return map_coordinates(self.density, idx, order=1, mode="constant", cval=0.0)

    @property
    def half_diagonal(self) -> float:
        return float(np.linalg.norm(np.asarray(self.density.shape) * self.spacing) / 2)

    @property
    def center(self) -> np.ndarray:
        return self.origin + (np.asarray(self.density.shape) - 1) * self.spacing / 2


def beam_frame(source: np.ndarray, isocenter: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(w, e_u, e_v): the central axis from source to isocenter and two lateral axes."""
    w = isocenter - source
    w = w / np.linalg.norm(w)
    ref = np.array([0.0, 1.0, 0.0]) if abs(w[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    eu = np.cross(w, ref)
    eu /= np.linalg.norm(eu)
    ev = np.cross(w, eu)
    return w, eu, ev


@dataclass(frozen=True)
class BeamGeometry:
    source: np.ndarray
    isocenter: np.ndarray
    beamlets: np.ndarray  # (m, 4): u0, u1, v0, v1 on the iso plane, mm

    @property
    def sad(self) -> float:
        return float(np.linalg.norm(self.isocenter - self.source))


def project(points: np.ndarray, geom: BeamGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axial distance t from the source and iso-plane coordinates (u, v) of each point."""
    w, eu, ev = beam_frame(geom.source, geom.isocenter)
    rel = points - geom.source
    t = rel @ w
    scale = geom.sad / np.maximum(t, 1e-6)
    return t, (rel @ eu) * scale, (rel @ ev) * scale


def radiological_depth(grid: DensityGrid, geom: BeamGeometry, t: np.ndarray, u: np.ndarray,
                       v: np.ndarray, model: BeamModel) -> np.ndarray:
    """Water-equivalent depth from the source to each (t, u, v) point, by ray tracing."""
    step, lat = model.ray_step_mm, model.ray_spacing_mm
    w, eu, ev = beam_frame(geom.source, geom.isocenter)
    pad = 2 * lat
    ug = np.arange(u.min() - pad, u.max() + pad + lat, lat)
    vg = np.arange(v.min() - pad, v.max() + pad + lat, lat)
    dist_c = float(np.linalg.norm(grid.center - geom.source))
    t0 = max(1.0, dist_c - grid.half_diagonal - step)
    t_end = max(t.max(), t0) + step
    tg = np.arange(t0, t_end + step, step)
    U, V, T = np.meshgrid(ug, vg, tg, indexing="ij")
    f = T / geom.sad
    pts = (geom.source[None, :] + (T.ravel() * 1.0)[:, None] * w[None, :]
           + (U.ravel() * f.ravel())[:, None] * eu[None, :]
           + (V.ravel() * f.ravel())[:, None] * ev[None, :])
    rho = grid.sample(pts).reshape(U.shape)
    stretch = np.sqrt(1.0 + (ug[:, None] ** 2 + vg[None, :] ** 2) / geom.sad**2)[:, :, None]
    # depth at sample k: density integrated from the first sample (in air) up to t_k
    seg = 0.5 * (rho[:, :, 1:] + rho[:, :, :-1]) * step * stretch
    depth = np.concatenate([np.zeros(rho.shape[:2] + (1,)), np.cumsum(seg, axis=2)], axis=2)
    coords = np.stack([(u - ug[0]) / lat, (v - vg[0]) / lat, (t - tg[0]) / step])
    return map_coordinates(depth, coords, order=1, mode="nearest")


def _rect_profile(u, v, u0, u1, v0, v1, sigma):
    s = SQRT2 * sigma
    return 0.25 * (erf((u1 - u) / s) - erf((u0 - u) / s)) * (erf((v1 - v) / s) - erf((v0 - v) / s))


def aperture_runs(beamlets: np.ndarray) -> list[tuple[float, float, float, float]]:
    """The union of beamlet rectangles as maximal runs along u, one list per beamlet row."""
    runs = []
    for v0 in np.unique(beamlets[:, 2]):
        row = beamlets[beamlets[:, 2] == v0]
        row = row[np.argsort(row[:, 0])]
        a0, a1, v1 = row[0, 0], row[0, 1], row[0, 3]
        for b in row[1:]:
            if abs(b[0] - a1) < 1e-9:
                a1 = b[1]
            else:
                runs.append((a0, a1, v0, v1))
                a0, a1 = b[0], b[1]
        runs.append((a0, a1, v0, v1))
    return runs


def beam_dose(grid: DensityGrid, points: np.ndarray, local_density: np.ndarray,
              geom: BeamGeometry, model: BeamModel | None = None
              ) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    """Dose per MU of one beam's beamlets at ``points``.

    Returns the primary block (points x beamlets, CSC float32), and the beam's scatter dose
    per MU of the whole aperture as (row indices, values) for points within its reach.
    """
    model = model or BeamModel()
    bl = geom.beamlets
    u0, u1, v0, v1 = bl[:, 0].min(), bl[:, 1].max(), bl[:, 2].min(), bl[:, 3].max()
    t, u, v = project(points, geom)
    reach = model.scatter_cutoff_mm
    near = np.flatnonzero((t > 0) & (u > u0 - reach) & (u < u1 + reach)
                          & (v > v0 - reach) & (v < v1 + reach))
    tn, un, vn = t[near], u[near], v[near]
    depth = radiological_depth(grid, geom, tn, un, vn, model)
    sad = geom.sad
    iso_scale = sad / tn  # physical mm at distance t -> iso-plane mm
    base = model.n0 * (sad / tn) ** 2 * model.depth_dose(depth) / (1.0 + model.scatter_total)
    # scatter of the whole aperture, shared by its beamlets; the aperture as merged row runs
    scatter = np.zeros(near.size)
    runs = aperture_runs(bl)
    for weight, sigma in model.scatter:
        sig_s = sigma * iso_scale
        for a0, a1, b0, b1 in runs:
            scatter += weight * _rect_profile(un, vn, a0, a1, b0, b1, sig_s)
    scatter *= base
    # primary, per beamlet, within its cutoff
    rho = np.clip(local_density[near], 0.05, 2.0)
    sig_p = model.sigma_water_mm * rho ** (-model.density_exponent) * iso_scale
    cut = model.primary_cutoff_mm
    indptr = [0]
    rows_all, vals_all = [], []
    in_field = np.flatnonzero((un > u0 - cut) & (un < u1 + cut) & (vn > v0 - cut) & (vn < v1 + cut))
    uf, vf = un[in_field], vn[in_field]
    for b in bl:
        sel = np.flatnonzero((uf > b[0] - cut) & (uf < b[1] + cut) & (vf > b[2] - cut)
                             & (vf < b[3] + cut))
        idx = in_field[sel]
        val = base[idx] * _rect_profile(un[idx], vn[idx], b[0], b[1], b[2], b[3], sig_p[idx])
        rows_all.append(near[idx])
        vals_all.append(val.astype(np.float32))
        indptr.append(indptr[-1] + idx.size)
    primary = sp.csc_matrix(
        (np.concatenate(vals_all), np.concatenate(rows_all).astype(np.int32),
         np.asarray(indptr, dtype=np.int64)), shape=(points.shape[0], bl.shape[0]))
    keep = scatter > 0
    return primary, near[keep].astype(np.int32), scatter[keep].astype(np.float32)


def smoothed_density(grid: DensityGrid, sigma_voxels: float = 1.0) -> np.ndarray:
    """Local density for the lateral spread: the grid blurred over about one voxel."""
    return gaussian_filter(grid.density, sigma_voxels, mode="nearest")


@dataclass
class DoseMatrix:
    """Dose per MU: voxels x beamlets = primary + scatter[:, beam of beamlet] (factored)."""

    primary: sp.csc_matrix  # voxels x beamlets
    scatter: sp.csc_matrix  # voxels x beams (whole aperture at 1 MU per beamlet, per beamlet)
    beamlet_beam: np.ndarray  # beam index (0-based, among beams) of each beamlet
    beamlets: np.ndarray  # (n_beamlets, 4) iso-plane rectangles

    @property
    def n_beams(self) -> int:
        return int(self.scatter.shape[1])

    def columns_of(self, beams: np.ndarray | list[int]) -> np.ndarray:
        return np.flatnonzero(np.isin(self.beamlet_beam, np.asarray(beams)))

    def beam_sum_operator(self, cols: np.ndarray) -> sp.csr_matrix:
        """B: beams x len(cols), B[b, j] = 1 / n_b when column j belongs to beam b."""
        beams = self.beamlet_beam[cols]
        counts = np.bincount(self.beamlet_beam, minlength=self.n_beams).astype(float)
        return sp.csr_matrix((1.0 / counts[beams], (beams, np.arange(cols.size))),
                             shape=(self.n_beams, cols.size))

    def dose(self, weights: np.ndarray, cols: np.ndarray | None = None) -> np.ndarray:
        cols = np.arange(self.primary.shape[1]) if cols is None else cols
        w = np.asarray(weights, dtype=float)
        return (self.primary[:, cols] @ w) + self.scatter @ (self.beam_sum_operator(cols) @ w)

    def matrix(self, cols: np.ndarray | None = None) -> sp.csc_matrix:
        cols = np.arange(self.primary.shape[1]) if cols is None else cols
        B = self.beam_sum_operator(cols)
        return (self.primary[:, cols] + self.scatter @ B).tocsc()
