"""The reduced instance: what is left of a problem after a partial sequence, as ``nco`` sees it.

After a prefix S = s_1..s_t (from home, ending at c = s_t, or at home when t = 0) the rest of the
problem is the same problem on the nodes not yet used: choose ``N - t`` more beams and an order,
starting at c and ending at home (closed paths) or anywhere (open ones), where each node's own
cost is its dose term *plus its spread penalties against S*, and pairs among the new beams pay
their spread as before. So

    objective(S + suffix) = prefix_cost(S) + reduced_cost(S, suffix)             (tested)

with the prefix's cost its legs, dose terms and spread within S. A policy that reads the reduced
instance at every step needs no memory of how it got there (Drakulic et al. 2023, BQ-NCO), and
every suffix of an expert's sequence is a training example of its own.

:class:`Reduced` keeps the state incrementally (the spread against S is a running sum), and
:func:`step_tokens` makes the network's inputs for one step: the current node, home, and the
``window`` remaining nodes nearest the current one (all of them on small instances), with
features and pairwise relations that are distances, angles and costs only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.scales import instance_scales

N_TOKEN = 8  # per token: is-current, is-home, own cost, leg from current, leg to home, cost rank,
#              leg allowed from current, leg to home allowed
N_GLOBAL = 7  # beams left / N, beams left / remaining, N / 50, return home, and three term scales
N_PAIR = 3  # per pair: leg cost, spread penalty, leg allowed


def squash(x: np.ndarray) -> np.ndarray:
    """sign(x) log(1 + |x|): costs over many decades in a bounded, monotone range."""
    return np.sign(x) * np.log1p(np.abs(x))


def cost_rank(cost: np.ndarray) -> np.ndarray:
    """Each entry's rank among ``cost`` (ties by position), centred in (0, 1): a feature that
    keeps the order of costs whatever their scale."""
    return (np.argsort(np.argsort(cost, kind="stable"), kind="stable") + 0.5) / max(cost.size, 1)


@dataclass
class Problem:
    """The instance's matrices in float64 and in the network's cost unit (sigma)."""

    inst: Instance
    sigma: float
    dist: np.ndarray  # (n, n) objective units, inf on forbidden legs
    spread: np.ndarray  # (n, n)
    score: np.ndarray  # (n,), 0 at home
    global_scales: np.ndarray  # three bounded features: dose, leg, spread scale against sigma

    @classmethod
    def of(cls, inst: Instance) -> Problem:
        sc = instance_scales(inst)
        # one beam node has no nearest neighbour (an infinite leg scale): finite terms only
        terms = np.nan_to_num(np.array([sc.dose, sc.leg, sc.spread]), nan=0.0, posinf=0.0)
        sigma = float(terms.sum()) if terms.sum() > 0 else 1.0
        dist = np.where(inst.allowed, inst.dist, np.inf)
        np.fill_diagonal(dist, 0.0)
        g = terms / sigma
        return cls(inst, sigma, dist, np.asarray(inst.spread), np.asarray(inst.beam_score), g)


class Reduced:
    """The reduced instance after a prefix; :meth:`add` extends the prefix by one beam."""

    def __init__(self, problem: Problem, prefix: Sequence[int] = ()):
        self.p = problem
        inst = problem.inst
        self.remaining = np.ones(inst.n_nodes, dtype=bool)
        self.remaining[inst.home] = False
        self.spread_to_prefix = np.zeros(inst.n_nodes)
        self.prefix: list[int] = []
        self.current = inst.home
        for v in prefix:
            self.add(int(v))

    @property
    def beams_left(self) -> int:
        return self.p.inst.n_beams - len(self.prefix)

    def copy(self) -> Reduced:
        """A snapshot that a later :meth:`add` of either leaves alone (the problem is shared)."""
        out = Reduced.__new__(Reduced)
        out.p, out.current, out.prefix = self.p, self.current, list(self.prefix)
        out.remaining, out.spread_to_prefix = self.remaining.copy(), self.spread_to_prefix.copy()
        return out

    def add(self, v: int) -> None:
        if not self.remaining[v]:
            raise ValueError(f"node {v} is home or already in the prefix")
        self.remaining[v] = False
        self.spread_to_prefix += self.p.spread[:, v]
        self.prefix.append(v)
        self.current = v

    def node_cost(self) -> np.ndarray:
        """Each node's own cost in the reduced instance: dose term + spread against the prefix."""
        return self.p.score + self.spread_to_prefix

    def _legs_and_within(self, path: Sequence[int], beams: Sequence[int]) -> float:
        """The legs along ``path`` and the spread among ``beams`` (each pair once)."""
        legs = float(sum(self.p.dist[a, b] for a, b in zip(path[:-1], path[1:], strict=True)))
        s = np.asarray(beams, dtype=np.int64)
        return legs + (float(np.triu(self.p.spread[np.ix_(s, s)], k=1).sum()) if s.size else 0.0)

    def prefix_cost(self) -> float:
        """Legs from home to the current node, dose terms and spread within the prefix."""
        path = [self.p.inst.home, *self.prefix]
        return self._legs_and_within(path, self.prefix) + float(self.p.score[self.prefix].sum())

    def reduced_cost(self, suffix: Sequence[int]) -> float:
        """The objective of ``suffix`` in the reduced instance (inf over a forbidden leg)."""
        inst = self.p.inst
        path = [self.current, *suffix] + ([inst.home] if inst.return_home else [])
        own = float(self.node_cost()[np.asarray(suffix, dtype=np.int64)].sum())
        return self._legs_and_within(path, suffix) + own

    def window(self, size: int, must: int | None = None) -> np.ndarray:
        """The remaining nodes nearest the current one (by leg cost; forbidden legs last), at
        most ``size``; ``must`` (the expert's next node, in training) is always among them."""
        cand = np.flatnonzero(self.remaining)
        if cand.size > size:
            d = self.p.inst.dist[self.current, cand] + np.where(
                np.isinf(self.p.dist[self.current, cand]), 1e6, 0.0)
            keep = np.argpartition(d, size - 1)[:size]
            chosen = cand[np.sort(keep)]
            if must is not None and must not in chosen:
                far = int(np.argmax(self.p.inst.dist[self.current, chosen]))
                chosen[far] = must
                chosen.sort()
            return chosen
        return cand


