"""The ``nco`` solver's training family, its held-out families and the scale sets of the
equal-wall-time study.

The training family covers the ranges the suite supports for learned solvers (a product decision,
docs/learned.md): one draw (:func:`nco_family_instance`) picks, independently,

==========================  =====================================================  ==============
what                        how                                                    range
==========================  =====================================================  ==============
beam nodes M                log-uniform integer (small sizes drawn more often)     20 - 1,000
beams N                     uniform integer, at most M / 2                         5 - 50
node layout                 quasi-random on the cap, or a Fibonacci lattice (50 %)
lowest elevation            uniform, degrees (negative: below the horizontal)      -20 - 10
isocenter offset            uniform per axis, mm (nodes stay 800 mm from it)       +-200
home (perch)                one of 4 directions (feet, head, left, right), radius  1,000 - 1,400 mm
dose source                 the phantom patients' beams (50 %), or log-normal per
                            OAR with a spatially smooth part
OARs                        uniform count, weights log-uniform                     1 - 8, 0.1 - 10
dose scale c                log-uniform factor on every OAR dose                   0.01 - 100
log-dose sigma, OAR         as :mod:`ckboo.data.family`                            0.2 - 1.2,
correlation, smoothness                                                            0 - 0.8, 0 - 0.8
spread constant K           0 with probability 0.1, else log-uniform               1e-4 - 0.05
forbidden edges             none (50 %) or a uniform share of beam-beam edges      0 - 50 %
path                        closed (returns home) or open, 50 % each
==========================  =====================================================  ==============

The eighth OAR, ``Chest Wall``, takes its features from the pool's ribs (then the augmentation
or its own log-normal draw), since the phantoms contour seven.

The held-out families (:data:`NCO_HELD_OUT`) each differ from the training family in one named
way, were written before any ``nco`` training run, and are never used to choose anything:
``M-2000`` (1,500-2,000 nodes), ``N-70`` (N = 60-80), ``rings`` (nodes on a few elevation rings,
a geometry the caps never make), ``dose-cones`` (OAR doses high only inside a cone of beam
directions and near zero outside: a hard-edged structure neither dose source makes), ``K-0.15``
(K = 0.07-0.15) and ``no-crossing`` (edges whose straight path passes within 650 mm of the
isocenter are forbidden: the arm may not sweep through the patient's space, a structured pattern
where the family forbids edges at random; at most 300 nodes). The scale sets
(:data:`SCALE_SETS`) are training-family draws at M = 1,000 and N = 50. Committed sets draw no
random forbidden edges above 300 nodes (:func:`committable`: a file lists its forbidden edges
one by one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ckboo.core.instance import Instance, save_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.family import (
    HOME_DIRECTIONS,
    cap_node_directions,
    instance_from_parts,
    lognormal_doses,
    patient_doses,
    random_forbidden,
)
from ckboo.data.generator import OARS, SAD_MM, TARGET, default_source

NCO_OARS = (*OARS, "Chest Wall")
POOL_ALIAS = {"Chest Wall": "Ribs"}  # an OAR the phantoms do not contour: features from this one
NCO_HELD_OUT_DIR = INSTANCES_DIR / "generalization"
SCALE_DIR = INSTANCES_DIR / "scale"
NCO_HELD_OUT_SEED = 6_000_000  # + 10,000 per family: apart from every other set's seeds
SCALE_SEED = 7_000_000  # scale-validation: + 0..; scale-test: + 100,000 + 0..
NCO_TRAIN_SEED = 8_000_000  # the label sweep's draws: + 0, 1, 2, ...
NCO_VALIDATION_SEED = 9_000_000  # in-family validation draws (chosen on, never held out)
FILE_FORBIDDEN_MAX_NODES = 300  # committed sets: random forbidden edges only up to this size


@dataclass(frozen=True)
class NcoDraw:
    """The parameters of one instance; the last four fields are the held-out families' knobs
    (their defaults: what the training family does)."""

    n_beam_nodes: int = 100
    n_beams: int = 25
    lattice: bool = False
    min_elevation_deg: float = 5.0
    isocenter_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home: str = "feet"
    home_radius_mm: float = 1200.0
    source: str = "patients"  # or "lognormal"
    oars: tuple[str, ...] = OARS
    oar_weights: tuple[float, ...] = (1.0,) * len(OARS)
    dose_scale: float = 1.0
    log_sigma: float = 0.7
    oar_correlation: float = 0.0
    smoothness: float = 0.0
    spread_K: float = 0.002
    forbidden_fraction: float = 0.0
    return_home: bool = True
    rings: int = 0  # > 0: nodes on this many elevation rings
    dose_cones: bool = False  # OAR doses from cones of beam directions
    no_crossing_mm: float = 0.0  # > 0: forbid legs passing this close to the isocenter

    def __post_init__(self) -> None:
        if not 1 <= self.n_beams <= self.n_beam_nodes:
            raise ValueError(f"NcoDraw: need 1 <= n_beams ({self.n_beams}) <= n_beam_nodes "
                             f"({self.n_beam_nodes})")
        if self.source not in ("patients", "lognormal"):
            raise ValueError(f"NcoDraw.source must be 'patients' or 'lognormal', got {self.source!r}")
        if self.home not in HOME_DIRECTIONS:
            raise ValueError(f"NcoDraw.home must be one of {sorted(HOME_DIRECTIONS)}, got {self.home!r}")
        if len(self.oars) != len(self.oar_weights) or not self.oars:
            raise ValueError("NcoDraw: one weight per OAR, at least one OAR")


@dataclass(frozen=True)
class NcoFamily:
    """The training family's ranges (the module docstring's table); every field visible."""

    nodes: tuple[int, int] = (20, 1000)
    n_beams: tuple[int, int] = (5, 50)
    p_lattice: float = 0.5
    min_elevation_deg: tuple[float, float] = (-20.0, 10.0)
    isocenter_offset_mm: float = 200.0
    home_radius_mm: tuple[float, float] = (1000.0, 1400.0)
    p_patient_doses: float = 0.5
    n_oars: tuple[int, int] = (1, 8)
    oar_weight: tuple[float, float] = (0.1, 10.0)
    dose_scale: tuple[float, float] = (0.01, 100.0)
    log_sigma: tuple[float, float] = (0.2, 1.2)
    oar_correlation: tuple[float, float] = (0.0, 0.8)
    smoothness: tuple[float, float] = (0.0, 0.8)
    p_no_spread: float = 0.1
    spread_K: tuple[float, float] = (1e-4, 0.05)
    p_forbidden: float = 0.5
    forbidden_fraction: tuple[float, float] = (0.0, 0.5)
    p_return_home: float = 0.5

    def sample(self, rng: np.random.Generator) -> NcoDraw:
        def log_uniform(lo: float, hi: float) -> float:
            return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))

        m = int(round(log_uniform(*self.nodes)))
        n = int(rng.integers(self.n_beams[0], min(self.n_beams[1], m // 2) + 1))
        k_oars = int(rng.integers(self.n_oars[0], self.n_oars[1] + 1))
        oars = tuple(str(o) for o in rng.choice(NCO_OARS, size=k_oars, replace=False))
        off = rng.uniform(-self.isocenter_offset_mm, self.isocenter_offset_mm, 3)
        no_spread = rng.random() < self.p_no_spread
        k = log_uniform(*self.spread_K)
        return NcoDraw(
            n_beam_nodes=m, n_beams=n, lattice=bool(rng.random() < self.p_lattice),
            min_elevation_deg=float(rng.uniform(*self.min_elevation_deg)),
            isocenter_mm=(float(off[0]), float(off[1]), float(off[2])),
            home=str(rng.choice(sorted(HOME_DIRECTIONS))),
            home_radius_mm=float(rng.uniform(*self.home_radius_mm)),
            source="patients" if rng.random() < self.p_patient_doses else "lognormal",
            oars=oars, oar_weights=tuple(log_uniform(*self.oar_weight) for _ in range(k_oars)),
            dose_scale=log_uniform(*self.dose_scale),
            log_sigma=float(rng.uniform(*self.log_sigma)),
            oar_correlation=float(rng.uniform(*self.oar_correlation)),
            smoothness=float(rng.uniform(*self.smoothness)),
            spread_K=0.0 if no_spread else k,
            forbidden_fraction=(float(rng.uniform(*self.forbidden_fraction))
                                if rng.random() < self.p_forbidden else 0.0),
            return_home=bool(rng.random() < self.p_return_home),
        )


NCO_FAMILY = NcoFamily()


# ----- building an instance from a draw ----------------------------------------------------------
def _directions(rng: np.random.Generator, d: NcoDraw) -> np.ndarray:
    m = d.n_beam_nodes
    if d.rings > 0:  # evenly spaced azimuths on each ring, rings evenly spaced in elevation
        elev = np.radians(np.linspace(d.min_elevation_deg, 75.0, d.rings))
        circ = np.cos(elev)
        counts = np.maximum(1, np.round(m * circ / circ.sum()).astype(int))
        counts[-1] += m - counts.sum()
        out = []
        for e, c in zip(elev, counts, strict=True):
            phi = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(c) / c
            out.append(np.stack([np.cos(e) * np.cos(phi), np.cos(e) * np.sin(phi),
                                 np.full(c, np.sin(e))], axis=1))
        return np.vstack(out)
    return cap_node_directions(rng, m, d.min_elevation_deg, d.lattice)


def _pool(name: str) -> np.ndarray:
    return default_source().pool[POOL_ALIAS.get(name, name)]


def _doses(rng: np.random.Generator, d: NcoDraw, dirs: np.ndarray) -> dict[str, np.ndarray]:
    n = dirs.shape[0]
    if d.dose_cones:  # each OAR: high inside a cone about its own direction, ~0 outside
        tgt = np.exp(np.log(np.median(_pool(TARGET))) + 0.1 * rng.normal(size=n))
        out = {TARGET: tgt}
        for o in d.oars:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            half = np.radians(rng.uniform(20.0, 45.0))
            inside = dirs @ axis > np.cos(half)
            high = np.quantile(_pool(o), 0.9) * np.exp(0.2 * rng.normal(size=n))
            out[o] = np.where(inside, high, 0.02 * np.median(_pool(o)) * rng.uniform(0.5, 1.5, n))
        return out
    if d.source == "patients":
        return patient_doses(rng, d, n, pool=_pool)
    return lognormal_doses(rng, d, dirs, pool=_pool)


def _segment_near(coords: np.ndarray, center: np.ndarray, radius: float) -> list[list[int]]:
    """Pairs (i < j) whose straight segment passes within ``radius`` of ``center``."""
    p = coords - center
    a, b = np.triu_indices(p.shape[0], k=1)
    u, v = p[a], p[b]
    w = v - u
    t = np.clip(-(u * w).sum(1) / np.maximum((w * w).sum(1), 1e-12), 0.0, 1.0)
    near = np.linalg.norm(u + t[:, None] * w, axis=1) < radius
    return [[int(i), int(j)] for i, j in zip(a[near], b[near], strict=True)]


def build_nco_instance(seed: int, d: NcoDraw, name: str, family: str) -> Instance:
    """The instance of ``d`` with randomness from ``seed`` (node 0 is home)."""
    rng = np.random.default_rng([int(seed), 1])
    dirs = _directions(rng, d)
    iso = np.asarray(d.isocenter_mm, dtype=float)
    home = iso + d.home_radius_mm * np.asarray(HOME_DIRECTIONS[d.home])
    coords = np.vstack([home, iso + SAD_MM * dirs])
    dose = _doses(rng, d, dirs)
    forbidden = random_forbidden(rng, d.n_beam_nodes, d.forbidden_fraction)
    if d.no_crossing_mm > 0:
        forbidden = _segment_near(coords, iso, d.no_crossing_mm)
    return instance_from_parts(seed, d, name, family, iso, coords, dose, forbidden)


def nco_family_instance(seed: int, family: NcoFamily = NCO_FAMILY, name: str | None = None
                        ) -> Instance:
    """One reproducible training-family draw."""
    draw = family.sample(np.random.default_rng([int(seed), 0]))
    return build_nco_instance(seed, draw, name or f"nco-{seed}", family="nco-training")


# ----- held-out families and scale sets ----------------------------------------------------------
@dataclass(frozen=True)
class NcoHeldOut:
    name: str
    differs: str  # the one named way it differs from the training family
    change: Callable[[np.random.Generator, NcoDraw], NcoDraw]
    size: int = 50


def _n70(rng: np.random.Generator, d: NcoDraw) -> NcoDraw:
    n = int(rng.integers(60, 81))
    return replace(d, n_beams=n, n_beam_nodes=max(d.n_beam_nodes, 2 * n))


def _rings(rng: np.random.Generator, d: NcoDraw) -> NcoDraw:
    return replace(d, rings=int(rng.integers(4, 9)), lattice=False)


def _no_crossing(rng: np.random.Generator, d: NcoDraw) -> NcoDraw:
    return replace(d, no_crossing_mm=650.0, forbidden_fraction=0.0,
                   n_beam_nodes=min(d.n_beam_nodes, FILE_FORBIDDEN_MAX_NODES))


def committable(d: NcoDraw) -> NcoDraw:
    """A draw as the committed sets hold it: no random forbidden edges above
    :data:`FILE_FORBIDDEN_MAX_NODES` nodes. An instance file lists its forbidden edges one by one,
    and a share of the 2 million pairs of a 2,000-node set would make every file several MB."""
    if d.n_beam_nodes > FILE_FORBIDDEN_MAX_NODES and d.forbidden_fraction > 0:
        return replace(d, forbidden_fraction=0.0)
    return d


NCO_HELD_OUT: tuple[NcoHeldOut, ...] = (
    NcoHeldOut("M-2000", "1,500-2,000 nodes (training: 20-1,000)",
               lambda rng, d: replace(d, n_beam_nodes=int(rng.integers(1500, 2001))), size=20),
    NcoHeldOut("N-70", "N = 60-80 beams, M at least 2N (training: N 5-50)", _n70),
    NcoHeldOut("rings", "nodes on 4-8 elevation rings, evenly spaced azimuths (training: caps)", _rings),
    NcoHeldOut("dose-cones", "OAR doses high inside a cone of beam directions, ~0 outside "
               "(training: log-normal or pooled)", lambda rng, d: replace(d, dose_cones=True)),
    NcoHeldOut("K-0.15", "spread constant K = 0.07-0.15 (training: 0-0.05)",
               lambda rng, d: replace(d, spread_K=float(rng.uniform(0.07, 0.15)))),
    NcoHeldOut("no-crossing", "legs passing within 650 mm of the isocenter forbidden "
               "(training: random forbidden edges)", _no_crossing),
)
NCO_HELD_OUT_FAMILIES = {f.name: f for f in NCO_HELD_OUT}
SCALE_SETS = {"scale-validation": (SCALE_SEED, 20), "scale-test": (SCALE_SEED + 100_000, 20)}


def nco_held_out_instances(family: str, size: int | None = None) -> list[Instance]:
    """A held-out family's instances in memory (the committed files hold the same)."""
    if family not in NCO_HELD_OUT_FAMILIES:
        raise ValueError(f"unknown held-out family {family!r}; expected one of "
                         f"{sorted(NCO_HELD_OUT_FAMILIES)}")
    fam = NCO_HELD_OUT_FAMILIES[family]
    k = list(NCO_HELD_OUT_FAMILIES).index(family)
    out = []
    for i in range(fam.size if size is None else size):
        seed = NCO_HELD_OUT_SEED + 10_000 * k + i
        rng = np.random.default_rng([seed, 0])
        draw = committable(fam.change(np.random.default_rng([seed, 3]), NCO_FAMILY.sample(rng)))
        out.append(build_nco_instance(seed, draw, f"{family}-{i:03d}", family=family))
    return out


