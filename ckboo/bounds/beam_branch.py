"""Branch and bound over the selection, bounded by the warm-started Shor SDP: the proof of
optimality that the root bound alone does not reach.

Every ILS ordering is optimal for its beams (an external TSP solver agrees), so what a proof
has left to close is which beams. A node fixes some beams in and some out
(:func:`ckboo.bounds.scs_sdp.scs_sdp_node`: their y fixed in SCS's box and in the certifying
LP), so its certificate bounds every sequence that agrees with it. A child starts SCS from
its parent's iterate and cuts, which is what makes a node cost one SCS round, not a root solve
(patient2: a child 5-7 s, the root 27 s). Beams are fixed by reduced cost at every node, and
a node whose beams are all decided is a leaf: its routing is solved exactly (CP-SAT's circuit
over home and those beams), which may give a better incumbent; the leaf is closed at its SDP
certificate or CP-SAT's bound on the route, whichever is higher.

The tree's bound is the least of: the open nodes' bounds, the bounds that closed a node or
fixed a beam, and the incumbent. Each is a certificate on its part of the selection space and
the parts cover it (a node's two children split it; a fixing's region is the part it cuts
off), so the least is a bound on every sequence. The search stops when that bound is within
``PROOF_GAP`` of the incumbent (Gurobi's default relative MIP gap, the 0.01 % of the paper's
proof), when its work budget (``max_nodes`` SDP solves of ``node_iterations`` SCS iterations)
is spent, or at a deadline (a timing study).

Best first (least bound, ties by creation order), branching on the free beam whose y in SCS's
primal point is nearest 1/2: deterministic given the budget. The two children of a node are
solved in parallel with ``workers`` = 2 (each one process, one BLAS thread), with the same
values as one at a time.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ckboo.bounds.scs_sdp import SDP_ITERATIONS, SdpStart, scs_sdp_node
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate

NODE_ITERATIONS = 2_000  # SCS iterations per child node, started from its parent's iterate
PROOF_GAP = 1e-4  # relative: the bound within 0.01 % of the incumbent is a proof
MAX_NODES = 2_000  # SDP solves: the work budget of a proof (the paper's hour takes fewer here)
LEAF_SCALE = 10**6  # CP-SAT's integer leg costs: objective units x 1e6
LEAF_WORK = 100.0  # CP-SAT's deterministic time on one leaf's routing (25 beams take under 1)


@dataclass
class BranchNode:
    """A part of the selection space: the sequences using every beam of ``beams_in`` and none
    of ``beams_out``, and the certified bound on their objectives."""

    beams_in: frozenset[int]
    beams_out: frozenset[int]
    bound: float
    depth: int
    reduced: np.ndarray | None = None  # y's reduced costs in its certificate
    value: float = -math.inf  # its own certificate's value (bound also holds the parent's)
    start: SdpStart | None = None


@dataclass
class BranchResult:
    """What the search proved: ``bound`` <= every sequence's objective, ``incumbent`` the best
    sequence found (the given one unless a leaf beat it)."""

    bound: float
    incumbent: float
    sequence: tuple[int, ...]
    status: str  # "optimal" (within PROOF_GAP), "budget" (nodes spent), "deadline", "no bound"
    nodes: int  # SDP solves, the root included
    open_nodes: int
    leaves: int
    fixed_in: int  # beams fixed by reduced cost, over all nodes
    fixed_out: int
    max_depth: int
    seconds: float
    profile: list[tuple[float, int, float, float]] = field(default_factory=list)
    # the parts the search closed or left open, (beams in, beams out, bound, why): together they
    # cover every sequence, and the tree's bound is the least of theirs (capped at the incumbent)
    regions: list[tuple[tuple[int, ...], tuple[int, ...], float, str]] = field(default_factory=list)

    @property
    def gap(self) -> float:
        """(incumbent - bound) / |incumbent|."""
        return (self.incumbent - self.bound) / max(abs(self.incumbent), 1e-12)


def _solve(inst: Instance, iterations: int, beams_in: frozenset[int], beams_out: frozenset[int],
           start: SdpStart | None, deadline: float | None):
    bound, cert, _, ended = scs_sdp_node(inst, iterations, deadline=deadline, beams_in=beams_in,
                                         beams_out=beams_out, start=start)
    lay = cert.layout if cert is not None else None
    reduced = None if cert is None else cert.reduced[lay.oy:lay.oY].copy()
    return bound.value, reduced, ended


def leaf_route(inst: Instance, beams: Sequence[int]) -> tuple[tuple[int, ...] | None, float]:
    """The best order of exactly these beams (CP-SAT's circuit over home and them, one worker,
    fixed seed) and a lower bound on every order's objective: the found order's objective less
    its distance, plus CP-SAT's bound on the distance less the rounding of its integer legs.
    (None, +inf) when no order uses allowed edges only; (None, -inf) when the work ran out
    before an order was found."""
    from ortools.sat.python import cp_model

    nodes = [inst.home, *(int(b) for b in beams)]
    m = cp_model.CpModel()
    arcs, cost = [], []
    for a, i in enumerate(nodes):
        for b, j in enumerate(nodes):
            if a == b or not inst.allowed[i, j] and (inst.return_home or j != inst.home):
                continue
            lit = m.new_bool_var(f"x{a}_{b}")
            arcs.append((a, b, lit))
            free = not inst.return_home and j == inst.home  # an open path's closing arc
            cost.append((0 if free else round(float(inst.dist[i, j]) * LEAF_SCALE), lit))
    m.add_circuit(arcs)
    m.minimize(sum(c * lit for c, lit in cost))
    solver = cp_model.CpSolver()
    solver.parameters.num_workers = 1
    solver.parameters.random_seed = 0
    solver.parameters.max_deterministic_time = LEAF_WORK
    code = solver.solve(m)
    if code == cp_model.INFEASIBLE:
        return None, math.inf
    if code not in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        return None, -math.inf
    succ = {a: b for a, b, lit in arcs if solver.boolean_value(lit)}
    seq, at = [], succ[0]
    while at != 0:
        seq.append(nodes[at])
        at = succ[at]
    br = evaluate(inst, seq)
    slack = len(nodes) * 0.5 / LEAF_SCALE  # each leg's rounding, at most half a unit
    return tuple(seq), br.total - br.distance + solver.best_objective_bound / LEAF_SCALE - slack


def branch_and_bound(inst: Instance, incumbent: Sequence[int], *, root_iterations: int = SDP_ITERATIONS,
                     node_iterations: int = NODE_ITERATIONS, max_nodes: int = MAX_NODES,
                     gap: float = PROOF_GAP, deadline: float | None = None, workers: int = 1,
                     progress: bool = False) -> BranchResult:
    """Prove ``incumbent`` (a sequence) optimal within ``gap``, or return the bound reached when
    ``max_nodes`` SDP solves are spent (or at ``deadline``, perf_counter). Dense layouts only:
    above ``pair_lp.MAX_BEAMS`` beams, or where the root has no certificate, the answer is the
    root's (status ``no bound``)."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    best_seq = tuple(int(b) for b in incumbent)
    best = evaluate(inst, best_seq).total
    N = inst.n_beams
    beams = np.asarray(inst.beam_nodes)
    index = {int(b): k for k, b in enumerate(beams)}
    regions: list[tuple[tuple[int, ...], tuple[int, ...], float, str]] = []
    order = itertools.count()
    counts = {"nodes": 0, "leaves": 0, "in": 0, "out": 0, "depth": 0}
    profile: list[tuple[float, int, float, float]] = []
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None

    def target() -> float:
        return best - gap * abs(best)

    def close(beams_in: frozenset[int], beams_out: frozenset[int], bound: float, why: str) -> None:
        nonlocal closed
        closed = min(closed, bound)
        regions.append((tuple(sorted(beams_in)), tuple(sorted(beams_out)), bound, why))

    closed = math.inf  # the least bound of the closed regions

    def tree_bound(heap: list) -> float:
        return min(best, closed, heap[0][0] if heap else math.inf)

    def make(parent: BranchNode | None, beams_in: frozenset[int], beams_out: frozenset[int],
             result: tuple) -> BranchNode:
        value, reduced, start = result
        inherited = -math.inf if parent is None else parent.bound
        depth = 0 if parent is None else parent.depth + 1
        counts["depth"] = max(counts["depth"], depth)
        return BranchNode(beams_in, beams_out, max(inherited, value), depth, reduced, value, start)

    def solve_all(tasks: list[tuple]) -> list[tuple]:
        counts["nodes"] += len(tasks)
        args = [(inst, it, b_in, b_out, st, deadline) for it, b_in, b_out, st in tasks]
        if pool is None or len(tasks) == 1:
            return [_solve(*a) for a in args]
        return list(pool.map(_solve, *zip(*args, strict=True)))

    def fix(node: BranchNode) -> BranchNode:
        """Reduced-cost fixing on the node's own certificate: a free beam whose forcing would
        lift it to the target is decided, and its region closed at that lifted value."""
        if node.reduced is None or not math.isfinite(node.value):
            return node
        free = np.array([b for b in beams.tolist() if b not in node.beams_in and b not in node.beams_out],
                        dtype=np.int64)
        if free.size == 0:
            return node
        r = node.reduced[[index[b] for b in free.tolist()]]
        lift = node.value + np.abs(r)
        decided = lift >= target()
        if not decided.any():
            return node
        out = frozenset(free[decided & (r > 0)].tolist())
        into = frozenset(free[decided & (r < 0)].tolist())
        for b, v in zip(free[decided].tolist(), lift[decided].tolist(), strict=True):  # the part cut off
            if b in out:
                close(node.beams_in | {b}, node.beams_out, v, "fixed out")
            else:
                close(node.beams_in, node.beams_out | {b}, v, "fixed in")
        counts["out"] += len(out)
        counts["in"] += len(into)
        return BranchNode(node.beams_in | into, node.beams_out | out, node.bound, node.depth,
                          node.reduced, node.value, node.start)

    def branching_beam(node: BranchNode) -> int:
        free = [b for b in beams.tolist() if b not in node.beams_in and b not in node.beams_out]
        if node.start is None:
            return free[0]
        y = node.start.beams_y
        return min(free, key=lambda b: (abs(y[index[b]] - 0.5), index[b]))

    heap: list = []
    stopped = "budget"
    try:
        root = make(None, frozenset(), frozenset(),
                    solve_all([(root_iterations, frozenset(), frozenset(), None)])[0])
        heapq.heappush(heap, (root.bound, next(order), root))
        if root.reduced is None:  # no SDP here: nothing to branch with
            stopped = "no bound"
        bar = tqdm(total=max_nodes, desc=f"{inst.name}: branch and bound", unit="node",
                   disable=not progress, leave=False)
        bar.update(1)
        while heap and stopped != "no bound":
            if best - tree_bound(heap) <= gap * abs(best):
                break
            if counts["nodes"] >= max_nodes:
                break
            if deadline is not None and time.perf_counter() >= deadline:
                stopped = "deadline"
                break
            _, _, node = heapq.heappop(heap)
            if node.bound >= target():  # the incumbent improved since it was queued
                close(node.beams_in, node.beams_out, node.bound, "pruned")
                continue
            node = fix(node)
            n_in, n_free = len(node.beams_in), beams.size - len(node.beams_in) - len(node.beams_out)
            if n_in > N or n_in + n_free < N:  # no sequence agrees with the fixings
                close(node.beams_in, node.beams_out, math.inf, "empty")
                continue
            if n_in == N or n_in + n_free == N:  # every beam decided: route them exactly
                chosen = node.beams_in if n_in == N else frozenset(beams.tolist()) - node.beams_out
                counts["leaves"] += 1
                seq, low = leaf_route(inst, sorted(chosen))
                if seq is not None and evaluate(inst, seq).total < best:
                    best, best_seq = evaluate(inst, seq).total, seq
                # its SDP certificate or CP-SAT's bound on the route, whichever is higher
                close(node.beams_in, node.beams_out, max(node.bound, low), "leaf")
                continue
            k = branching_beam(node)
            sides = [(node.beams_in, node.beams_out | {k}), (node.beams_in | {k}, node.beams_out)]
            results = solve_all([(node_iterations, b_in, b_out, node.start) for b_in, b_out in sides])
            bar.update(len(results))
            for (b_in, b_out), res in zip(sides, results, strict=True):
                child = make(node, b_in, b_out, res)
                if child.bound >= target():
                    close(b_in, b_out, child.bound, "pruned")
                else:
                    heapq.heappush(heap, (child.bound, next(order), child))
            profile.append((round(time.perf_counter() - t0, 3), counts["nodes"], tree_bound(heap), best))
            bar.set_postfix(gap=f"{(best - tree_bound(heap)) / abs(best):.4%}", open=len(heap))
        bar.close()
        end = (counts["nodes"], tree_bound(heap), best)
        if not profile or tuple(profile[-1][1:]) != end:
            profile.append((round(time.perf_counter() - t0, 3), *end))
    finally:
        if pool is not None:
            pool.shutdown()
    status = "optimal" if best - tree_bound(heap) <= gap * abs(best) else stopped
    for bound, _, node in sorted(heap, key=lambda e: e[:2]):
        regions.append((tuple(sorted(node.beams_in)), tuple(sorted(node.beams_out)), bound, "open"))
    return BranchResult(bound=tree_bound(heap), incumbent=best, sequence=best_seq, status=status,
                        nodes=counts["nodes"], open_nodes=len(heap), leaves=counts["leaves"],
                        fixed_in=counts["in"], fixed_out=counts["out"], max_depth=counts["depth"],
                        seconds=round(time.perf_counter() - t0, 3), profile=profile, regions=regions)
