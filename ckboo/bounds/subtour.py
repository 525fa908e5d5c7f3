"""Subtour elimination for the pair LP's route: the generalized cuts x(E(S)) <= y(S) - y_k, found
by minimum cuts, and a check that a row is one of them.

The pair LP's route is a fractional 2-matching on the chosen beams (degree 2 y_i), which admits
cycles away from home. On a sequence's 0/1 point, the route's edges inside any set S of beams
(home outside) form paths, so for every k in S

    x(E(S)) <= y(S) - y_k        equivalently (with the degree rows)   x(delta(S)) >= 2 y_k - e(S)

(e: the open path's end; 0 on closed paths). Separation: for each beam k, a minimum k-home cut
in the support graph with capacities x, plus h on home's edges and e_i on an edge i-home; a cut
below 2 y_k is a violated set S (Padberg-Rinaldi for the prize-collecting TSP; Fischetti,
Salazar-Gonzalez & Toth 1997 for the selective TSP). On the validation instances these cuts take
the pair LP from 10.59 to 10.71 on val-000 (best known 10.74) in 5 s; on the patients, where
the spread term leaves the gap, they add little.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

from ckboo.bounds.pair_lp import PairLayout

FLOW_SCALE = 2**22  # capacities to integers for scipy's max flow; violations are re-checked in floats
MIN_VIOLATION = 1e-4
MIN_Y = 0.05  # beams chosen less than this are not tried as k


def subtour_cuts(lay: PairLayout, v: np.ndarray, limit: int = 100) -> sp.csr_matrix:
    """Up to ``limit`` violated cuts at the point ``v`` of the pair LP, each a row r with
    r v <= 0 on every sequence, over v's layout (distinct sets S, most chosen beams first)."""
    n = lay.beams.size
    y, X, h = v[lay.oy:lay.oY], v[lay.oX:lay.oh], v[lay.oh:lay.oe]
    home = n
    to_home = np.zeros(n)
    to_home[lay.hb] += h
    if not lay.closed:
        to_home += v[lay.oe:lay.oe + n]
    keep, hk = X > 1e-9, to_home > 1e-9
    ii = np.r_[lay.xi[keep], np.flatnonzero(hk)]
    jj = np.r_[lay.xj[keep], np.full(int(hk.sum()), home)]
    cap = np.floor(np.r_[X[keep], to_home[hk]] * FLOW_SCALE).astype(np.int32)
    C = sp.csr_matrix((np.r_[cap, cap], (np.r_[ii, jj], np.r_[jj, ii])), shape=(n + 1, n + 1))
    C.sum_duplicates()
    C.sort_indices()
    seen: set[frozenset[int]] = set()
    rows: list[tuple[np.ndarray, np.ndarray]] = []
    for k in np.argsort(-y, kind="stable"):
        if y[k] < MIN_Y or len(rows) >= limit:
            break
        flow = maximum_flow(C, int(k), home, method="dinic")
        if flow.flow_value / FLOW_SCALE >= 2 * y[k] - MIN_VIOLATION:
            continue
        R = C - flow.flow
        R.data = (R.data > 0).astype(np.int8)
        R.eliminate_zeros()
        S = frozenset(breadth_first_order(R, int(k), directed=True, return_predecessors=False).tolist())
        if home in S or S in seen:
            continue
        seen.add(S)
        members = np.array(sorted(S))
        inside = np.zeros(n, dtype=bool)
        inside[members] = True
        edges = np.flatnonzero(inside[lay.xi] & inside[lay.xj])
        top = members[np.argmax(y[members])]  # the strongest k for this S
        if X[edges].sum() - y[members].sum() + y[top] <= MIN_VIOLATION:
            continue
        rest = members[members != top]  # the row x(E(S)) - y(S - k) <= 0
        rows.append((np.r_[lay.oX + edges, lay.oy + rest],
                     np.r_[np.ones(edges.size), -np.ones(rest.size)]))
    if not rows:
        return sp.csr_matrix((0, lay.nv))
    r = np.concatenate([np.full(cols.size, i) for i, (cols, _) in enumerate(rows)])
    return sp.csr_matrix((np.concatenate([vals for _, vals in rows]),
                          (r, np.concatenate([cols for cols, _ in rows]))), shape=(len(rows), lay.nv))


def check_subtour_rows(lay: PairLayout, rows: sp.csr_matrix) -> None:
    """Raise ValueError unless every row is x(E(S)) - y(S - k) for a set S of beams and at most
    one k in S, every allowed edge inside S with coefficient 1 (valid for every sequence: it is
    x(E(S)) <= y(S) - y_k). A certificate read back from elsewhere cannot smuggle in a row that
    cuts off a plan."""
    rows = sp.csr_matrix(rows)
    if rows.shape[1] != lay.nv:
        raise ValueError(f"subtour rows: {rows.shape[1]} columns, the pair LP has {lay.nv}")
    n = lay.beams.size
    for r in range(rows.shape[0]):
        cols = rows.indices[rows.indptr[r]:rows.indptr[r + 1]]
        vals = rows.data[rows.indptr[r]:rows.indptr[r + 1]]
        on_y = cols < lay.oY
        on_x = (cols >= lay.oX) & (cols < lay.oh)
        rest = set((cols[on_y] - lay.oy).tolist())
        edges = cols[on_x] - lay.oX
        ends = set(lay.xi[edges].tolist()) | set(lay.xj[edges].tolist())
        k = ends - rest
        inside = np.zeros(n, dtype=bool)
        inside[list(rest | k)] = True
        ok = (bool((on_y | on_x).all()) and bool(np.all(vals[on_y] == -1.0))
              and bool(np.all(vals[on_x] == 1.0)) and len(k) <= 1
              and np.array_equal(np.sort(edges), np.flatnonzero(inside[lay.xi] & inside[lay.xj])))
        if not ok:
            raise ValueError(f"subtour rows: row {r} is not x(E(S)) - y(S - k) for a set S of beams")