def scale_instances(which: str) -> list[Instance]:
    """The equal-wall-time study's sets: training-family draws at M = 1,000, N = 50."""
    if which not in SCALE_SETS:
        raise ValueError(f"unknown scale set {which!r}; expected one of {sorted(SCALE_SETS)}")
    base, size = SCALE_SETS[which]
    out = []
    for i in range(size):
        seed = base + i
        draw = committable(replace(NCO_FAMILY.sample(np.random.default_rng([seed, 0])),
                                   n_beam_nodes=1000, n_beams=50))
        out.append(build_nco_instance(seed, draw, f"{which}-{i:03d}", family=which))
    return out


def write_nco_sets(held_out_dir: Path = NCO_HELD_OUT_DIR, scale_dir: Path = SCALE_DIR) -> list[Path]:
    """The held-out families (one folder each under ``held_out_dir``) and the scale sets (under
    ``scale_dir``)."""
    paths = []
    groups = [(Path(held_out_dir) / f.name, lambda f=f: nco_held_out_instances(f.name))
              for f in NCO_HELD_OUT]
    groups += [(Path(scale_dir) / s, lambda s=s: scale_instances(s)) for s in SCALE_SETS]
    for folder, make in tqdm(groups, desc="nco held-out sets", unit="set"):
        for inst in make():
            paths.append(save_instance(inst, folder / f"{inst.name}.json"))
    return paths
