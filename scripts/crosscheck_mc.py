"""Check the pencil-beam engine against Monte Carlo: ompMC 0.4, EGSnrc's photon-electron
transport, in water, in a lung slab and in the phantom patients.

ompMC is GPL-3, so it is never a dependency of ckboo: it comes with the optional ``mc`` extra.
Two commands:

    pip install '.[mc]'
    python scripts/crosscheck_mc.py            # every row: about 40 min on 2 cores
    python scripts/crosscheck_mc.py --quick    # the lung-slab rows again: about 4 min

``compare`` recomputes every row from the committed Monte Carlo files without ompMC (the engine
against mc_reference.csv and mc_patient_beams.csv); ``fit`` searches the engine's water and
low-density constants against them.

The Monte Carlo machine is first commissioned against the published 6 MV data the engine was
fitted to (PDD(10 cm) of 2, 5 and 10 cm fields at 100 cm SSD, the 80-20 % penumbra of a 5 cm
field): the shipped Mohan 6 MV spectrum with its energies scaled by one factor, fitted to the
10 cm field's PDD(10 cm), and a Gaussian focal spot behind a collimator halfway to the
isocentre, its width fitted to the penumbra. The comparison in lung then isolates the
heterogeneity physics, not two machines.

Every Monte Carlo run has a fixed number of histories and a fixed seed: a work budget, so the
rows are the same on any machine and under any load (up to round-off, about 1e-16, in the
transport's thread sums: ``--quick --fresh`` rewrites mc_reference.csv byte for byte). Each
finished run is kept in the user's cache (``ckboo.core.cache``), written atomically, so a
stopped run resumes where it was; ``--fresh`` recomputes. A case's histories are split into
SLAB_RUNS independent runs, whose spread is its statistical uncertainty.

Geometry as the robot's: the source 800 mm from the isocentre, which is 50 mm deep (SSD 750 mm);
square fields of 20, 30 and 50 mm at the isocentre; 2 mm voxels where the dose is compared
(10 mm beyond, out to 150 mm either side, so the phantom scatters as a wide one). The slab:
30 mm water, 100 mm lung (0.25 g/cc, ICRU lung), then water. The engine is evaluated on the same
voxel centres and reduced the same way (the same central square, bins and profile bands), so a
difference is the engines', not the scoring's. Head leakage is not transport, so it is left out
of both (``leakage_fraction = 0``) in water and slab, and added to both, as the engine models
it, in the patients' beam doses.

The patients: for each phantom patient, 10 beams (5 of its ILS plan in results/table1.csv, 5
others drawn with a fixed seed), Monte Carlo on the phantom's own 3 mm grid (air, ICRU lung,
water, ICRP bone by density), calibrated to cGy per MU at the engine's reference point (60 mm
field, 15 mm deep, 800 mm SAD), each beamlet at 1 MU; the per-structure mean doses over the dose
matrix's own rows and volumes, the statistical uncertainty from independent seeds.
``--all-nodes`` also scores every node's beam (as the instance files do) for the rank
correlation of the beam dose scores and an ILS re-plan on them.

Writes results/bench/mc_crosscheck.csv (the layout of dose_crosscheck.csv with an ``engine``
column, the Monte Carlo value in ``mc``, its 1-sigma statistical uncertainty in ``mc_sigma``,
``met`` for every row with a target), results/bench/mc_crosscheck.png, and the Monte Carlo
files: mc_reference.csv (slab curves), mc_patient_beams.csv and mc_source.json (the
commissioned source, which ``--quick`` reuses).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ckboo.core.atomic import write_atomic, write_text_atomic
from ckboo.core.cache import user_cache_dir
from ckboo.planning.dose_engine import (
    BeamGeometry,
    BeamModel,
    DensityGrid,
    beam_dose,
    beam_frame,
    local_density,
    square_beamlets,
)
from ckboo.planning.patients import ENGINE_VERSION, PatientLayout, patient_layout, shape_field

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
BENCH = REPO_ROOT / "results" / "bench"
OUT_CSV = BENCH / "mc_crosscheck.csv"
OUT_PNG = BENCH / "mc_crosscheck.png"
SOURCE_JSON = BENCH / "mc_source.json"
REFERENCE_CSV = BENCH / "mc_reference.csv"  # the Monte Carlo curves, in Gy per particle
PATIENT_CSV = BENCH / "mc_patient_beams.csv"
CACHE = user_cache_dir("mc")

SEED = 2026  # first Philox seed of every run; the second numbers the run
SAD_MM = 800.0
ISO_DEPTH_MM = 50.0
FIELDS_MM = (20.0, 30.0, 50.0)
LUNG_MM = (30.0, 130.0)  # depth range of the slab's lung
LUNG_DENSITY = 0.25
VOXEL_MM = 2.0
COARSE_MM = 10.0
HALF_WIDTH_MM = 150.0
DEPTH_MM = 300.0
FINE_DEPTH_MM = 260.0
PROFILE_DEPTH_MM = 80.0  # mid-lung in the slab
BIN_MM = 20.0  # depth-dose comparison bins: ten 2 mm voxels
SLAB_RUNS = 4  # independent runs per slab case (seeds 0-3): the statistics come from them
DMAX_BAND_MM = (12.0, 18.0)  # each depth dose normalized to its mean here (water, d_max)
COMPARE_FROM_MM = 20.0  # "beyond the build-up"
COMPARE_TO_MM = 250.0
HISTORIES = 120_000  # per field: about 70 s on 2 cores (each history splits into 20 photons)
COMMISSION_HISTORIES = 120_000

# published 6 MV data pb-2 is fitted to, at 100 cm SSD (ckboo/planning/dose_engine.py)
PUBLISHED_PDD10 = {20.0: 58.0, 50.0: 62.9, 100.0: 66.7}
PUBLISHED_PENUMBRA_MM = 6.5  # 5 cm field, 10 cm deep
COMMISSION_SCALES = (1.0, 0.9)  # the two energy scales the fit interpolates between

# patients
PATIENT_BEAMS = 10
PLAN_BEAMS = 5  # of the 10, from the ILS plan
PATIENT_SEEDS = 4  # independent runs per beam: the structure means' uncertainty
PATIENT_HISTORIES = 40_000  # per beam, over all its seeds
ALL_NODE_HISTORIES = 12_000  # per beam for --all-nodes (<= 5 % in the beam dose score)
REF_FIELD_MM = 60.0
COLLIMATOR_FRACTION = 0.5  # the collimator plane, as a fraction of the source-isocentre distance
REF_DEPTH_MM = 15.0
REF_HISTORIES = 400_000

TARGET_WATER_PCT, TARGET_LUNG_PCT = 2.0, 3.0
TARGET_WATER_PENUMBRA_MM, TARGET_LUNG_PENUMBRA_MM = 1.0, 2.0
TARGET_PATIENT_PCT, TARGET_PATIENT_FLOOR = 3.0, 0.005  # 0.5 % of the beam's target dose
TARGET_SPEARMAN = 0.95
TARGET_COMMISSION_PDD, TARGET_COMMISSION_PENUMBRA_MM = 1.0, 1.0

# the low-density constants the fit step searches (BeamModel fields)
FIT_LUNG_GRID: dict[str, tuple[float, ...]] = {
    "disequilibrium_lung": (0.1, 0.15, 0.2, 0.25, 0.3),
    "disequilibrium_sigma_mm": (3.0, 5.0, 8.0),
    "disequilibrium_upstream_mm": (10.0, 20.0, 30.0),
    "disequilibrium_local_weight": (0.0, 0.3, 0.5),
}
FIT_MC_WEIGHT = 0.5  # of a Monte Carlo depth-dose bin's % miss, against a published % point
FIT_MAX_EVALUATIONS = 200

# other engines compared beside the current one, as changes to today's BeamModel: the ones it
# replaced (before and after against the same reference) and candidates; the candidate below is
# the fit step's best low-density constants on pb-2's water constants
OTHER_ENGINES: dict[str, dict[str, float]] = {
    "pb-2 + disequilibrium (candidate)": {"disequilibrium_lung": 0.25,
                                          "disequilibrium_sigma_mm": 5.0,
                                          "disequilibrium_upstream_mm": 20.0,
                                          "disequilibrium_local_weight": 0.3},
}

AIR_DENSITY = 0.05  # below: air (the phantoms' trachea, outside the body)
MEDIA = ("AIR700ICRU", "LUNG700ICRU", "H2O700ICRU", "ICRPBONE700ICRU")


# ---------------------------------------------------------------- the Monte Carlo source
@dataclass(frozen=True)
class SourceModel:
    """The Monte Carlo machine: a shipped spectrum with its energies scaled, and a Gaussian
    focal spot behind a collimator halfway to the isocentre."""

    spectrum: str = "mohan6"
    energy_scale: float = 1.0
    focal_spot_mm: float = 0.0  # sigma of the Gaussian focal spot; 0: a point source


def read_spectrum(path: Path) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """An EGSnrc ``.spectrum`` file: (bin upper edges MeV, values, lowest edge, per MeV?)."""
    lines = [ln.split() for ln in Path(path).read_text().splitlines()[1:] if ln.strip()]
    n, e_min, mode = int(lines[0][0]), float(lines[0][1]), int(lines[0][2])
    rows = np.array([[float(a), float(b)] for a, b in lines[1:n + 1]])
    if rows.shape != (n, 2):
        raise ValueError(f"{path}: {rows.shape[0]} bins, the header says {n}")
    return rows[:, 0], rows[:, 1], e_min, mode == 1


def mc_spectrum(model: SourceModel):
    import ompmc

    e, v, e_min, per_mev = read_spectrum(ompmc.data_path() / "spectra" / f"{model.spectrum}.spectrum")
    s = model.energy_scale
    return ompmc.Spectrum.from_histogram(e * s, v, e_min=e_min * s, per_mev=per_mev)


def run_mc(key: dict, geometry, beams: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
           model: SourceModel, histories: int, run: int, fresh: bool
           ) -> tuple[np.ndarray, np.ndarray]:
    """Dose and relative uncertainty cubes of one Monte Carlo run, from the cache when it has it.

    ``beams``: (source, isocentre, beamlet rectangles u0, u1, v0, v1 on the iso plane) per beam,
    all in mm, each beamlet at 1 MU: it weighs its area over the reference field's, so every
    beamlet carries the same fluence per area as the reference field per MU, which is pb-2's
    "1 MU per beamlet". The beamlets' openings sit on the collimator plane, COLLIMATOR_FRACTION
    of the way from the source to the isocentre, so the Gaussian focal spot blurs their edges
    as a real head's does.
    """
    import ompmc

    h = hashlib.sha256(json.dumps({**key, "model": asdict(model), "histories": histories,
                                   "run": run, "seed": SEED, "ompmc": ompmc.__version__,
                                   "collimator": COLLIMATOR_FRACTION},
                                  sort_keys=True).encode()).hexdigest()[:20]
    path = CACHE / f"{key['case']}-{h}.npz"
    if path.exists() and not fresh:
        z = np.load(path)
        return z["dose"], z["uncertainty"]
    i_beam, sources, openings, weights = [], [], [], []
    for b, (src, iso, rects) in enumerate(beams):
        at_iso = iso_rectangles(src, iso, rects)
        f = COLLIMATOR_FRACTION
        openings.append(np.hstack([src + f * (at_iso[:, :3] - src), f * at_iso[:, 3:]]))
        sources.append(src)
        i_beam.append(np.full(len(rects), b))
        weights.append((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2]) / REF_FIELD_MM**2)
    o = np.vstack(openings) / 10.0
    source = ompmc.BeamletSource(i_beam=np.concatenate(i_beam), source=np.array(sources) / 10.0,
                                 corner=o[:, :3], side1=o[:, 3:6], side2=o[:, 6:9])
    spot = model.focal_spot_mm / 10.0
    dose, unc = ompmc.calc_forward(geometry, source, np.concatenate(weights), mc_spectrum(model),
                                   ompmc.Physics(seeds=(SEED, run)), n_histories=histories,
                                   n_batches=10, gaussian_source=spot > 0,
                                   source_width=max(spot, 1e-6))
    write_atomic(path, lambda fh: np.savez(fh, dose=dose, uncertainty=unc), binary=True)
    return dose, unc


def iso_rectangles(source: np.ndarray, iso: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Iso-plane rectangles (u0, u1, v0, v1) in the engine's beam frame as (corner, side1,
    side2) rows of 9, mm."""
    _, eu, ev = beam_frame(source, iso)
    u0, u1, v0, v1 = (rects[:, k:k + 1] for k in range(4))
    return np.hstack([iso + u0 * eu + v0 * ev, (u1 - u0) * eu, (v1 - v0) * ev])


