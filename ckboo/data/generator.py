"""Random instances for training, validation and testing (paper sections 3.6 and 4.2).

Two coordinate modes:

- ``unit`` (the paper's): every node, home included, uniform in (0, 1)^3; the isocenter is the
  cube's centre.
- ``sphere`` (realistic, the default): beam nodes quasi-random on the part of an 800 mm sphere
  around the isocenter that a CyberKnife can reach (elevation >= 5 degrees: nothing from the
  couch side), home a perch 1200 mm out, above the patient's feet.
- ``lattice``: the same cap and home, but the nodes on a Fibonacci lattice with a random
  azimuthal phase, the regular layout of the phantom patients' node sets (``ckboo.planning.nodes``);
  the DQN trains on a mix of both (:func:`training_instance`).

Per-beam structure doses come from a :class:`DoseSource` and are then augmented as in the
paper: white Gaussian noise of zero mean and squared coefficient of variation 0.25 (standard
deviation = 0.5 x value), clipped at 5 % of the clean value so that doses stay positive.

The default source, :class:`PatientFeatureSource`, is the paper's: each node's clean doses are
the per-structure features of one beam drawn at random from the pooled beams of the three
phantom patients of the dose pool (``instances/pool``: the patient files the committed instance
sets were drawn from; see :data:`ckboo.core.paths.POOL_DIR`). :class:`ParametricDoseSource` is a geometric
stand-in (a random lung layout per instance; an organ's dose is high when the beam enters
through it, lower when it exits through it). The wider family of distributions the learned
solvers train on, and the held-out generalization suite, are :mod:`ckboo.data.family`.

Default spread constant K = 0.002: on 100-node sphere instances with N = 25 it makes the three
terms of the greedy heuristic's solution the same order (distance 5.1, dose 4.4, spread 2.9 on
average over 20 validation instances; K = 0.01 would make spread 12 against distance 5.5).
``scripts/calibrate_k.py`` prints the table.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from ckboo.core.defaults import DEFAULT_K
from ckboo.core.instance import FORMAT, Instance, load_instance, save_instance
from ckboo.core.paths import POOL_DIR
from ckboo.planning.nodes import cap_directions

CV2 = 0.25
SAD_MM = 800.0
MIN_ELEVATION_DEG = 5.0
HOME_RADIUS_MM = 1200.0

OARS = ("Right Lung", "Left Lung", "Ribs", "Heart", "Esophagus", "Spinal Cord", "Trachea")
TARGET = "Target"

VALIDATION_SEED = 1_000_000
TEST_SEED = 2_000_000
SET_SIZE = 100


class DoseSource(Protocol):
    """Clean (noise-free) per-node mean doses at unit intensity, by structure name."""

    def structures(self) -> dict[str, dict[str, float | str]]: ...

    def clean_doses(self, rng: np.random.Generator, directions: np.ndarray) -> dict[str, np.ndarray]:
        ...


@dataclass(frozen=True)
class ParametricDoseSource:
    """Stand-in for the patients' dose features; see the module docstring."""

    # organ: (peak mean-dose ratio when the beam enters through it, angular width, floor)
    organs: dict[str, tuple[float, float, float]] = field(default_factory=lambda: {
        "Right Lung": (0.060, 0.50, 0.15),
        "Left Lung": (0.040, 0.50, 0.10),
        "Ribs": (0.030, 0.35, 0.20),
        "Heart": (0.030, 0.30, 0.10),
        "Esophagus": (0.020, 0.25, 0.10),
        "Spinal Cord": (0.015, 0.25, 0.05),
        "Trachea": (0.015, 0.25, 0.05),
    })
    exit_fraction: float = 0.4
    mu_per_mm: float = 0.0045

    def structures(self) -> dict[str, dict[str, float | str]]:
        s: dict[str, dict[str, float | str]] = {TARGET: {"role": "target", "weight": 1.0}}
        s.update({name: {"role": "oar", "weight": 1.0} for name in self.organs})
        return s

    def clean_doses(self, rng: np.random.Generator, directions: np.ndarray) -> dict[str, np.ndarray]:
        side = rng.choice([-1.0, 1.0])  # tumour in the right (-x) or left (+x) lung
        # Organ directions from the tumour, in patient axes (x lateral, y head, z anterior).
        nominal = {
            "Right Lung": (-0.3 * side, 0.0, 0.2), "Left Lung": (-side, 0.0, 0.1),
            "Ribs": (side, 0.0, 0.3), "Heart": (-side, -0.3, 0.4),
            "Esophagus": (-side, 0.0, -0.6), "Spinal Cord": (-0.5 * side, 0.0, -1.0),
            "Trachea": (-side, 0.8, -0.2),
        }
        doses: dict[str, np.ndarray] = {}
        for name, (peak, width, floor) in self.organs.items():
            u = np.asarray(nominal.get(name, (0.0, 0.0, 1.0)), float) + rng.normal(0, 0.25, 3)
            u /= np.linalg.norm(u)
            cos = directions @ u
            entry = np.exp(-(1.0 - cos) / width)
            exit_ = self.exit_fraction * np.exp(-(1.0 + cos) / width)
            doses[name] = peak * rng.uniform(0.7, 1.3) * (floor + entry + exit_)
        # Depth of the tumour below the surface of an elliptic body (semi-axes 170 x 110 mm).
        centre = np.array([0.45 * side * 170.0, 0.0, rng.uniform(-20.0, 20.0)])
        depth = _depth_to_ellipse(centre, directions, a=170.0, c=110.0)
        doses[TARGET] = np.exp(-self.mu_per_mm * depth)
        return doses


