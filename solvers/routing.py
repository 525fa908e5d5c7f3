"""``routing``: the peer a user would reach for, OR-Tools' vehicle-routing library.

One vehicle leaves home; one disjunction over the beam nodes with cardinality N and a negative
penalty (OR-Tools: mandatory, so exactly N are visited); each beam's dose score is folded into
the cost of every arc into it; forbidden edges are removed from the successor domains; open
paths make the arcs back into home free. Cheapest-arc first solution, then guided local
search.

**It cannot see the spread term**: the routing model's costs are per arc, and the spread
penalty K / (1 - cos a_ab) is a function of every pair of chosen beams. Its sequence is scored
by the one evaluator with the full objective, so its row shows what a general routing engine
gives on this problem, spread included, against ILS and the DQN (README, report).

Budgets: a work budget ``Stop(max_iterations=k)`` is OR-Tools' ``solution_limit`` (the search
stops after k solutions; single-threaded, so the same k gives the same sequence on any machine);
a wall limit is its ``time_limit``. Costs are scaled to integers by 10^6 per objective unit.
"""

from __future__ import annotations

import time

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.registry import Solver, checked_float, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import Stop

SCALE = 1e6
DEFAULT_STOP = Stop(max_iterations=100)
# Guided local search cannot always produce k solutions: on a tiny instance with most arcs
# forbidden (5 nodes, N = 1-2, 5-7 forbidden edges in the fuzz set) it finds every route early
# and then searches forever without a new one. A stop without a wall limit therefore gets this
# safety cap; when it binds the row says ``stopped_by: time`` (not reproducible), as a harness
# job that hits its wall cap does.
SAFETY_CAP_S = 30.0


@register
class OrToolsRouting(Solver):
    """Default budget: 100 solutions of guided local search, 1.8-3.2 s on the patients on this
    2-core machine, idle, about as long as ``ils`` (2,000 took 88 s under load and improved the
    objective by 0.7 %). A stop must bound the search: ``max_iterations`` or ``time_limit_s``
    (``max_stall`` and ``deterministic_time`` have no routing equivalent and are refused)."""

    name = "routing"
    role = "heuristic"
    color = "tab:pink"
    default_stop = DEFAULT_STOP

    def __init__(self, scale: float = SCALE) -> None:
        self.scale = checked_float(self.name, "scale", scale, 1.0, 1e9)

    def solve(self, instance: Instance, stop: Stop = DEFAULT_STOP, seed: int = 0) -> Solution:
        from google.protobuf.duration_pb2 import Duration
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2

        t0 = time.perf_counter()
        inst = instance
        if stop.max_stall is not None or stop.deterministic_time is not None:
            raise ValueError(f"routing: stop {stop.label()} has no OR-Tools routing equivalent; "
                             "give max_iterations (its solution_limit) or time_limit_s")
        if stop.max_iterations is None and stop.time_limit_s is None:
            raise ValueError("routing: the stop gives no limit, and guided local search never "
                             "ends on its own; give max_iterations or time_limit_s")
        if inst.infeasibility:
            return make_solution(inst, self.name, None, status="infeasible",
                                 wall_time_s=time.perf_counter() - t0, seed=seed,
                                 extras={"reason": inst.infeasibility})
        n, home = inst.n_nodes, inst.home
        manager = pywrapcp.RoutingIndexManager(n, 1, home)
        model = pywrapcp.RoutingModel(manager)
        # arc i -> j costs the leg plus j's dose score; the leg into home is free on open paths
        cost = np.rint((inst.dist + inst.beam_score[None, :]) * self.scale)
        cost[:, home] = 0.0 if not inst.return_home else np.rint(inst.dist[:, home] * self.scale)
        cost_rows = cost.astype(np.int64).tolist()  # plain ints: the callback runs per arc look-up

        def arc_cost(i_index: int, j_index: int) -> int:
            return cost_rows[manager.IndexToNode(i_index)][manager.IndexToNode(j_index)]

        transit = model.RegisterTransitCallback(arc_cost)
        model.SetArcCostEvaluatorOfAllVehicles(transit)
        beams = [manager.NodeToIndex(int(b)) for b in inst.beam_nodes]
        model.AddDisjunction(beams, -1, inst.n_beams)  # negative penalty: exactly N visited
        for i, j in inst.forbidden:
            for a, b in ((i, j), (j, i)):
                if b == home and not inst.return_home:
                    continue  # the fictitious closing arc of an open path
                ia = manager.NodeToIndex(a)
                jb = model.End(0) if b == home else manager.NodeToIndex(b)
                if ia >= 0 and not model.IsEnd(ia):
                    model.NextVar(ia).RemoveValue(jb)
        params = pywrapcp.DefaultRoutingSearchParameters()
        params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
        params.local_search_metaheuristic = (
            routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH)
        if stop.max_iterations is not None:
            params.solution_limit = int(stop.max_iterations)
        wall = stop.time_limit_s if stop.time_limit_s is not None else SAFETY_CAP_S
        left = max(0.0, wall - (time.perf_counter() - t0))  # building the model counts
        params.time_limit.CopyFrom(Duration(seconds=int(left), nanos=int(1e9 * (left % 1))))
        assignment = model.SolveWithParameters(params)
        extras = {"status": int(model.status()), "objective_units": None, "sees_spread": False}
        if time.perf_counter() - t0 >= 0.99 * wall:
            extras["stopped_by"] = "time"
        if assignment is None:
            return make_solution(inst, self.name, None, status="unknown",
                                 wall_time_s=time.perf_counter() - t0, seed=seed,
                                 extras={**extras, "reason": "OR-Tools routing found no route "
                                                             "within its limits"})
        seq, index = [], model.Start(0)
        while not model.IsEnd(index):
            index = assignment.Value(model.NextVar(index))
            if not model.IsEnd(index):
                seq.append(manager.IndexToNode(index))
        extras["objective_units"] = assignment.ObjectiveValue()
        extras["routing_objective"] = assignment.ObjectiveValue() / self.scale  # travel + dose
        return make_solution(inst, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