# ---------------------------------------------------------------- water and the lung slab
@dataclass(frozen=True)
class SlabCase:
    name: str
    field_mm: float  # side at the aperture plane
    ssd_mm: float
    aperture_depth_mm: float  # where the field is defined (the isocentre)
    lung: bool
    histories: int
    profile_depth_mm: float = PROFILE_DEPTH_MM

    @property
    def sad_mm(self) -> float:
        return self.ssd_mm + self.aperture_depth_mm

    def central_voxels(self) -> int:
        """Side of the central square (odd, in voxels) the depth dose averages: about half the
        field at the surface, so the statistics are alike for every field."""
        n = max(3, int(round(0.5 * self.field_mm * self.ssd_mm / self.sad_mm / VOXEL_MM)))
        return n if n % 2 else n + 1

    def fine_half_mm(self) -> float:
        """Half width of the 2 mm region: the field at the deepest compared depth plus 24 mm."""
        half = 0.5 * self.field_mm * (self.ssd_mm + FINE_DEPTH_MM) / self.sad_mm + 24.0
        return 2.0 * np.ceil((half - 1.0) / 2.0) + 1.0  # odd: a voxel centred on the axis


def lateral_bounds(case: SlabCase) -> np.ndarray:
    f = case.fine_half_mm()
    fine = np.arange(-f, f + 1e-9, VOXEL_MM)
    coarse = np.arange(f + COARSE_MM, HALF_WIDTH_MM + 1e-9, COARSE_MM)
    return np.concatenate([-coarse[::-1], fine, coarse])


def depth_bounds() -> np.ndarray:
    fine = np.arange(0.0, FINE_DEPTH_MM + 1e-9, VOXEL_MM)
    return np.concatenate([fine, np.arange(FINE_DEPTH_MM + COARSE_MM, DEPTH_MM + 1e-9, COARSE_MM)])


