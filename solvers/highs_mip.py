"""``highs``: the generic-MIP peer. The paper solved its program with Gurobi; this is the same
program, linearized, in the open-source MIP solver HiGHS, as a user without CP-SAT's circuit
constraint would write it.

Model: the pair LP of :mod:`ckboo.bounds.pair_lp` (beams y, pairs Y, undirected edges X, home
edges h, the open path's end e) with y, X, h and e binary. Y stays continuous: for 0/1 beams the
RLT rows sum_j Y_ij = (N - 1) y_i with Y_ij <= y_i, y_j force Y_ij = y_i y_j. The degree rows
make the edges a path from home plus, possibly, cycles among the beams (subtours).

**Subtours in rounds.** HiGHS has no lazy-constraint callback, so: solve until the first
incumbent that holds a subtour (its improving-solution callback reads each incumbent's edges,
its interrupt callback then stops the search), and for each cycle S without home add
x(E(S)) <= y(S) - y_k for every k in S (the generalized subtour elimination of ``cpsat``'s lazy
model: valid for every selection); then solve again with the best sequence so far as the MIP
start. Each round's answer is **repaired** into a sequence
(its beams, ordered by the local search's order moves from the path it holds), scored by the one
evaluator; the best of them is the incumbent. A round without subtours is the model's own
optimum (or, out of time, its best point).

**Budget: wall clock only** (``time_limit_s``, the model's building included; ``max_iterations``
additionally caps the rounds). HiGHS's branch and bound has no deterministic work limit across
re-solves, so every ``highs`` row is a timing study, labelled so; it is not in ``compare.py``'s
default run.

**Bound: the solver's own.** HiGHS's dual bound of the last round is a bound of a relaxation
(fewer subtour cuts; edges charged at their cheaper direction), but it is what the solver
reports, with its tolerances, not a certificate recomputable from the instance. It goes into
``extras["solver_bound"]`` with ``solver_bound_source``, never into ``extras["bound"]``, so it never
enters a proven gap (``ckboo/report/tables.py`` reads only certified bounds and ``cpsat``'s).
"""

from __future__ import annotations

import math
import time

import networkx as nx
import numpy as np

from ckboo.bounds.pair_lp import MAX_BEAMS, highs_lp, new_highs, pair_program, sequence_point
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import Solver, checked_bool, checked_float, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import Stop
from solvers.local_search import best_order

DEFAULT_STOP = Stop(time_limit_s=60.0)
MIP_REL_GAP = 1e-6  # HiGHS's default 1e-4 would stop a round 0.01 % short of its optimum
SOLVER_BOUND_SOURCE = "highs (solver-reported MIP dual bound; not certified)"


