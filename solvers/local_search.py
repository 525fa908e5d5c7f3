"""The local-search library every search in the suite shares: a tour whose objective is kept
up to date under three neighbourhoods, all evaluated with numpy at once.

- exchange: remove a selected beam and insert an unselected one (or the same one: a
  relocation) at its best position; spread sums are kept per node and updated in O(n);
- 2-opt on the order;
- or-opt: move a segment of 2 or 3 consecutive beams elsewhere, possibly reversed.

:func:`polish` is best-improvement descent plus random kicks from any sequence (``ils``,
``heuristic-ls``, ``dqn-search``, the trainer's expert); :func:`best_order` runs the order
moves alone, the set fixed (``dqn``'s reorder); :func:`cheapest_insertion` builds a start.

Forbidden edges are infinite entries of the distance matrix, so no move that uses one is ever
accepted. When the instance does not return home, a dummy end node at distance 0 from every
node closes the tour, so that the same cycle moves serve open paths.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.stop import Tracker

EPS = 1e-12


class TourState:
    """A current sequence with its objective maintained incrementally under the moves."""

    def __init__(self, instance: Instance, sequence: Sequence[int],
                 candidates: np.ndarray | None = None):
        """``candidates``: a boolean mask over the nodes; the exchange then brings in only
        unselected nodes of the mask (a candidate list, as LKH's: the O(N M) exchange scan
        shrinks to O(N C)). Kicks still draw from every unselected node."""
        inst = instance
        n = inst.n_nodes
        self.inst = inst
        D = np.full((n + 1, n + 1), np.inf)
        D[:n, :n] = np.where(inst.allowed, inst.dist, np.inf)
        np.fill_diagonal(D, 0.0)
        D[n, :] = D[:, n] = 0.0  # the dummy end node of open paths
        self.D = D
        self.end = inst.home if inst.return_home else n
        self.f = inst.beam_score
        self.S = inst.spread
        self.beams = inst.beam_nodes
        self.candidates = None if candidates is None else np.asarray(candidates, dtype=bool)
        if self.candidates is not None and self.candidates.shape != (n,):
            raise ValueError(f"candidates: a mask of {n} nodes, got shape {self.candidates.shape}")
        self.set_sequence(sequence)

    # ----- state --------------------------------------------------------------------------
    def set_sequence(self, sequence: Sequence[int]) -> None:
        self.seq = [int(v) for v in sequence]
        self.selected = np.zeros(self.inst.n_nodes, dtype=bool)
        self.selected[self.seq] = True
        self.ssum = self.S[:, self.seq].sum(axis=1) if self.seq else np.zeros(self.inst.n_nodes)
        self.cost = self.full_cost()

    def full_cost(self) -> float:
        t = self.tour()
        seq = np.asarray(self.seq, dtype=np.int64)
        spread = float(np.triu(self.S[np.ix_(seq, seq)], k=1).sum()) if seq.size else 0.0
        return float(self.D[t[:-1], t[1:]].sum()) + float(self.f[seq].sum()) + spread

    def tour(self) -> np.ndarray:
        return np.array([self.inst.home, *self.seq, self.end], dtype=np.int64)

    def unselected(self) -> np.ndarray:
        return self.beams[~self.selected[self.beams]]

    def _replace(self, p: int, x: int) -> None:
        """Sequence index p now holds x (a node that was unselected)."""
        s = self.seq[p]
        self.seq[p] = x
        self.selected[s], self.selected[x] = False, True
        self.ssum = self.ssum + self.S[:, x] - self.S[:, s]

    # ----- move 1: exchange / relocation --------------------------------------------------
    def best_exchange(self) -> tuple[float, tuple]:
        D, t = self.D, self.tour()
        N = len(self.seq)
        a, s, b = t[:-2], t[1:-1], t[2:]
        with np.errstate(invalid="ignore"):
            r = D[a, s] + D[s, b] - D[a, b]  # tour saving of removing position p (-inf: bridge)
        ea, eb = t[:-1], t[1:]
        base = D[ea, eb]
        best = (0.0, ("none",))
        X = self.unselected()
        if self.candidates is not None:
            X = X[self.candidates[X]]
        p_idx = np.arange(1, N + 1)
        if X.size:
            ins = D[np.ix_(X, ea)] + D[np.ix_(X, eb)] - base  # M x (N+1)
            k3 = np.argsort(ins, axis=1, kind="stable")[:, :3]
            v3 = np.take_along_axis(ins, k3, axis=1)
            bad = (k3[:, :, None] == p_idx - 1) | (k3[:, :, None] == p_idx)  # M x 3 x N
            v3m = np.where(bad, np.inf, v3[:, :, None])
            j = np.argmin(v3m, axis=1)  # M x N: which of the three smallest is allowed
            other = np.take_along_axis(v3m, j[:, None, :], axis=1)[:, 0, :]
            other_k = np.take_along_axis(np.broadcast_to(k3[:, :, None], v3m.shape),
                                         j[:, None, :], axis=1)[:, 0, :]
            bridge = D[np.ix_(X, a)] + D[np.ix_(X, b)] - (D[a, s] + D[s, b])[None, :]
            tour_other = -r[None, :] + other
            use_bridge = bridge <= tour_other
            tour_delta = np.where(use_bridge, bridge, tour_other)
            ds = (self.f[X][:, None] - self.f[s][None, :] + self.ssum[X][:, None]
                  - self.S[np.ix_(X, s)] - self.ssum[s][None, :])
            delta = tour_delta + ds
            m, p = np.unravel_index(int(np.argmin(delta)), delta.shape)
            if delta[m, p] < best[0] - EPS:
                k = -1 if use_bridge[m, p] else int(other_k[m, p])
                best = (float(delta[m, p]), ("exchange", int(p), int(X[m]), k))
        reloc = self._best_relocation(t, r, base)
        if reloc[0] < best[0] - EPS:
            best = reloc
        return best

    def best_relocation(self) -> tuple[float, tuple]:
        """The best move of one beam to another edge of the tour (or-opt of a segment of 1): an
        order move, so ``best_order`` uses it too."""
        D, t = self.D, self.tour()
        with np.errstate(invalid="ignore"):
            r = D[t[:-2], t[1:-1]] + D[t[1:-1], t[2:]] - D[t[:-2], t[2:]]
        reloc = self._best_relocation(t, r, D[t[:-1], t[1:]])
        return reloc if reloc[0] < -EPS else (0.0, ("none",))

    def _best_relocation(self, t: np.ndarray, r: np.ndarray, base: np.ndarray) -> tuple[float, tuple]:
        """Relocation of each selected beam to its best other edge; ``r`` is each position's
        tour saving when removed, ``base`` each edge's length."""
        D, s = self.D, t[1:-1]
        N = s.size
        with np.errstate(invalid="ignore"):  # inf - inf where edges are forbidden
            insS = D[np.ix_(s, t[:-1])] + D[np.ix_(s, t[1:])] - base  # N x (N+1)
        insS[np.isnan(insS)] = np.inf
        rows = np.arange(N)
        insS[rows, rows] = np.inf
        insS[rows, rows + 1] = np.inf
        kk = np.argmin(insS, axis=1)
        reloc = -r + insS[rows, kk]
        p = int(np.argmin(reloc))
        return float(reloc[p]), ("relocate", p, int(s[p]), int(kk[p]))

    def _apply_exchange(self, p: int, x: int, k: int) -> None:
        if k < 0:
            self._replace(p, x)
            return
        s = self.seq[p]
        if x != s:
            self._replace(p, x)
        self.seq.pop(p)
        self.seq.insert(k if k < p else k - 1, x)

    # ----- move 2: 2-opt ------------------------------------------------------------------
    def best_two_opt(self) -> tuple[float, tuple]:
        D, t = self.D, self.tour()
        m = t.size - 1  # edges 0..m-1
        i = np.arange(m)[:, None]
        j = np.arange(m)[None, :]
        with np.errstate(invalid="ignore"):
            delta = D[t[i], t[j]] + D[t[i + 1], t[j + 1]] - D[t[i], t[i + 1]] - D[t[j], t[j + 1]]
        delta = np.where(j > i + 1, delta, np.inf)
        delta = np.where(np.isnan(delta), np.inf, delta)
        a, b = np.unravel_index(int(np.argmin(delta)), delta.shape)
        if delta[a, b] < -EPS:
            return float(delta[a, b]), ("2opt", int(a), int(b))
        return 0.0, ("none",)

    # ----- move 3: or-opt of segments of 2 and 3 ------------------------------------------
    def best_or_opt(self) -> tuple[float, tuple]:
        """The best move of a segment of L = 2 or 3 beams (starting at tour position i) onto
        edge k, forwards or reversed. Every (i, k) of one L at once as a 2-D array, then the
        candidates scanned in the order (L, i, forwards before reversed) with the strict
        EPS-improvement rule, so the move chosen is the one a loop over them would choose."""
        D, t = self.D, self.tour()
        N = len(self.seq)
        ea, eb = t[:-1], t[1:]
        base = D[ea, eb]
        best = (0.0, ("none",))
        k = np.arange(N + 1)
        for L in (2, 3):
            i = np.arange(1, N - L + 2)
            if not i.size:
                continue
            first, last, a, b = t[i], t[i + L - 1], t[i - 1], t[i + L]
            with np.errstate(invalid="ignore"):  # inf - inf where edges are forbidden
                r = D[a, first] + D[last, b] - D[a, b]
                fwd = D[ea[None, :], first[:, None]] + D[last[:, None], eb[None, :]] - base[None, :]
                rev = D[ea[None, :], last[:, None]] + D[first[:, None], eb[None, :]] - base[None, :]
            # nan (inf - inf, forbidden) is never chosen; a segment cannot go onto an edge that
            # touches it (a mask, not np.nan_to_num: that is a quarter of an order descent)
            fwd[np.isnan(fwd)] = np.inf
            rev[np.isnan(rev)] = np.inf
            touching = (k[None, :] >= i[:, None] - 1) & (k[None, :] <= i[:, None] + L - 1)
            fwd[touching] = np.inf
            rev[touching] = np.inf
            kf, kr = fwd.argmin(axis=1), rev.argmin(axis=1)
            rows = np.arange(i.size)
            df, dr = fwd[rows, kf] - r, rev[rows, kr] - r
            for j in np.flatnonzero(np.isfinite(r) & ((df < -EPS) | (dr < -EPS))).tolist():
                for d, kk, reverse in ((df[j], kf[j], False), (dr[j], kr[j], True)):
                    if d < best[0] - EPS:
                        best = (float(d), ("oropt", int(i[j]), L, int(kk), reverse))
        return best

    def _apply(self, move: tuple, delta: float) -> None:
        kind = move[0]
        if kind in ("exchange", "relocate"):
            _, p, x, k = move
            self._apply_exchange(p, x, k)
        elif kind == "2opt":
            _, a, b = move
            self.seq[a:b] = self.seq[a:b][::-1]
        elif kind == "oropt":
            _, i, L, k, reverse = move
            seg = self.seq[i - 1:i - 1 + L]
            if reverse:
                seg = seg[::-1]
            rest = self.seq[:i - 1] + self.seq[i - 1 + L:]
            pos = k if k < i - 1 else k - L
            self.seq = rest[:pos] + seg + rest[pos:]
        self.cost += delta

    def descend(self, deadline: float | None = None, *, order_only: bool = False) -> int:
        """Best improvement until no move improves; returns the number of moves made.
        ``order_only`` keeps the set of beams and improves only their order (relocation of one
        beam, 2-opt, or-opt of 2 and 3)."""
        moves = 0
        while deadline is None or time.perf_counter() < deadline:
            cands = [self.best_two_opt(), self.best_or_opt()]
            # first: it wins ties, as it always has (the exchange move includes relocation)
            cands.insert(0, self.best_relocation() if order_only else self.best_exchange())
            delta, move = min(cands, key=lambda c: c[0])
            if move[0] == "none" or delta >= -EPS:
                break
            self._apply(move, delta)
            moves += 1
        return moves

    def kick(self, rng: np.random.Generator, n_swaps: int) -> None:
        """Replace a few random beams by random unselected ones, in place where feasible."""
        for _ in range(n_swaps):
            X = self.unselected()
            if X.size == 0:
                if len(self.seq) < 2:  # one beam and no other node: nothing can change
                    break
                p, q = rng.choice(len(self.seq), 2, replace=False)
                self.seq[p], self.seq[q] = self.seq[q], self.seq[p]
                if not math.isfinite(self.full_cost()):  # the swap crossed a forbidden edge
                    self.seq[p], self.seq[q] = self.seq[q], self.seq[p]
                continue
            for _try in range(10):
                p, x = int(rng.integers(len(self.seq))), int(rng.choice(X))
                t = self.tour()
                if np.isfinite(self.D[t[p], x] + self.D[x, t[p + 2]]):
                    self._replace(p, x)
                    break
        self.cost = self.full_cost()


