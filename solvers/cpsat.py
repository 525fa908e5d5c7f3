"""Exact model (``cpsat``): the paper's mathematical program (appendix A.1-A.7) in OR-Tools CP-SAT.

Variables: y_i = beam i selected; the tour through home and the selected beams; z_ij (i < j)
for the product y_i y_j of the spread term, linearized as
    z_ij >= y_i + y_j - 1 (a clause),  z_ij <= y_i,  z_ij <= y_j,
    sum_{j != i} z_ij = (N - 1) y_i            (RLT equalities: a much stronger LP bound).
sum_i y_i = N, and home is always in the tour.

Two exact subtour eliminations (``formulation``):

- ``circuit`` (default): directed arcs in CP-SAT's AddCircuit, with a self-loop literal
  (= not y_i) for each beam so that skipped beams leave the circuit; CP-SAT separates the
  subtour cuts itself. ``coupling`` adds x_ij + x_ji <= y_i, which tightens its LP.
- ``lazy`` (the paper's): undirected edges with degree constraints x(delta(i)) = 2 y_i
  (= 2 at home) and an outer loop: solve, find the subtours of the incumbent, add for each
  subtour S not containing home and each k in S the generalized subtour elimination constraint
  x(E(S)) <= y(S) - y_k, re-solve with the previous solution as hint, until the incumbent is
  one tour. The paper's (A.3), x(E(S)) <= |S| - 1 over subsets S, is the TSP form; here the tour
  has only N + 1 of the nodes, so for a set S that contains home and exactly the tour's nodes
  (|S| = N + 1, "N" in the paper's count that includes the resting node) the tour itself has
  |S| edges inside S and the constraint cuts off every feasible tour on S. The generalized form
  with y(S) - y_k, over sets S without home, is valid for every selection (and no weaker: y(S) -
  y_k <= |S| - 1), so that is what is used here.

Coefficients are scaled to integers by ``scale`` (default 10^6 per objective unit) and rounded
down, so CP-SAT's bound / scale is a valid lower bound on the true objective; the reported
objective is always re-evaluated by the shared float evaluator. Spread coefficients above a
known feasible objective (the warm start's) are capped there: any selection holding such a pair
is worse than that solution already, so the optimum is unchanged.

Open paths (``return_home`` false): arcs into home cost 0 (circuit); the lazy model adds a dummy
end node joined to home by a fixed edge and to every beam at cost 0.

Before the search (``relaxation``, see RELAXATIONS): certified lower bounds from
:mod:`ckboo.bounds.solver_free`, :mod:`ckboo.bounds.pair_lp` (the pair LP) and, under long wall
limits or on request, its Shor SDP (:mod:`ckboo.bounds.scs_sdp`). The best is the objective cut.
With a warm start of objective U, each bound's Lagrangian certificate also fixes variables
(``fixing``): a beam, pair or edge whose reduced cost exceeds U - bound is in no sequence of
objective <= U, so the model leaves it out (or forces it). The warm start satisfies every
fixing (checked), so the reduced model still holds an optimum, and its bound is a bound on the
full problem.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import networkx as nx
import numpy as np
from ortools.sat.python import cp_model

from ckboo.bounds.pair_lp import Fixings, fixings, pair_lp_certificate, sdp_certificate
from ckboo.bounds.scs_sdp import SDP_ITERATIONS, scs_sdp_certificate
from ckboo.bounds.solver_free import instance_bound
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import (
    Solver,
    SolverParameterError,
    checked_bool,
    checked_float,
    checked_int,
    register,
)
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import Stop, Tracker
from ckboo.core.threads import job_threads
from solvers.construct import NoFeasiblePath, SearchLimitReached
from solvers.ils import DEFAULT_STOP as ILS_STOP
from solvers.ils import ils_sequence

DEFAULT_SCALE = 1e6
# Above this many beam nodes the model is not built: CP-SAT's memory grows with the pair
# variables (measured with the default budget: 200 beam nodes 1.0 GB, 300 nodes 2.0 GB, 1,000
# nodes 5.2 GB and 110 s).
MAX_EXACT_BEAM_NODES = 300
FORMULATIONS = ("circuit", "lazy")
# Lower bounds computed before the search (ckboo/bounds/solver_free.py, ckboo/bounds/pair_lp.py): "qcr" the
# solver-free ones only; "pair-lp" adds the pair LP (2-3 s on a 100-node instance, one thread);
# "sdp-scs" adds its Shor SDP solved by SCS and certified by an LP (ckboo/bounds/scs_sdp.py:
# SDP_ITERATIONS under a work budget, 40-45 s there); "sdp" the same SDP by Clarabel's interior
# point (150-390 s there); "auto" is the pair LP, and the SCS SDP as well under a wall limit of
# at least SDP_MIN_TIME_LIMIT_S.
RELAXATIONS = ("auto", "qcr", "pair-lp", "sdp", "sdp-scs")
SDP_MIN_TIME_LIMIT_S = 300.0
SDP_SHARE = 0.5  # of the time left when the SDP starts: the search keeps the rest
# Clarabel sets up and factorizes the SDP's KKT system before it first looks at its clock: 7-14 s
# on a 100-node instance here (2 cores, loaded). With less than this left, the SDP is skipped.
SDP_MIN_LEFT_S = 60.0
# SCS under a wall limit: its share of the time decides, this only caps the rounds
SDP_WALL_ITERATIONS = 10**7
TRIANGLE_SHARE = 0.3  # of the time left, for triangle rounds under a wall limit


class OutOfTime(Exception):
    """The wall limit passed while the model was being built, or before a search could start."""


# CP-SAT loads and presolves a model without looking at the clock between some steps: on the
# largest model (300 beam nodes, ~450 k terms) a search ran 0.1-0.8 s past its limit, where the
# Python build of the same model took 1.4-3.2 s, on this 2-core machine. The build's own time
# is the machine- and load-aware estimate of that overrun: the search gets what is left less
# this fraction of it, and is not started when that would leave it less than the overrun.
PRESOLVE_OVERRUN_PER_BUILD_SECOND = 0.3


def _check(deadline: float | None) -> None:
    if deadline is not None and time.perf_counter() >= deadline:
        raise OutOfTime


MAX_OBJECTIVE_UNITS = 2.0**53  # CP-SAT needs the objective's |coefficient| sum within int64


def safe_scale(inst: Instance, cap: float | None) -> float:
    """The largest scale at which the sum of every objective coefficient stays below 2^53
    (exact in float64, far inside int64): the default 10^6 unless spread or dose terms are
    huge, where a smaller scale keeps the model valid and its bound still a floor."""
    beams = inst.beam_nodes
    spread = inst.spread[np.ix_(beams, beams)]
    if cap is not None:
        spread = np.minimum(spread, cap)
    total = (float(np.sum(inst.beam_score)) + float(np.sum(inst.dist)) + float(np.sum(spread)) / 2)
    return MAX_OBJECTIVE_UNITS / max(total, 1e-300)


class _Model:
    """The shared part of both formulations: y, z, cardinality, dose and spread terms.
    Building counts against the wall limit: it stops with :class:`OutOfTime` at ``deadline``."""

    def __init__(self, inst: Instance, scale: float, cap: float | None, deadline: float | None,
                 fix: Fixings | None = None):
        self.started = time.perf_counter()
        self.inst = inst
        self.deadline = deadline
        self.fix = fix = fix or Fixings()
        self.scale = min(scale, safe_scale(inst, cap))
        self.m = cp_model.CpModel()
        # beams fixed out by reduced costs are not in the model at all (see solve())
        self.beams = [int(b) for b in inst.beam_nodes if int(b) not in fix.beams_out]
        self.y = {b: self.m.new_bool_var(f"y{b}") for b in self.beams}
        self.m.add(sum(self.y.values()) == inst.n_beams)
        for b in fix.beams_in:
            self.m.add(self.y[b] == 1)
        for i, j in fix.pairs_in:
            self.m.add(self.y[i] == 1)
            self.m.add(self.y[j] == 1)
        # the objective as parallel lists (variable index, coefficient), written straight into
        # the model's proto by minimize(): cp_model's own minimize() of a 135 k-term sum took
        # 0.8 s in one piece, and nothing could look at the clock inside it
        self.obj_vars: list[int] = []
        self.obj_coefs: list[int] = []
        for b in self.beams:
            self.add_cost(self.coef(inst.beam_score[b]), self.y[b])
        self.z: dict[tuple[int, int], cp_model.IntVar] = {}
        N = inst.n_beams
        if inst.spread_K > 0 and N >= 2:
            for ai, i in enumerate(self.beams):
                _check(deadline)
                for j in self.beams[ai + 1:]:
                    z = self.m.new_bool_var(f"z{i}_{j}")
                    self.z[i, j] = z
                    self.m.add_bool_or([self.y[i].Not(), self.y[j].Not(), z])
                    self.m.add_implication(z, self.y[i])
                    self.m.add_implication(z, self.y[j])
                    s = float(inst.spread[i, j])
                    if cap is not None:
                        s = min(s, cap)
                    self.add_cost(self.coef(s), z)
                    if (i, j) in fix.pairs_out:
                        self.m.add(z == 0)
            for i in self.beams:
                _check(deadline)
                terms = [self.z[min(i, j), max(i, j)] for j in self.beams if j != i]
                self.m.add(sum(terms) == (N - 1) * self.y[i])
        if not self.z:  # no spread term: a pair fixed out is still a clause on y
            for i, j in fix.pairs_out:
                if i in self.y and j in self.y:
                    self.m.add_bool_or([self.y[i].Not(), self.y[j].Not()])

    def arc_allowed(self, i: int, j: int) -> bool:
        """Whether arc i -> j may be in the model: allowed by the instance (or the free closing
        arc of an open path) and not fixed out. Fixed edges are undirected; an open path's home
        edge is its first leg only, and its closing arc is the 'ends here' choice."""
        inst = self.inst
        if j == inst.home and not inst.return_home:
            return i not in self.fix.ends_out
        return bool(inst.allowed[i, j]) and (min(i, j), max(i, j)) not in self.fix.edges_out

    def add_cost(self, coef: int, var: cp_model.IntVar) -> None:
        self.obj_vars.append(var.index)
        self.obj_coefs.append(coef)

    def minimize(self, lower: float | None) -> None:
        """The objective, and with ``lower`` (a certified bound on the true objective) the cut
        objective >= lower: each of a solution's at most 2N + 1 + N(N - 1)/2 terms is rounded
        down by less than one unit, so the scaled cut stays valid."""
        proto = self.m.proto
        proto.clear_objective()
        proto.objective.vars.extend(self.obj_vars)
        proto.objective.coeffs.extend(self.obj_coefs)
        if lower is not None and math.isfinite(lower):
            N = self.inst.n_beams
            cut = proto.constraints.add().linear
            cut.vars.extend(self.obj_vars)
            cut.coeffs.extend(self.obj_coefs)
            rhs = self.coef(lower) - (2 * N + 1 + N * (N - 1) // 2)
            cut.domain.extend([rhs, max(rhs, sum(c for c in self.obj_coefs if c > 0))])

    def hint(self, values: list[tuple[cp_model.IntVar, int]]) -> None:
        """Replace the solution hint; through the proto for the same reason as minimize()
        (140 k add_hint calls took 1.1 s)."""
        self.m.clear_hints()
        hint = self.m.proto.solution_hint
        hint.vars.extend([var.index for var, _ in values])
        hint.values.extend([int(v) for _, v in values])

    def coef(self, v: float) -> int:
        return int(math.floor(v * self.scale))

    def distance_cost(self, i: int, j: int) -> int:
        """Cost of arc i -> j; the leg back into home is free for open paths."""
        if j == self.inst.home and not self.inst.return_home:
            return 0
        return self.coef(self.inst.dist[i, j])


INTERLEAVE_BATCH = 6  # fixed, so that the interleaved search does not depend on the worker count
DEFAULT_STOP = Stop(deterministic_time=5.0)


def _params(time_limit: float | None, deterministic_time: float | None, workers: int,
            interleave: bool, seed: int, log: bool) -> cp_model.CpSolver:
    solver = cp_model.CpSolver()
    p = solver.parameters
    if time_limit is not None:
        p.max_time_in_seconds = max(0.01, time_limit)
    if deterministic_time is not None:
        p.max_deterministic_time = deterministic_time
    p.num_workers = workers
    # Interleaved search is CP-SAT's deterministic parallel mode: with a fixed batch size its
    # result does not depend on the number of threads (measured: 1 and 2 workers, same bound).
    p.interleave_search = interleave
    if interleave:
        p.interleave_batch_size = INTERLEAVE_BATCH
    p.random_seed = seed
    # With 2 workers the default portfolio has no LP-heavy worker; add one so that the
    # circuit/subtour cuts and the RLT bound are used (visible in the log as cut counts).
    p.extra_subsolvers.append("max_lp")
    p.log_search_progress = log
    p.log_to_stdout = False
    return solver


class _FirstSolution(cp_model.CpSolverSolutionCallback):
    """Records when CP-SAT's search found its first incumbent (perf_counter seconds) and, with
    ``events``, every incumbent's model objective (the anytime profile)."""

    def __init__(self, events: list | None = None) -> None:
        super().__init__()
        self.at: float | None = None
        self.events = events

    def on_solution_callback(self) -> None:
        now = time.perf_counter()
        if self.at is None:
            self.at = now
        if self.events is not None:
            self.events.append((now, "incumbent", float(self.objective_value)))