@dataclass(frozen=True)
class PatientFeatureSource:
    """Clean doses of each node = the features of a random beam of the phantom patients."""

    pool: dict[str, np.ndarray]
    roles: dict[str, dict[str, float | str]]

    @classmethod
    def from_dir(cls, patients_dir: Path = POOL_DIR) -> PatientFeatureSource:
        files = sorted(Path(patients_dir).glob("*.json"))
        if not files:
            raise FileNotFoundError(f"no patient instance files in {patients_dir}; copy them there "
                                    "from instances/patients ('ckboo patients "
                                    "--write' builds those)")
        insts = [load_instance(f) for f in files]
        names = list(insts[0].structures)
        for inst in insts[1:]:
            if list(inst.structures) != names:
                raise ValueError(f"{inst.source}: structures {list(inst.structures)} differ from "
                                 f"{names} of {insts[0].source}")
        pool = {k: np.concatenate([i.dose[k][i.beam_nodes] for i in insts]) for k in names}
        roles = {k: {"role": s.role, "weight": s.weight} for k, s in insts[0].structures.items()}
        return cls(pool=pool, roles=roles)

    def structures(self) -> dict[str, dict[str, float | str]]:
        return {k: dict(v) for k, v in self.roles.items()}

    def clean_doses(self, rng: np.random.Generator, directions: np.ndarray) -> dict[str, np.ndarray]:
        size = next(iter(self.pool.values())).size
        idx = rng.integers(0, size, directions.shape[0])
        return {k: v[idx] for k, v in self.pool.items()}


_DEFAULT_SOURCE: PatientFeatureSource | None = None


def default_source() -> PatientFeatureSource:
    """The patients' pooled features, loaded once per process."""
    global _DEFAULT_SOURCE
    if _DEFAULT_SOURCE is None:
        _DEFAULT_SOURCE = PatientFeatureSource.from_dir()
    return _DEFAULT_SOURCE


def _depth_to_ellipse(p: np.ndarray, d: np.ndarray, a: float, c: float) -> np.ndarray:
    """Distance from interior point p along unit directions d to the surface x^2/a^2+z^2/c^2=1."""
    qa = d[:, 0] ** 2 / a**2 + d[:, 2] ** 2 / c**2
    qb = 2 * (p[0] * d[:, 0] / a**2 + p[2] * d[:, 2] / c**2)
    qc = p[0] ** 2 / a**2 + p[2] ** 2 / c**2 - 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-qb + np.sqrt(qb**2 - 4 * qa * qc)) / (2 * qa)
    return np.where(qa > 1e-12, t, 200.0)  # along the body axis: a long, fixed path


MODES = ("sphere", "unit", "lattice")


