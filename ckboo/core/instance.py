"""The problem instance: one validated, immutable description of a beam-orientation problem.

An instance file (JSON, ``"format": "ck-boo-instance/1"``, :mod:`ckboo.core.validation`) is the only
thing a solver, the evaluator or the harness needs; an :class:`Instance` exists only once every
field of it has been validated. The matrices every solver needs (scaled distances, per-beam
dose scores, pairwise spread penalties, the allowed-edge mask) are derived once and cached.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ckboo.core.atomic import write_text_atomic
from ckboo.core.feasibility import infeasibility_reason
from ckboo.core.validation import (
    FORMAT,
    MAX_FILE_BYTES,
    InstanceError,
    Structure,
    parse_json,
    read_only,
    validated_fields,
)

DIST_BLOCK = 256


@dataclass(frozen=True, eq=False)
class Instance:
    """A validated instance. Build it with :meth:`from_dict` or :func:`load_instance`."""

    name: str
    n_beams: int
    home: int
    isocenter: np.ndarray
    coords: np.ndarray
    structures: Mapping[str, Structure]
    dose: Mapping[str, np.ndarray]
    spread_K: float
    return_home: bool
    forbidden: tuple[tuple[int, int], ...] = ()
    clinical_order: tuple[int, ...] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<memory>"

    # ----- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<memory>") -> Instance:
        return cls(**validated_fields(data, source), source=source)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": FORMAT,
            "name": self.name,
            "n_beams": self.n_beams,
            "home": self.home,
            "isocenter_mm": [float(v) for v in self.isocenter],
            "coords_mm": [[float(v) for v in row] for row in self.coords],
            "structures": {k: {"role": s.role, "weight": s.weight} for k, s in self.structures.items()},
            "dose": {k: [float(v) for v in arr] for k, arr in self.dose.items()},
            "spread_K": self.spread_K,
            "return_home": self.return_home,
        }
        if self.forbidden:
            out["forbidden"] = [list(e) for e in self.forbidden]
        if self.clinical_order is not None:
            out["clinical_order"] = list(self.clinical_order)
        out.update(self.extra)
        return out

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the fields only, not the cached matrices (a job sent to a worker process
        carries its instance; the worker recomputes what it needs)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    @cached_property
    def content_hash(self) -> str:
        """sha256 of the instance's content (not its file name or location): the job store's
        key, so a renamed or moved file is the same job and an edited one a new job."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def with_changes(self, **changes: Any) -> Instance:
        """A new validated instance with some spec fields replaced (e.g. ``n_beams=8``)."""
        data = self.to_dict()
        data.update(changes)
        return Instance.from_dict(data, source=self.source)

    # ----- basic sizes --------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return int(self.coords.shape[0])

    @cached_property
    def beam_nodes(self) -> np.ndarray:
        """Indices of all candidate beams (every node except home), ascending."""
        return read_only(np.array([i for i in range(self.n_nodes) if i != self.home], dtype=np.int64))

    @cached_property
    def target(self) -> str:
        return next(k for k, s in self.structures.items() if s.role == "target")

    @cached_property
    def oars(self) -> tuple[str, ...]:
        return tuple(k for k, s in self.structures.items() if s.role == "oar")

    # ----- derived matrices (cached) ------------------------------------------------------
    @cached_property
    def scale(self) -> float:
        """L: the largest extent of the node coordinates over the three axes (home included)."""
        return float(np.max(self.coords.max(axis=0) - self.coords.min(axis=0)))

    @cached_property
    def dist_mm(self) -> np.ndarray:
        # in blocks of rows: the n x n x 3 difference tensor would be 100 MB at 2,000 nodes
        n, c = self.n_nodes, self.coords
        out = np.empty((n, n))
        for a in range(0, n, DIST_BLOCK):
            diff = c[a:a + DIST_BLOCK, None, :] - c[None, :, :]
            out[a:a + DIST_BLOCK] = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        return read_only(out)

    @cached_property
    def dist(self) -> np.ndarray:
        """Distances divided by :attr:`scale`: the objective's distance unit."""
        return read_only(self.dist_mm / self.scale)

    @cached_property
    def directions(self) -> np.ndarray:
        """Unit vectors from the isocenter to each node (the beam axes, reversed)."""
        v = self.coords - self.isocenter
        return read_only(v / np.linalg.norm(v, axis=1, keepdims=True))

    @cached_property
    def beam_score(self) -> np.ndarray:
        """f_b = sum_oar w_oar dose[oar][b] / (w_target dose[target][b]); 0 at home."""
        tgt = self.structures[self.target]
        oar = np.zeros(self.n_nodes)
        for name in self.oars:
            oar += self.structures[name].weight * self.dose[name]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = oar / (tgt.weight * self.dose[self.target])
        f[self.home] = 0.0
        return read_only(f)

    @cached_property
    def spread(self) -> np.ndarray:
        """s_ab = K / (1 - cos alpha_ab) for beams a != b; 0 on the diagonal and for home."""
        cos = np.clip(self.directions @ self.directions.T, -1.0, 1.0)
        with np.errstate(divide="ignore"):
            s = self.spread_K / (1.0 - cos) if self.spread_K > 0 else np.zeros_like(cos)
        np.fill_diagonal(s, 0.0)
        s[self.home, :] = 0.0
        s[:, self.home] = 0.0
        return read_only(s)

    @cached_property
    def allowed(self) -> np.ndarray:
        """allowed[i, j]: the robot may travel i -> j (undirected; False on the diagonal)."""
        a = ~np.eye(self.n_nodes, dtype=bool)
        for i, j in self.forbidden:
            a[i, j] = a[j, i] = False
        return read_only(a)

    @cached_property
    def infeasibility(self) -> str | None:
        """Why no sequence can exist (a cheap proof, :mod:`ckboo.core.feasibility`), or None when
        no such proof was found; every solver answers ``infeasible`` with this reason."""
        if not self.forbidden:  # the complete graph: a sequence always exists (n_beams < n)
            return None
        return infeasibility_reason(self.allowed, self.home, self.n_beams, self.return_home)

    def __repr__(self) -> str:
        return (
            f"Instance(name={self.name!r}, n_nodes={self.n_nodes}, n_beams={self.n_beams}, "
            f"home={self.home}, K={self.spread_K}, forbidden={len(self.forbidden)})"
        )


# ----- file I/O -----------------------------------------------------------------------------
def load_instance(path: str | os.PathLike) -> Instance:
    """Read and validate one instance file; every problem is an :class:`InstanceError`."""
    p = Path(path)
    src = str(p)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):  # a folder, or a pipe that would block the read
            raise InstanceError(src, "<file>", "not a regular file", str(p))
        size = st.st_size
        if size > MAX_FILE_BYTES:
            raise InstanceError(src, "<file>", f"file is larger than the supported "
                                f"{MAX_FILE_BYTES // 2**20} MiB", size)
        raw = p.read_bytes()
    except OSError as exc:
        raise InstanceError(src, "<file>", f"cannot read file: {exc.strerror or exc}",
                            str(p)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InstanceError(src, "<file>", f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at "
                            f"offset {exc.start}); instance files are UTF-8 JSON",
                            raw[max(0, exc.start - 10): exc.start + 10]) from None
    return Instance.from_dict(parse_json(text, src), source=src)


def save_instance(instance: Instance, path: str | os.PathLike) -> Path:
    """Write atomically; floats are written with repr so that loading gives the same bits."""
    return write_text_atomic(path, json.dumps(instance.to_dict(), indent=None) + "\n")
