"""A documented family of instance distributions: what the learned solvers train on, and the
held-out generalization suite that checks them (``instances/generalization/``).

The fixed validation and test sets (:mod:`ckboo.data.generator`) are one point of this family: 100
quasi-random nodes on the cap above 5 degrees elevation, N = 25, K = 0.002, a closed path, doses
from the phantom patients' beams. A user's instance can differ in every one of those, so the
training family spans them. One draw (:func:`family_instance`) picks, independently:

==========================  =========================================================  ===========
what                        how                                                        range
==========================  =========================================================  ===========
beam nodes M                log-uniform integer                                        50 - 300
beams N                     uniform integer, at most M / 2                             10 - 40
node layout                 quasi-random on the cap, or a Fibonacci lattice (50 %)
lowest elevation            uniform, degrees (negative: below the horizontal)          -15 - 10
isocenter offset            uniform per axis, mm (nodes stay 800 mm from it)           +-200
home (perch)                one of 4 directions (feet, head, left, right), radius mm   1000 - 1400
dose source                 the phantom patients' beams (the paper's, 50 %), or
                            log-normal per OAR with a spatially smooth part
OARs                        uniform count, weights log-uniform                         1 - 5, 0.3 - 3
dose scale c                log-uniform factor on every OAR dose                       0.1 - 10
log-dose sigma (log-normal) per OAR                                                    0.2 - 1.2
OAR correlation             shared part of the OARs' log-doses                         0 - 0.8
smoothness                  share of log-dose variance from a smooth field over        0 - 0.8
                            beam directions (neighbouring beams see similar doses)
spread constant K           uniform                                                    0 - 0.02
forbidden edges             none (50 %) or a uniform share of beam-beam edges          0 - 20 %
path                        closed (returns home) or open, 50 % each
==========================  =========================================================  ===========

Every draw goes through :class:`~ckboo.core.instance.Instance` validation, so every file written is
a valid ``ck-boo-instance/1`` file; ``generator`` in the file records the family and the draw.

The generalization suite (:data:`GENERALIZATION`) holds families that each differ from the
validation setting in one named way, most of them outside the training ranges (dose scale x30,
log-dose sigma 2, K = 0.05, 40 % forbidden edges) and two at their edges (N = 40, M = 300); plus
``foreign-planner``, instances as another planning system exports them (its
three-OAR doses, several times larger with a heavier tail, some nodes below the horizontal,
91-111 nodes). Seeds are fixed, disjoint from training, validation and test.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from ckboo.core.defaults import DEFAULT_K
from ckboo.core.instance import FORMAT, Instance, save_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.generator import (
    CV2,
    HOME_RADIUS_MM,
    MIN_ELEVATION_DEG,
    OARS,
    SAD_MM,
    TARGET,
    augment,
    default_source,
    training_instance,
)
from ckboo.planning.nodes import cap_directions

GENERALIZATION_DIR = INSTANCES_DIR / "generalization"
FAMILY_SIZE = 50
GENERALIZATION_SEED = 4_000_000  # + 10,000 per family: apart from validation/test/training seeds
FAMILY_VALIDATION_SEED = 5_000_000  # the trainer's in-family validation draws
HOME_DIRECTIONS = {  # patient axes: x left, y superior, z anterior (up)
    "feet": (0.0, -np.cos(np.radians(40)), np.sin(np.radians(40))),
    "head": (0.0, np.cos(np.radians(40)), np.sin(np.radians(40))),
    "left": (np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))),
    "right": (-np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))),
}


@dataclass(frozen=True)
class Draw:
    """The parameters of one instance (what :class:`FamilyConfig` samples)."""

    n_beam_nodes: int = 100
    n_beams: int = 25
    lattice: bool = False
    min_elevation_deg: float = MIN_ELEVATION_DEG
    isocenter_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home: str = "feet"
    home_radius_mm: float = HOME_RADIUS_MM
    source: str = "patients"  # or "lognormal"
    oars: tuple[str, ...] = OARS
    oar_weights: tuple[float, ...] = (1.0,) * len(OARS)
    dose_scale: float = 1.0
    log_sigma: float = 0.7  # log-normal source only
    oar_correlation: float = 0.0  # log-normal source only
    smoothness: float = 0.0  # log-normal source only
    spread_K: float = DEFAULT_K
    forbidden_fraction: float = 0.0
    return_home: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.n_beams <= self.n_beam_nodes:
            raise ValueError(f"Draw: need 1 <= n_beams ({self.n_beams}) <= n_beam_nodes "
                             f"({self.n_beam_nodes})")
        if self.source not in ("patients", "lognormal"):
            raise ValueError(f"Draw.source must be 'patients' or 'lognormal', got {self.source!r}")
        if self.home not in HOME_DIRECTIONS:
            raise ValueError(f"Draw.home must be one of {sorted(HOME_DIRECTIONS)}, got {self.home!r}")
        if len(self.oars) != len(self.oar_weights) or not self.oars:
            raise ValueError("Draw: one weight per OAR, at least one OAR")


@dataclass(frozen=True)
class FamilyConfig:
    """The training family's ranges (see the module docstring); every field is visible."""

    nodes: tuple[int, int] = (50, 300)
    n_beams: tuple[int, int] = (10, 40)
    p_lattice: float = 0.5
    min_elevation_deg: tuple[float, float] = (-15.0, 10.0)
    isocenter_offset_mm: float = 200.0
    home_radius_mm: tuple[float, float] = (1000.0, 1400.0)
    p_patient_doses: float = 0.5
    n_oars: tuple[int, int] = (1, 5)
    oar_weight: tuple[float, float] = (0.3, 3.0)
    dose_scale: tuple[float, float] = (0.1, 10.0)
    log_sigma: tuple[float, float] = (0.2, 1.2)
    oar_correlation: tuple[float, float] = (0.0, 0.8)
    smoothness: tuple[float, float] = (0.0, 0.8)
    spread_K: tuple[float, float] = (0.0, 0.02)
    p_forbidden: float = 0.5
    forbidden_fraction: tuple[float, float] = (0.0, 0.2)
    p_return_home: float = 0.5

    def sample(self, rng: np.random.Generator) -> Draw:
        m = int(round(np.exp(rng.uniform(np.log(self.nodes[0]), np.log(self.nodes[1])))))
        n = int(rng.integers(self.n_beams[0], min(self.n_beams[1], m // 2) + 1))
        k_oars = int(rng.integers(self.n_oars[0], self.n_oars[1] + 1))
        oars = tuple(str(o) for o in rng.choice(OARS, size=k_oars, replace=False))
        lo, hi = np.log(self.oar_weight)
        off = rng.uniform(-self.isocenter_offset_mm, self.isocenter_offset_mm, 3)
        return Draw(
            n_beam_nodes=m, n_beams=n, lattice=bool(rng.random() < self.p_lattice),
            min_elevation_deg=float(rng.uniform(*self.min_elevation_deg)),
            isocenter_mm=(float(off[0]), float(off[1]), float(off[2])),
            home=str(rng.choice(sorted(HOME_DIRECTIONS))),
            home_radius_mm=float(rng.uniform(*self.home_radius_mm)),
            source="patients" if rng.random() < self.p_patient_doses else "lognormal",
            oars=oars, oar_weights=tuple(float(w) for w in np.exp(rng.uniform(lo, hi, k_oars))),
            dose_scale=float(np.exp(rng.uniform(*np.log(self.dose_scale)))),
            log_sigma=float(rng.uniform(*self.log_sigma)),
            oar_correlation=float(rng.uniform(*self.oar_correlation)),
            smoothness=float(rng.uniform(*self.smoothness)),
            spread_K=float(rng.uniform(*self.spread_K)),
            forbidden_fraction=(float(rng.uniform(*self.forbidden_fraction))
                                if rng.random() < self.p_forbidden else 0.0),
            return_home=bool(rng.random() < self.p_return_home),
        )


TRAINING_FAMILY = FamilyConfig()


def _smooth_field(rng: np.random.Generator, directions: np.ndarray, bumps: int = 6) -> np.ndarray:
    """A standardized random field over beam directions: a sum of von Mises bumps."""
    u = rng.normal(size=(bumps, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    kappa = rng.uniform(2.0, 8.0, bumps)
    a = rng.normal(size=bumps)
    f = (a[None, :] * np.exp(kappa[None, :] * (directions @ u.T - 1.0))).sum(axis=1)
    sd = f.std()
    return (f - f.mean()) / sd if sd > 0 else np.zeros_like(f)


PoolOf = Callable[[str], np.ndarray]


def pool_features(name: str) -> np.ndarray:
    """The phantom patients' per-beam features of one structure: the pool both dose sources
    start from."""
    return default_source().pool[name]


class DrawLike(Protocol):
    """What the shared builders read of a draw (:class:`Draw` and the nco family's alike)."""

    n_beams: int
    oars: tuple[str, ...]
    oar_weights: tuple[float, ...]
    dose_scale: float
    log_sigma: float
    oar_correlation: float
    smoothness: float
    spread_K: float
    return_home: bool


def cap_node_directions(rng: np.random.Generator, m: int, min_elevation_deg: float, lattice: bool
                        ) -> np.ndarray:
    """``m`` unit directions on the cap above ``min_elevation_deg``: a Fibonacci lattice at a
    random phase, or uniform on the cap's area."""
    if lattice:
        return cap_directions(m, min_elevation_deg, phase=rng.uniform(0, 2 * np.pi))
    z = rng.uniform(np.sin(np.radians(min_elevation_deg)), 1.0, m)
    phi = rng.uniform(0.0, 2 * np.pi, m)
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def lognormal_doses(rng: np.random.Generator, draw: DrawLike, directions: np.ndarray,
                    pool: PoolOf = pool_features) -> dict[str, np.ndarray]:
    """Per-OAR log-doses = pool log-mean + sigma x (shared + own part, each iid + smooth)."""
    n = directions.shape[0]

    def unit_noise() -> np.ndarray:
        return (np.sqrt(1 - draw.smoothness) * rng.normal(size=n)
                + np.sqrt(draw.smoothness) * _smooth_field(rng, directions))

    shared = unit_noise()
    rho = draw.oar_correlation
    out = {TARGET: np.exp(np.log(np.median(pool(TARGET))) + 0.1 * unit_noise())}
    for o in draw.oars:
        z = np.sqrt(rho) * shared + np.sqrt(1 - rho) * unit_noise()
        out[o] = np.exp(np.mean(np.log(np.maximum(pool(o), 1e-6))) + draw.log_sigma * z)
    return out


def patient_doses(rng: np.random.Generator, draw: DrawLike, n: int, pool: PoolOf = pool_features
                  ) -> dict[str, np.ndarray]:
    """The paper's: each node gets a random phantom beam's features, then the augmentation."""
    idx = rng.integers(0, pool(TARGET).size, n)
    return {k: augment(rng, pool(k)[idx], CV2) for k in (TARGET, *draw.oars)}


def random_forbidden(rng: np.random.Generator, m: int, fraction: float) -> list[list[int]]:
    """A uniform share of the beam-beam edges (nodes 1..m), each pair once."""
    if fraction <= 0:
        return []
    iu = np.triu_indices(m, k=1)
    pick = rng.random(iu[0].size) < fraction
    return [[int(a) + 1, int(b) + 1] for a, b in zip(iu[0][pick], iu[1][pick], strict=True)]


def instance_from_parts(seed: int, draw: DrawLike, name: str, family: str, iso: np.ndarray,
                        coords: np.ndarray, dose: dict[str, np.ndarray], forbidden: list[list[int]]
                        ) -> Instance:
    """The validated instance of a draw's drawn parts: OAR doses scaled, home (node 0) given the
    median dose (unused), the draw recorded under ``generator``."""
    dose = {k: v * draw.dose_scale if k in draw.oars else v for k, v in dose.items()}
    dose = {k: np.concatenate([[float(np.median(v))], v]) for k, v in dose.items()}
    structures = {TARGET: {"role": "target", "weight": 1.0}}
    structures.update({o: {"role": "oar", "weight": w} for o, w in zip(draw.oars, draw.oar_weights,
                                                                          strict=True)})
    data = {
        "format": FORMAT, "name": name, "n_beams": draw.n_beams, "home": 0,
        "isocenter_mm": iso.tolist(), "coords_mm": coords.tolist(), "structures": structures,
        "dose": {k: v.tolist() for k, v in dose.items()}, "spread_K": draw.spread_K,
        "return_home": draw.return_home,
        "generator": {"family": family, "seed": int(seed), "draw": _jsonable(asdict(draw))},
    }
    if forbidden:
        data["forbidden"] = forbidden
    return Instance.from_dict(data, source=name)


def build_instance(seed: int, draw: Draw, name: str, family: str = "custom") -> Instance:
    """The instance of ``draw`` with randomness from ``seed`` (node 0 is home)."""
    rng = np.random.default_rng([int(seed), 1])
    m = draw.n_beam_nodes
    dirs = cap_node_directions(rng, m, draw.min_elevation_deg, draw.lattice)
    iso = np.asarray(draw.isocenter_mm, dtype=float)
    home = iso + draw.home_radius_mm * np.asarray(HOME_DIRECTIONS[draw.home])
    coords = np.vstack([home, iso + SAD_MM * dirs])
    dose = (patient_doses(rng, draw, m) if draw.source == "patients"
            else lognormal_doses(rng, draw, dirs))
    forbidden = random_forbidden(rng, m, draw.forbidden_fraction)
    return instance_from_parts(seed, draw, name, family, iso, coords, dose, forbidden)


def _jsonable(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def family_instance(seed: int, config: FamilyConfig = TRAINING_FAMILY, name: str | None = None
                    ) -> Instance:
    """One reproducible draw from ``config``."""
    draw = config.sample(np.random.default_rng([int(seed), 0]))
    return build_instance(seed, draw, name or f"family-{seed}", family="training")


def training_round(seed: int, count: int, config: FamilyConfig = TRAINING_FAMILY,
                   p_paper: float = 0.25, lattice_fraction: float = 0.5) -> list[Instance]:
    """``count`` training instances of one size (node count and N), for the trainer to play side
    by side: with probability ``p_paper`` the paper's distribution (the validation setting,
    :func:`ckboo.data.generator.training_instance`), otherwise family draws that share the round's
    size and differ in everything else. Deterministic per seed."""
    if count > 64:
        raise ValueError(f"training_round: at most 64 instances per round, got {count}")
    rng = np.random.default_rng([int(seed), 2])
    seeds = [int(seed) * 64 + k for k in range(count)]
    if rng.random() < p_paper:
        return [training_instance(s, lattice_fraction) for s in seeds]
    size = config.sample(rng)
    out = []
    for s in seeds:
        draw = replace(config.sample(np.random.default_rng([s, 0])), n_beam_nodes=size.n_beam_nodes,
                       n_beams=size.n_beams)
        out.append(build_instance(s, draw, f"family-{s}", family="training"))
    return out


# ----- the generalization suite ----------------------------------------------------------------
BASE = Draw()  # the validation setting


def _foreign(rng: np.random.Generator) -> Draw:
    """Another planning system's instances: its three OARs, beam scores about 3x the validation
    set's (median 0.9) with a heavier tail, 91-111 nodes, the cap reaching 5-10 degrees below
    the horizontal."""
    return Draw(n_beam_nodes=int(rng.integers(91, 112)), source="lognormal",
                oars=("Right Lung", "Heart", "Spinal Cord"), oar_weights=(1.0, 1.0, 1.0),
                dose_scale=float(rng.uniform(10.0, 20.0)), log_sigma=1.3, oar_correlation=0.3,
                smoothness=0.5, min_elevation_deg=float(rng.uniform(-10.0, -5.0)))


@dataclass(frozen=True)
class HeldOutFamily:
    name: str
    differs: str  # the one named way it differs from the validation setting
    draw: Callable[[np.random.Generator], Draw]


def _fixed(**changes) -> Callable[[np.random.Generator], Draw]:
    d = Draw(**{**asdict(BASE), **changes})
    return lambda rng: d


GENERALIZATION: tuple[HeldOutFamily, ...] = (
    HeldOutFamily("dose-x30", "every OAR dose x30 (training: x0.1-x10)", _fixed(dose_scale=30.0)),
    HeldOutFamily("heavy-tails", "log-normal doses, log-sigma 2.0 (training: 0.2-1.2)",
                  _fixed(source="lognormal", log_sigma=2.0)),
    HeldOutFamily("K-0.05", "spread constant K = 0.05 (training: 0-0.02)", _fixed(spread_K=0.05)),
    HeldOutFamily("N-40", "N = 40 beams (training edge)", _fixed(n_beams=40)),
    HeldOutFamily("M-300", "M = 300 nodes (training edge)", _fixed(n_beam_nodes=300)),
    HeldOutFamily("forbidden-40", "40 % of beam-beam edges forbidden (training: 0-20 %)",
                  _fixed(forbidden_fraction=0.4)),
    HeldOutFamily("foreign-planner", "another planner's instances: 3 OARs, beam scores ~3x, heavy tail, "
                  "nodes below the horizontal, 91-111 nodes", _foreign),
)
FAMILIES = {f.name: f for f in GENERALIZATION}


def held_out_instances(family: str, size: int = FAMILY_SIZE) -> list[Instance]:
    """The held-out family's instances, in memory (the committed files hold the same)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown generalization family {family!r}; expected one of {sorted(FAMILIES)}")
    k = list(FAMILIES).index(family)
    out = []
    for i in range(size):
        seed = GENERALIZATION_SEED + 10_000 * k + i
        draw = FAMILIES[family].draw(np.random.default_rng([seed, 0]))
        out.append(build_instance(seed, draw, f"{family}-{i:03d}", family=family))
    return out


def write_generalization_suite(out_dir: Path = GENERALIZATION_DIR, size: int = FAMILY_SIZE) -> list[Path]:
    paths = []
    for fam in tqdm(GENERALIZATION, desc="generalization families", unit="family"):
        for inst in held_out_instances(fam.name, size):
            paths.append(save_instance(inst, Path(out_dir) / fam.name / f"{inst.name}.json"))
    return paths
