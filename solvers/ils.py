"""Iterated local search (``ils``): the strongest classical heuristic of the suite.

1. Greedy construction by cheapest insertion: repeatedly add the unselected beam whose dose
   term + spread against the chosen beams + cheapest insertion into the current tour is least.
2. Best-improvement local search over exchange, 2-opt and or-opt moves
   (:mod:`solvers.local_search`).
3. Perturbation by a few random exchanges, then local search again; the best tour is kept and
   each kick starts from it. Stops as its :class:`ckboo.core.stop.Stop` says: after ``max_stall``
   kicks that did not improve the best or ``max_iterations`` kicks in all (then the result
   depends on the seed only, not on the machine's speed), or at the wall limit.

``cpsat`` uses :func:`ils_sequence` for its warm start.
"""

from __future__ import annotations

import math

from ckboo.core.instance import Instance
from ckboo.core.registry import Solver, register
from ckboo.core.solution import Solution
from ckboo.core.stop import Stop, Tracker
from solvers.construct import packaged, sequence_or_raise
from solvers.heuristic import NearestNHeuristic
from solvers.local_search import cheapest_insertion, polish

DEFAULT_STOP = Stop(max_stall=300, max_iterations=5000)


def _feasible_start(instance: Instance, tracker: Tracker) -> list[int]:
    seq = cheapest_insertion(instance)
    if seq is None:  # forbidden edges: fall back on the backtracking greedy
        left = tracker.remaining()
        cap = Stop(time_limit_s=left if math.isfinite(left) and left > 0 else None)
        seq = sequence_or_raise(NearestNHeuristic().solve(instance, cap, seed=0))
    return seq


def ils_sequence(instance: Instance, tracker: Tracker, *, seed: int) -> tuple[list[int], dict]:
    start = _feasible_start(instance, tracker)
    return polish(instance, start, tracker, seed=seed)


@register
class IteratedLocalSearch(Solver):
    """Default budget: stop after 300 kicks without improvement, or 5,000 kicks in all."""

    name = "ils"
    role = "heuristic"
    color = "tab:green"
    default_stop = DEFAULT_STOP

    def solve(self, instance: Instance, stop: Stop = DEFAULT_STOP, seed: int = 0) -> Solution:
        tracker = stop.start()
        return packaged(instance, self.name, seed, lambda: ils_sequence(instance, tracker, seed=seed))
