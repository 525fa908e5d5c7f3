"""What the learned solvers share: a checkpoint's content hash in the job key, and the rows of a
decode that ran into a dead end or out of time."""

from __future__ import annotations

import hashlib
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ckboo.core.instance import FORMAT, Instance
from ckboo.core.registry import Solver
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import Stop
from solvers.heuristic import NearestNHeuristic


@lru_cache(maxsize=4)
def file_sha256(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def dead_end(instance: Instance, solver: str, t0: float, seed: int, why: str) -> Solution:
    """Decoding hit a forbidden-edge dead end: infeasible if the backtracking search proves
    that no path exists, unknown otherwise."""
    proof = NearestNHeuristic().solve(instance, Stop(time_limit_s=5.0), seed=seed)
    status = "infeasible" if proof.status == "infeasible" else "unknown"
    reason = proof.extras.get("reason", why) if status == "infeasible" else why
    return make_solution(instance, solver, None, status=status,
                         wall_time_s=time.perf_counter() - t0, seed=seed, extras={"reason": reason})


def decode_timed_out(instance: Instance, solver: str, t0: float, seed: int,
                      exc: Exception) -> Solution:
    """The wall limit passed while decoding: no solution, and the row says why."""
    return make_solution(instance, solver, None, status="unknown", wall_time_s=time.perf_counter() - t0,
                         seed=seed, extras={"reason": str(exc), "stopped_by": "time"})


def warm_up_instance() -> Instance:
    """Eight beam nodes on a ring and home above it: the smallest instance worth one rollout."""
    ring = [[800.0 * np.cos(a), 800.0 * np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    return Instance.from_dict({
        "format": FORMAT, "name": "warm-up", "n_beams": 3, "home": 0, "isocenter_mm": [0.0, 0.0, 0.0],
        "coords_mm": [[0.0, 0.0, 800.0], *ring], "spread_K": 0.002, "return_home": True,
        "structures": {"PTV": {"role": "target", "weight": 1.0}, "OAR": {"role": "oar", "weight": 1.0}},
        "dose": {"PTV": [0.0] + [1.0] * 8, "OAR": [0.0] + [0.1 * (k + 1) for k in range(8)]}})


class CheckpointSolver(Solver):
    checkpoint: str

    def fingerprint(self) -> dict[str, Any]:
        return {"checkpoint_sha256": file_sha256(self.checkpoint)}