def slab_density(case: SlabCase, z_centres: np.ndarray) -> np.ndarray:
    rho = np.ones_like(z_centres)
    if case.lung:
        rho[(z_centres >= LUNG_MM[0]) & (z_centres < LUNG_MM[1])] = LUNG_DENSITY
    return rho


def slab_geometry(case: SlabCase):
    import ompmc

    xb, zb = lateral_bounds(case), depth_bounds()
    zc = 0.5 * (zb[1:] + zb[:-1])
    rho = slab_density(case, zc)
    mat = np.where(rho < 0.9, 2, 3).astype(np.int32)  # MEDIA, from 1
    shape = (xb.size - 1, xb.size - 1, zb.size - 1)
    density = np.asfortranarray(np.broadcast_to(rho, shape), dtype=np.float64)
    material = np.asfortranarray(np.broadcast_to(mat, shape), dtype=np.int32)
    return ompmc.Geometry(xb / 10.0, xb / 10.0, zb / 10.0, list(MEDIA), density, material)


def slab_beam(case: SlabCase) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source, isocentre, pb-2 beamlets) of a slab case: the beam runs down +z."""
    iso = np.array([0.0, 0.0, case.aperture_depth_mm])
    src = iso - np.array([0.0, 0.0, case.sad_mm])
    return src, iso, square_beamlets(case.field_mm, 2.5)


@dataclass(frozen=True)
class SlabCurves:
    """A case's central-square depth dose and folded profile, one row per independent run
    (the engine: one run). Statistics come from the spread of the runs, which counts the
    correlation between voxels that one particle's track makes."""

    depth: np.ndarray  # voxel centres, mm
    central: np.ndarray  # (runs, depths): dose averaged over the central square
    offaxis: np.ndarray  # profile positions, mm (0 = the axis)
    profile: np.ndarray  # (runs, positions): folded profile at the profile depth