def cheapest_insertion(instance: Instance) -> list[int] | None:
    """Greedy construction; None when it walks into a forbidden-edge dead end."""
    st = TourState(instance, [])
    D = st.D
    for _ in range(instance.n_beams):
        t = st.tour()
        ea, eb = t[:-1], t[1:]
        X = st.unselected()
        ins = D[np.ix_(X, ea)] + D[np.ix_(X, eb)] - D[ea, eb]
        k = np.argmin(ins, axis=1)
        cost = ins[np.arange(X.size), k] + st.f[X] + st.ssum[X]
        m = int(np.argmin(cost))
        if not np.isfinite(cost[m]):
            return None
        x = int(X[m])
        st.seq.insert(int(k[m]), x)
        st.selected[x] = True
        st.ssum = st.ssum + st.S[:, x]
    return st.seq


def best_order(instance: Instance, sequence: Sequence[int], deadline: float | None = None, *,
               multistart: bool = False) -> list[int]:
    """The beams of ``sequence`` in an order that no order move improves (relocation of one
    beam, 2-opt, or-opt of 2 and 3; the set is kept, so the dose and spread terms are too; only
    travel can fall). A feasible order stays feasible: a move over a forbidden edge costs
    infinity and is never taken. Deterministic. The descent stops early at ``deadline``
    (perf_counter seconds) with the best order so far.

    ``multistart`` descends from four more orders of the same beams (cheapest insertion in the
    order the first descent reached and in its reverse, farthest insertion, nearest neighbour
    from home; a feasible one only) and keeps the best, the first descent's on ties. Why: from
    the order a rollout appended its beams in, the descent often stops in a poor order of a
    good set (validation:
    the network's beams descended from its own order are 5.0 % above the best known; the best of
    the five descents 4.4 %; the best of 100 random restarts 0.9 points below the first)."""
    st = TourState(instance, sequence)
    st.descend(deadline, order_only=True)
    best, best_cost = list(st.seq), st.cost
    if not multistart or len(best) < 3:
        return best
    for start in _order_starts(st, best):
        if deadline is not None and time.perf_counter() >= deadline:
            break
        st.set_sequence(start)
        if not math.isfinite(st.cost):  # the construction had to use a forbidden edge
            continue
        st.descend(deadline, order_only=True)
        if st.cost < best_cost - EPS:
            best, best_cost = list(st.seq), st.cost
    return best


