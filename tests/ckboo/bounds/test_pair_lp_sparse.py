"""The sparse layout (pairs among neighbours, far pairs and edges counted per beam): every
sequence's point satisfies its rows at no more than its objective, so its LP and SDP stay below
the brute-force optimum; its certificate recomputes and stays a bound for any multipliers, and
with every pair kept it is the dense pair LP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ckboo.bounds.pair_lp import (
    MAX_SPARSE_BEAMS,
    SPARSE_NEIGHBOURS,
    _rows,
    far_costs,
    fixings,
    pair_lp_bound,
    sequence_point,
    sparse_pair_layout,
)
from ckboo.bounds.scs_sdp import (
    MAX_SPARSE_SDP_BEAMS,
    SdpMultipliers,
    certified_value,
    scs_sdp_certificate,
)
from ckboo.bounds.subtour import subtour_cuts
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from tests.ckboo.bounds.test_pair_lp import BINDING, _all_sequences
from tests.ckboo.bounds.test_solver_free import CASES, _small, brute_force_optimum

# (case, neighbours): few neighbours so that most pairs and edges are far
SPARSE = [(c, k) for c in CASES[1::3] if c[2] >= 2 for k in (1, 2)] + [
    ((seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3)), k) for seed, nb, N, K in BINDING for k in (2, 3)]


@pytest.mark.parametrize("case,k", SPARSE)
def test_every_sequence_is_a_feasible_point_costing_at_most_its_objective(case, k):
    inst = _small(*case)
    lay = sparse_pair_layout(inst, k)
    c, A, lo, hi = _rows(inst, lay)
    far_pairs = math.comb(len(inst.beam_nodes), 2) - lay.iu.size
    assert far_pairs > 0  # the case exercises the far counts
    seen = 0
    for seq, obj in _all_sequences(inst):
        v = sequence_point(inst, lay, seq)
        Av = A @ v
        assert np.all(Av >= lo - 1e-9) and np.all(Av <= hi + 1e-9) and v.min() >= 0 and v.max() <= 1
        assert c @ v <= obj + 1e-9
        seen += bool(v[lay.oF:lay.oF + lay.beams.size].any())
    assert seen  # some sequence has far partners


@pytest.mark.parametrize("case,k", SPARSE)
def test_sparse_lp_and_sdp_never_above_the_optimum(case, k):
    inst = _small(*case)
    opt = brute_force_optimum(inst)
    lp = pair_lp_bound(inst, neighbours=k)
    b, cert, mult = scs_sdp_certificate(inst, iterations=1000, round_iterations=500, neighbours=k)
    if math.isinf(opt):
        assert b.value == math.inf or b.value <= opt
        return
    assert lp.method == "pair-lp-sparse" and lp.value <= opt + 1e-12
    assert b.method == "pair-sdp-scs-sparse" and b.value <= opt + 1e-12, (b, opt)
    assert b.value >= lp.value - 1e-6 * max(1.0, abs(lp.value))  # M = 0 is the LP itself


@pytest.mark.parametrize("seed,nb,N,K", BINDING)
def test_sparse_certificate_recomputes_and_holds_for_any_multipliers(seed, nb, N, K):
    inst = _small(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3))
    opt = brute_force_optimum(inst)
    b, _, mult = scs_sdp_certificate(inst, iterations=1000, round_iterations=500, neighbours=2)
    assert mult.neighbours == 2 and mult.far is not None
    value = certified_value(inst, mult)[0]
    assert b.value <= value < b.value + 2e-6
    rng = np.random.default_rng(seed)
    d = mult.psd.shape[0]
    for scale in (1e-3, 1e-1, 1.0):  # M with far entries, any split, any row multipliers
        E = rng.standard_normal((d, d)) * scale
        other = SdpMultipliers(mult.psd + E + E.T,
                               mult.rows + scale * rng.standard_normal(mult.rows.size), mult.cuts,
                               2, mult.far + scale * rng.standard_normal(mult.far.size))
        assert certified_value(inst, other)[0] <= opt + 1e-9


def test_far_costs_split_every_far_pair():
    inst = _small(*BINDING[0][:4], True, 0)
    lay = sparse_pair_layout(inst, 2)
    n = lay.beams.size
    far = ~np.eye(n, dtype=bool)
    far[lay.iu, lay.ju] = far[lay.ju, lay.iu] = False
    rng = np.random.default_rng(0)
    S = rng.standard_normal((n, n))
    shift = S + S.T
    r = inst.spread[np.ix_(inst.beam_nodes, inst.beam_nodes)] - shift
    for base in (None, rng.standard_normal(n)):
        a, b = far_costs(inst, lay, shift, base)
        assert np.all((a[:, None] + a[None, :] <= r + 1e-12)[far])
    d = inst.dist[np.ix_(inst.beam_nodes, inst.beam_nodes)]
    assert np.all((b[:, None] + b[None, :] <= np.minimum(d, d.T) + 1e-12)[far])


def test_every_pair_kept_is_the_dense_lp():
    inst = _small(*BINDING[1][:4], False, 0)
    n = len(inst.beam_nodes)
    assert pair_lp_bound(inst, neighbours=n - 1).value == pytest.approx(pair_lp_bound(inst).value,
                                                                          abs=1e-6)


@pytest.mark.parametrize("seed,nb,N,K", BINDING[:3])
def test_sparse_subtour_cuts_and_fixings_keep_every_sequence(seed, nb, N, K):
    inst = _small(seed, nb, N, K, True, 0)
    seqs = list(_all_sequences(inst))
    opt = min(v for _, v in seqs)
    b, cert, mult = scs_sdp_certificate(inst, iterations=1000, round_iterations=500, neighbours=2)
    lay = cert.layout
    for seq, _ in seqs:
        assert (mult.cuts @ sequence_point(inst, lay, seq)).max(initial=0.0) <= 1e-12
    fix = fixings(inst, cert, opt * 1.02)
    assert all(fix.admits(inst.home, s, True) for s, v in seqs if v <= opt * 1.02)
    point = np.full(lay.nv, 0.5)
    assert subtour_cuts(lay, point).shape[1] == lay.nv


def test_the_sparse_lp_is_built_on_the_large_families_and_the_sdp_limit_honoured():
    inst = load_instance(INSTANCES_DIR / "generalization" / "M-300" / "M-300-000.json")
    assert len(inst.beam_nodes) <= MAX_SPARSE_SDP_BEAMS
    b = pair_lp_bound(inst, neighbours=40)
    assert b.method == "pair-lp-sparse" and 8.0 < b.value < 8.9346  # best known 8.9346
    big = load_instance(INSTANCES_DIR / "generalization" / "M-2000" / "M-2000-000.json")
    assert MAX_SPARSE_SDP_BEAMS < len(big.beam_nodes) <= MAX_SPARSE_BEAMS
    assert 2.0 < pair_lp_bound(big, neighbours=20).value < 2.5980  # best known 2.5980
    skipped = scs_sdp_certificate(big, neighbours=20)
    assert skipped[0].value == -math.inf and skipped[1] is None


@pytest.mark.slow
def test_m300_sdp_within_five_percent_of_the_best_known():
    """The 600 s target on M-300-000 (the sparse SDP at the default SCS budget, ~3 min here)."""
    inst = load_instance(INSTANCES_DIR / "generalization" / "M-300" / "M-300-000.json")
    b = scs_sdp_certificate(inst, neighbours=SPARSE_NEIGHBOURS)[0]
    assert b.value <= 8.934595
    assert (8.934595 - b.value) / 8.934595 < 0.05
