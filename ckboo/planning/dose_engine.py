"""Beamlet pencil-beam dose engine for 6 MV photons (numpy/scipy, vectorized per beam).

For a voxel at axial distance t from the source (along the beam's central axis), radiological
depth d and projected iso-plane coordinates (u, v) = lateral offsets x SAD / t, the dose at 1 MU
of a beamlet covering the iso-plane rectangle [u0, u1] x [v0, v1] is

    D = N0 (SAD / t)^2 T(d) [ P(u, v; sigma(rho)) + (d / 100 mm) sum_k w_k P_beam(u, v; s_k) ]
        + L(r)

- d: radiological depth (water-equivalent mm) from ray tracing through the density grid: per
  beam, rays on a 4 mm beam's-eye-view lattice are sampled every 3 mm with trilinear
  interpolation and integrated; each voxel then interpolates its own depth in that ray bundle.
- T(d) = (1 - exp(-d / b)) exp(-mu d): build-up (b = 3.5 mm, depth of maximum ~15 mm, the
  published 6 MV d_max) times the primary attenuation mu = 0.0052 / mm.
- P: the beamlet's lateral profile, a rectangle blurred by a Gaussian (a product of erf
  differences), sigma = sqrt(2.06^2 + (0.0256 d)^2) mm in water (the penumbra widens with
  depth), growing as rho^-1/2 in low density (down to rho = 0.1; rho is the density blurred
  by 3 mm, :func:`local_density`), evaluated up to 4 local sigmas beyond the beamlet's edges,
  so the lung-widened penumbra is not truncated.
- An optional lateral-disequilibrium term (``disequilibrium_lung``, 0 in pb-2: off): in low
  density a fraction of the primary moves from P into a wide kernel of the whole aperture
  whose sigma scales as 1 / rho, rho the mean density over the ray's last few cm (the
  electrons come from upstream), optionally mixed with the local one.
  ``scripts/crosscheck_mc.py fit`` searches its constants against a Monte Carlo reference;
  docs/planning.md says what it does and why it is off.
- Phantom scatter: two Gaussians of the beam's whole aperture, (w, s) = (0.169, 16.1 mm) and
  (0.090, 40.0 mm), whose weight grows linearly with depth. This is what makes the depth dose
  depend on field size: a small field keeps little of the scatter, so its dose falls faster
  with depth. The scatter of a field barely changes with the fluence inside it, so it is
  computed once per beam and shared by the beam's beamlets, a rank-one term per beam.
  :class:`DoseMatrix` keeps it factored; ``matrix()`` materializes it.
- L(r) = 0.00256 exp(-r / 382 mm) cGy per MU: head leakage and far scatter, with r the distance
  from the field edge. It goes through the two CyberKnife peripheral-dose points of Petti et
  al. 2006 (Med Phys 33, doi 10.1118/1.2198173): 0.16 % of MU at 18 cm and 0.04 % at
  71 cm. It reaches every voxel and joins the rank-one per-beam term.
- N0 makes 1 MU = 1 cGy at 800 mm SAD and 15 mm depth in water for a 60 mm field.

``scripts/fit_beam_model.py`` fits mu, the two sigma constants and the scatter kernels to
published 6 MV data with this engine in water, and prints the residuals:

| quantity | data | source | model |
|---|---:|---|---:|
| PDD(10 cm), 2 x 2 cm, 100 cm SSD | 58.0 % | small-field 6 MV measurements (57-59 %) | 57.8 % |
| PDD(10 cm), 5 x 5 cm | 62.9 % | BJR Supplement 25 (1996), 6 MV | 63.4 % |
| PDD(10 cm), 10 x 10 cm | 66.7 % | BJR Supplement 25 | 66.3 % |
| PDD(20 cm), 10 x 10 cm | 38.5 % | BJR Supplement 25 | 39.8 % |
| 80-20 % penumbra, 5 x 5 cm, 10 cm deep | 6.5 mm | typical 6 MV commissioning data (6-7 mm) | 6.5 mm |
| output factor, 10 mm cone / 60 mm | 0.893 | Kurup, J Med Phys 35:63 (2010) | 0.911 |
| output factor, 7.5 mm cone | 0.83 | Kurup 2010 | 0.77 |
| output factor, 5 mm cone | 0.67 | Kurup 2010 | 0.49 |

``scripts/crosscheck_pyradplan.py`` compares the engine with pyRadPlan's independent pencil
beam (results/bench/dose_crosscheck.csv and .png, discussed in the README).

Below 10 mm a single Gaussian source cannot follow the measured output (source occlusion);
the MLC fields of the patients are 30 mm and wider, so it does not enter the plans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.special import erf

SQRT2 = np.sqrt(2.0)

# Published 6 MV data the constants are fitted to (sources in the module docstring):
# (field side at the surface mm, depth mm, PDD % at 100 cm SSD)
PUBLISHED_PDD: tuple[tuple[float, float, float], ...] = (
    (20.0, 100.0, 58.0), (50.0, 100.0, 62.9), (100.0, 100.0, 66.7), (100.0, 200.0, 38.5))
# (CyberKnife cone diameter mm, output factor relative to the 60 mm cone, 15 mm deep, 800 mm SAD)
PUBLISHED_OUTPUT_FACTORS: tuple[tuple[float, float], ...] = ((10.0, 0.893), (7.5, 0.83), (5.0, 0.67))
# (field side mm, depth mm, 80-20 % penumbra mm at 100 cm SSD): typical 6 MV linac
# commissioning values (about 6-7 mm at 10 cm depth for fields of a few cm)
PUBLISHED_PENUMBRA: tuple[tuple[float, float, float], ...] = ((50.0, 100.0, 6.5),)
# (distance from the field edge mm, peripheral dose as a fraction of MU), Petti et al. 2006
PUBLISHED_PERIPHERAL: tuple[tuple[float, float], ...] = ((180.0, 0.0016), (710.0, 0.0004))


@dataclass(frozen=True)
class BeamModel:
    """6 MV beam constants; :mod:`scripts.fit_beam_model` fits the starred ones to the
    published data listed in the module docstring (and prints the residuals)."""

    sad_mm: float = 800.0
    mu_per_mm: float = 0.0052  # * primary attenuation
    buildup_mm: float = 3.5
    sigma_water_mm: float = 2.06  # * primary lateral spread in water at the surface
    sigma_depth_per_mm: float = 0.0256  # * its growth with depth: sqrt(s^2 + (k d)^2)
    density_exponent: float = 0.5
    primary_cutoff_sigmas: float = 4.0  # beyond a beamlet's edge, in local sigmas
    min_local_density: float = 0.1  # sigma grows as rho^-1/2 down to this density
    local_density_sigma_mm: float = 3.0  # the density the spread sees: blurred this much
    # lateral electron disequilibrium: the fraction of the primary that a 0.25 g/cc lung moves
    # into a wide kernel (linear in 1 - rho, none at rho >= 1) of sigma (this / rho) mm, rho the
    # mean density over the ray's last disequilibrium_upstream_mm
    disequilibrium_lung: float = 0.0
    disequilibrium_sigma_mm: float = 5.0
    disequilibrium_upstream_mm: float = 20.0  # the density that decides it: the last this many mm
    disequilibrium_local_weight: float = 0.0  # ... mixed (geometric mean) with the local one
    # * phantom scatter: (weight at 10 cm depth, sigma mm); the weight grows linearly with depth
    scatter: tuple[tuple[float, float], ...] = ((0.169, 16.1), (0.090, 40.0))
    scatter_ref_depth_mm: float = 100.0
    scatter_cutoff_mm: float = 250.0
    # head leakage and far scatter: A exp(-r / lambda) per MU, r = distance from the field edge
    leakage_fraction: float = 0.00256
    leakage_length_mm: float = 382.0
    ray_step_mm: float = 3.0
    ray_spacing_mm: float = 4.0
    ref_depth_mm: float = 15.0
    ref_field_mm: float = 60.0

    def depth_dose(self, d: np.ndarray) -> np.ndarray:
        """Primary depth factor: build-up times attenuation."""
        return (1.0 - np.exp(-d / self.buildup_mm)) * np.exp(-self.mu_per_mm * d)

    def disequilibrium(self, rho: np.ndarray) -> np.ndarray:
        """Fraction of the primary moved to the wide kernel at local density rho."""
        return self.disequilibrium_lung * np.clip((1.0 - rho) / 0.75, 0.0, 1.0)

    def scatter_growth(self, d: np.ndarray) -> np.ndarray:
        """Scatter-to-primary ratio per unit kernel weight: linear in depth."""
        return np.asarray(d) / self.scatter_ref_depth_mm

    def leakage(self, r_mm: np.ndarray) -> np.ndarray:
        return self.leakage_fraction * np.exp(-np.maximum(r_mm, 0.0) / self.leakage_length_mm)

    @property
    def n0(self) -> float:
        """Output factor: 1 cGy per MU at the reference point (60 mm field, 15 mm deep)."""
        h = self.ref_field_mm / 2
        p = erf(h / (SQRT2 * self.sigma_water_mm)) ** 2
        g = float(self.scatter_growth(np.array(self.ref_depth_mm)))
        s = sum(w * g * erf(h / (SQRT2 * sig)) ** 2 for w, sig in self.scatter)
        dd = float(self.depth_dose(np.array(self.ref_depth_mm)))
        return float((1.0 - self.leakage_fraction) / (dd * (p + s)))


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
    # samples at whole steps from the source, so the same ray samples the same points in any
    # grid that contains them (a longer phantom changes a depth only where its tissue is)
    t0 = max(step, step * np.floor((dist_c - grid.half_diagonal) / step))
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


def square_beamlets(side_mm: float, step_mm: float) -> np.ndarray:
    """An open square field on the iso plane as beamlets of about ``step_mm`` (the side split
    into whole steps): the field of the water-phantom fits, cross-checks and tests."""
    n = max(1, int(round(side_mm / step_mm)))
    e = -side_mm / 2 + (side_mm / n) * np.arange(n + 1)
    return np.array([[e[i], e[i + 1], e[j], e[j + 1]] for i in range(n) for j in range(n)])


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

    Returns the primary block (points x beamlets, CSC float32), and the beam's aperture-wide
    dose per MU (phantom scatter of the whole aperture plus head leakage) as (row indices,
    values); the leakage reaches every point in front of the source.
    """
    model = model or BeamModel()
    bl = geom.beamlets
    u0, u1, v0, v1 = bl[:, 0].min(), bl[:, 1].max(), bl[:, 2].min(), bl[:, 3].max()
    t, u, v = project(points, geom)
    sad = geom.sad
    ahead = np.flatnonzero(t > 0)
    # leakage: distance from the aperture's bounding box, in physical mm at the point's plane
    du = np.maximum.reduce([u0 - u[ahead], u[ahead] - u1, np.zeros(ahead.size)])
    dv = np.maximum.reduce([v0 - v[ahead], v[ahead] - v1, np.zeros(ahead.size)])
    wide = np.zeros(points.shape[0])
    wide[ahead] = model.leakage(np.hypot(du, dv) * t[ahead] / sad)
    reach = model.scatter_cutoff_mm
    near = np.flatnonzero((t > 0) & (u > u0 - reach) & (u < u1 + reach)
                          & (v > v0 - reach) & (v < v1 + reach))
    tn, un, vn = t[near], u[near], v[near]
    back = model.disequilibrium_upstream_mm if model.disequilibrium_lung > 0 else 0.0
    if not near.size:
        depth = np.zeros(0)
        back = 0.0
    elif back > 0:
        # the same rays, also back_mm towards the source: the density upstream of each point
        both = radiological_depth(grid, geom, np.r_[tn, tn - back], np.r_[un, un],
                                  np.r_[vn, vn], model)
        depth, upstream = both[:near.size], (both[:near.size] - both[near.size:]) / back
    else:
        depth = radiological_depth(grid, geom, tn, un, vn, model)
    iso_scale = sad / tn  # physical mm at distance t -> iso-plane mm
    base = model.n0 * (sad / tn) ** 2 * model.depth_dose(depth)
    # scatter of the whole aperture, shared by its beamlets; the aperture as merged row runs
    scatter = np.zeros(near.size)
    runs = aperture_runs(bl)
    for weight, sigma in model.scatter:
        sig_s = sigma * iso_scale
        for a0, a1, b0, b1 in runs:
            scatter += weight * _rect_profile(un, vn, a0, a1, b0, b1, sig_s)
    wide[near] += scatter * base * model.scatter_growth(depth)
    rho = np.clip(local_density[near], model.min_local_density, 2.0)
    # lateral electron disequilibrium in low density: a fraction of the primary leaves the
    # narrow kernel for a wide one of the whole aperture, whose spread scales as 1 / rho; rho
    # mostly upstream (the mean over the ray's last few cm), as the electrons come from there
    if back > 0:
        w = model.disequilibrium_local_weight  # the local density's share (geometric mean)
        rho_up = np.clip(upstream, model.min_local_density, 2.0) ** (1.0 - w) * rho**w
        lost = model.disequilibrium(rho_up)
        sig_l = model.disequilibrium_sigma_mm / rho_up * iso_scale
        spread = np.zeros(near.size)
        for a0, a1, b0, b1 in runs:
            spread += _rect_profile(un, vn, a0, a1, b0, b1, sig_l)
        wide[near] += lost * spread * base
        base = base * (1.0 - lost)
    # primary, per beamlet, within a few local sigmas of its edges
    sig_w = np.sqrt(model.sigma_water_mm**2 + (model.sigma_depth_per_mm * depth) ** 2)
    sig_p = sig_w * rho ** (-model.density_exponent) * iso_scale
    cut = model.primary_cutoff_sigmas * sig_p
    indptr = [0]
    rows_all, vals_all = [], []
    in_field = np.flatnonzero((un > u0 - cut) & (un < u1 + cut) & (vn > v0 - cut)
                              & (vn < v1 + cut))
    uf, vf, cf = un[in_field], vn[in_field], cut[in_field]
    for b in bl:
        sel = np.flatnonzero((uf > b[0] - cf) & (uf < b[1] + cf) & (vf > b[2] - cf)
                             & (vf < b[3] + cf))
        idx = in_field[sel]
        val = base[idx] * _rect_profile(un[idx], vn[idx], b[0], b[1], b[2], b[3], sig_p[idx])
        rows_all.append(near[idx])
        vals_all.append(val.astype(np.float32))
        indptr.append(indptr[-1] + idx.size)
    primary = sp.csc_matrix(
        (np.concatenate(vals_all), np.concatenate(rows_all).astype(np.int32),
         np.asarray(indptr, dtype=np.int64)), shape=(points.shape[0], bl.shape[0]))
    keep = np.flatnonzero(wide > 0)
    return primary, keep.astype(np.int32), wide[keep].astype(np.float32)


def local_density(grid: DensityGrid, model: BeamModel | None = None) -> np.ndarray:
    """The density the lateral spread sees: the grid blurred by ``local_density_sigma_mm``."""
    model = model or BeamModel()
    return gaussian_filter(grid.density, model.local_density_sigma_mm / grid.spacing,
                           mode="nearest")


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
