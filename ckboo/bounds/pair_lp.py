"""A linear-programming lower bound that couples the route to the selection: the ``pair-lp``
bound, certified by weak duality.

The solver-free bounds of :mod:`ckboo.bounds.solver_free` charge every chosen beam half its two cheapest legs
to *any* node, chosen or not, and convexify the spread with a uniform shift. On patient1 that
loses 0.5 of travel and 1.4 of spread against the best known plan (bound 9.11 against 10.70).
This LP sees which pairs are chosen together:

    y_i       beam i is chosen                       sum_i y_i = N
    Y_ij      beams i and j are both chosen (i < j)  sum_{j != i} Y_ij = (N - 1) y_i,
                                                      Y_ij <= y_i, Y_ij <= y_j, Y_ij >= y_i + y_j - 1
    X_ij      the route uses edge ij (allowed only)  X_ij <= Y_ij   (an edge needs both ends)
    h_i       the route uses home-i (allowed only)   h_i <= y_i,  sum_i h_i = 2 (closed) or 1 (open)
    degree    sum_j X_ij + h_i = 2 y_i (closed);  = 2 y_i - e_i with sum e = 1, e_i <= y_i (open)

    minimize  sum_i f_i y_i + sum_{i<j} s_ij Y_ij + sum_{i<j} d_ij X_ij + sum_i d_hi h_i

Every sequence gives a feasible 0/1 point of the same cost, so the LP optimum is a lower bound.
It is the first level of the Sherali-Adams (RLT) hierarchy on the cardinality constraint, with
the fractional 2-matching (degree) relaxation of the route restricted to chosen pairs.

The value reported is not the LP solver's objective but the Lagrangian dual value of the row
multipliers it returns, recomputed here (:func:`dual_value`): for min c'v over lo <= A v <= hi
and the 0..1 box every variable lives in, and any multipliers lam (clipped to the signs the rows
allow),

    c'v >= sum_k min(0, (c - A' lam)_k) + sum_r min(lam_r lo_r, lam_r hi_r)

by weak duality. So the bound is valid however accurately the LP was solved; a poor solve only
makes it weaker. It is rounded down to 1e-6.

Two tightenings:

- triangle cuts (``pair_lp_bound(inst, triangle_rounds=R)``): rounds of the most violated
  Y_ij + Y_ik - Y_jk <= y_i, re-solved from the last basis;
- the Shor semidefinite constraint [1 y'; y Y] PSD (:func:`sdp_bound`), certified the same way
  once its multipliers are moved into their dual cones.

The exact solver (``solvers/cpsat.py``) uses them inside its search: the best value as the
objective cut, and the certificate's reduced costs (:class:`Certificate`) to fix variables
against its warm start (:func:`fixings`). The tables' bound (:mod:`ckboo.bounds.reporting`) is the
plain LP or the Shor SDP solved by SCS (:mod:`ckboo.bounds.scs_sdp`), whichever is higher.

Size: a 100-node instance has 4,950 pairs, so about 10,000 variables and 20,000 inequalities;
HiGHS (dual simplex, one thread: deterministic) solves it in 2-5 s. The LP grows with the
square of the node count: beyond ``MAX_BEAMS`` beams the dense LP is not built, so that the
bound stays a function of the instance, not of the machine. Above it the sparse layout
(:func:`sparse_pair_layout`) keeps the pairs among each beam's neighbours and counts the far
ones per beam (:func:`_model`): at 80 neighbours M-300's LP has 13,400 pairs instead of
44,850 and solves in 0.5 s (the dense one 63 s), M-2000's (233,000 pairs) in 10 s.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ckboo.bounds.solver_free import Bound, floor_bound, single_beam_bound
from ckboo.core.instance import Instance

MAX_BEAMS = 160  # 12,720 pairs: ~26,000 variables; above it the LP is not built (seconds -> minutes)
MAX_SPARSE_BEAMS = 2500  # the sparse LP's limit (M-2000: 233,000 pairs at 80 neighbours, 10 s)
# neighbours per beam of the sparse layout the tables use above MAX_BEAMS: of 20, 40 and 80, the
# tightest on 300-node validation draws (scripts/tune_sparse_layout.py; 80 costs 14 % more than 40)
SPARSE_NEIGHBOURS = 80
# dual simplex iterations a reported bound may take: 100-node sets need about 5,000, 125 nodes
# with N = 62 about 19,000, but a degenerate 128-node LP ran for over 15 minutes unfinished
REPORTING_LP_ITERATIONS = 200_000


@dataclass(frozen=True)
class PairLayout:
    """Where each kind of variable sits in v = [y, Y, X, h, e, F, G], and which beams it joins
    (indices into ``beams``, the instance's beam node ids). The pairs are all pairs of beams,
    or, in a sparse layout (:func:`sparse_pair_layout`), a neighbourhood graph's: there the far
    pairs and far edges are counted per beam by F and G (:func:`_model`); dense layouts have no F, G."""

    beams: np.ndarray
    iu: np.ndarray  # pair p = (iu[p], ju[p]) of Y
    ju: np.ndarray
    xi: np.ndarray  # edge q = (xi[q], xj[q]) of X
    xj: np.ndarray
    pair_of_x: np.ndarray
    hb: np.ndarray  # beams with an allowed edge to home (h)
    closed: bool
    oy: int
    oY: int
    oX: int
    oh: int
    oe: int
    nv: int
    oF: int = -1  # sparse only: F_i, G_i at oF + i, oG + i
    oG: int = -1

    @property
    def sparse(self) -> bool:
        return self.oF >= 0


def pair_layout(inst: Instance) -> PairLayout:
    """The dense layout: every pair of beams."""
    n = len(inst.beam_nodes)
    iu, ju = np.triu_indices(n, 1)
    return _layout(inst, iu, ju, sparse=False)


def neighbour_pairs(inst: Instance, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """(iu, ju), iu < ju: each beam joined to its ``neighbours`` highest-spread partners and its
    ``neighbours`` nearest by travel, the union made symmetric; in (iu, ju) order."""
    B = inst.beam_nodes
    n = len(B)
    k = min(int(neighbours), n - 1)
    near = np.zeros((n, n), dtype=bool)
    rows = np.arange(n)[:, None]
    for score in (-inst.spread[np.ix_(B, B)], inst.dist[np.ix_(B, B)]):
        score = np.array(score, dtype=float)
        score[np.diag_indices(n)] = np.inf
        near[rows, np.argsort(score, axis=1, kind="stable")[:, :k]] = True
    near |= near.T
    iu, ju = np.nonzero(np.triu(near, 1))
    return iu, ju


def sparse_pair_layout(inst: Instance, neighbours: int) -> PairLayout:
    """The layout over :func:`neighbour_pairs`, with the far pairs' and far edges' counts F, G."""
    return _layout(inst, *neighbour_pairs(inst, neighbours), sparse=True)


def layout_for(inst: Instance, neighbours: int | None) -> PairLayout:
    """The dense layout (``neighbours`` None) or the sparse one on that many neighbours."""
    return pair_layout(inst) if neighbours is None else sparse_pair_layout(inst, neighbours)


def _layout(inst: Instance, iu: np.ndarray, ju: np.ndarray, sparse: bool) -> PairLayout:
    B = inst.beam_nodes
    n = len(B)
    npair = iu.size
    # X is undirected: an edge may be used in either allowed direction, at the cheaper one's cost
    ok = inst.allowed | inst.allowed.T
    allowed = ok[np.ix_(B, B)][iu, ju]
    xi, xj = iu[allowed], ju[allowed]
    nx = xi.size
    hb = np.flatnonzero(ok[inst.home, B])
    nh = hb.size
    closed = bool(inst.return_home)
    ne = 0 if closed else n
    oy, oY, oX, oh, oe = 0, n, n + npair, n + npair + nx, n + npair + nx + nh
    end = oe + ne
    if not sparse:
        return PairLayout(np.asarray(B), iu, ju, xi, xj, np.flatnonzero(allowed), hb, closed,
                          oy, oY, oX, oh, oe, end)
    return PairLayout(np.asarray(B), iu, ju, xi, xj, np.flatnonzero(allowed), hb, closed,
                      oy, oY, oX, oh, oe, end + 2 * n, end, end + n)


def _model(inst: Instance, lay: PairLayout | None = None
           ) -> tuple[np.ndarray, sp.csr_matrix, np.ndarray, sp.csr_matrix, np.ndarray]:
    """(c, A_ub, b_ub, A_eq, b_eq) over v = [y, Y, X, h, e (, F, G)] (see :class:`PairLayout`),
    every variable in [0, 1]; the dense layout by default.

    A sparse layout keeps Y and X on its pairs only and counts the rest per beam: F_i, the
    share of i's N - 1 partners that are far (not paired with i in the layout), and G_i, half
    the number of i's route edges to far beams. Charged at a_i = half of i's least far spread
    and b_i = half its shortest far leg, they bound the far terms from below, since every far
    pair ij costs s_ij >= a_i + a_j and every far edge d_ij >= b_i + b_j:

        sum_{far ij chosen} s_ij >= sum_i (N - 1) a_i F_i,   sum_{far edges} d_ij >= sum_i 2 b_i G_i.

    Rows: sum_{paired j} Y_ij + (N - 1) F_i = (N - 1) y_i; the degree row gains 2 G_i;
    F_i, G_i <= their most (:func:`far_caps`) times y_i and 2 G_i <= (N - 1) F_i (a far
    edge joins a far pair)."""
    lay = pair_layout(inst) if lay is None else lay
    B, home, N = inst.beam_nodes, inst.home, inst.n_beams
    n = len(B)
    iu, ju, xi, xj, hb = lay.iu, lay.ju, lay.xi, lay.xj, lay.hb
    npair, nx, nh = iu.size, xi.size, hb.size
    dist = undirected_legs(inst)
    closed = lay.closed
    oy, oY, oX, oh, oe, nv = lay.oy, lay.oY, lay.oX, lay.oh, lay.oe, lay.nv

    c = np.zeros(nv)
    c[oy:oY] = inst.beam_score[B]
    c[oY:oX] = inst.spread[np.ix_(B, B)][iu, ju]
    c[oX:oh] = dist[np.ix_(B, B)][xi, xj]
    c[oh:oe] = dist[home, B[hb]]
    if lay.sparse:
        a, b = far_costs(inst, lay)
        c[lay.oF:lay.oG] = (N - 1.0) * a
        c[lay.oG:lay.oG + n] = 2.0 * b

    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    r = 0

    def add(row: np.ndarray, col: np.ndarray, val: float | np.ndarray) -> None:
        rows.append(row)
        cols.append(col)
        vals.append(np.broadcast_to(np.asarray(val, dtype=float), row.shape))

    # inequalities (<= b_ub)
    p = np.arange(npair)
    add(r + p, oY + p, 1.0)
    add(r + p, oy + iu, -1.0)  # Y_ij - y_i <= 0
    r += npair
    add(r + p, oY + p, 1.0)
    add(r + p, oy + ju, -1.0)  # Y_ij - y_j <= 0
    r += npair
    add(r + p, oY + p, -1.0)
    add(r + p, oy + iu, 1.0)
    add(r + p, oy + ju, 1.0)  # y_i + y_j - Y_ij <= 1
    b_ub = [np.zeros(2 * npair), np.ones(npair)]
    r += npair
    q = np.arange(nx)
    pair_of_x = lay.pair_of_x
    add(r + q, oX + q, 1.0)
    add(r + q, oY + pair_of_x, -1.0)  # X_ij - Y_ij <= 0
    r += nx
    k = np.arange(nh)
    add(r + k, oh + k, 1.0)
    add(r + k, oy + hb, -1.0)  # h_i - y_i <= 0
    r += nh
    b_ub += [np.zeros(nx + nh)]
    if not closed:
        k = np.arange(n)
        add(r + k, oe + k, 1.0)
        add(r + k, oy + k, -1.0)  # e_i - y_i <= 0
        r += n
        b_ub += [np.zeros(n)]
    if lay.sparse:
        k = np.arange(n)
        for o, cap in zip((lay.oF, lay.oG), far_caps(inst, lay), strict=True):
            add(r + k, o + k, 1.0)
            add(r + k, oy + k, -cap)  # F_i - cap_i y_i <= 0, G_i - cap_i y_i <= 0
            r += n
        add(r + k, lay.oG + k, 2.0)
        add(r + k, lay.oF + k, -(N - 1.0))  # 2 G_i - (N - 1) F_i <= 0
        r += n
        b_ub += [np.zeros(3 * n)]
    A_ub = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(r, nv))
    b_ub_v = np.concatenate(b_ub)

    rows, cols, vals = [], [], []
    r = 0
    add(np.zeros(n, dtype=np.int64), oy + np.arange(n), 1.0)  # sum y = N
    r += 1
    add(r + iu, oY + p, 1.0)
    add(r + ju, oY + p, 1.0)
    add(r + np.arange(n), oy + np.arange(n), -(N - 1.0))  # sum_j Y_ij - (N - 1) y_i = 0
    if lay.sparse:
        add(r + np.arange(n), lay.oF + np.arange(n), N - 1.0)  # (+ (N - 1) F_i)
    r += n
    add(r + xi, oX + q, 1.0)
    add(r + xj, oX + q, 1.0)
    add(r + hb, oh + np.arange(nh), 1.0)
    add(r + np.arange(n), oy + np.arange(n), -2.0)  # degree: sum X + h - 2 y (+ e) = 0
    if not closed:
        add(r + np.arange(n), oe + np.arange(n), 1.0)
    if lay.sparse:
        add(r + np.arange(n), lay.oG + np.arange(n), 2.0)  # (+ 2 G_i)
    r += n
    add(np.full(nh, r), oh + np.arange(nh), 1.0)  # home's degree
    r += 1
    b_eq = [float(N), *np.zeros(2 * n), 2.0 if closed else 1.0]
    if not closed:
        add(np.full(n, r), oe + np.arange(n), 1.0)  # one beam ends the path
        r += 1
        b_eq.append(1.0)
    A_eq = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(r, nv))
    return c, A_ub, b_ub_v, A_eq, np.asarray(b_eq)


def undirected_legs(inst: Instance) -> np.ndarray:
    """Node-by-node cost of an undirected edge: its cheaper allowed direction (inf where neither
    is allowed), as the model's X and h charge it."""
    return np.minimum(np.where(inst.allowed, inst.dist, np.inf),
                      np.where(inst.allowed.T, inst.dist.T, np.inf))


def far_mask(lay: PairLayout) -> np.ndarray:
    """beams x beams: i and j differ and are not a pair of the layout (symmetric)."""
    n = lay.beams.size
    far = ~np.eye(n, dtype=bool)
    far[lay.iu, lay.ju] = far[lay.ju, lay.iu] = False
    return far


def far_caps(inst: Instance, lay: PairLayout) -> tuple[np.ndarray, np.ndarray]:
    """The most F_i and G_i can be on a 0/1 point of a sparse layout: i's far partners over
    N - 1, and half its allowed far legs, each at most 1."""
    B = inst.beam_nodes
    far = far_mask(lay)
    ok = (inst.allowed | inst.allowed.T)[np.ix_(B, B)]
    return (np.minimum(1.0, far.sum(axis=1) / max(1.0, inst.n_beams - 1.0)),
            np.minimum(1.0, (far & ok).sum(axis=1) / 2.0))


def far_costs(inst: Instance, lay: PairLayout, pair_shift: np.ndarray | None = None,
              base: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) of a sparse layout (:func:`_model`): a_i + a_j <= r_ij for every far pair, where
    r_ij = s_ij - pair_shift_ij (``pair_shift``: an n x n symmetric matrix taken off every
    pair's spread, as an SDP multiplier does; zero by default), split at ``base`` (any vector,
    say the multipliers of the far pairs' rows; zero by default) as
    a_i = base_i + min over i's far partners j of (r_ij - base_i - base_j) / 2; b_i half of
    i's shortest allowed far leg. Either is 0 where i has no far partner (F_i, G_i are then 0)."""
    B = inst.beam_nodes
    n = len(B)
    far = far_mask(lay)
    r = np.array(inst.spread[np.ix_(B, B)], dtype=float)
    if pair_shift is not None:
        r = r - pair_shift
    u = np.zeros(n) if base is None else np.asarray(base, dtype=float)
    a = u + 0.5 * np.where(far, r - u[:, None] - u[None, :], np.inf).min(axis=1)
    b = 0.5 * np.where(far, undirected_legs(inst)[np.ix_(B, B)], np.inf).min(axis=1)
    return np.where(np.isfinite(a), a, 0.0), np.where(np.isfinite(b), b, 0.0)


def dual_value(c: np.ndarray, A: sp.csr_matrix, lo: np.ndarray, hi: np.ndarray, lam: np.ndarray
               ) -> tuple[float, float]:
    """Weak duality for min c'v over lo <= A v <= hi, 0 <= v <= 1: for any row multipliers
    ``lam`` (clipped to the signs the rows allow: <= 0 where lo = -inf, >= 0 where hi = +inf),

        c'v = (c - A' lam)'v + lam'(A v) >= sum_k min(0, (c - A' lam)_k) + sum_r min(lam_r lo_r, lam_r hi_r).

    Returns (value, magnitude of the terms, for rounding)."""
    return _dual_parts(c, A, lo, hi, lam)[:2]


def _dual_parts(c: np.ndarray, A: sp.csr_matrix, lo: np.ndarray, hi: np.ndarray, lam: np.ndarray,
                box: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, float, np.ndarray]:
    """:func:`dual_value`'s (value, magnitude) and the reduced costs c - A' lam behind them.
    ``box``: the columns' (lower, upper) where some are fixed (a node of a branch and bound;
    0 <= v <= 1 otherwise)."""
    lam = np.where(np.isinf(lo), np.minimum(lam, 0.0), lam)
    lam = np.where(np.isinf(hi), np.maximum(lam, 0.0), lam)
    with np.errstate(invalid="ignore"):
        row = np.minimum(np.where(lam != 0, lam * lo, 0.0), np.where(lam != 0, lam * hi, 0.0))
    red = c - A.T @ lam
    if box is None:
        value = float(row.sum()) + float(np.minimum(red, 0.0).sum())
    else:
        value = float(row.sum()) + float(np.minimum(red * box[0], red * box[1]).sum())
    magnitude = float(np.abs(lam).sum() + np.abs(c).sum())
    return value, magnitude, red


def _rows(inst: Instance, lay: PairLayout | None = None
          ) -> tuple[np.ndarray, sp.csr_matrix, np.ndarray, np.ndarray]:
    """The model as (c, A, lo, hi): lo <= A v <= hi (the dense layout by default)."""
    c, A_ub, b_ub, A_eq, b_eq = _model(inst, lay)
    A = sp.vstack([A_ub, A_eq]).tocsr()
    return c, A, np.r_[np.full(b_ub.size, -np.inf), b_eq], np.r_[b_ub, b_eq]


def pair_program(inst: Instance) -> tuple[np.ndarray, sp.csr_matrix, np.ndarray, np.ndarray, PairLayout]:
    """The pair LP as (c, A, lo, hi, layout), lo <= A v <= hi, 0 <= v <= 1: with y, X, h and e
    integral and the subtours cut off it is the paper's program, linearized (the ``highs``
    solver's model)."""
    return (*_rows(inst), pair_layout(inst))


def sequence_point(inst: Instance, lay: PairLayout, sequence: list[int] | tuple[int, ...]) -> np.ndarray:
    """The 0/1 point v of a sequence (its beams, their pairs, its undirected edges, its end; in
    a sparse layout also its far counts F, G, which are fractions): feasible for every row of
    the model, of cost c'v <= its objective (each edge is charged at
    its cheaper allowed direction; equal where legs are symmetric). N >= 2: a closed path of one
    beam uses its home edge twice, which no 0/1 point holds (the model enumerates N = 1)."""
    if len(sequence) < 2:
        raise ValueError(f"sequence_point: a sequence of {len(sequence)} beam(s) has no point; N >= 2")
    pos = {int(b): k for k, b in enumerate(lay.beams)}
    n = lay.beams.size
    v = np.zeros(lay.nv)
    idx = np.array([pos[int(s)] for s in sequence], dtype=np.int64)
    v[lay.oy + idx] = 1.0
    chosen = np.zeros(n, dtype=bool)
    chosen[idx] = True
    v[lay.oY:lay.oX] = (chosen[lay.iu] & chosen[lay.ju]).astype(float)
    edge_of = {(int(i), int(j)): q for q, (i, j) in enumerate(zip(lay.xi, lay.xj, strict=True))}
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        q = edge_of.get((min(a, b), max(a, b)))
        if q is not None:
            v[lay.oX + q] = 1.0
        else:  # a far edge (sparse layouts): half a count at either end
            v[lay.oG + np.array([a, b])] += 0.5
    if lay.sparse:  # F_i: the share of i's partners that are far
        paired = np.bincount(lay.iu[v[lay.oY:lay.oX] > 0], minlength=n)
        paired += np.bincount(lay.ju[v[lay.oY:lay.oX] > 0], minlength=n)
        v[lay.oF + idx] = (len(idx) - 1 - paired[idx]) / (inst.n_beams - 1.0)
    home_of = {int(b): k for k, b in enumerate(lay.hb)}
    ends = [idx[0], idx[-1]] if lay.closed else [idx[0]]
    for b in ends:
        v[lay.oh + home_of[int(b)]] += 1.0
    if not lay.closed:
        v[lay.oe + idx[-1]] = 1.0
    return v


def new_highs():
    """``highspy.Highs()`` without its banner: highspy 1.16 prints two lines to the process's
    stdout (fd 1, below Python) in the constructor, before ``output_flag`` can be set (HiGHS
    issues 1702, 2749), once per process: in every worker of a sweep. fd 1 points at
    /dev/null for the constructor only."""
    import highspy  # tested: imports before or after OR-Tools alike (highspy 1.16, ortools 9.15)

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    return h


def highs_lp(c: np.ndarray, A: sp.csr_matrix, lo: np.ndarray, hi: np.ndarray):
    """min c'v over lo <= A v <= hi, 0 <= v <= 1, as a ``highspy.HighsLp`` (the pair LP here,
    the ``highs`` solver's MIP once it sets integrality)."""
    import highspy

    csc = A.tocsc()
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = A.shape[1], A.shape[0]
    lp.col_cost_ = c
    lp.col_lower_, lp.col_upper_ = np.zeros(A.shape[1]), np.ones(A.shape[1])
    inf = highspy.kHighsInf
    lp.row_lower_ = np.where(np.isinf(lo), -inf, lo)
    lp.row_upper_ = np.where(np.isinf(hi), inf, hi)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_, lp.a_matrix_.index_ = csc.indptr, csc.indices
    lp.a_matrix_.value_ = csc.data
    return lp


def _highs(c: np.ndarray, A: sp.csr_matrix, lo: np.ndarray, hi: np.ndarray):
    """A HiGHS instance holding the LP: one thread, fixed seed, dual simplex (deterministic, and
    warm-started from its basis when cut rows are added)."""
    h = new_highs()
    for k, v in (("output_flag", False), ("threads", 1), ("random_seed", 0), ("solver", "simplex"),
                 ("simplex_strategy", 1)):
        h.setOptionValue(k, v)
    h.passModel(highs_lp(c, A, lo, hi))
    return h


def _triangle_cuts(inst: Instance, v: np.ndarray, limit: int) -> sp.csr_matrix:
    """The ``limit`` most violated triangle inequalities Y_ij + Y_ik - Y_jk <= y_i (valid: on
    0/1 points, i and j chosen and i and k chosen mean j and k are chosen), as rows over v."""
    n = len(inst.beam_nodes)
    iu, ju = np.triu_indices(n, 1)
    pid = np.zeros((n, n), dtype=np.int64)
    pid[iu, ju] = pid[ju, iu] = np.arange(iu.size)
    y = v[:n]
    Y = np.zeros((n, n))
    Y[iu, ju] = v[n:n + iu.size]
    Y += Y.T
    viol = Y[:, iu] + Y[:, ju] - Y[iu, ju][None, :] - y[:, None]  # row i, pair (j, k)
    viol[iu, np.arange(iu.size)] = viol[ju, np.arange(iu.size)] = -1.0  # i must differ from j, k
    flat = np.argsort(-viol, axis=None, kind="stable")[:limit]
    i, p = np.unravel_index(flat, viol.shape)
    keep = viol[i, p] > 1e-6
    i, p = i[keep], p[keep]
    j, k = iu[p], ju[p]
    m = i.size
    r = np.arange(m)
    return sp.csr_matrix((np.r_[np.ones(2 * m), -np.ones(2 * m)],
                          (np.r_[r, r, r, r], np.r_[n + pid[i, j], n + pid[i, k], n + pid[j, k], i])),
                         shape=(m, v.size))


def _without_a_model(inst: Instance, method: str, max_beams: int | None = None) -> Bound | None:
    """The answer where no model is built: an infeasible instance, N = 1 (enumerated), or more
    than ``max_beams`` (default ``MAX_BEAMS``) beams (skipped, ``Bound(-inf)``); None where the
    model is to be solved."""
    if inst.infeasibility:
        return Bound(math.inf, "infeasible", {"reason": inst.infeasibility})
    if inst.n_beams == 1:
        return single_beam_bound(inst)
    n = len(inst.beam_nodes)
    limit = MAX_BEAMS if max_beams is None else max_beams
    if n > limit:
        return Bound(-math.inf, method, {"skipped": f"{n} beams > {limit}"})
    return None


@dataclass(frozen=True)
class Certificate:
    """The Lagrangian behind a certified bound: its rounded value and the reduced costs
    c - A' lam of every variable of v (see :class:`PairLayout`). For every sequence, with v its
    0/1 point, objective >= value + sum_k |reduced_k| [v_k differs from the box minimizer
    (0 where reduced_k > 0, 1 where < 0)]: the basis of :func:`fixings`."""

    value: float
    reduced: np.ndarray
    layout: PairLayout


FIXING_FIELDS = ("beams_out", "beams_in", "pairs_out", "pairs_in", "edges_out", "ends_out")


@dataclass(frozen=True)
class Fixings:
    """What every sequence of objective <= an incumbent's must satisfy (node ids; pairs and
    edges as (smaller, larger)). ``edges_out`` holds beam-beam and home-beam edges, either
    direction; ``ends_out`` the beams that cannot end an open path."""

    beams_out: frozenset[int] = frozenset()
    beams_in: frozenset[int] = frozenset()
    pairs_out: frozenset[tuple[int, int]] = frozenset()
    pairs_in: frozenset[tuple[int, int]] = frozenset()
    edges_out: frozenset[tuple[int, int]] = frozenset()
    ends_out: frozenset[int] = frozenset()

    def union(self, other: Fixings) -> Fixings:
        """Both sets of fixings at once (each is valid on its own, so together too)."""
        return Fixings(*(getattr(self, k) | getattr(other, k) for k in FIXING_FIELDS))

    def counts(self) -> dict[str, int]:
        return {k: len(getattr(self, k)) for k in FIXING_FIELDS}

    def admits(self, home: int, sequence: list[int], closed: bool) -> bool:
        """Whether a sequence satisfies every fixing (an incumbent always should)."""
        chosen = set(sequence)
        if chosen & self.beams_out or not self.beams_in <= chosen:
            return False
        if any(i in chosen and j in chosen for i, j in self.pairs_out):
            return False
        if any(not (i in chosen and j in chosen) for i, j in self.pairs_in):
            return False
        path = [home, *sequence, *([home] if closed else [])]
        edges = {(min(a, b), max(a, b)) for a, b in zip(path[:-1], path[1:], strict=True)}
        if edges & self.edges_out:
            return False
        return closed or not sequence or sequence[-1] not in self.ends_out


FIXING_TOLERANCE = 1e-6  # objective units: far above the float error of value and reduced costs


def fixings(inst: Instance, cert: Certificate, incumbent: float) -> Fixings:
    """Reduced-cost fixing: a variable whose reduced cost exceeds incumbent - value (plus a
    tolerance) cannot leave its box minimizer in any sequence of objective <= incumbent. So an
    exact search for a better sequence, or a proof that none exists, may drop (or force) it:
    the incumbent itself always satisfies the fixings."""
    lay, red = cert.layout, cert.reduced
    slack = incumbent - cert.value + FIXING_TOLERANCE
    if not (math.isfinite(slack) and slack > 0):
        return Fixings()
    B, home = lay.beams, inst.home
    n = B.size

    def node_pairs(i: np.ndarray, j: np.ndarray) -> frozenset[tuple[int, int]]:
        a, b = B[i], B[j]
        return frozenset(zip(np.minimum(a, b).tolist(), np.maximum(a, b).tolist(), strict=True))

    ry = red[lay.oy:lay.oY]
    rY = red[lay.oY:lay.oX]
    rX = red[lay.oX:lay.oh]
    rh = red[lay.oh:lay.oe]
    edges = set(node_pairs(lay.xi[rX > slack], lay.xj[rX > slack]))
    edges |= {(min(home, int(b)), max(home, int(b))) for b in B[lay.hb[rh > slack]]}
    ends: frozenset[int] = frozenset()
    if not lay.closed:
        ends = frozenset(B[red[lay.oe:lay.oe + n] > slack].tolist())
    return Fixings(beams_out=frozenset(B[ry > slack].tolist()),
                   beams_in=frozenset(B[-ry > slack].tolist()),
                   pairs_out=node_pairs(lay.iu[rY > slack], lay.ju[rY > slack]),
                   pairs_in=node_pairs(lay.iu[-rY > slack], lay.ju[-rY > slack]),
                   edges_out=frozenset(edges), ends_out=ends)


def pair_lp_bound(inst: Instance, triangle_rounds: int = 0, cuts_per_round: int = 1500,
                  deadline: float | None = None, iteration_limit: int | None = None,
                  neighbours: int | None = None) -> Bound:
    """The pair LP's certified bound (see the module docstring), after ``triangle_rounds`` rounds
    of adding the ``cuts_per_round`` most violated triangle inequalities (a work budget; the
    default 0 is the plain LP). At ``deadline`` (perf_counter) the loop stops with the best
    certified value so far. ``iteration_limit`` caps each solve's dual simplex iterations (a
    work budget): a solve stopped there still gives a certified, weaker bound, because the
    certificate holds for any multipliers. ``Bound(-inf)`` above ``MAX_BEAMS`` beams.
    ``neighbours``: the LP over :func:`sparse_pair_layout` instead (``pair-lp-sparse``, up to
    ``MAX_SPARSE_BEAMS`` beams; no triangle rounds)."""
    return pair_lp_certificate(inst, triangle_rounds, cuts_per_round, deadline, iteration_limit,
                               neighbours)[0]


def pair_lp_certificate(inst: Instance, triangle_rounds: int = 0, cuts_per_round: int = 1500,
                        deadline: float | None = None, iteration_limit: int | None = None,
                        neighbours: int | None = None) -> tuple[Bound, Certificate | None]:
    """:func:`pair_lp_bound` and the certificate of its best value (None where no model is
    built or no solve finished). With a ``deadline``, HiGHS is also told the time left."""
    if neighbours is not None and triangle_rounds:
        raise ValueError("pair_lp_certificate: triangle rounds need the dense layout (neighbours=None)")
    method = "pair-lp" if neighbours is None else "pair-lp-sparse"
    early = _without_a_model(inst, method, None if neighbours is None else MAX_SPARSE_BEAMS)
    if early is not None:
        return early, None
    import highspy

    lay = layout_for(inst, neighbours)
    c, A, lo, hi = _rows(inst, lay)
    base_rows = A.shape[0]
    h = _highs(c, A, lo, hi)
    if iteration_limit is not None:
        h.setOptionValue("simplex_iteration_limit", int(iteration_limit))
    best, magnitude, lp_obj, rounds, profile = -math.inf, 0.0, math.nan, 0, []
    stopped = False
    reduced = None
    t0 = time.perf_counter()
    while True:
        if deadline is not None:
            h.setOptionValue("time_limit", max(0.01, deadline - time.perf_counter()))
        h.run()
        if h.getModelStatus() == highspy.HighsModelStatus.kInfeasible:
            return Bound(math.inf, "infeasible", {"reason": "pair LP infeasible"}), None
        sol = h.getSolution()
        if not sol.dual_valid:
            break
        lp_obj = float(h.getInfo().objective_function_value)
        value, mag, red = _dual_parts(c, A, lo, hi, np.asarray(sol.row_dual))
        if value > best:
            best, magnitude, reduced = value, mag, red
        profile.append((round(time.perf_counter() - t0, 3), round(best, 6)))
        stopped = h.getModelStatus() == highspy.HighsModelStatus.kIterationLimit
        if (stopped or rounds >= triangle_rounds
                or (deadline is not None and time.perf_counter() >= deadline)):
            break
        cuts = _triangle_cuts(inst, np.asarray(sol.col_value), cuts_per_round)
        if cuts.shape[0] == 0:
            break
        rounds += 1
        csr = cuts.tocsr()
        h.addRows(csr.shape[0], np.full(csr.shape[0], -highspy.kHighsInf), np.zeros(csr.shape[0]),
                  csr.nnz, csr.indptr[:-1], csr.indices, csr.data)
        A = sp.vstack([A, csr]).tocsr()
        lo, hi = np.r_[lo, np.full(csr.shape[0], -np.inf)], np.r_[hi, np.zeros(csr.shape[0])]
    if not math.isfinite(best):
        return Bound(-math.inf, method, {"status": str(h.getModelStatus())}), None
    detail = {"lp_objective": lp_obj, "triangle_rounds": rounds, "cuts": int(A.shape[0] - base_rows)}
    if neighbours is not None:
        detail |= {"neighbours": int(neighbours), "pairs": int(lay.iu.size)}
    if stopped:  # the last solve ended at the iteration limit, not at the LP's optimum
        detail["iteration_limit"] = int(iteration_limit)
    if triangle_rounds:  # (seconds since the start, best bound) after each solve: timing only
        detail["profile"] = profile
    value = floor_bound(best, magnitude)
    bound = Bound(value, method if not rounds else "pair-lp+triangles", detail)
    return bound, Certificate(value, reduced, lay)


def _svec_index(d: int) -> np.ndarray:
    """Position of entry (i, j), i <= j, of a d x d matrix in Clarabel's PSD-triangle vector
    (upper triangle, column by column)."""
    idx = np.zeros((d, d), dtype=np.int64)
    k = 0
    for j in range(d):
        for i in range(j + 1):
            idx[i, j] = idx[j, i] = k
            k += 1
    return idx


def shor_rows(n: int, nv: int, idx: np.ndarray,
              pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
              ) -> tuple[sp.csr_matrix, np.ndarray]:
    """(G, b) with b - G v the PSD-cone vector of P(v) = [1 y'; y Y] over the pair LP's v (y
    first): the constant at (0, 0), y on the border and the diagonal, Y_ij off it, off-diagonals
    times sqrt 2. ``idx``: each entry's position in the solver's vector (its own triangle and
    order; symmetric). ``pairs``: (i, j, column of Y_ij) for every off-diagonal entry; by default
    the dense layout's, every pair in (iu, ju) order right after y."""
    if pairs is None:
        iu, ju = np.triu_indices(n, 1)
        pairs = (iu, ju, n + np.arange(iu.size))
    iu, ju, col = pairs
    r2 = math.sqrt(2.0)
    k = np.arange(n)
    rows = np.r_[idx[0, k + 1], idx[k + 1, k + 1], idx[iu + 1, ju + 1]]
    cols = np.r_[k, k, col]
    vals = np.r_[np.full(n, -r2), np.full(n, -1.0), np.full(iu.size, -r2)]
    size = (n + 1) * (n + 2) // 2
    b = np.zeros(size)
    b[idx[0, 0]] = 1.0
    return sp.csr_matrix((vals, (rows, cols)), shape=(size, nv)), b


def _project_psd_svec(z: np.ndarray, d: int, idx: np.ndarray) -> np.ndarray:
    """Clip the negative eigenvalues of the matrix behind a PSD-triangle vector (off-diagonal
    entries carry sqrt 2), so that the multiplier lies in the PSD cone exactly."""
    iu, ju = np.triu_indices(d)
    scale = np.where(iu == ju, 1.0, 1.0 / math.sqrt(2.0))
    Z = np.zeros((d, d))
    Z[iu, ju] = z[idx[iu, ju]] * scale
    Z = Z + np.triu(Z, 1).T
    w, V = np.linalg.eigh(Z)
    Zp = (V * np.maximum(w, 0.0)) @ V.T
    out = np.empty_like(z)
    out[idx[iu, ju]] = Zp[iu, ju] / scale
    return out


def sdp_bound(inst: Instance, max_iter: int = 200) -> Bound:
    """The pair LP plus the Shor semidefinite constraint [1 y'; y Y] PSD (diag Y = y), solved by
    Clarabel and certified like the LP: the conic multipliers are moved into their dual cones
    (nonnegative parts clipped, the PSD part's negative eigenvalues clipped) and the Lagrangian
    is minimized over the 0..1 box, so the value is a bound whatever the solver's accuracy.
    Minutes on a 100-node instance (the PSD block of the KKT system is dense): the exact
    solver runs it only under long wall limits; the tables' bound is the plain LP."""
    return sdp_certificate(inst, max_iter)[0]


def sdp_certificate(inst: Instance, max_iter: int = 200, time_limit_s: float | None = None
                    ) -> tuple[Bound, Certificate | None]:
    """:func:`sdp_bound` and its certificate; ``time_limit_s`` stops Clarabel early (its
    multipliers at that point still certify a, weaker, bound)."""
    import clarabel

    early = _without_a_model(inst, "pair-sdp")
    if early is not None:
        return early, None
    n = len(inst.beam_nodes)
    c, A, lo, hi = _rows(inst)
    nv = c.size
    eq = lo == hi
    d = n + 1
    idx = _svec_index(d)
    G_psd, b_psd = shor_rows(n, nv, idx)
    eye = sp.identity(nv, format="csr")
    G = sp.vstack([A[eq], A[~eq], eye, -eye, G_psd]).tocsc()
    b = np.r_[hi[eq], hi[~eq], np.ones(nv), np.zeros(nv), b_psd]
    n_zero, n_ineq = int(eq.sum()), int((~eq).sum())
    n_nonneg = n_ineq + 2 * nv
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = max_iter
    settings.max_threads = 1
    if time_limit_s is not None:
        settings.time_limit = max(0.01, float(time_limit_s))
    solver = clarabel.DefaultSolver(sp.csc_matrix((nv, nv)), c, G, b,
                                    [clarabel.ZeroConeT(n_zero), clarabel.NonnegativeConeT(n_nonneg),
                                     clarabel.PSDTriangleConeT(d)], settings)
    sol = solver.solve()
    z = np.asarray(sol.z, dtype=float)
    if not np.all(np.isfinite(z)):
        return Bound(-math.inf, "pair-sdp", {"status": str(sol.status)}), None
    z[n_zero:n_zero + n_ineq] = np.maximum(z[n_zero:n_zero + n_ineq], 0.0)
    # the box rows' multipliers are dropped: minimizing over the box below is their best choice
    # (never a lower value than any nonnegative ones), and it leaves the reduced costs whole
    z[n_zero + n_ineq:n_zero + n_nonneg] = 0.0
    z[n_zero + n_nonneg:] = _project_psd_svec(z[n_zero + n_nonneg:], d, idx)
    # q'v >= (q + G'z)'v - b'z for feasible v (z in the dual cone); minimized over the box
    red = c + G.T @ z
    value = -float(b @ z) + float(np.minimum(red, 0.0).sum())
    magnitude = float(np.abs(z).sum() + np.abs(c).sum())
    bound = Bound(floor_bound(value, magnitude), "pair-sdp",
                  {"status": str(sol.status), "solver_objective": float(sol.obj_val),
                   "iterations": int(sol.iterations)})
    return bound, Certificate(bound.value, red, pair_layout(inst))
