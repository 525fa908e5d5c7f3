"""Greedy nearest-n heuristic (paper 4.2).

From home, the n nearest feasible unvisited beams are the candidates for the next step; each is
scored by what choosing it adds to the objective (leg distance + its dose term + its spread
against the beams chosen so far, + the return leg on the last step) and the cheapest is
appended. n = 10 by default: mean validation objective 12.24, against 20.12 for n = 3, 15.30
for n = 5 and 11.98 when every node is a candidate (``scripts/bench_baselines.py
--tune-heuristic``); 10 keeps the paper's nearest-n character within 2 % of the unrestricted
greedy. With forbidden edges
the remaining candidates follow, ranked by the same score, so a dead end backtracks.
"""

from __future__ import annotations

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.registry import Solver, checked_int, register
from ckboo.core.solution import Solution
from ckboo.core.stop import NO_LIMIT, Stop
from ckboo.core.validation import MAX_NODES
from solvers.construct import build_sequence, packaged

DEFAULT_N_NEAREST = 10


def step_costs(instance: Instance, cur: int, partial: list[int], cand: np.ndarray) -> np.ndarray:
    """Objective added by appending each candidate after ``partial`` (current node ``cur``)."""
    cost = instance.dist[cur, cand] + instance.beam_score[cand]
    if partial:
        cost = cost + instance.spread[np.ix_(cand, partial)].sum(axis=1)
    if instance.return_home and len(partial) == instance.n_beams - 1:
        cost = cost + instance.dist[cand, instance.home]
    return cost


@register
class NearestNHeuristic(Solver):
    """Deterministic by construction: the default stop has no limit (a wall limit, when given,
    bounds the backtracking search of instances with forbidden edges)."""

    name = "heuristic"
    role = "heuristic"
    paper_name = "Heuristic"
    color = "tab:orange"

    def __init__(self, n_nearest: int = DEFAULT_N_NEAREST) -> None:
        self.n_nearest = checked_int(self.name, "n_nearest", n_nearest, 1, MAX_NODES)

    def rank(self, instance: Instance, cur: int, partial: list[int], cand: np.ndarray
             ) -> np.ndarray:
        near = np.argsort(instance.dist[cur, cand], kind="stable")
        head, tail = cand[near[: self.n_nearest]], cand[near[self.n_nearest:]]
        order_head = head[np.argsort(step_costs(instance, cur, partial, head), kind="stable")]
        if tail.size == 0:
            return order_head
        order_tail = tail[np.argsort(step_costs(instance, cur, partial, tail), kind="stable")]
        return np.concatenate([order_head, order_tail])

    def solve(self, instance: Instance, stop: Stop = NO_LIMIT, seed: int = 0) -> Solution:
        deadline = stop.start().deadline

        def build() -> tuple[list[int], dict]:
            seq = build_sequence(instance, lambda c, p, cand: self.rank(instance, c, p, cand),
                                 deadline=deadline)
            return seq, {"n_nearest": self.n_nearest}

        return packaged(instance, self.name, seed, build)
