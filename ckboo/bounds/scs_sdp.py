"""The Shor SDP bound at the default budget: solved roughly by a first-order method (SCS),
certified exactly by an LP.

The pair LP (:mod:`ckboo.bounds.pair_lp`) linearizes the spread term pair by pair; its Shor
strengthening, P(v) = [1 y'; y Y] positive semidefinite with diag Y = y, closes most of what it
leaves (patient1: LP 9.64, SDP 10.41, best known plan 10.60). The interior-point solve
(:func:`ckboo.bounds.pair_lp.sdp_certificate`, Clarabel) factorizes a dense 5,151-row block per
iteration: 150-390 s on a 100-node instance here. SCS's iterations cost a sparse solve with a
factorization made once and an eigendecomposition of a 101 x 101 matrix: 2-4 ms each.

The bound does not trust SCS. For any symmetric M that is positive semidefinite, every 0/1
point v of a sequence has <M, P(v)> >= 0 (P(v) is PSD, rank one), so

    objective(v) >= c'v - <M, P(v)> = c_M'v - M_00,
    c_M = c less (2 M_0i + M_ii) on y_i and 2 M_ij on Y_ij,

and the pair LP with cost c_M is a relaxation of the right-hand side: its Lagrangian dual value
(:func:`ckboo.bounds.pair_lp.dual_value`, for HiGHS's row multipliers) less M_00 is a certified
bound for the pair (M, multipliers), whatever either solver's accuracy. M is SCS's PSD dual with
its negative eigenvalues clipped; what float error leaves of a negative eigenvalue mu is charged
as |mu| trace P(v) = |mu| (1 + N). The LP re-solve also recovers what SCS's dual residual would
cost if the box alone absorbed it (patient1 after 2,000 iterations: 10.392 against 10.340).

A work budget: ``SDP_ITERATIONS`` SCS iterations in rounds of ``SDP_ROUND``, each round warm
started from the last and certified; the best certificate is the bound. One BLAS thread, always:
ten thousand first-order iterations carry a last-bit difference in a sum (two BLAS threads
instead of one) into the third decimal of the bound (patient1: 10.4881 against 10.4863). The
value is a certified bound either way; on another machine's BLAS kernels its last digits may
differ in the same way.

Measured at that budget (docs/bounds.md, "Every bound at its work budget"): patient1 10.486
against the best known 10.604 (without the subtour cuts 10.410, Clarabel's SDP optimum 10.411),
22-57 s per patient on one core of the 2-core machine (the other busy).

Above 160 beams the SDP lies over the pair LP's sparse layout
(:func:`ckboo.bounds.pair_lp.sparse_pair_layout`, ``neighbours``): the far pairs are PSD
entries W_ij >= 0 at their spread, tied to the layout by (N - 1) F_i = sum_far W_ij, and the
certificate charges them through F's cost (:func:`psd_cost`), split at those rows' multipliers.
(With the far entries free instead, at no cost, SCS's M has no far entries, and the bound
loses most of what the SDP adds to the sparse LP.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ckboo.bounds.pair_lp import (
    Certificate,
    PairLayout,
    _dual_parts,
    _highs,
    _rows,
    _without_a_model,
    far_costs,
    far_mask,
    layout_for,
    pair_layout,
    shor_rows,
)
from ckboo.bounds.solver_free import Bound, floor_bound
from ckboo.bounds.subtour import check_subtour_rows, subtour_cuts
from ckboo.core.instance import Instance
from ckboo.core.threads import blas_threads

SDP_ITERATIONS = 10_000  # SCS iterations: the default budget (patient1 46 s here, see above)
SDP_ROUND = 2_000  # SCS iterations between certifications (each a warm-started LP solve)
CERTIFY_LP_ITERATIONS = 100_000  # dual simplex iterations per certification (2,000-8,000 typical)
SUBTOUR_ROUNDS = 5  # separations after each SCS round (each a warm LP re-solve)
SUBTOUR_CUTS = 100  # cuts per separation at most
# the sparse SDP's limit: each iteration is an eigendecomposition of a (beams + 1)-square matrix
# (15 ms at 301, M-300's 10,000 iterations about 170 s here; seconds each at 2,000 beams)
MAX_SPARSE_SDP_BEAMS = 400


@dataclass(frozen=True)
class SdpMultipliers:
    """What the bound is recomputed from (:func:`certified_value`): the PSD multiplier M of
    P(v) = [1 y'; y Y] (beams in ``Instance.beam_nodes`` order), the subtour cuts added to the
    pair LP (rows r v <= 0, checked to be such cuts) and the multipliers of the pair LP's rows
    and then the cuts, for the cost c_M."""

    psd: np.ndarray
    rows: np.ndarray
    cuts: sp.csr_matrix
    neighbours: int | None = None  # the sparse layout's (:func:`ckboo.bounds.pair_lp.sparse_pair_layout`)
    far: np.ndarray | None = None  # sparse: the split of the far pairs' cost (far_costs' ``base``)
    # a node of the branch and bound over beams (ckboo.bounds.beam_branch): the bound holds for
    # the sequences that use every beam of ``beams_in`` and none of ``beams_out`` (node ids)
    beams_in: frozenset[int] = frozenset()
    beams_out: frozenset[int] = frozenset()


def beam_box(lay: PairLayout, beams_in: frozenset[int], beams_out: frozenset[int]
             ) -> tuple[np.ndarray, np.ndarray] | None:
    """The columns' (lower, upper) with those beams' y fixed at 1 and 0 (None: none fixed)."""
    if not beams_in and not beams_out:
        return None
    pos = {int(b): k for k, b in enumerate(lay.beams)}
    lower, upper = np.zeros(lay.nv), np.ones(lay.nv)
    lower[[lay.oy + pos[b] for b in beams_in]] = 1.0
    upper[[lay.oy + pos[b] for b in beams_out]] = 0.0
    return lower, upper


def psd_cost(inst: Instance, c: np.ndarray, M: np.ndarray, lay: PairLayout | None = None,
             far: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(c_M, M_00): c'v - <M, P(v)> = c_M'v - M_00 on every 0/1 point of the pair LP (dense
    layout by default). In a sparse layout F's cost bounds the far pairs' spread less 2 M_ij
    (:func:`ckboo.bounds.pair_lp.far_costs`, split at ``far``), so there the objective less
    <M, P(v)> is at least c_M'v - M_00."""
    lay = pair_layout(inst) if lay is None else lay
    n = lay.beams.size
    cm = np.array(c, dtype=float)
    d = np.arange(n)
    cm[lay.oy + d] -= 2.0 * M[0, d + 1] + M[d + 1, d + 1]
    cm[lay.oY:lay.oX] -= 2.0 * M[lay.iu + 1, lay.ju + 1]
    if lay.sparse:
        a, _ = far_costs(inst, lay, pair_shift=2.0 * M[1:, 1:], base=far)
        cm[lay.oF:lay.oG] = (inst.n_beams - 1.0) * a
    return cm, float(M[0, 0])


def certified_value(inst: Instance, mult: SdpMultipliers, program: tuple | None = None
                    ) -> tuple[float, float, np.ndarray]:
    """(value, magnitude of its terms, reduced costs) of the certificate ``mult``: a lower bound
    on every sequence's objective for any symmetric M and any row multipliers (M's negative
    eigenvalues are charged, not trusted away). ``program``: the pair LP's (c, A, lo, hi) where
    the caller has it."""
    lay = layout_for(inst, mult.neighbours)
    c, A, lo, hi = program if program is not None else _rows(inst, lay)
    check_subtour_rows(lay, mult.cuts)
    k = mult.cuts.shape[0]
    A = sp.vstack([A, mult.cuts]).tocsr()
    lo, hi = np.r_[lo, np.full(k, -np.inf)], np.r_[hi, np.zeros(k)]
    M = 0.5 * (mult.psd + mult.psd.T)
    cm, m00 = psd_cost(inst, c, M, lay, mult.far)
    box = beam_box(lay, mult.beams_in, mult.beams_out)
    value, magnitude, red = _dual_parts(cm, A, lo, hi, mult.rows, box)
    mu = float(np.linalg.eigvalsh(M)[0])
    value -= m00 + max(0.0, -mu) * (1.0 + inst.n_beams)
    return value, magnitude + float(np.abs(M).sum()), red


def _lower_index(d: int) -> np.ndarray:
    """Position of entry (i, j) of a d x d matrix in SCS's PSD vector (lower triangle, column by
    column, off-diagonals scaled by sqrt 2)."""
    idx = np.zeros((d, d), dtype=np.int64)
    k = 0
    for j in range(d):
        idx[j:, j] = idx[j, j:] = np.arange(k, k + d - j)
        k += d - j
    return idx


def _unpack(z: np.ndarray, d: int, idx: np.ndarray) -> np.ndarray:
    """The symmetric matrix behind an SCS PSD vector."""
    Z = z[idx] / math.sqrt(2.0)
    Z[np.diag_indices(d)] *= math.sqrt(2.0)
    return Z


def _clip_psd(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(M)
    return (V * np.maximum(w, 0.0)) @ V.T


def _scs_problem(inst: Instance, program: tuple, cuts: sp.csr_matrix, lay: PairLayout,
                 box: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[dict, dict, int, int, np.ndarray, int]:
    """The SDP in SCS's form min c'v, G v + s = b, s in K (zero, nonnegative, PSD), over the pair
    LP's variables, with its cuts and the 0..1 box as rows; returns (data, cone, where the cuts'
    rows end, where the PSD rows start, PSD index, where the far rows start).

    A sparse layout's far pairs enter as variables W_ij >= 0 after v, in P(v) and at their own
    spread, tied to the layout by (N - 1) F_i = sum_{far j} W_ij (F's cost is then W's): the
    dense SDP less the far pairs' RLT rows. The certificate charges the far pairs through F's
    cost, split by these rows' multipliers (:func:`ckboo.bounds.pair_lp.far_costs`). ``box``:
    the columns' bounds where a node fixes some (:func:`beam_box`)."""
    c, A, lo, hi = program
    n, nv = len(inst.beam_nodes), c.size
    eq = lo == hi
    d = n + 1
    idx = _lower_index(d)
    pairs, extra, cost = None, 0, c
    link = sp.csr_matrix((0, nv))
    if lay.sparse:
        fi, fj = np.nonzero(np.triu(far_mask(lay), 1))
        extra = fi.size
        pairs = (np.r_[lay.iu, fi], np.r_[lay.ju, fj],
                 np.r_[lay.oY + np.arange(lay.iu.size), nv + np.arange(extra)])
        w = nv + np.arange(extra)
        link = sp.csr_matrix((np.r_[np.full(n, inst.n_beams - 1.0), -np.ones(2 * extra)],
                              (np.r_[np.arange(n), fi, fj], np.r_[lay.oF + np.arange(n), w, w])),
                             shape=(n, nv + extra))
        B = inst.beam_nodes
        cost = np.r_[c, np.asarray(inst.spread[B[fi], B[fj]], dtype=float)]
        cost[lay.oF:lay.oG] = 0.0
    G_psd, b_psd = shor_rows(n, nv + extra, idx, pairs)
    wide = sp.hstack([sp.vstack([A[eq], A[~eq], cuts]),
                      sp.csr_matrix((A.shape[0] + cuts.shape[0], extra))]).tocsr()
    n_eq = int(eq.sum())
    G = sp.vstack([wide[:n_eq], link, wide[n_eq:], sp.eye(nv, nv + extra), -sp.eye(nv, nv + extra),
                   -sp.eye(extra, nv + extra, nv), G_psd]).tocsc()
    upper, neg_lower = (np.ones(nv), np.zeros(nv)) if box is None else (box[1], -box[0])
    b = np.r_[hi[eq], np.zeros(link.shape[0]), hi[~eq], np.zeros(cuts.shape[0]), upper,
              neg_lower, np.zeros(extra), b_psd]
    n_zero = n_eq + link.shape[0]
    n_nonneg = int((~eq).sum()) + cuts.shape[0] + 2 * nv + extra
    cuts_end = n_zero + int((~eq).sum()) + cuts.shape[0]
    return (dict(A=G, b=b, c=cost), dict(z=n_zero, l=n_nonneg, s=[d]), cuts_end,
            n_zero + n_nonneg, idx, n_eq)


def scs_sdp_bound(inst: Instance, iterations: int = SDP_ITERATIONS, round_iterations: int = SDP_ROUND,
                  deadline: float | None = None, neighbours: int | None = None) -> Bound:
    """The certified Shor SDP bound after ``iterations`` SCS iterations (a work budget; see the
    module docstring). ``neighbours``: over the sparse layout on that many neighbours per beam
    (``pair-sdp-scs-sparse``, up to ``MAX_SPARSE_SDP_BEAMS`` beams), else dense (up to
    ``pair_lp.MAX_BEAMS``); ``Bound(-inf)`` above the limit."""
    return scs_sdp_certificate(inst, iterations, round_iterations, deadline, neighbours)[0]


def scs_sdp_certificate(inst: Instance, iterations: int = SDP_ITERATIONS,
                        round_iterations: int = SDP_ROUND, deadline: float | None = None,
                        neighbours: int | None = None
                        ) -> tuple[Bound, Certificate | None, SdpMultipliers | None]:
    """:func:`scs_sdp_bound`, the reduced costs of its best certificate (for
    :func:`ckboo.bounds.pair_lp.fixings`) and the multipliers it is recomputed from. At
    ``deadline`` (perf_counter) the rounds stop with the best certified value so far."""
    return scs_sdp_node(inst, iterations, round_iterations, deadline, neighbours)[:3]


@dataclass(frozen=True)
class SdpStart:
    """Where an SCS solve ended, for a solve of the same rows with more columns fixed (a child
    node of :mod:`ckboo.bounds.beam_branch`) to start from: its subtour cuts, SCS's (x, y, s)
    and the beams' y in SCS's primal point (the branching signal)."""

    cuts: sp.csr_matrix
    warm: dict
    beams_y: np.ndarray


def scs_sdp_node(inst: Instance, iterations: int = SDP_ITERATIONS, round_iterations: int = SDP_ROUND,
                 deadline: float | None = None, neighbours: int | None = None,
                 beams_in: frozenset[int] = frozenset(), beams_out: frozenset[int] = frozenset(),
                 start: SdpStart | None = None
                 ) -> tuple[Bound, Certificate | None, SdpMultipliers | None, SdpStart | None]:
    """:func:`scs_sdp_certificate` over the sequences that use every beam of ``beams_in`` and
    none of ``beams_out`` (their y fixed in SCS's box and in the certifying LP), started from
    ``start`` (a parent node's), and where this solve ended."""
    method = "pair-sdp-scs" if neighbours is None else "pair-sdp-scs-sparse"
    early = _without_a_model(inst, method, None if neighbours is None else MAX_SPARSE_SDP_BEAMS)
    if early is not None:
        return early, None, None, None
    with blas_threads(1):  # SCS's projections and the eigendecompositions: the same sums on any load
        return _scs_sdp_certificate(inst, iterations, round_iterations, deadline, neighbours, method,
                                    frozenset(beams_in), frozenset(beams_out), start)


def _scs_sdp_certificate(inst: Instance, iterations: int, round_iterations: int,
                         deadline: float | None, neighbours: int | None, method: str,
                         beams_in: frozenset[int], beams_out: frozenset[int], start: SdpStart | None
                         ) -> tuple[Bound, Certificate | None, SdpMultipliers | None, SdpStart | None]:
    import highspy
    import scs

    t0 = time.perf_counter()
    lay = layout_for(inst, neighbours)
    program = _rows(inst, lay)
    c, A, lo, hi = program
    n_beams = lay.beams.size
    cuts = sp.csr_matrix((0, c.size)) if start is None else start.cuts
    box = beam_box(lay, beams_in, beams_out)
    h = _highs(c, A, lo, hi)
    h.setOptionValue("simplex_iteration_limit", CERTIFY_LP_ITERATIONS)
    if box is not None:
        cols = np.flatnonzero((box[0] > 0) | (box[1] < 1)).astype(np.int32)
        h.changeColsBounds(cols.size, cols, box[0][cols], box[1][cols])
    if cuts.shape[0]:
        h.addRows(cuts.shape[0], np.full(cuts.shape[0], -highspy.kHighsInf), np.zeros(cuts.shape[0]),
                  cuts.nnz, cuts.indptr[:-1], cuts.indices, cuts.data)
    best = (-math.inf, 0.0, None, None)
    profile, done, warm = [], 0, None if start is None else start.warm
    ended = start

    def certify(M: np.ndarray, far: np.ndarray | None) -> np.ndarray | None:
        """The LP with cost c_M over the pair LP and its cuts; keeps the best certificate and
        returns the LP's point (None when it gave no multipliers)."""
        nonlocal best
        if deadline is not None:
            h.setOptionValue("time_limit", max(0.01, deadline - time.perf_counter()))
        h.run()
        sol = h.getSolution()
        if not sol.dual_valid:
            return None
        mult = SdpMultipliers(M, np.asarray(sol.row_dual, dtype=float), cuts, neighbours, far,
                              beams_in, beams_out)
        value, magnitude, red = certified_value(inst, mult, program)
        if value > best[0]:
            best = (value, magnitude, red, mult)
        return np.asarray(sol.col_value)

    while done < iterations:
        step = min(int(round_iterations), iterations - done)
        limits = {}
        if deadline is not None:  # SCS's own clock, so that a round cannot overrun the limit
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            limits["time_limit_secs"] = left
        data, cone, cuts_end, psd_at, idx, far_at = _scs_problem(inst, program, cuts, lay, box)
        solver = scs.SCS(data, cone, verbose=False, max_iters=step, eps_abs=1e-12, eps_rel=1e-12,
                         eps_infeas=1e-12, **limits)
        out = solver.solve(warm_start=warm is not None, **(warm or {}))
        ran = int(out["info"]["iter"])
        done += ran
        y = np.asarray(out["y"])
        if not np.all(np.isfinite(y)):
            break
        M = _clip_psd(_unpack(y[psd_at:], idx.shape[0], idx))
        far = y[far_at:far_at + n_beams] if lay.sparse else None
        cm, _ = psd_cost(inst, c, M, lay, far)
        h.changeColsCost(cm.size, np.arange(cm.size, dtype=np.int32), cm)
        added = 0
        point = certify(M, far)
        for _ in range(SUBTOUR_ROUNDS):  # subtour cuts at the LP's point, re-solved warm
            if point is None or (deadline is not None and time.perf_counter() >= deadline):
                break
            new = subtour_cuts(lay, point, SUBTOUR_CUTS)
            if new.shape[0] == 0:
                break
            h.addRows(new.shape[0], np.full(new.shape[0], -highspy.kHighsInf),
                      np.zeros(new.shape[0]), new.nnz, new.indptr[:-1], new.indices, new.data)
            cuts = sp.vstack([cuts, new]).tocsr()
            added += new.shape[0]
            point = certify(M, far)
        # the next SCS round starts where this one ended, the new cuts' multipliers at 0
        x = np.asarray(out["x"])
        new_rows = cuts[cuts.shape[0] - added:]
        warm = {"x": x,
                "y": np.r_[y[:cuts_end], np.zeros(added), y[cuts_end:]],
                "s": np.r_[out["s"][:cuts_end], np.maximum(0.0, -(new_rows @ x[:c.size])),
                       out["s"][cuts_end:]]}
        ended = SdpStart(cuts, warm, x[lay.oy:lay.oY].copy())
        certified = floor_bound(best[0], best[1]) if math.isfinite(best[0]) else -math.inf
        profile.append((round(time.perf_counter() - t0, 3), done, certified))
        if ran < step and not added:  # converged to SCS's tolerance, or its clock ran out
            break
    value, magnitude, red, mult = best
    if not math.isfinite(value):
        return Bound(-math.inf, method, {"status": "no certified round"}), None, None, ended
    detail = {} if neighbours is None else {"neighbours": int(neighbours), "pairs": int(lay.iu.size)}
    bound = Bound(floor_bound(value, magnitude), method,
                  {**detail, "scs_iterations": done, "subtour_cuts": int(mult.cuts.shape[0]),
                   "profile": profile})
    return bound, Certificate(bound.value, red, lay), mult, ended
