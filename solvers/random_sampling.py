"""Random sampling baseline (paper 4.2): 50 random feasible trajectories, keep the best.

Without forbidden edges each trajectory is a uniform draw over ordered sequences of n_beams
distinct beams; with them, each step picks uniformly among the feasible next beams (and
backtracks from dead ends). The worst and mean objectives of the samples
are reported too (the band of the paper's Figure 4).
"""

from __future__ import annotations

import time

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import Solver, checked_int, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import NO_LIMIT, Stop
from solvers.construct import NoFeasiblePath, SearchLimitReached, build_sequence


@register
class RandomSampling(Solver):
    """Deterministic given the seed: ``n_samples`` draws (a wall limit, when given, may end the
    sampling early)."""

    name = "random"
    role = "baseline"
    paper_name = "Random"
    color = "tab:gray"

    def __init__(self, n_samples: int = 50) -> None:
        self.n_samples = checked_int(self.name, "n_samples", n_samples, 1, 1_000_000)

    def solve(self, instance: Instance, stop: Stop = NO_LIMIT, seed: int = 0) -> Solution:
        t0 = time.perf_counter()
        tracker = stop.start(t0)
        deadline = tracker.deadline
        rng = np.random.default_rng(seed)

        def rank(_cur: int, _partial: list[int], cand: np.ndarray) -> np.ndarray:
            return rng.permutation(cand)

        def draw() -> list[int]:
            if not instance.forbidden:  # every ordered sequence is feasible: draw one directly
                return rng.choice(instance.beam_nodes, instance.n_beams, replace=False).tolist()
            return build_sequence(instance, rank, deadline=deadline)

        samples: list[tuple[float, list[int]]] = []
        try:
            for _ in range(self.n_samples):
                seq = draw()
                samples.append((evaluate(instance, seq).total, seq))
                if tracker.out_of_time():
                    break
        except NoFeasiblePath as exc:
            return make_solution(instance, self.name, None, status="infeasible",
                                 wall_time_s=time.perf_counter() - t0, seed=seed,
                                 extras={"reason": str(exc)})
        except SearchLimitReached as exc:
            if not samples:
                return make_solution(instance, self.name, None, status="unknown",
                                     wall_time_s=time.perf_counter() - t0, seed=seed,
                                     extras={"reason": str(exc)})
        objs = np.array([s[0] for s in samples])
        best = samples[int(np.argmin(objs))][1]
        return make_solution(
            instance, self.name, best, status="feasible", wall_time_s=time.perf_counter() - t0,
            seed=seed, extras={"n_samples": len(samples),
                               "stopped_by": tracker.stopped_by or "completed",
                               "best": float(objs.min()), "worst": float(objs.max()),
                               "mean": float(objs.mean())})