@register
class HighsMip(Solver):
    """The paper's program, linearized, in HiGHS MIP with subtour cuts in rounds (module
    docstring). A wall-clock solver: its stop needs ``time_limit_s``."""

    name = "highs"
    role = "exact"
    paper_name = "Gurobi (the paper's MIQP)"
    color = "tab:brown"
    default_stop = DEFAULT_STOP  # a wall clock: not in compare.py's default run (work budgets)

    def __init__(self, mip_rel_gap: float = MIP_REL_GAP, restart_on_subtour: bool = True) -> None:
        self.mip_rel_gap = checked_float(self.name, "mip_rel_gap", mip_rel_gap, 0.0, 1.0)
        # False: each round runs to its own end (optimum or the wall limit) before cuts are
        # added, so a long first round searches the model without any subtour cut
        self.restart_on_subtour = checked_bool(self.name, "restart_on_subtour", restart_on_subtour)

    def solve(self, instance: Instance, stop: Stop = DEFAULT_STOP, seed: int = 0) -> Solution:
        t0 = time.perf_counter()
        inst = instance
        if stop.time_limit_s is None or stop.max_stall is not None or stop.deterministic_time is not None:
            raise ValueError(f"highs: stop {stop.label()} is not a wall limit; HiGHS's branch and "
                             "bound has no deterministic work limit across re-solves, so give "
                             "time_limit_s (and optionally max_iterations, the rounds)")
        tracker = stop.start(t0)

        def done(status: str, seq: list[int] | None, **extras) -> Solution:
            return make_solution(inst, self.name, seq, status=status, seed=seed,
                                 wall_time_s=time.perf_counter() - t0, extras=extras)

        if inst.infeasibility:
            return done("infeasible", None, reason=inst.infeasibility)
        if inst.n_beams == 1:  # nothing to route: every beam alone, by the evaluator
            costs = [(evaluate(inst, [int(b)]).total, int(b)) for b in inst.beam_nodes]
            best = min(costs)
            if not math.isfinite(best[0]):
                return done("infeasible", None, reason="no single beam has an allowed path")
            return done("optimal", [best[1]], rounds=0, solver_bound=best[0],
                        solver_bound_source="enumerated")
        if inst.n_nodes > MAX_BEAMS:
            note = (f"model not built: {inst.n_nodes} nodes is above the {MAX_BEAMS} the pair "
                    "model supports (it grows with the square of the node count)")
            return done("unknown", None, reason=note, warnings=[note], stopped_by="size")
        return self._rounds(inst, stop, tracker, seed, done)

    def _rounds(self, inst: Instance, stop: Stop, tracker, seed: int, done) -> Solution:
        import highspy

        c, A, lo, hi, lay = pair_program(inst)
        h = new_highs()
        for k, v in (("output_flag", False), ("threads", 1), ("random_seed", int(seed) % 2**31),
                     ("mip_rel_gap", self.mip_rel_gap)):
            h.setOptionValue(k, v)
        lp = highs_lp(c, A, lo, hi)
        integral = np.zeros(A.shape[1], dtype=bool)
        integral[lay.oy:lay.oY] = True
        integral[lay.oX:lay.nv] = True
        lp.integrality_ = [highspy.HighsVarType.kInteger if f else highspy.HighsVarType.kContinuous
                           for f in integral]
        h.passModel(lp)
        # a round ends at its first incumbent that holds a subtour: its cuts are added and the
        # search starts again from the best sequence so far (HiGHS cannot take a cut mid-search)
        found: list[np.ndarray] = []  # this round's incumbents that hold a subtour

        def on_improving(e) -> None:
            x = np.array(e.data_out.mip_solution, dtype=float)
            if x.size == lay.nv and _read_route(inst, lay, x)[1]:
                found.append(x)

        def on_interrupt(e) -> None:
            e.interrupt(bool(found))  # explicitly: HiGHS keeps the flag into the next run

        h.cbMipImprovingSolution.subscribe(on_improving)
        if self.restart_on_subtour:
            h.cbMipInterrupt.subscribe(on_interrupt)

        best: list[int] | None = None
        best_obj = math.inf
        rounds, cuts, solver_bound, proven, profile = 0, 0, -math.inf, False, []
        while True:
            left = tracker.remaining()
            if left <= 0.0 or (stop.max_iterations is not None and rounds >= stop.max_iterations):
                break
            h.setOptionValue("time_limit", left)
            if best is not None:
                sol = highspy.HighsSolution()
                sol.col_value = sequence_point(inst, lay, best).tolist()
                sol.value_valid = True
                h.setSolution(sol)
            found.clear()
            h.run()
            rounds += 1
            status = h.getModelStatus()
            if status == highspy.HighsModelStatus.kInfeasible:
                if best is None:
                    return done("infeasible", None, reason="HiGHS proved the model infeasible",
                                rounds=rounds)
                break  # cannot happen with a feasible incumbent; keep it
            info = h.getInfo()
            if math.isfinite(info.mip_dual_bound):
                solver_bound = max(solver_bound, float(info.mip_dual_bound))
            points = list(found)
            sol = h.getSolution()
            if sol.value_valid and len(sol.col_value) == lay.nv:
                points.append(np.asarray(sol.col_value))
            if not points:
                break  # no point within the time left
            cycles: dict[tuple[int, ...], None] = {}
            for x in points:
                seq, cyc = _read_route(inst, lay, x)
                cycles.update(dict.fromkeys(tuple(S) for S in cyc))
                cand, obj = _repair(inst, lay, x, seq)
                if obj < best_obj - 1e-12:
                    best, best_obj = cand, obj
            profile.append([round(tracker.elapsed(), 3), round(best_obj, 6), round(solver_bound, 6)])
            if not cycles:  # an interrupt always comes with a subtour, so this round ran to its end
                proven = status == highspy.HighsModelStatus.kOptimal
                break
            for S in cycles:
                cuts += _add_subtour_cuts(h, lay, list(S))
        out_of_time = tracker.remaining() <= 0.0
        extras = {"rounds": rounds, "subtour_cuts": cuts, "profile": profile,
                  "stopped_by": "completed" if proven else "time" if out_of_time else "iterations"}
        if math.isfinite(solver_bound):
            extras.update(solver_bound=min(solver_bound, best_obj), solver_bound_source=SOLVER_BOUND_SOURCE)
        if best is None:
            return done("unknown", None, reason="HiGHS found no point within the limits", **extras)
        # optimal: the last round had no subtour, HiGHS closed its gap, and the best sequence
        # meets its bound (the model charges an edge its cheaper direction: on asymmetric legs
        # the model's optimum can lie below every sequence)
        exact = proven and best_obj - solver_bound <= self.mip_rel_gap * max(1.0, abs(best_obj)) + 1e-9
        return done("optimal" if exact else "feasible", best, **extras)


