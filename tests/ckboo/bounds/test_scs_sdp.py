"""The Shor SDP solved by SCS and certified by an LP: never above the brute-force optimum,
recomputable from its multipliers (and still a bound for perturbed ones), at least the pair LP,
its fixings keep every good sequence, and it honours its limits."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from ckboo.bounds.pair_lp import fixings, pair_lp_bound
from ckboo.bounds.scs_sdp import SdpMultipliers, certified_value, scs_sdp_certificate
from ckboo.core.instance import load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from tests.ckboo.bounds.test_pair_lp import BINDING, FIXING_CASES, _all_sequences
from tests.ckboo.bounds.test_solver_free import CASES, _small, brute_force_optimum

SMALL = CASES[::2] + [(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3)) for seed, nb, N, K in BINDING]


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", SMALL)
def test_never_above_the_optimum_and_not_below_the_lp(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    b, cert, mult = scs_sdp_certificate(inst)
    if math.isinf(opt):
        assert b.value == math.inf or b.value <= opt
        return
    assert math.isfinite(b.value) and b.value <= opt + 1e-12, (b, opt)
    if N > 1:
        lp = pair_lp_bound(inst).value
        assert b.value >= lp - 1e-6 * max(1.0, abs(lp))  # M = 0 is the LP itself
        assert cert.value == b.value


def test_binding_cases_are_lifted_above_the_lp():
    lifted = 0
    for seed, nb, N, K in BINDING:
        inst = _small(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3))
        lifted += scs_sdp_certificate(inst)[0].value > pair_lp_bound(inst).value + 1e-6
    assert lifted >= 3


@pytest.mark.parametrize("seed,nb,N,K", BINDING)
def test_recomputed_from_its_multipliers_and_valid_for_any(seed, nb, N, K):
    """The value is a function of (M, row multipliers) alone; a perturbed, indefinite M or
    perturbed row multipliers still give a bound (their negative eigenvalues are charged)."""
    inst = _small(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3))
    opt = brute_force_optimum(inst)
    b, _, mult = scs_sdp_certificate(inst)
    value = certified_value(inst, mult)[0]
    assert b.value <= value < b.value + 2e-6
    rng = np.random.default_rng(seed)
    d = mult.psd.shape[0]
    for scale in (1e-3, 1e-1, 1.0):
        E = rng.standard_normal((d, d)) * scale
        other = SdpMultipliers(mult.psd + E + E.T,
                               mult.rows + scale * rng.standard_normal(mult.rows.size), mult.cuts)
        assert certified_value(inst, other)[0] <= opt + 1e-9
    assert np.linalg.eigvalsh(mult.psd)[0] >= -1e-9  # SCS's dual, clipped into the cone


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", FIXING_CASES)
def test_fixings_admit_every_sequence_up_to_the_incumbent(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    seqs = list(_all_sequences(inst))
    if not seqs:
        pytest.skip("infeasible case")
    opt = min(v for _, v in seqs)
    cert = scs_sdp_certificate(inst)[1]
    for U in (opt, opt * 1.01, opt * 1.05):
        fix = fixings(inst, cert, U)
        for seq, v in seqs:
            if v <= U:
                assert fix.admits(inst.home, seq, inst.return_home), (seq, v, U, fix.counts())


def test_a_passed_deadline_gives_no_bound_at_once():
    inst = load_instance(INSTANCES_DIR / "validation" / "val-000.json")
    t = time.perf_counter()
    b, cert, mult = scs_sdp_certificate(inst, deadline=t)
    assert b.value == -math.inf and cert is None and mult is None
    assert time.perf_counter() - t < 5.0  # the model is built, no round is run


def test_a_work_budget_gives_the_same_bound_twice():
    inst = load_instance(INSTANCES_DIR / "validation" / "val-000.json")
    a = scs_sdp_certificate(inst, iterations=400, round_iterations=200)[0]
    b = scs_sdp_certificate(inst, iterations=400, round_iterations=200)[0]
    assert a.value == b.value and a.detail["scs_iterations"] == 400


@pytest.mark.slow
def test_patients_within_two_percent_of_an_ils_plan():
    """The default budget's target on the patients, against ILS's plan at its default work
    budget (the best known there or within 0.05 % of it)."""
    from solvers.ils import DEFAULT_STOP, ils_sequence

    for name in ("patient1", "patient2", "patient3"):
        inst = load_instance(INSTANCES_DIR / "patients" / f"{name}.json")
        seq, _ = ils_sequence(inst, DEFAULT_STOP.start(time.perf_counter()), seed=0)
        plan = evaluate(inst, seq).total
        b = scs_sdp_certificate(inst)[0].value
        assert pair_lp_bound(inst).value < b <= plan
        assert (plan - b) / plan < 0.02
