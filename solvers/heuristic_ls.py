"""``heuristic-ls``: the greedy heuristic followed by the ILS polish, with the same default
budget as ``dqn-search`` (:mod:`solvers.dqn`), so that the two starts compare on equal terms.
A module of its own so that its results (and job keys) depend on the classical code only, not
on the learned solver's."""

from __future__ import annotations

from ckboo.core.instance import Instance
from ckboo.core.registry import Solver, register
from ckboo.core.solution import Solution
from ckboo.core.stop import Stop
from solvers.construct import packaged, sequence_or_raise
from solvers.heuristic import NearestNHeuristic
from solvers.local_search import polish

# the polish budget of heuristic-ls and dqn-search: work, so results depend on the seed only
SEARCH_STOP = Stop(max_stall=100, max_iterations=2000)


@register
class HeuristicLocalSearch(Solver):
    """The greedy heuristic followed by the same polish as ``dqn-search`` (same default
    budget), for a fair comparison of the two starts."""

    name = "heuristic-ls"
    role = "heuristic"
    color = "tab:brown"
    default_stop = SEARCH_STOP

    def solve(self, instance: Instance, stop: Stop = SEARCH_STOP, seed: int = 0) -> Solution:
        tracker = stop.start()

        def build():
            cap = Stop(time_limit_s=stop.time_limit_s)
            start = NearestNHeuristic().solve(instance, cap, seed=seed)
            first = sequence_or_raise(start)
            seq, stats = polish(instance, first, tracker, seed=seed)
            return seq, {"start_objective": start.objective, **stats}

        return packaged(instance, self.name, seed, build)