def _solve_interruptibly(solver: cp_model.CpSolver, model: cp_model.CpModel,
                         callback: cp_model.CpSolverSolutionCallback | None = None) -> int:
    """Solve in a helper thread while the main thread waits: Ctrl-C then reaches Python as
    KeyboardInterrupt, stops the search and goes on to the runner. (CP-SAT's own SIGINT
    handling would return the truncated search as if a limit had been reached, and the runner
    would store it as a result.)"""
    solver.parameters.catch_sigint_signal = False
    out: dict[str, int] = {}
    done = threading.Event()

    def work() -> None:
        try:
            out["code"] = solver.solve(model, callback)
        finally:
            done.set()

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    try:
        # wait on an Event, not Thread.join: an interrupted join can wrongly report the thread
        # finished (CPython 3.11), and the process would then exit under a running search
        while not done.wait(0.05):
            pass
    except KeyboardInterrupt:
        solver.stop_search()
        done.wait()
        raise
    return out["code"]


def _sequence_from_successors(inst: Instance, succ: dict[int, int]) -> list[int]:
    seq, cur = [], succ[inst.home]
    while cur != inst.home and len(seq) <= inst.n_nodes:
        seq.append(cur)
        cur = succ[cur]
    return seq


@register
class CpSatSolver(Solver):
    """Default budget: 5 units of CP-SAT's deterministic time (about 14 s of search on these
    2 cores, 17 s in all on patient1) in its interleaved, deterministic search, after an ILS
    warm start with the ``ils`` default work budget: the same objective, bound and sequence on
    any machine; the pair LP before the search is deterministic too (one thread, dual simplex).
    With a wall limit only (a timing study) it runs CP-SAT's parallel portfolio instead, the warm
    start gets at most ``hint_fraction`` of the time, and from 300 s on the Shor SDP runs before
    the search, for at most half of what is left. Either way the wall limit counts everything:
    the warm start, the bounds, building the model (which stops at the limit on large
    instances) and the search."""

    name = "cpsat"
    role = "exact"
    paper_name = "Gurobi"
    color = "tab:purple"
    default_stop = DEFAULT_STOP

    def __init__(self, formulation: str = "circuit", workers: int | None = None, hint: bool = True,
                 hint_fraction: float = 0.2, coupling: bool = True, use_bound: bool = True,
                 relaxation: str = "auto", triangle_rounds: int = 0, fixing: bool = True,
                 profile: bool = False,
                 scale: float = DEFAULT_SCALE, log_path: str | Path | None = None) -> None:
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
        if relaxation not in RELAXATIONS:
            raise SolverParameterError(f"solver 'cpsat': relaxation must be one of {RELAXATIONS}, "
                                       f"got {relaxation!r}")
        for flag, v in (("hint", hint), ("coupling", coupling), ("use_bound", use_bound),
                        ("fixing", fixing), ("profile", profile)):
            checked_bool(self.name, flag, v)
        self.formulation = formulation
        self.workers = None if workers is None else checked_int(self.name, "workers", workers, 1, 256)
        self.hint = hint
        self.hint_fraction = checked_float(self.name, "hint_fraction", hint_fraction, 0.0, 1.0,
                                           open_low=True)
        self.coupling = coupling
        self.use_bound = use_bound
        self.relaxation = relaxation
        self.triangle_rounds = checked_int(self.name, "triangle_rounds", triangle_rounds, 0, 10_000)
        self.fixing = fixing
        self.profile = profile
        self.scale = checked_float(self.name, "scale", scale, 1.0, 1e12)
        self.log_path = Path(log_path) if log_path else None

    # ------------------------------------------------------------------------------------
    def solve(self, instance: Instance, stop: Stop = DEFAULT_STOP, seed: int = 0) -> Solution:
        t0 = time.perf_counter()
        tracker = stop.start(t0)
        self._first_solution_at: float | None = None
        self._events: list[tuple[float, str, float]] = []  # CP-SAT's, in model units
        self._model_scale = self.scale
        profile: list[list] = []  # (seconds since start, what, objective units)
        inst = instance
        warm: list[int] | None = None
        extras: dict = {"formulation": self.formulation,
                        "search": "interleaved" if stop.kind == "work" else "portfolio"}
        if self.hint:
            hint_stop = ILS_STOP
            if stop.kind != "work" and stop.time_limit_s is not None:
                hint_stop = ILS_STOP.with_wall_cap(self.hint_fraction * stop.time_limit_s)
            try:
                warm, _ = ils_sequence(inst, tracker.child(hint_stop), seed=seed)
            except NoFeasiblePath as exc:
                return make_solution(inst, self.name, None, status="infeasible",
                                     wall_time_s=time.perf_counter() - t0, seed=seed,
                                     extras={**extras, "reason": str(exc)})
            except SearchLimitReached:
                warm = None
        cap = evaluate(inst, warm).total if warm is not None else None
        extras["hint_objective"] = cap
        if cap is not None:
            profile.append([time.perf_counter() - t0, "incumbent", cap])
        self._lower = None
        self._fix = Fixings()
        if self.use_bound:  # certified bounds, before the search; they count against the limit
            self._relax(inst, stop, tracker, cap, warm, extras, profile, t0)
        n_beam_nodes = inst.n_nodes - 1
        if n_beam_nodes > MAX_EXACT_BEAM_NODES:
            note = (f"exact model not built: {n_beam_nodes} beam nodes is above the "
                    f"{MAX_EXACT_BEAM_NODES} it supports (its memory grows with the "
                    f"{n_beam_nodes * (n_beam_nodes - 1) // 2:,} beam pairs; 2.0 GB measured at "
                    f"300 nodes); this row is the ILS warm start, without a bound")
            extras.update(reason=note, warnings=[note], stopped_by="size")
            return make_solution(inst, self.name, warm, status="feasible" if warm else "unknown",
                                 wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
        log_lines: list[str] = []
        bound = None
        try:
            if self.formulation == "circuit":
                status, seq, bound = self._solve_circuit(inst, cap, warm, tracker, seed, log_lines)
            else:
                status, seq, bound, rounds = self._solve_lazy(inst, cap, warm, tracker, seed,
                                                              log_lines)
                extras["lazy_rounds"] = rounds
        except OutOfTime:
            status, seq = "unknown", None
            extras["reason"] = ("the wall limit passed while the model was being built, or too "
                                "little was left for CP-SAT to load and presolve it")
        extras["stopped_by"] = tracker.stopped_by or ("time" if tracker.out_of_time() else "completed")
        if self.profile:  # the anytime picture: incumbent and bound against time
            profile += [[at - t0, what, v / self._model_scale] for at, what, v in self._events]
            extras["profile"] = [[round(a, 4), w, v] for a, w, v in sorted(profile)]
        if self._first_solution_at is not None:  # CP-SAT's own first incumbent, from the solve's start
            extras["first_solution_s"] = self._first_solution_at - t0
        if self.log_path is not None:
            write_text_atomic(self.log_path, "\n".join(log_lines) + "\n")
        if status == "infeasible":
            return make_solution(inst, self.name, None, status="infeasible",
                                 wall_time_s=time.perf_counter() - t0, seed=seed,
                                 extras={**extras, "reason": "CP-SAT proved the model infeasible"})
        # the warm start is a valid incumbent when CP-SAT found nothing better
        if warm is not None and (seq is None or evaluate(inst, warm).total < evaluate(inst, seq).total):
            seq = warm
            if status == "optimal":  # only possible through rounding ties
                status = "optimal" if bound is not None else "feasible"
            elif status == "unknown":
                status = "feasible"
        if seq is None:
            extras.setdefault("reason", "no solution within the limits")
            return make_solution(inst, self.name, None, status="unknown",
                                 wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
        obj = evaluate(inst, seq).total
        if self._lower is not None:
            bound = self._lower if bound is None else max(bound, self._lower)
        if bound is not None:
            bound = min(bound, obj)
            extras["bound"] = bound
            extras["gap"] = max(0.0, (obj - bound) / max(abs(obj), 1e-12))
        return make_solution(inst, self.name, seq, status=status,
                             wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)

    # ------------------------------------------------------------------------------------
    def _relax(self, inst: Instance, stop: Stop, tracker: Tracker, cap: float | None,
               warm: list[int] | None, extras: dict, profile: list, t0: float) -> None:
        """The certified lower bounds, best first used as the objective cut (``self._lower``),
        and the reduced-cost fixings of their certificates against the warm start
        (``self._fix``): the solver-free bound, then the pair LP (``relaxation``), its triangle
        rounds and the Shor SDP where the stop allows (see the class docstring)."""
        found: dict[str, float] = {}

        def record(name: str, value: float) -> None:
            if math.isfinite(value):
                found[name] = value
                self._lower = value if self._lower is None else max(self._lower, value)
                profile.append([time.perf_counter() - t0, "bound", value])

        lower = instance_bound(inst, deadline=tracker.deadline)
        record(lower.method, lower.value)
        if math.isfinite(lower.value):
            extras["instance_bound"] = {"value": lower.value, "method": lower.method}
        certs = []
        if self.relaxation in ("pair-lp", "sdp", "sdp-scs", "auto") and not tracker.out_of_time():
            deadline = tracker.deadline
            if self.triangle_rounds and deadline is not None:  # the rounds get a share of the time
                deadline = time.perf_counter() + TRIANGLE_SHARE * tracker.remaining()
            bound, cert = pair_lp_certificate(inst, triangle_rounds=self.triangle_rounds,
                                              deadline=deadline)
            record(bound.method, bound.value)
            certs.append(cert)
        left = tracker.remaining()
        if self.relaxation == "sdp" and left >= SDP_MIN_LEFT_S:
            bound, cert = sdp_certificate(inst, time_limit_s=None if math.isinf(left)
                                          else SDP_SHARE * left)
            record(bound.method, bound.value)
            certs.append(cert)
        elif self._wants_scs_sdp(stop) and not tracker.out_of_time():
            wall = stop.kind != "work" and not math.isinf(left)
            bound, cert, _ = scs_sdp_certificate(
                inst, iterations=SDP_WALL_ITERATIONS if wall else SDP_ITERATIONS,
                deadline=time.perf_counter() + SDP_SHARE * left if wall else tracker.deadline)
            record(bound.method, bound.value)
            certs.append(cert)
        extras["relaxations"] = found
        if self.fixing and cap is not None and warm is not None:
            fix = Fixings()
            for cert in certs:
                if cert is not None:
                    fix = fix.union(fixings(inst, cert, cap))
            if fix.admits(inst.home, warm, inst.return_home):
                self._fix = fix
                extras["fixed"] = fix.counts()
            else:  # cannot happen in exact arithmetic; never let it cut off the incumbent
                extras.setdefault("warnings", []).append(
                    "reduced-cost fixing would cut off the warm start: not applied")

    def _wants_scs_sdp(self, stop: Stop) -> bool:
        if self.relaxation == "sdp-scs":
            return True
        return (self.relaxation == "auto" and stop.kind != "work" and stop.time_limit_s is not None
                and stop.time_limit_s >= SDP_MIN_TIME_LIMIT_S)

    def _run(self, model: cp_model.CpModel, tracker: Tracker, seed: int, log_lines: list[str],
             build_s: float) -> tuple[cp_model.CpSolver, int]:
        stop = tracker.stop
        left = tracker.remaining()
        if not math.isinf(left):
            overrun = PRESOLVE_OVERRUN_PER_BUILD_SECOND * build_s
            if left <= 2 * overrun:
                tracker.stopped_by = "time"
                raise OutOfTime
            left -= overrun
        dtime = stop.deterministic_time
        if dtime is not None:  # a work budget: what earlier rounds used is spent
            dtime = max(1e-3, dtime - self._dtime_used)
        workers = self.workers or job_threads()
        solver = _params(None if math.isinf(left) else left, dtime, workers,
                         stop.kind == "work", seed, self.log_path is not None)
        if self.log_path is not None:
            solver.log_callback = log_lines.append
        events = self._events if self.profile else None
        if events is not None:
            solver.best_bound_callback = lambda b: events.append((time.perf_counter(), "bound", b))
        first = _FirstSolution(events)
        code = _solve_interruptibly(solver, model, first)
        if first.at is not None and self._first_solution_at is None:
            self._first_solution_at = first.at
        used = float(solver.response_proto.deterministic_time)
        self._dtime_used += used
        if code in (cp_model.FEASIBLE, cp_model.UNKNOWN):
            tracker.stopped_by = ("deterministic_time" if dtime is not None and used >= 0.95 * dtime
                                  else "time")
        return solver, code

    @staticmethod
    def _bound(solver: cp_model.CpSolver, code: int, scale: float) -> float | None:
        if code in (cp_model.OPTIMAL, cp_model.FEASIBLE) or solver.best_objective_bound > -1e300:
            return float(solver.best_objective_bound) / scale
        return None

    def _solve_circuit(self, inst: Instance, cap, warm, tracker, seed, log_lines):
        self._dtime_used = 0.0
        mod = _Model(inst, self.scale, cap, tracker.deadline, self._fix)
        self._model_scale = mod.scale
        m = mod.m
        nodes = [inst.home, *mod.beams]
        x: dict[tuple[int, int], cp_model.IntVar] = {}
        arcs = []
        for i in nodes:
            _check(mod.deadline)
            for j in nodes:
                # open paths: the closing arc into home is fictitious and free
                if i != j and mod.arc_allowed(i, j):
                    x[i, j] = m.new_bool_var(f"x{i}_{j}")
                    arcs.append((i, j, x[i, j]))
                    mod.add_cost(mod.distance_cost(i, j), x[i, j])
        for b in mod.beams:
            arcs.append((b, b, mod.y[b].Not()))
        m.add_circuit(arcs)
        if self.coupling and inst.n_beams >= 2:
            for n_arcs, ((i, j), lit) in enumerate(x.items()):
                if n_arcs % 4096 == 0:
                    _check(mod.deadline)
                if i < j and (j, i) in x:
                    for k in (i, j):
                        if k != inst.home:
                            m.add(lit + x[j, i] <= mod.y[k])
        mod.minimize(self._lower)
        _check(mod.deadline)
        if warm is not None:
            chosen = set(warm)
            path = [inst.home, *warm, inst.home]
            used = set(zip(path[:-1], path[1:], strict=True))
            mod.hint([*((mod.y[b], b in chosen) for b in mod.beams),
                      *((lit, key in used) for key, lit in x.items()),
                      *((z, i in chosen and j in chosen) for (i, j), z in mod.z.items())])
        _check(mod.deadline)
        solver, code = self._run(m, tracker, seed, log_lines, time.perf_counter() - mod.started)
        if code == cp_model.INFEASIBLE:
            return "infeasible", None, None
        if code == cp_model.MODEL_INVALID:
            raise RuntimeError(f"cpsat: invalid model: {m.validate()}")
        bound = self._bound(solver, code, mod.scale)
        if code not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
            return "unknown", None, bound
        # read the arcs among the selected nodes only: (N + 1)^2 look-ups, not all M^2 arcs
        tour_nodes = [inst.home, *(b for b in mod.beams if solver.boolean_value(mod.y[b]))]
        succ = {i: j for i in tour_nodes for j in tour_nodes
                if (i, j) in x and solver.boolean_value(x[i, j])}
        seq = _sequence_from_successors(inst, succ)
        return ("optimal" if code == cp_model.OPTIMAL else "feasible"), seq, bound

    def _solve_lazy(self, inst: Instance, cap, warm, tracker, seed, log_lines):
        self._dtime_used = 0.0
        mod = _Model(inst, self.scale, cap, tracker.deadline, self._fix)
        self._model_scale = mod.scale
        m = mod.m
        home = inst.home
        end = inst.n_nodes  # dummy end node of open paths
        nodes = [home, *mod.beams]
        x: dict[tuple[int, int], cp_model.IntVar] = {}
        for ai, i in enumerate(nodes):
            _check(mod.deadline)
            for j in nodes[ai + 1:]:
                if not mod.arc_allowed(i, j):  # j is never home here: the edge i-j as such
                    continue
                a, b = min(i, j), max(i, j)
                twice = inst.return_home and inst.n_beams == 1 and home in (a, b)
                x[a, b] = (m.new_int_var(0, 2, f"x{a}_{b}") if twice
                           else m.new_bool_var(f"x{a}_{b}"))
                mod.add_cost(mod.coef(inst.dist[a, b]), x[a, b])
        if not inst.return_home:
            for b in mod.beams:
                if b not in mod.fix.ends_out:
                    x[b, end] = m.new_bool_var(f"x{b}_end")
            x[home, end] = m.new_constant(1)
        incident: dict[int, list] = {}
        for (a, b), var in x.items():
            incident.setdefault(a, []).append(var)
            incident.setdefault(b, []).append(var)
        for b in mod.beams:
            _check(mod.deadline)
            m.add(sum(incident.get(b, [])) == 2 * mod.y[b])
        m.add(sum(incident.get(home, [])) == 2)
        if not inst.return_home:
            m.add(sum(incident[end]) == 2)
        mod.minimize(self._lower)
        _check(mod.deadline)

        def hint_from(values: dict[tuple[int, int], int], chosen: set[int]) -> None:
            mod.hint([*((mod.y[b], b in chosen) for b in mod.beams),
                      *((var, values.get(key, 0)) for key, var in x.items() if key != (home, end)),
                      *((z, i in chosen and j in chosen) for (i, j), z in mod.z.items())])

        if warm is not None:
            path = [home, *warm, home if inst.return_home else end]
            vals: dict[tuple[int, int], int] = {}
            for a, b in zip(path[:-1], path[1:], strict=True):
                key = (min(a, b), max(a, b))
                vals[key] = vals.get(key, 0) + 1
            hint_from(vals, set(warm))
        build_s = time.perf_counter() - mod.started  # later rounds add a few cuts to this model
        rounds = 0
        bound = None
        while True:
            rounds += 1
            if tracker.out_of_time() or (tracker.stop.deterministic_time is not None and
                                         self._dtime_used >= tracker.stop.deterministic_time):
                return "unknown", None, bound, rounds
            try:
                solver, code = self._run(m, tracker, seed, log_lines, build_s)
            except OutOfTime:  # too little left for another round: keep what earlier ones proved
                tracker.stopped_by = "time"
                return "unknown", None, bound, rounds
            if code == cp_model.INFEASIBLE:
                return "infeasible", None, None, rounds
            if code == cp_model.MODEL_INVALID:
                raise RuntimeError(f"cpsat: invalid model: {m.validate()}")
            # every round solves a relaxation of the final model: each bound is valid, and a
            # round cut short by the time limit may prove less than an earlier one did
            b = self._bound(solver, code, mod.scale)
            if b is not None:
                bound = b if bound is None else max(bound, b)
            if code not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
                return "unknown", None, bound, rounds
            vals = {k: int(solver.value(v)) for k, v in x.items()}
            g = nx.MultiGraph()
            for (a, b), v in vals.items():
                for _ in range(v):
                    g.add_edge(a, b)
            subtours = [c for c in nx.connected_components(g) if home not in c]
            if not subtours:
                walk = self._walk(inst, g, end)
                status = "optimal" if code == cp_model.OPTIMAL else "feasible"
                return status, walk, bound, rounds
            for S in subtours:
                inside = [v for (a, b), v in x.items() if a in S and b in S]
                for k in S:
                    m.add(sum(inside) <= sum(mod.y[i] for i in S) - mod.y[k])
            hint_from(vals, {b for b in mod.beams if solver.boolean_value(mod.y[b])})

    @staticmethod
    def _walk(inst: Instance, g: nx.MultiGraph, end: int) -> list[int]:
        """The beam order of the single tour in g, starting from home."""
        home = inst.home
        seq: list[int] = []
        prev, cur = None, home
        while True:
            nbrs = [v for v in g.neighbors(cur) if v != prev or g.number_of_edges(cur, v) > 1]
            nxt = next((v for v in nbrs if v not in seq and v != home and v != end), None)
            if nxt is None:
                break
            seq.append(nxt)
            prev, cur = cur, nxt
        return seq