def _order_starts(st: TourState, beams: list[int]) -> list[list[int]]:
    """Classical constructions of a path through ``beams`` from home (to home, or open): the
    starts of :func:`best_order`'s multistart."""
    D, home = st.D, st.inst.home

    def inserted(order: Sequence[int]) -> list[int]:  # each beam where it lengthens the path least
        path: list[int] = []
        for x in order:
            t = np.array([home, *path, st.end])
            with np.errstate(invalid="ignore"):
                c = np.nan_to_num(D[t[:-1], x] + D[x, t[1:]] - D[t[:-1], t[1:]], nan=np.inf)
            path.insert(int(np.argmin(c)), int(x))
        return path

    def farthest_first() -> list[int]:  # the next beam: the farthest from home and those so far
        left = np.asarray(beams)
        near = np.nan_to_num(D[home, left], posinf=1e18)
        order = []
        while left.size:
            k = int(np.argmax(near))
            order.append(int(left[k]))
            left, near = np.delete(left, k), np.delete(near, k)
            near = np.minimum(near, np.nan_to_num(D[order[-1], left], posinf=1e18))
        return order

    def nearest_neighbour() -> list[int]:
        left, cur, out = list(beams), home, []
        while left:
            x = min(left, key=lambda y: D[cur, y])
            out.append(x)
            left.remove(x)
            cur = x
        return out

    return [inserted(beams), inserted(beams[::-1]), inserted(farthest_first()), nearest_neighbour()]