def mean_sigma(per_run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs (axis 0) and the standard error of that mean (0 for one run)."""
    per_run = np.asarray(per_run, dtype=float)
    k = per_run.shape[0]
    sigma = per_run.std(axis=0, ddof=1) / np.sqrt(k) if k > 1 else np.zeros(per_run.shape[1:])
    return per_run.mean(axis=0), sigma


def reduce_cube(case: SlabCase, dose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """(depths, central-square depth dose, profile positions, folded profile) of one dose cube:
    the profile folds four half-profiles, across a band of three voxels and the two voxels
    around the profile depth."""
    xb, zb = lateral_bounds(case), depth_bounds()
    xc, zc = 0.5 * (xb[1:] + xb[:-1]), 0.5 * (zb[1:] + zb[:-1])
    mid = int(np.argmin(np.abs(xc)))
    h = case.central_voxels() // 2
    central = dose[mid - h:mid + h + 1, mid - h:mid + h + 1, :].mean(axis=(0, 1))
    fine = np.flatnonzero(np.abs(xc) < case.fine_half_mm())
    right = fine[xc[fine] >= 0]
    left = 2 * mid - right
    zsel = np.flatnonzero(np.abs(zc - case.profile_depth_mm) <= VOXEL_MM / 2 + 1e-9)
    band = np.arange(mid - 1, mid + 2)
    halves = [dose[np.ix_(right, band, zsel)], dose[np.ix_(left, band, zsel)],
              dose[np.ix_(band, right, zsel)].transpose(1, 0, 2),
              dose[np.ix_(band, left, zsel)].transpose(1, 0, 2)]
    profile = np.stack(halves).mean(axis=(0, 2, 3))
    keep = zc < FINE_DEPTH_MM
    return zc[keep], central[keep], xc[right], profile


def curves_of_runs(case: SlabCase, cubes: list[np.ndarray]) -> SlabCurves:
    parts = [reduce_cube(case, d) for d in cubes]
    return SlabCurves(parts[0][0], np.stack([p[1] for p in parts]), parts[0][2],
                      np.stack([p[3] for p in parts]))


def transport_model(model: BeamModel | None = None) -> BeamModel:
    """The engine as the patients use it, without head leakage (not transport; see the
    module docstring)."""
    return replace(model or BeamModel(), leakage_fraction=0.0)


def engine_cube_points(case: SlabCase) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The voxel centres reduce_cube reads (central square, profile bands), as points and
    their cube indices."""
    xb, zb = lateral_bounds(case), depth_bounds()
    xc, zc = 0.5 * (xb[1:] + xb[:-1]), 0.5 * (zb[1:] + zb[:-1])
    mid = int(np.argmin(np.abs(xc)))
    h = max(case.central_voxels() // 2, 1)
    need = np.zeros((xc.size, xc.size, zc.size), dtype=bool)
    need[mid - h:mid + h + 1, mid - h:mid + h + 1, :] = True
    zsel = np.abs(zc - case.profile_depth_mm) <= VOXEL_MM / 2 + 1e-9
    need[:, mid - 1:mid + 2, zsel] = True
    need[mid - 1:mid + 2, :, zsel] = True
    idx = np.nonzero(need)
    pts = np.stack([xc[idx[0]], xc[idx[1]], zc[idx[2]]], axis=1)
    return pts, idx


def engine_slab(case: SlabCase, model: BeamModel | None = None) -> SlabCurves:
    """The engine (``model``, default the current one) on the case's voxel centres, reduced as
    the Monte Carlo cube is."""
    model = transport_model(model)
    spacing = VOXEL_MM
    n_lat = int(round(2 * HALF_WIDTH_MM / spacing))
    z_centres = np.arange(-20.0, DEPTH_MM, spacing) + spacing / 2
    x_centres = -HALF_WIDTH_MM + spacing / 2 + spacing * np.arange(n_lat)
    rho_z = np.where(z_centres > 0, slab_density(case, np.maximum(z_centres, 0.0)), 0.0)
    grid = DensityGrid(np.broadcast_to(rho_z, (n_lat, n_lat, z_centres.size)).copy(),
                       np.array([x_centres[0], x_centres[0], z_centres[0]]), spacing)
    local_grid = DensityGrid(local_density(grid, model), grid.origin, spacing)
    pts, idx = engine_cube_points(case)
    src, iso, rects = slab_beam(case)
    prim, rows, vals = beam_dose(grid, pts, np.maximum(local_grid.sample(pts), 1e-3),
                                 BeamGeometry(src, iso, rects), model)
    d = np.asarray(prim.sum(axis=1)).ravel()
    d[rows] += vals
    xb, zb = lateral_bounds(case), depth_bounds()
    cube = np.zeros((xb.size - 1, xb.size - 1, zb.size - 1))
    cube[idx] = d
    return curves_of_runs(case, [cube])


def mc_slab(case: SlabCase, model: SourceModel, fresh: bool) -> SlabCurves:
    """SLAB_RUNS independent Monte Carlo runs of the case, its histories shared among them."""
    src, iso, rects = slab_beam(case)
    key = {"case": case.name, "field": case.field_mm, "ssd": case.ssd_mm,
           "aperture_depth": case.aperture_depth_mm, "lung": case.lung,
           "voxel": VOXEL_MM, "fine_half": case.fine_half_mm()}
    geometry = slab_geometry(case)
    cubes = [run_mc(key, geometry, [(src, iso, rects)], model, case.histories // SLAB_RUNS, run,
                    fresh)[0] for run in range(SLAB_RUNS)]
    return curves_of_runs(case, cubes)


def normalized(c: SlabCurves) -> np.ndarray:
    """Each run's depth dose relative to its own mean over the d_max band (water)."""
    band = (c.depth >= DMAX_BAND_MM[0]) & (c.depth <= DMAX_BAND_MM[1])
    return c.central / c.central[:, band].mean(axis=1, keepdims=True)


def binned(depth: np.ndarray, per_run: np.ndarray, lo: float, hi: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Means over BIN_MM bins from lo to hi: (bin centres, means, their standard errors)."""
    edges = np.arange(lo, hi + 1e-9, BIN_MM)
    sel = [(depth >= a) & (depth < b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    means, sigma = mean_sigma(np.stack([per_run[:, m].mean(axis=1) for m in sel], axis=1))
    return 0.5 * (edges[:-1] + edges[1:]), means, sigma


def penumbra(x: np.ndarray, prof: np.ndarray) -> float:
    """80-20 % width of a folded profile (x >= 0, ascending) normalized to its value on axis."""
    p = prof / prof[0]
    below80 = int(np.argmax(p < 0.8))
    below20 = int(np.argmax(p < 0.2))

    def cross(level: float, k: int) -> float:
        return float(np.interp(level, [p[k], p[k - 1]], [x[k], x[k - 1]]))

    return cross(0.2, below20) - cross(0.8, below80)


def penumbra_of(c: SlabCurves) -> tuple[float, float]:
    """The penumbra of the runs' mean profile, and its standard error from the runs'."""
    value = penumbra(c.offaxis, c.profile.mean(axis=0))
    if c.profile.shape[0] == 1:
        return value, 0.0
    return value, float(mean_sigma(np.array([penumbra(c.offaxis, p) for p in c.profile]))[1])


def pdd_at(c: SlabCurves, depth_mm: float) -> tuple[float, float]:
    """Percent depth dose at depth_mm and its sigma: the mean of the voxels within 5 mm (the
    depth dose is straight there, so the mean is the value at depth_mm)."""
    sel = np.abs(c.depth - depth_mm) <= 5.0
    m, sd = mean_sigma(normalized(c)[:, sel].mean(axis=1))
    return 100 * float(m), 100 * float(sd)


# ---------------------------------------------------------------- commissioning
def commission_case(field_mm: float, profile_depth: float = 100.0) -> SlabCase:
    return SlabCase(f"commission-{field_mm:g}mm", field_mm, 1000.0, 0.0, False,
                    COMMISSION_HISTORIES, profile_depth)


def commission(curves: dict, fresh: bool, log) -> tuple[SourceModel, dict]:
    """Fit the energy scale to the 10 cm field's PDD(10 cm) (two scales, interpolated), then
    the focal spot to the 5 cm field's penumbra; run the fitted machine's fields
    (into ``curves``) for the commissioning rows."""
    pdds = []
    for s in COMMISSION_SCALES:
        m = SourceModel(energy_scale=s)
        pdds.append(pdd_at(mc_slab(commission_case(100.0), m, fresh), 100.0)[0])
        log(f"commission: energy scale {s}: PDD(10 cm) 10 x 10 cm {pdds[-1]:.2f} %")
    (s0, s1), (p0, p1) = COMMISSION_SCALES, pdds
    scale = float(s0 + (PUBLISHED_PDD10[100.0] - p0) * (s1 - s0) / (p1 - p0))
    point = SourceModel(energy_scale=round(scale, 4))
    pen0 = penumbra_of(mc_slab(commission_case(50.0), point, fresh))[0]
    # the focal spot adds in quadrature: 80-20 % of a Gaussian is 1.683 sigma; behind a
    # collimator halfway (500 mm), 10 cm deep at 100 cm SSD sees the spot x (1100 - 500) / 500;
    # then one secant step on the blurred machine's own penumbra
    extra = max(PUBLISHED_PENUMBRA_MM**2 - pen0**2, 0.0) ** 0.5
    spot = round(extra / (1.683 * 1.2), 3)
    first = SourceModel(energy_scale=point.energy_scale, focal_spot_mm=spot)
    pen1 = penumbra_of(mc_slab(commission_case(50.0), first, fresh))[0]
    if pen1 > pen0:
        spot = round(spot * extra / (pen1**2 - pen0**2) ** 0.5, 3)
    model = SourceModel(energy_scale=point.energy_scale, focal_spot_mm=spot)
    log(f"commission: energy scale {model.energy_scale}, penumbra {pen0:.2f} mm (point "
        f"source), {pen1:.2f} mm (spot {first.focal_spot_mm} mm); focal spot {spot} mm")
    for field_mm in PUBLISHED_PDD10:
        case = commission_case(field_mm)
        curves[case.name] = mc_slab(case, model, fresh)
    return model, {"pdd10_10cm_at_scales": dict(zip(map(str, COMMISSION_SCALES), pdds,
                                                    strict=True)),
                   "penumbra_mm_point_source": pen0,
                   "penumbra_mm_at_first_spot": [first.focal_spot_mm, pen1]}


def commission_rows(mc: dict[str, SlabCurves]) -> list[dict]:
    """The commissioned Monte Carlo machine against the published data, in water at 100 cm
    SSD (the ``ckboo`` column holds the published value)."""
    rows = []
    for field_mm, published in PUBLISHED_PDD10.items():
        c = mc[commission_case(field_mm).name]
        p, ps = pdd_at(c, 100.0)
        rows.append(row(f"commission-{field_mm:g}mm", "PDD(100 mm) at 100 cm SSD: Monte Carlo "
                        "(mc) against published (ckboo)", p, ps, published, "% of d_max",
                        TARGET_COMMISSION_PDD, f"within {TARGET_COMMISSION_PDD:g} % point"))
        if field_mm == 50.0:
            rows.append(row(f"commission-{field_mm:g}mm", "80-20 % penumbra at 100 mm: Monte "
                            "Carlo (mc) against published (ckboo)", *penumbra_of(c),
                            PUBLISHED_PENUMBRA_MM, "mm", TARGET_COMMISSION_PENUMBRA_MM,
                            f"within {TARGET_COMMISSION_PENUMBRA_MM:g} mm"))
    return rows


def row(case: str, quantity: str, mc: float, mc_sigma: float, ours: float, unit: str,
        limit: float | None, target: str) -> dict:
    """One CSV row. ``ckboo`` holds the engine's value (for commissioning rows, the published
    one); ``difference`` is ckboo - mc."""
    diff = ours - mc
    met = "" if limit is None else bool(abs(diff) <= limit)
    return {"case": case, "quantity": quantity, "mc": mc, "mc_sigma": mc_sigma, "ckboo": ours,
            "difference": diff, "unit": unit, "target": target, "met": met}


# ---------------------------------------------------------------- the slab rows
def slab_cases(lung: bool) -> list[SlabCase]:
    kind = "lung" if lung else "water"
    return [SlabCase(f"{kind}-{f:g}mm", f, SAD_MM - ISO_DEPTH_MM, ISO_DEPTH_MM, lung, HISTORIES)
            for f in FIELDS_MM]


def compare_slab(case: SlabCase, mc: SlabCurves, curves: dict,
                 model: BeamModel | None = None) -> list[dict]:
    """The engine (``model``, default the current one) against the Monte Carlo curves of one
    water or slab case."""
    pb = engine_slab(case, model)
    mv, pv = normalized(mc), normalized(pb)
    curves[case.name] = (mc, pb)
    rows = []
    limit = TARGET_LUNG_PCT if case.lung else TARGET_WATER_PCT
    regions = ([("in the lung", LUNG_MM[0], LUNG_MM[1]), ("beyond the lung", LUNG_MM[1],
                COMPARE_TO_MM)] if case.lung else [("beyond the build-up", COMPARE_FROM_MM,
                                                    COMPARE_TO_MM)])
    for label, lo, hi in regions:
        centres, m, ms = binned(mc.depth, mv, lo, hi)
        p = binned(pb.depth, pv, lo, hi)[1]
        dev = 100 * (p / m - 1)
        k = int(np.argmax(np.abs(dev)))
        rows.append({"case": case.name, "quantity": f"depth dose {label} ({lo:g}-{hi:g} mm), "
                     f"max |ckboo / mc - 1| over {BIN_MM:g} mm bins (at {centres[k]:g} mm)",
                     "mc": 100 * m[k], "mc_sigma": 100 * ms[k], "ckboo": 100 * p[k],
                     "difference": float(abs(dev[k])), "unit": "%",
                     "target": f"<= {limit:g} %", "met": bool(abs(dev[k]) <= limit)})
    for d in (50.0, 100.0, 150.0, 200.0):
        (m, ms), (p, _) = pdd_at(mc, d), pdd_at(pb, d)
        rows.append(row(case.name, f"depth dose at {d:g} mm", m, ms, p, "% of d_max", None, ""))
    (pen_m, pen_s), (pen_p, _) = penumbra_of(mc), penumbra_of(pb)
    plimit = TARGET_LUNG_PENUMBRA_MM if case.lung else TARGET_WATER_PENUMBRA_MM
    where = "in the lung" if case.lung else "in water"
    rows.append(row(case.name, f"80-20 % penumbra at {case.profile_depth_mm:g} mm ({where})",
                    pen_m, pen_s, pen_p, "mm", plimit, f"within {plimit:g} mm"))
    return rows


def heterogeneity_rows(curves: dict) -> list[dict]:
    """The lung-to-water dose ratio on the axis (each field): the engine's against Monte
    Carlo's. The water residual of the two machines cancels in it, leaving the heterogeneity
    physics."""
    rows = []
    for f in FIELDS_MM:
        (mw, pw), (ml, pl) = curves[f"water-{f:g}mm"], curves[f"lung-{f:g}mm"]
        for label, lo, hi in (("in the lung", LUNG_MM[0], LUNG_MM[1]),
                              ("beyond the lung", LUNG_MM[1], COMPARE_TO_MM)):
            c, a, a_sd = binned(mw.depth, normalized(ml) / normalized(mw), lo, hi)
            b = binned(pw.depth, normalized(pl) / normalized(pw), lo, hi)[1]
            dev = 100 * (b / a - 1)
            k = int(np.argmax(np.abs(dev)))
            rows.append({"case": f"lung/water-{f:g}mm",
                         "quantity": f"heterogeneity factor {label}, max |ckboo / mc - 1| over "
                         f"{BIN_MM:g} mm bins (at {c[k]:g} mm)", "mc": a[k], "mc_sigma": a_sd[k],
                         "ckboo": b[k], "difference": float(abs(dev[k])), "unit": "%",
                         "target": "", "met": ""})
    return rows


# ---------------------------------------------------------------- patients
def patient_geometry(phantom):
    import ompmc

    rho = phantom.density
    mat = np.select([rho < AIR_DENSITY, rho < 0.6, rho < 1.2], [1, 2, 3], 4).astype(np.int32)
    density = np.where(rho < AIR_DENSITY, 0.0012, rho)
    bounds = [(phantom.origin[k] - phantom.spacing / 2 + phantom.spacing
               * np.arange(phantom.shape[k] + 1)) / 10.0 for k in range(3)]
    return ompmc.Geometry(*bounds, list(MEDIA), np.asfortranarray(density, dtype=np.float64),
                          np.asfortranarray(mat))


def reference_case() -> SlabCase:
    """pb-2's reference point: 60 mm field, 15 mm deep, 800 mm SAD."""
    return SlabCase("reference-60mm", REF_FIELD_MM, SAD_MM - REF_DEPTH_MM, REF_DEPTH_MM, False,
                    REF_HISTORIES)


def calibration(mc: SlabCurves) -> float:
    """cGy per MU per unit Monte Carlo dose: both engines over the same central voxels around
    the reference point, the leakage-free engine giving 1 cGy per MU there (its N0)."""
    pb = engine_slab(reference_case())
    band = np.abs(mc.depth - REF_DEPTH_MM) <= 3.0 + 1e-9
    return float(pb.central[:, band].mean() / mc.central[:, band].mean())


def patient_beams(name: str, instance) -> tuple[list[int], list[int]]:
    """(nodes, of which in the ILS plan): 5 of the ILS plan's beams, evenly along its sequence
    in results/table1.csv, and 5 other nodes drawn with a fixed seed."""
    t1 = pd.read_csv(REPO_ROOT / "results" / "table1.csv", keep_default_na=False)
    seq = [int(v) for v in t1[(t1["instance"] == name) & (t1["method"] == "ils")]["sequence"]
           .iloc[0].split()]
    plan = [seq[int(k)] for k in np.linspace(0, len(seq) - 1, PLAN_BEAMS)]
    rest = sorted(set(int(b) for b in instance.beam_nodes) - set(seq))
    rng = np.random.default_rng(SEED)
    others = sorted(int(b) for b in rng.choice(rest, PATIENT_BEAMS - PLAN_BEAMS, replace=False))
    return plan + others, plan


def structure_means(dose_rows: np.ndarray, rowsets: dict) -> dict[str, float]:
    return {n: float(np.dot(dose_rows[r.rows], r.volume) / r.volume.sum())
            for n, r in rowsets.items()}


def patient_instance(name: str):
    from ckboo.core.instance import load_instance
    from ckboo.core.paths import PATIENTS_DIR

    return load_instance(PATIENTS_DIR / f"{name}.json")


def field_of(patient: PatientLayout, node: int) -> np.ndarray:
    """The MLC beamlets of a node's beam, as the patient's dose matrix has them."""
    ph = patient.phantom
    ptv = ph.voxel_centers()[ph.masks["Target"].ravel()]
    return shape_field(ptv, patient.nodes.coords[node], patient.isocenter, ph.spacing)


def scored_structures(patient: PatientLayout) -> dict:
    """The target and OARs of the beam dose score, less any that is air in the phantom (its
    trachea): ompMC scores no dose in air, and the engine scores it as tissue at density 0.1,
    so neither number means anything there; both engines' scores leave it out."""
    from ckboo.planning.patients import OARS

    ph = patient.phantom
    masks = ph.exclusive_masks()
    return {k: v for k, v in patient.structure_rows().items()
            if k in ("Target", *OARS) and ph.density[masks[k]].mean() >= AIR_DENSITY}


def mc_patient_beams(names: list[str], model: SourceModel, k_cal: float, all_nodes: bool,
                     fresh: bool, log) -> list[dict]:
    """Monte Carlo per-structure mean dose of each chosen beam (cGy per MU, leakage-free),
    each beamlet at 1 MU, over the dose matrix's own rows; sigma from PATIENT_SEEDS runs."""
    out = []
    for name in names:
        patient, inst = patient_layout(name), patient_instance(name)
        geometry = patient_geometry(patient.phantom)
        rowsets = scored_structures(patient)
        beam_nodes = [int(b) for b in inst.beam_nodes]
        chosen, plan = patient_beams(name, inst)
        todo = chosen + ([b for b in beam_nodes if b not in chosen] if all_nodes else [])
        t0 = time.perf_counter()
        for node in tqdm(todo, desc=f"Monte Carlo {name}", unit="beam", file=sys.stderr):
            src = patient.nodes.coords[node]
            rects = field_of(patient, node)
            detailed = node in chosen
            hist = (PATIENT_HISTORIES if detailed else ALL_NODE_HISTORIES) // PATIENT_SEEDS
            per_run = []
            for run in range(PATIENT_SEEDS):
                key = {"case": f"{name}-node{node}", "patient": repr(patient.case),
                       "src": [round(float(x), 6) for x in src],
                       "rects": hashlib.sha256(rects.tobytes()).hexdigest()[:16]}
                dose, _ = run_mc(key, geometry, [(src, patient.isocenter, rects)], model, hist,
                                 run, fresh)
                flat = np.asarray(dose).ravel(order="C")[patient.voxel_index] * k_cal
                per_run.append(structure_means(flat, rowsets))
            for s in rowsets:
                vals = np.array([p[s] for p in per_run])
                out.append({"patient": name, "node": node, "in_ils_plan": node in plan,
                            "detailed": detailed, "structure": s, "mc_phys": vals.mean(),
                            "mc_phys_sigma": vals.std(ddof=1) / np.sqrt(PATIENT_SEEDS)})
        log(f"{name}: {len(todo)} beams in {time.perf_counter() - t0:.0f} s")
    return out


def beam_means(patient: PatientLayout, node: int, model: BeamModel, grid: DensityGrid,
               points: np.ndarray, rowsets: dict) -> dict[str, float]:
    """The engine's per-structure mean dose of one node's beam, every beamlet at 1 MU."""
    local = local_density(grid, model).ravel()[patient.voxel_index]
    geom = BeamGeometry(patient.nodes.coords[node], patient.isocenter, field_of(patient, node))
    prim, r, v = beam_dose(grid, points, local, geom, model)
    dose = np.asarray(prim.sum(axis=1)).ravel()
    dose[r] += v
    return structure_means(dose, rowsets)


def patient_dose_table(beams: pd.DataFrame, model: BeamModel | None, log) -> pd.DataFrame:
    """Each beam and structure: the engine's mean dose (leakage included) and the Monte Carlo
    one with the engine's own leakage added (head leakage is not transport):
    mc = (1 - L) mc_phys + (engine - (1 - L) engine_phys). ``model`` None: the current engine,
    whose full doses are the instance file's (every beam); otherwise that engine on the
    detailed beams only."""
    current = model is None
    model = model or BeamModel()
    df = beams if current else beams[beams["detailed"]]
    df = df.copy()
    df["pb"], df["mc"], df["mc_sigma"] = np.nan, np.nan, np.nan
    keep = 1.0 - model.leakage_fraction
    scored = []
    for name, sub in df.groupby("patient", sort=True):
        patient, inst = patient_layout(name, model=model), patient_instance(name)
        ph = patient.phantom
        grid = DensityGrid(ph.density, ph.origin, ph.spacing)
        points = ph.voxel_centers()[patient.voxel_index]
        rowsets = scored_structures(patient)
        sub = sub[sub["structure"].isin(rowsets)]
        scored.append(sub.index)
        for node in tqdm(sorted(int(n) for n in sub["node"].unique()), desc=f"engine {name}",
                         unit="beam", file=sys.stderr, leave=False):
            phys = beam_means(patient, node, transport_model(model), grid, points, rowsets)
            if current:
                full = {st: float(inst.dose[st][node]) for st in rowsets}
            else:
                full = beam_means(patient, node, model, grid, points, rowsets)
            for idx in sub.index[sub["node"] == node]:
                st = df.at[idx, "structure"]
                df.at[idx, "pb"] = full[st]
                df.at[idx, "mc"] = keep * df.at[idx, "mc_phys"] + full[st] - keep * phys[st]
                df.at[idx, "mc_sigma"] = keep * df.at[idx, "mc_phys_sigma"]
        log(f"engine on {name}: {sub['node'].nunique()} beams")
    return df.loc[np.concatenate(scored)]


def beam_scores(part, col: str):
    wide = part.pivot(index="node", columns="structure", values=col)
    return wide.drop(columns="Target").sum(axis=1) / wide["Target"]


def replan_rows(name: str, part) -> list[dict]:
    """The ILS plan on the engine's beam dose scores against the ILS plan on Monte Carlo's:
    how many beams they share, and what each plan scores on the Monte Carlo instance."""
    import solvers  # noqa: F401  (registers the solvers)
    from ckboo.core.instance import load_instance
    from ckboo.core.objective import evaluate
    from ckboo.core.paths import PATIENTS_DIR
    from ckboo.core.registry import make_solver, solver_class

    inst = load_instance(PATIENTS_DIR / f"{name}.json")
    dose = {s: list(inst.dose[s]) for s in inst.dose}
    for _, r in part.iterrows():
        dose[r["structure"]][int(r["node"])] = float(r["mc"])
    mc_inst = inst.with_changes(dose=dose)
    stop = solver_class("ils").default_stop
    plans = {k: make_solver("ils").solve(i, stop, 0) for k, i in (("pb", inst), ("mc", mc_inst))}
    a, b = set(plans["pb"].sequence), set(plans["mc"].sequence)
    on_mc = {k: evaluate(mc_inst, p.sequence).total for k, p in plans.items()}
    return [{"case": name, "quantity": "ILS plan on the engine's scores: beams shared with the "
             f"ILS plan on Monte Carlo's (of {len(a)})", "mc": np.nan, "mc_sigma": np.nan,
             "ckboo": len(a & b), "difference": np.nan, "unit": "beams", "target": "",
             "met": ""},
            {"case": name, "quantity": "objective on the Monte Carlo instance: the engine's ILS "
             "plan (ckboo) against the Monte Carlo ILS plan (mc)", "mc": on_mc["mc"],
             "mc_sigma": np.nan, "ckboo": on_mc["pb"],
             "difference": 100 * (on_mc["pb"] / on_mc["mc"] - 1), "unit": "%", "target": "",
             "met": ""}]


def patient_summary(df) -> list[dict]:
    """Per patient and structure: the worst of the 10 beams against the target; the beam dose
    scores' rank correlation; with every node scored, the ILS re-plan."""
    from scipy.stats import spearmanr

    rows = []
    for name, sub in df.groupby("patient", sort=True):
        det = sub[sub["detailed"]]
        tgt = det[det["structure"] == "Target"].set_index("node")
        for s, g in det.groupby("structure", sort=False):
            g = g.set_index("node")
            floor = TARGET_PATIENT_FLOOR * tgt.loc[g.index, "pb"]
            diff = g["pb"] - g["mc"]
            ok = diff.abs() <= np.maximum(TARGET_PATIENT_PCT / 100 * g["mc"].abs(), floor)
            rel = 100 * diff / g["mc"]
            k = rel.abs().idxmax()
            rows.append({"case": name, "quantity": f"{s} mean dose per beam, worst of "
                         f"{len(g)} beams (node {k}); met: every beam within",
                         "mc": g.loc[k, "mc"], "mc_sigma": g.loc[k, "mc_sigma"],
                         "ckboo": g.loc[k, "pb"], "difference": float(rel[k]), "unit": "%",
                         "target": f"<= {TARGET_PATIENT_PCT:g} % or {100 * TARGET_PATIENT_FLOOR:g}"
                         " % of the beam's target dose", "met": bool(ok.all())})
            if s == "Target":
                worst = float((g["mc_sigma"] / g["mc"]).max())
                rows.append({"case": name, "quantity": "Target mean dose per beam, largest "
                             f"1-sigma statistical uncertainty of {len(g)} beams",
                             "mc": 100 * worst, "mc_sigma": np.nan, "ckboo": np.nan,
                             "difference": np.nan, "unit": "%", "target": "<= 2 %",
                             "met": bool(worst <= 0.02)})
        every = sub["node"].nunique() > det["node"].nunique()
        for label, part in (("10 beams", det), ("every node", sub))[:2 if every else 1]:
            rho = float(spearmanr(beam_scores(part, "pb"), beam_scores(part, "mc")).statistic)
            rows.append({"case": name, "quantity": f"Spearman rank correlation of the beam dose "
                         f"scores, {label}", "mc": np.nan, "mc_sigma": np.nan, "ckboo": rho,
                         "difference": np.nan, "unit": "", "target": f">= {TARGET_SPEARMAN}",
                         "met": bool(rho >= TARGET_SPEARMAN)})
        if every:
            rows += replan_rows(name, sub)
    return rows


# ---------------------------------------------------------------- the reference files
def curves_frame(curves: dict[str, SlabCurves]) -> pd.DataFrame:
    parts = []
    for case, c in curves.items():
        for curve, x, per_run in (("depth", c.depth, c.central), ("profile", c.offaxis, c.profile)):
            for run, v in enumerate(per_run):
                parts.append(pd.DataFrame({"case": case, "curve": curve, "run": run,
                                           "position_mm": x, "dose": v}))
    return pd.concat(parts, ignore_index=True)


def read_curves(path: Path) -> dict[str, SlabCurves]:
    if not path.is_file():
        raise SystemExit(f"{path} not found: run the Monte Carlo step (pip install '.[mc]')")
    df = pd.read_csv(path)
    out = {}
    for case, sub in df.groupby("case", sort=False):
        arrays = {}
        for curve in ("depth", "profile"):
            part = sub[sub["curve"] == curve]
            wide = part.pivot(index="run", columns="position_mm", values="dose")
            arrays[curve] = (wide.columns.to_numpy(dtype=float), wide.to_numpy(dtype=float))
        out[str(case)] = SlabCurves(arrays["depth"][0], arrays["depth"][1], arrays["profile"][0],
                                    arrays["profile"][1])
    return out


def monte_carlo(quick: bool, patients: list[str], all_nodes: bool, fresh: bool, log) -> None:
    """The step that needs ompMC: commission, run every slab case and the patients' beams,
    and write the reference files the comparison reads."""
    curves: dict[str, SlabCurves] = {}
    if quick:
        model = SourceModel(**json.loads(SOURCE_JSON.read_text())["model"])
        for case in slab_cases(lung=True):
            curves[case.name] = mc_slab(case, model, fresh)
        old = read_curves(REFERENCE_CSV)
        old.update(curves)
        write_text_atomic(REFERENCE_CSV, curves_frame(old).to_csv(index=False, float_format="%.6e"))
        return
    model, commission_log = commission(curves, fresh, log)
    for case in slab_cases(lung=False) + slab_cases(lung=True) + [reference_case()]:
        curves[case.name] = mc_slab(case, model, fresh)
        log(f"Monte Carlo {case.name}: done")
    write_text_atomic(REFERENCE_CSV, curves_frame(curves).to_csv(index=False, float_format="%.6e"))
    k_cal = calibration(curves[reference_case().name])
    write_text_atomic(SOURCE_JSON, json.dumps(
        {"model": asdict(model), "commissioning": commission_log, "seed": SEED,
         "histories": {"slab": HISTORIES, "commissioning": COMMISSION_HISTORIES,
                       "reference": REF_HISTORIES, "patient_beam": PATIENT_HISTORIES,
                       "every_node_beam": ALL_NODE_HISTORIES, "patient_seeds": PATIENT_SEEDS}},
        indent=1) + "\n")
    if patients:
        beams = pd.DataFrame(mc_patient_beams(patients, model, k_cal, all_nodes, fresh, log))
        if PATIENT_CSV.is_file():  # the other patients' beams stay
            old = pd.read_csv(PATIENT_CSV)
            beams = pd.concat([old[~old["patient"].isin(patients)], beams], ignore_index=True)
            beams = beams.sort_values("patient", kind="stable")
        write_text_atomic(PATIENT_CSV, beams.to_csv(index=False, float_format="%.6e"))


def lung_error(mc: dict[str, SlabCurves], model: BeamModel) -> float:
    """The engine's worst miss in the lung slabs' lung, as a fraction of its target: depth
    dose in the lung over 3 %, penumbra in the lung over 2 mm. (Beyond the lung the dose is
    the water model's: the low-density constants do not reach it.)"""
    worst = 0.0
    for case in slab_cases(lung=True):
        for r in compare_slab(case, mc[case.name], {}, model):
            if r["met"] == "" or "beyond" in r["quantity"]:
                continue
            limit = TARGET_LUNG_PENUMBRA_MM if r["unit"] == "mm" else TARGET_LUNG_PCT
            worst = max(worst, abs(r["difference"]) / limit)
    return worst


def fit_water(mc: dict[str, SlabCurves], log) -> BeamModel:
    """Refit the engine's water constants (fit_beam_model.py's seven) to the published data it
    was fitted to and, beside them, to the Monte Carlo depth doses of the robot's fields in
    water: the published set holds one small-field point (PDD(10 cm), 2 x 2 cm), the Monte
    Carlo the whole small-field depth dose."""
    import fit_beam_model as fbm  # scripts/, beside this file
    from scipy.optimize import least_squares

    grid = fbm.water()
    m0 = BeamModel()

    def f(p: np.ndarray) -> np.ndarray:
        model = fbm.with_params(m0, p)
        out = [w * (v - ref) for _, v, ref, w in fbm.residuals(grid, model)]
        for case in slab_cases(lung=False):
            _, m, _ = binned(mc[case.name].depth, normalized(mc[case.name]),
                                   COMPARE_FROM_MM, COMPARE_TO_MM)
            pb_curves = engine_slab(case, model)
            pb = binned(pb_curves.depth, normalized(pb_curves), COMPARE_FROM_MM, COMPARE_TO_MM)[1]
            out += list(FIT_MC_WEIGHT * 100 * (pb / m - 1))
        return np.array(out)

    x0 = np.array([m0.mu_per_mm, m0.sigma_water_mm, m0.sigma_depth_per_mm, *m0.scatter[0],
                   *m0.scatter[1]])
    res = least_squares(f, x0, bounds=([0.0040, 1.5, 0.0, 0.0, 5.0, 0.0, 30.0],
                                       [0.0056, 3.5, 0.1, 1.0, 60.0, 1.0, 200.0]),
                        diff_step=1e-3, max_nfev=FIT_MAX_EVALUATIONS)
    model = fbm.with_params(m0, np.round(res.x, 5))
    log("water fit: " + ", ".join(f"{k} {v:.5g}" for k, v in zip(
        ("mu_per_mm", "sigma_water_mm", "sigma_depth_per_mm", "w1", "s1", "w2", "s2"), res.x,
        strict=True)))
    for name, value, ref, _w in fbm.residuals(grid, model):
        log(f"  {name:28s} model {value:6.2f}  published {ref:6.2f}  diff {value - ref:+5.2f}")
    return model


def fit_lung(mc: dict[str, SlabCurves], water: BeamModel, log) -> BeamModel:
    """Grid search over the low-density constants (FIT_LUNG_GRID) against the lung-slab
    reference, on top of the water constants; logs every point, returns the one whose worst
    miss (as a fraction of its target) is smallest."""
    import itertools

    names = list(FIT_LUNG_GRID)
    best = (np.inf, water)
    for values in itertools.product(*FIT_LUNG_GRID.values()):
        model = replace(water, **dict(zip(names, values, strict=True)))
        err = lung_error(mc, model)
        log("  " + ", ".join(f"{n} {v:g}" for n, v in zip(names, values, strict=True))
            + f": worst miss {err:.2f} x target")
        if err < best[0]:
            best = (err, model)
    log(f"lung fit: worst miss {best[0]:.2f} x target at "
        + ", ".join(f"{n} {getattr(best[1], n):g}" for n in names))
    return best[1]


def engine_rows(mc: dict[str, SlabCurves], beams: pd.DataFrame | None,
                model: BeamModel | None, log) -> tuple[list[dict], dict]:
    """Every comparison row of one engine (``model`` None: the current one) and its curves."""
    rows: list[dict] = []
    curves: dict = {}
    for case in slab_cases(lung=False) + slab_cases(lung=True):
        rows += compare_slab(case, mc[case.name], curves, model)
    rows += heterogeneity_rows(curves)
    if beams is not None:
        rows += patient_summary(patient_dose_table(beams, model, log))
    return rows, curves


def compare(quick: bool, log) -> None:
    """The engine, and the engines it replaced, against the committed reference files (no
    ompMC needed). ``quick``: the slab rows only, the others kept from the file."""
    mc = read_curves(REFERENCE_CSV)
    beams = pd.read_csv(PATIENT_CSV) if PATIENT_CSV.is_file() and not quick else None
    rows = [{**r, "engine": "Monte Carlo"} for r in commission_rows(mc)]
    engines = [(ENGINE_VERSION, None)] + [(k, replace(BeamModel(), **v))
                                          for k, v in OTHER_ENGINES.items()]
    for version, model in engines:
        part, curves = engine_rows(mc, beams, model, log)
        rows += [{**r, "engine": version} for r in part]
        if model is None:
            plot(curves, OUT_PNG)
    out = pd.DataFrame(rows)
    if quick and OUT_CSV.is_file():  # keep the patient rows of the full run
        old = pd.read_csv(OUT_CSV)
        out = pd.concat([out, old[old["case"].str.startswith("patient")]], ignore_index=True)
    out = out[["engine"] + [c for c in out.columns if c != "engine"]]
    write_text_atomic(OUT_CSV, out.to_csv(index=False, float_format="%.4g"))
    log(out.to_string(index=False))


# ---------------------------------------------------------------- output
def plot(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    colors = dict(zip(FIELDS_MM, ("tab:blue", "tab:orange", "tab:green"), strict=True))
    for f in FIELDS_MM:
        for k, kind in enumerate(("water", "lung")):
            mc, pb = curves[f"{kind}-{f:g}mm"]
            mv, ms = mean_sigma(normalized(mc))
            axes[k].errorbar(mc.depth, 100 * mv, yerr=100 * ms, fmt=".", ms=2,
                             color=colors[f], alpha=0.6, label=f"{f:g} mm Monte Carlo")
            axes[k].plot(pb.depth, 100 * normalized(pb)[0], color=colors[f], lw=1.3,
                         label=f"{f:g} mm {ENGINE_VERSION}")
        mc, pb = curves[f"lung-{f:g}mm"]
        mp, pp = mc.profile.mean(axis=0), pb.profile[0]
        axes[2].plot(mc.offaxis, mp / mp[0], ".", color=colors[f], ms=3,
                     label=f"{f:g} mm Monte Carlo")
        axes[2].plot(pb.offaxis, pp / pp[0], color=colors[f], lw=1.3,
                     label=f"{f:g} mm {ENGINE_VERSION}")
    axes[0].set(title="water: central-axis depth dose (SAD 800 mm, SSD 750 mm)")
    axes[1].axvspan(*LUNG_MM, color="tab:blue", alpha=0.08, label="lung 0.25 g/cc")
    axes[1].set(title="lung slab: central-axis depth dose")
    for ax in axes[:2]:
        ax.set(xlabel="depth (mm)", ylabel="% of the 12-18 mm dose")
    axes[2].set(title=f"lung slab: profile {PROFILE_DEPTH_MM:g} mm deep (in the lung)",
                xlabel="off-axis (mm)", ylabel="relative dose", xlim=(0, 60))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    write_atomic(path, lambda fh: fig.savefig(fh, dpi=110, format="png"), binary=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", nargs="?", choices=("all", "compare", "fit"), default="all",
                    help="all: Monte Carlo (needs ompMC), then the comparison; compare: the "
                         "engine against the committed reference files only; fit: search the "
                         "engine's lateral-spread constants against the lung-slab reference")
    ap.add_argument("--quick", action="store_true",
                    help="Monte Carlo for the lung-slab rows only, with the committed source")
    ap.add_argument("--patients", default="patient1,patient2,patient3")
    ap.add_argument("--all-nodes", action="store_true",
                    help="also every node's beam dose score (rank correlation, ILS re-plan)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="OpenMP threads of the transport (changes speed only)")
    ap.add_argument("--fresh", action="store_true", help="recompute cached Monte Carlo runs")
    a = ap.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    if a.step == "fit":
        mc = read_curves(REFERENCE_CSV)
        model = fit_lung(mc, fit_water(mc, log), log)
        log(f"fitted engine: {model}")
        return 0
    if a.step == "all":
        os.environ["OMP_NUM_THREADS"] = str(a.threads)
        try:
            import ompmc  # noqa: F401
        except ImportError:
            raise SystemExit("ompMC is not installed: pip install '.[mc]' (GPL-3, optional); "
                             "'compare' needs only the committed reference files") from None
        if a.quick and not SOURCE_JSON.is_file():
            raise SystemExit(f"{SOURCE_JSON} not found: run without --quick once to commission")
        monte_carlo(a.quick, [n for n in a.patients.split(",") if n], a.all_nodes, a.fresh, log)
    compare(a.quick, log)
    log(f"wrote {OUT_CSV} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