def _read_route(inst: Instance, lay, x: np.ndarray) -> tuple[list[int], list[list[int]]]:
    """The path from home the point's edges hold (node ids, in order) and its other cycles
    (subtours, as indices into ``lay.beams``)."""
    g = nx.Graph()
    home = -1
    g.add_nodes_from(np.flatnonzero(x[lay.oy:lay.oY] > 0.5).tolist())
    g.add_node(home)
    g.add_edges_from((int(lay.xi[q]), int(lay.xj[q])) for q in np.flatnonzero(x[lay.oX:lay.oh] > 0.5))
    g.add_edges_from((home, int(lay.hb[k])) for k in np.flatnonzero(x[lay.oh:lay.oe] > 0.5))
    path: list[int] = []
    prev, cur = None, home
    while True:  # along the path (open) or around the cycle (closed) until it meets home again
        nxt = [v for v in g[cur] if v != prev and v != home and v not in path]
        if not nxt:
            break
        prev, cur = cur, nxt[0]
        path.append(cur)
    on_path = set(path) | {home}
    cycles = [sorted(comp) for comp in nx.connected_components(g)
              if not comp & on_path and len(comp) > 1]
    return [int(lay.beams[i]) for i in path], cycles


def _repair(inst: Instance, lay, x: np.ndarray, path: list[int]) -> tuple[list[int] | None, float]:
    """A feasible sequence from a point and its objective: its path from home, then the beams
    of its subtours, ordered by the local search's order moves (relocation, 2-opt, or-opt;
    several starts); (None, inf) where no order of its beams the search finds is allowed."""
    chosen = [int(lay.beams[i]) for i in np.flatnonzero(x[lay.oy:lay.oY] > 0.5)]
    if len(chosen) != inst.n_beams:
        return None, math.inf
    on_path = set(path)
    start = path + [b for b in chosen if b not in on_path]
    best, best_obj = None, math.inf
    for s in [start, start[::-1]] if inst.return_home else [start]:
        order = best_order(inst, s, multistart=True)
        br = evaluate(inst, order)
        if br.feasible and br.total < best_obj:
            best, best_obj = order, br.total
    return best, best_obj


def _add_subtour_cuts(h, lay, S: list[int]) -> int:
    """x(E(S)) - y(S) + y_k <= 0 for every k in S (S: beam indices of a cycle without home)."""
    import highspy

    members = set(S)
    edges = [q for q, (i, j) in enumerate(zip(lay.xi, lay.xj, strict=True))
             if int(i) in members and int(j) in members]
    for k in S:
        idx = [lay.oX + q for q in edges] + [lay.oy + i for i in S if i != k]
        val = [1.0] * len(edges) + [-1.0] * (len(S) - 1)
        h.addRow(-highspy.kHighsInf, 0.0, len(idx), np.asarray(idx, dtype=np.int32),
                 np.asarray(val, dtype=float))
    return len(S)