def polish(instance: Instance, sequence: Sequence[int], tracker: Tracker, *, seed: int = 0,
           kicks: bool = True, candidates: np.ndarray | None = None) -> tuple[list[int], dict]:
    """Local search (and, with ``kicks``, iterated local search) from ``sequence`` until
    ``tracker``'s stop says so: each kick is one iteration. ``candidates``: the exchange's
    candidate list (:class:`TourState`)."""
    rng = np.random.default_rng(seed)
    st = TourState(instance, sequence, candidates)
    start_cost = st.cost
    st.descend(tracker.deadline)
    best_seq, best_cost = list(st.seq), st.cost
    tracker.best = best_cost
    kicks = kicks and (len(st.seq) >= 2 or st.unselected().size > 0)  # else one solution only
    while kicks and not tracker.done():
        st.kick(rng, int(rng.integers(2, 5)))
        st.descend(tracker.deadline)
        if st.cost < best_cost - 1e-9:
            best_seq, best_cost = list(st.seq), st.cost
        else:
            st.set_sequence(best_seq)
        tracker(best_cost)
    if not kicks:
        tracker.out_of_time()
    stats = {"start_objective": start_cost, "kicks": tracker.iterations,
             "stopped_by": tracker.stopped_by or "descent", "time_s": tracker.elapsed()}
    return best_seq, stats
