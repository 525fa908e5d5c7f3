"""Subtour cuts: every cut found holds on every sequence of small enumerable cases (so adding
them never cuts off a plan), they are found where the LP's route has a cycle away from home, and
the row check accepts exactly such cuts."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ckboo.bounds.pair_lp import _highs, _rows, pair_layout, sequence_point
from ckboo.bounds.subtour import check_subtour_rows, subtour_cuts
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from tests.ckboo.bounds.test_pair_lp import FIXING_CASES, _all_sequences
from tests.ckboo.bounds.test_solver_free import _small


def _lp_point(inst):
    c, A, lo, hi = _rows(inst)
    h = _highs(c, A, lo, hi)
    h.run()
    return np.asarray(h.getSolution().col_value)


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", [c for c in FIXING_CASES if c[2] >= 3])
def test_cuts_hold_on_every_sequence(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    lay = pair_layout(inst)
    rng = np.random.default_rng(seed)
    v = _lp_point(inst)
    # the LP's point, and random fractional points of the same layout, to find more sets
    points = [v] + [rng.uniform(0, 1, v.size) * (v > 0) for _ in range(5)]
    cuts = sp.vstack([subtour_cuts(lay, p, 50) for p in points]).tocsr()
    check_subtour_rows(lay, cuts)
    for seq, _ in _all_sequences(inst):
        assert (cuts @ sequence_point(inst, lay, seq)).max(initial=0.0) <= 1e-12


def test_a_route_with_a_cycle_away_from_home_is_cut():
    inst = load_instance(INSTANCES_DIR / "validation" / "val-000.json")
    lay = pair_layout(inst)
    v = _lp_point(inst)
    cuts = subtour_cuts(lay, v)
    assert cuts.shape[0] > 0
    assert (cuts @ v).min() > 1e-4  # each is violated at the point it was found at
    check_subtour_rows(lay, cuts)


def test_the_row_check_rejects_anything_else():
    inst = _small(2, 10, 4, 0.2, True, 0)
    lay = pair_layout(inst)
    inside = np.isin(lay.xi, [0, 1, 2]) & np.isin(lay.xj, [0, 1, 2])  # S = {0, 1, 2}, k = 2
    edges = np.flatnonzero(inside)
    good = sp.csr_matrix((np.r_[np.ones(edges.size), -1.0, -1.0],
                          (np.zeros(edges.size + 2, dtype=int), np.r_[lay.oX + edges, lay.oy, lay.oy + 1])),
                         shape=(1, lay.nv))
    short = good.tolil()
    short[0, lay.oX + edges[0]] = 0.0  # one edge of E(S) left out: not the cut
    bad = sp.csr_matrix((np.ones(1), ([0], [lay.oX])), shape=(1, lay.nv))  # x_e <= 0
    with pytest.raises(ValueError, match="row 0 is not"):
        check_subtour_rows(lay, bad)
    pair = sp.csr_matrix((np.ones(1), ([0], [lay.oY])), shape=(1, lay.nv))  # Y_ij <= 0
    with pytest.raises(ValueError, match="row 0 is not"):
        check_subtour_rows(lay, pair)
    check_subtour_rows(lay, good)
    with pytest.raises(ValueError, match="row 0 is not"):
        check_subtour_rows(lay, _dropped(short))


def _dropped(m):
    out = sp.csr_matrix(m)
    out.eliminate_zeros()
    return out