@dataclass(frozen=True)
class GeneratorConfig:
    n_beam_nodes: int = 100
    n_beams: int = 25
    mode: str = "sphere"
    spread_K: float = DEFAULT_K
    return_home: bool = True
    cv2: float = CV2

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"GeneratorConfig.mode must be one of {MODES}, got {self.mode!r}")
        if not 1 <= self.n_beams <= self.n_beam_nodes:
            raise ValueError(f"GeneratorConfig: need 1 <= n_beams ({self.n_beams}) <= "
                             f"n_beam_nodes ({self.n_beam_nodes})")


def _cap_directions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform directions on the sphere cap with elevation >= MIN_ELEVATION_DEG (z up)."""
    zmin = np.sin(np.radians(MIN_ELEVATION_DEG))
    z = rng.uniform(zmin, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def augment(rng: np.random.Generator, clean: np.ndarray, cv2: float = CV2) -> np.ndarray:
    """Paper's augmentation: + N(0, cv2 * value^2), clipped at 5 % of the clean value."""
    noisy = clean + rng.normal(0.0, 1.0, clean.shape) * np.sqrt(cv2) * clean
    return np.maximum(noisy, 0.05 * clean)


def random_instance(seed: int, config: GeneratorConfig | None = None,
                    source: DoseSource | None = None, name: str | None = None) -> Instance:
    """One reproducible random instance; node 0 is home."""
    config = config or GeneratorConfig()
    source = source or default_source()
    rng = np.random.default_rng(seed)
    n = config.n_beam_nodes + 1
    if config.mode == "unit":
        iso = np.full(3, 0.5)
        coords = rng.uniform(0.0, 1.0, (n, 3))
    else:
        iso = np.zeros(3)
        if config.mode == "lattice":
            dirs = cap_directions(config.n_beam_nodes, MIN_ELEVATION_DEG, phase=rng.uniform(0, 2 * np.pi))
        else:
            dirs = _cap_directions(rng, config.n_beam_nodes)
        home = HOME_RADIUS_MM * np.array([0.0, -np.cos(np.radians(40)), np.sin(np.radians(40))])
        coords = np.vstack([home, SAD_MM * dirs])
    v = coords - iso
    directions = v / np.linalg.norm(v, axis=1, keepdims=True)
    clean = source.clean_doses(rng, directions)
    dose = {k: augment(rng, arr, config.cv2) for k, arr in clean.items()}
    data = {
        "format": FORMAT,
        "name": name or f"random-{config.mode}-{seed}",
        "n_beams": config.n_beams,
        "home": 0,
        "isocenter_mm": iso.tolist(),
        "coords_mm": coords.tolist(),
        "structures": source.structures(),
        "dose": {k: arr.tolist() for k, arr in dose.items()},
        "spread_K": config.spread_K,
        "return_home": config.return_home,
        "generator": {"seed": int(seed), "mode": config.mode, "cv2": config.cv2,
                      "source": type(source).__name__},
    }
    return Instance.from_dict(data, source=data["name"])


def training_instance(seed: int, lattice_fraction: float, config: GeneratorConfig | None = None
                      ) -> Instance:
    """A training instance: a lattice-mode one with probability ``lattice_fraction`` (drawn
    from the seed, so reproducible), a sphere-mode one otherwise."""
    config = config or GeneratorConfig()
    lattice = np.random.default_rng([int(seed), 7]).random() < lattice_fraction
    return random_instance(seed, replace(config, mode="lattice" if lattice else "sphere"))


def instance_set(which: str, config: GeneratorConfig | None = None,
                 size: int = SET_SIZE) -> Iterator[Instance]:
    """The fixed held-out sets: ``validation`` and ``test`` draw from disjoint seed ranges."""
    base = {"validation": VALIDATION_SEED, "test": TEST_SEED}
    if which not in base:
        raise ValueError(f"unknown instance set {which!r}; expected 'validation' or 'test'")
    prefix = "val" if which == "validation" else "test"
    for i in range(size):
        yield random_instance(base[which] + i, config, name=f"{prefix}-{i:03d}")


def write_set(which: str, out_dir: str | Path, config: GeneratorConfig | None = None,
              size: int = SET_SIZE) -> list[Path]:
    out = Path(out_dir)
    paths = []
    for inst in tqdm(instance_set(which, config, size), total=size, desc=f"writing {which}",
                     unit="inst", leave=False):
        paths.append(save_instance(inst, out / f"{inst.name}.json"))
    return paths