def step_tokens(red: Reduced, cand: np.ndarray, pairs: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(tokens (k + 2, N_TOKEN), global (N_GLOBAL,), pairs (k + 2, k + 2, N_PAIR)) for the
    candidates ``cand``; token 0 is the current node, token 1 home, then the candidates.
    ``pairs=False`` skips the pairwise relations (the light decoder reads the encoder's)."""
    p, inst = red.p, red.p.inst
    c, h = red.current, inst.home
    nodes = np.concatenate([[c, h], cand]).astype(np.int64)
    k = cand.size
    cost = red.node_cost()[cand] / p.sigma
    leg_c = p.dist[c, cand]
    leg_h = p.dist[cand, h]
    ok_c, ok_h = np.isfinite(leg_c), np.isfinite(leg_h) | (not inst.return_home)
    tok = np.zeros((k + 2, N_TOKEN))
    tok[0, 0] = 1.0
    tok[1, 1] = 1.0
    tok[2:, 2] = squash(cost)
    tok[2:, 3] = squash(np.where(ok_c, leg_c, 0.0) / p.sigma)
    tok[2:, 4] = squash(np.where(ok_h, leg_h, 0.0) / p.sigma) if inst.return_home else 0.0
    tok[2:, 5] = cost_rank(cost)
    tok[2:, 6] = ok_c
    tok[2:, 7] = ok_h
    n_left = red.beams_left
    g = np.concatenate([[n_left / inst.n_beams, min(1.0, n_left / max(1, int(red.remaining.sum()))),
                         inst.n_beams / 50.0, float(inst.return_home)], squash(p.global_scales)])
    rel = pair_features(p, nodes) if pairs else None
    return tok.astype(np.float32), g.astype(np.float32), rel


def pair_features(p: Problem, nodes: np.ndarray) -> np.ndarray:
    """(len, len, N_PAIR): leg cost and spread penalty in units of sigma (squashed), leg allowed."""
    d = p.dist[np.ix_(nodes, nodes)]
    ok = np.isfinite(d)
    return np.stack([squash(np.where(ok, d, 0.0) / p.sigma),
                     squash(p.spread[np.ix_(nodes, nodes)] / p.sigma), ok.astype(float)],
                    axis=-1).astype(np.float32)


N_STATIC = 5  # per node, for the light decoder's encoder: is-home, own cost, cost rank, leg home, allowed
N_STATIC_GLOBAL = 5  # N / 50, return home, three term scales


def static_tokens(p: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The whole instance before any step, for an encoder that runs once: (tokens (n, N_STATIC),
    global (N_STATIC_GLOBAL,), pairs (n, n, N_PAIR)), in node order."""
    inst = p.inst
    n, h = inst.n_nodes, inst.home
    cost = p.score / p.sigma
    leg_h = p.dist[:, h]
    ok_h = np.isfinite(leg_h)
    tok = np.zeros((n, N_STATIC))
    tok[h, 0] = 1.0
    tok[:, 1] = squash(cost)
    tok[:, 2] = cost_rank(cost)
    tok[:, 3] = squash(np.where(ok_h, leg_h, 0.0) / p.sigma) if inst.return_home else 0.0
    tok[:, 4] = ok_h | (not inst.return_home)
    g = np.concatenate([[inst.n_beams / 50.0, float(inst.return_home)], squash(p.global_scales)])
    return tok.astype(np.float32), g.astype(np.float32), pair_features(p, np.arange(n))


def legal(red: Reduced, cand: np.ndarray) -> np.ndarray:
    """Which candidates may come next: an allowed leg from the current node, and on the last beam
    of a closed path an allowed leg home."""
    ok = np.isfinite(red.p.dist[red.current, cand])
    if red.beams_left == 1 and red.p.inst.return_home:
        ok &= np.isfinite(red.p.dist[cand, red.p.inst.home])
    return ok
