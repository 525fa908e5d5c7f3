"""Feasibility-aware sequence construction shared by the constructive solvers.

Without forbidden edges every partial sequence extends, so a constructive rule (greedy, random)
never needs to look back. With forbidden edges it can walk into a dead end; this depth-first
search then backtracks to the last choice that had an untried candidate, trying candidates in
the order the rule ranks them. Exhausting the search proves that no feasible path exists.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.solution import Solution, make_solution

# rank(current node, partial sequence, candidate nodes) -> candidates in the order to try them
Ranker = Callable[[int, list[int], np.ndarray], np.ndarray]


class NoFeasiblePath(Exception):
    """The search was exhaustive: no sequence avoids the forbidden edges."""


class SearchLimitReached(Exception):
    """The node or time budget ran out before a feasible sequence was found."""


def build_sequence(instance: Instance, rank: Ranker, *, max_expansions: int = 200_000,
                   deadline: float | None = None) -> list[int]:
    """Depth-first construction; the first feasible sequence in ``rank`` order is returned."""
    reason = instance.infeasibility  # a cheap proof (ckboo/core/feasibility.py), else None
    if reason:
        raise NoFeasiblePath(reason)
    allowed, home, n_beams = instance.allowed, instance.home, instance.n_beams
    visited = np.zeros(instance.n_nodes, dtype=bool)
    visited[home] = True
    partial: list[int] = []

    def children() -> Iterator[int]:
        cur = partial[-1] if partial else home
        mask = allowed[cur] & ~visited
        if instance.return_home and len(partial) == n_beams - 1:
            mask &= allowed[home]
        cand = np.flatnonzero(mask)
        return iter(rank(cur, partial, cand).tolist()) if cand.size else iter(())

    stack = [children()]
    expansions = 0
    while stack:
        nxt = next(stack[-1], None)
        if nxt is None:
            stack.pop()
            if partial:
                visited[partial.pop()] = False
            continue
        expansions += 1
        if expansions > max_expansions or (
                deadline is not None and expansions % 256 == 0 and time.perf_counter() > deadline):
            raise SearchLimitReached(f"no feasible sequence found in {expansions - 1} expansions")
        partial.append(int(nxt))
        visited[nxt] = True
        if len(partial) == n_beams:
            return partial
        stack.append(children())
    raise NoFeasiblePath("exhaustive search found no sequence that avoids the forbidden edges")


def sequence_or_raise(solution: Solution) -> list[int]:
    """The sequence of a constructive solution, or the search exception its status stands for."""
    if solution.sequence is None:
        exc = NoFeasiblePath if solution.status == "infeasible" else SearchLimitReached
        raise exc(solution.extras.get("reason", solution.status))
    return list(solution.sequence)


def packaged(instance: Instance, solver: str, seed: int,
             build: Callable[[], tuple[list[int], dict[str, Any]]]) -> Solution:
    """Run ``build`` (a sequence and extras) and package the outcome as a Solution: feasible,
    or infeasible / unknown with the search's reason."""
    t0 = time.perf_counter()
    try:
        seq, extras = build()
    except NoFeasiblePath as exc:
        return make_solution(instance, solver, None, status="infeasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras={"reason": str(exc)})
    except SearchLimitReached as exc:
        return make_solution(instance, solver, None, status="unknown",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras={"reason": str(exc)})
    return make_solution(instance, solver, seq, status="feasible",
                         wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
