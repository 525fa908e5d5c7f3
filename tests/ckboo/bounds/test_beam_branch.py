"""Branch and bound over the selection: each node's certificate bounds the sequences that agree
with its fixings (enumerated) and recomputes from its multipliers; the tree proves the
brute-force optimum from a poor incumbent, never claims a bound above it, routes its leaves
exactly, honours its node budget, and gives the same answer with two workers as with one."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ckboo.bounds.beam_branch import branch_and_bound, leaf_route
from ckboo.bounds.pair_lp import MAX_BEAMS
from ckboo.bounds.scs_sdp import SdpMultipliers, certified_value, scs_sdp_certificate, scs_sdp_node
from ckboo.core.objective import evaluate
from ckboo.data.generator import GeneratorConfig, random_instance
from tests.ckboo.bounds.test_pair_lp import BINDING
from tests.ckboo.bounds.test_solver_free import CASES, _small, brute_force_optimum

BRANCH_CASES = [c for c in CASES if c[2] >= 2][::4] + [
    (seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3)) for seed, nb, N, K in BINDING]


def _first_feasible(inst) -> list[int] | None:
    for perm in itertools.permutations(inst.beam_nodes.tolist(), inst.n_beams):
        if evaluate(inst, list(perm)).feasible:
            return list(perm)
    return None


def _best_agreeing(inst, beams_in, beams_out) -> float:
    best = math.inf
    for perm in itertools.permutations(inst.beam_nodes.tolist(), inst.n_beams):
        chosen = set(perm)
        if beams_in <= chosen and not (beams_out & chosen):
            best = min(best, evaluate(inst, list(perm)).total)
    return best


@pytest.mark.parametrize("seed,nb,N,K", BINDING)
def test_a_node_bounds_the_sequences_that_agree_with_it(seed, nb, N, K):
    inst = _small(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3))
    beams = inst.beam_nodes.tolist()
    root, _, _, start = scs_sdp_node(inst, iterations=400, round_iterations=200)
    lifted = 0
    for b_in, b_out in [({beams[0]}, set()), (set(), {beams[0]}), ({beams[1]}, {beams[2], beams[3]}),
                        ({beams[1], beams[4]}, {beams[0]})]:
        b_in, b_out = frozenset(b_in), frozenset(b_out)
        b, _, mult, _ = scs_sdp_node(inst, iterations=200, beams_in=b_in, beams_out=b_out, start=start)
        opt = _best_agreeing(inst, b_in, b_out)
        assert b.value <= opt + 1e-9, (b_in, b_out, b.value, opt)
        assert mult.beams_in == b_in and mult.beams_out == b_out
        value = certified_value(inst, mult)[0]
        assert b.value <= value < b.value + 2e-6
        lifted += b.value > root.value + 1e-6
        # the same multipliers read as a root certificate (no fixings) may claim less, never more
        loose = SdpMultipliers(mult.psd, mult.rows, mult.cuts)
        assert certified_value(inst, loose)[0] <= value + 1e-9
    assert lifted >= 1  # fixing beams tightens something: the test could fail


def test_a_node_without_fixings_is_the_root_certificate():
    inst = _small(2, 10, 4, 0.2, True, 0)
    assert scs_sdp_node(inst, iterations=400)[0].value == scs_sdp_certificate(inst, iterations=400)[0].value


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", BRANCH_CASES)
def test_proves_the_brute_force_optimum_from_a_poor_incumbent(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    start = _first_feasible(inst)
    if start is None:
        pytest.skip("no feasible sequence")
    r = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=300)
    assert r.bound <= opt + 1e-9
    assert r.status == "optimal", r
    assert r.incumbent <= opt + 1e-4 * abs(opt) + 1e-12
    assert math.isclose(evaluate(inst, r.sequence).total, r.incumbent)
    assert r.gap <= 1e-4


def test_a_poor_incumbent_is_beaten_at_a_leaf():
    inst = _small(8, 10, 4, 0.2, True, 0)
    start = _first_feasible(inst)
    r = branch_and_bound(inst, start, root_iterations=400, node_iterations=200)
    assert r.leaves >= 1 and r.incumbent < evaluate(inst, start).total - 1.0


def test_the_node_budget_binds_and_the_root_is_its_bound():
    inst = _small(2, 10, 4, 0.2, True, 0)
    start = _first_feasible(inst)
    root = scs_sdp_certificate(inst, iterations=400)[0].value
    r = branch_and_bound(inst, start, root_iterations=400, max_nodes=1)
    assert r.status == "budget" and r.nodes == 1 and r.bound == root and r.open_nodes == 1


def test_two_workers_give_the_same_tree_as_one():
    inst = _small(10, 13, 4, 0.1, True, 4)
    start = _first_feasible(inst)
    one = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=9)
    two = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=9, workers=2)
    assert (one.bound, one.incumbent, one.nodes, one.sequence) == (two.bound, two.incumbent, two.nodes,
                                                                   two.sequence)
    assert [p[1:] for p in one.profile] == [p[1:] for p in two.profile]


@pytest.mark.parametrize("seed,rh,nf", [(3, True, 0), (4, False, 0), (5, True, 6), (7, False, 6)])
def test_a_leaf_is_routed_exactly(seed, rh, nf):
    inst = _small(seed, 9, 5, 0.05, rh, nf)
    beams = inst.beam_nodes.tolist()[:5]
    orders = [evaluate(inst, list(p)).total for p in itertools.permutations(beams)]
    seq, low = leaf_route(inst, beams)
    best = min(orders)
    if math.isinf(best):
        assert seq is None and low == math.inf
        return
    assert sorted(seq) == sorted(beams)
    assert math.isclose(evaluate(inst, seq).total, best, abs_tol=1e-5)
    assert low <= best + 1e-12 and best - low < 1e-5


def test_deterministic():
    inst = _small(6, 12, 4, 0.05, True, 0)
    start = _first_feasible(inst)
    a = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=7)
    b = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=7)
    assert (a.bound, a.nodes, a.sequence) == (b.bound, b.nodes, b.sequence)
    assert np.array_equal([p[1:] for p in a.profile], [p[1:] for p in b.profile])


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", BRANCH_CASES[::2])
@pytest.mark.parametrize("max_nodes", [3, 300])
def test_the_regions_cover_every_sequence_at_their_bounds(seed, nb, N, K, rh, nf, max_nodes):
    """The tree's certificate: every sequence lies in a region (closed or open), every region's
    bound is at most the objective of each sequence in it, and the tree's bound is the least of
    the regions' and the incumbent."""
    inst = _small(seed, nb, N, K, rh, nf)
    start = _first_feasible(inst)
    if start is None:
        pytest.skip("no feasible sequence")
    r = branch_and_bound(inst, start, root_iterations=400, node_iterations=200, max_nodes=max_nodes)
    assert r.regions and {why for *_, why in r.regions} <= {"pruned", "fixed in", "fixed out", "leaf",
                                                          "empty", "open"}
    assert r.bound == min([r.incumbent, *(b for *_, b, _ in r.regions)])
    for perm in itertools.permutations(inst.beam_nodes.tolist(), N):
        total = evaluate(inst, list(perm)).total
        if math.isinf(total):
            continue
        chosen = set(perm)
        holding = [b for b_in, b_out, b, _ in r.regions if set(b_in) <= chosen and not set(b_out) & chosen]
        assert holding and max(holding) <= total + 1e-9, (perm, total, holding)


def test_above_the_dense_limit_it_answers_at_once():
    """No SDP is built above MAX_BEAMS: the search stops at its root, claiming nothing."""
    inst = random_instance(3, GeneratorConfig(n_beam_nodes=MAX_BEAMS + 10, n_beams=5))
    seq = inst.beam_nodes.tolist()[:5]
    r = branch_and_bound(inst, seq, max_nodes=50)
    assert r.status == "no bound" and r.nodes == 1 and r.bound == -math.inf and r.open_nodes == 1
    assert r.incumbent == evaluate(inst, seq).total


def test_a_node_no_sequence_agrees_with_has_no_certificate_and_says_so():
    """More beams fixed in than the plan holds: the certifying LP has no multipliers, and the
    node answers -inf (its parent's bound then stands for it) instead of failing."""
    inst = _small(2, 10, 4, 0.2, True, 0)
    too_many = frozenset(inst.beam_nodes.tolist()[:5])
    b, cert, mult, start = scs_sdp_node(inst, iterations=400, beams_in=too_many)
    assert b.value == -math.inf and b.detail["status"] == "no certified round"
    assert cert is None and mult is None and start is not None
