"""The pair LP bound: never above the optimum (brute force with forbidden edges, open and closed
paths, several K), valid for any multipliers (weak duality), cached by content."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ckboo.bounds.pair_lp import (
    Fixings,
    _highs,
    _project_psd_svec,
    _rows,
    _svec_index,
    dual_value,
    fixings,
    pair_lp_bound,
    pair_lp_certificate,
    sdp_bound,
    sdp_certificate,
)
from ckboo.bounds.solver_free import instance_bound
from ckboo.core.instance import load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from tests.ckboo.bounds.test_solver_free import CASES, _small, brute_force_optimum


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES)
def test_pair_lp_never_exceeds_the_brute_force_optimum(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    b = pair_lp_bound(inst)
    if math.isinf(opt):
        assert b.value == math.inf or b.value <= opt
    else:
        assert math.isfinite(b.value) and b.value <= opt + 1e-12, (b, opt)


def test_pair_lp_is_tight_where_the_others_are_not():
    """It sees which pairs are chosen together: on these small cases it closes most of the
    distance between the solver-free bound and the optimum."""
    closed = []
    for c in CASES:
        inst = _small(*c)
        opt = brute_force_optimum(inst)
        if not math.isfinite(opt) or c[2] < 3:
            continue
        lp, old = pair_lp_bound(inst).value, instance_bound(inst).value
        assert lp >= old - 1e-6 or lp >= opt - 1e-6 * abs(opt), c  # never much weaker
        if opt - old > 1e-9:
            closed.append((lp - old) / (opt - old))
    assert np.median(closed) > 0.5


def test_certificate_holds_for_any_multipliers():
    """Weak duality: the recomputed dual value is below the LP optimum for the solver's
    multipliers and for perturbed or random ones (the bound never trusts the LP solver)."""
    inst = load_instance(INSTANCES_DIR / "validation" / "val-004.json")
    c, A, lo, hi = _rows(inst)
    h = _highs(c, A, lo, hi)
    h.run()
    opt = h.getInfo().objective_function_value
    lam = np.asarray(h.getSolution().row_dual)
    v, _ = dual_value(c, A, lo, hi, lam)
    assert v == pytest.approx(opt, rel=1e-7) and v <= opt + 1e-9
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1e-1, 1.0):  # entries of the wrong sign are clipped
        assert dual_value(c, A, lo, hi, lam + scale * rng.standard_normal(lam.size))[0] <= opt + 1e-9
    assert dual_value(c, A, lo, hi, -lam)[0] <= opt + 1e-9


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES[::5])
def test_triangle_cuts_stay_below_the_optimum_and_only_raise_the_bound(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    values = [pair_lp_bound(inst, triangle_rounds=r).value for r in (0, 1, 5)]
    assert values == sorted(values)
    assert values[-1] <= opt + 1e-12 or math.isinf(opt) and values[-1] == math.inf


def test_pair_lp_beats_qcr_on_the_patients_and_stays_below_the_best_known():
    inst = load_instance(INSTANCES_DIR / "patients" / "patient1.json")
    lp, q = pair_lp_bound(inst), instance_bound(inst)
    assert lp.method == "pair-lp" and lp.value > q.value + 0.3
    import pandas as pd

    best = pd.read_csv(INSTANCES_DIR / "validation" / "best_known.csv")
    for r in best.head(2).itertuples():
        v = pair_lp_bound(load_instance(INSTANCES_DIR / "validation" / f"{r.instance}.json")).value
        assert v <= r.objective and v >= 0.95 * r.objective


@pytest.mark.slow
def test_pair_lp_below_every_best_known_on_ten_validation_instances():
    import pandas as pd

    best = pd.read_csv(INSTANCES_DIR / "validation" / "best_known.csv")
    for r in best.head(10).itertuples():
        v = pair_lp_bound(load_instance(INSTANCES_DIR / "validation" / f"{r.instance}.json")).value
        assert v <= r.objective


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES[:6])
def test_an_iteration_limit_gives_a_weaker_certified_bound_and_says_so(seed, nb, N, K, rh, nf):
    """Stopped early, the dual simplex's multipliers are not optimal, but the certificate holds
    for any multipliers: the value stays below the optimum and the full LP, is the same on every
    run (a work budget), and its detail names the limit."""
    inst = _small(seed, nb, N, K, rh, nf)
    opt, full = brute_force_optimum(inst), pair_lp_bound(inst)
    if not (math.isfinite(opt) and math.isfinite(full.value)):
        pytest.skip("infeasible case")
    short = pair_lp_bound(inst, iteration_limit=3)
    assert short == pair_lp_bound(inst, iteration_limit=3)
    assert short.value <= full.value + 1e-9 and short.value <= opt + 1e-12
    assert short.detail.get("iteration_limit") == 3
    assert "iteration_limit" not in full.detail
    assert pair_lp_bound(inst, iteration_limit=10**6) == full  # a limit not reached changes nothing


def test_too_many_beams_is_skipped_not_slow():
    from ckboo.bounds.pair_lp import MAX_BEAMS
    from ckboo.data.generator import GeneratorConfig, random_instance

    inst = random_instance(0, GeneratorConfig(n_beam_nodes=MAX_BEAMS + 1, n_beams=10))
    b = pair_lp_bound(inst)
    assert b.value == -math.inf and "skipped" in b.detail


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES[1::6])
def test_sdp_bound_stays_below_the_optimum_and_not_below_the_lp(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    s, lp = sdp_bound(inst), pair_lp_bound(inst)
    if math.isinf(opt):
        assert s.value == math.inf or s.value <= opt
        return
    assert s.value <= opt + 1e-12
    assert s.value >= lp.value - 1e-3 * max(1.0, abs(lp.value))  # one more constraint


def test_psd_projection_lands_in_the_cone():
    d = 6
    idx = _svec_index(d)
    rng = np.random.default_rng(1)
    M = rng.standard_normal((d, d))
    M = M + M.T
    iu, ju = np.triu_indices(d)
    z = np.empty(d * (d + 1) // 2)
    z[idx[iu, ju]] = np.where(iu == ju, 1.0, np.sqrt(2.0)) * M[iu, ju]
    p = _project_psd_svec(z, d, idx)
    P = np.zeros((d, d))
    P[iu, ju] = p[idx[iu, ju]] / np.where(iu == ju, 1.0, np.sqrt(2.0))
    P = P + np.triu(P, 1).T
    assert np.linalg.eigvalsh(P).min() >= -1e-12
    assert np.linalg.eigvalsh(M).min() < 0  # the input was not PSD


# small instances where triangle cuts do bind (found by search; most enumerable cases are tight
# already): the cut loop and the SDP must stay below the brute-force optimum there too
BINDING = [(2, 10, 4, 0.2), (8, 10, 4, 0.2), (6, 12, 4, 0.05), (10, 13, 4, 0.1), (12, 12, 4, 0.05)]


@pytest.mark.parametrize("seed,nb,N,K", BINDING)
def test_binding_triangle_cuts_raise_the_bound_and_stay_valid(seed, nb, N, K):
    inst = _small(seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3))
    opt = brute_force_optimum(inst)
    plain, cut = pair_lp_bound(inst), pair_lp_bound(inst, triangle_rounds=10)
    assert cut.detail["cuts"] > 0 and cut.value > plain.value
    assert cut.value <= opt + 1e-12
    assert sdp_bound(inst).value <= opt + 1e-12


def _all_sequences(inst):
    for perm in itertools.permutations(inst.beam_nodes.tolist(), inst.n_beams):
        b = evaluate(inst, list(perm))
        if b.feasible:
            yield list(perm), b.total


FIXING_CASES = [c for c in CASES if c[2] >= 2][::3] + [
    (seed, nb, N, K, seed % 2 == 0, 4 * (seed % 3)) for seed, nb, N, K in BINDING[:3]]


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", FIXING_CASES)
def test_fixings_admit_every_sequence_up_to_the_incumbent(seed, nb, N, K, rh, nf):
    """Reduced-cost fixing against an incumbent U must keep every sequence of objective <= U
    (enumerated), for U at the optimum and a little above it, from the LP, its triangle rounds
    and the SDP; and it must fix something (so that this test can fail)."""
    inst = _small(seed, nb, N, K, rh, nf)
    seqs = list(_all_sequences(inst))
    if not seqs:
        pytest.skip("infeasible case")
    opt = min(v for _, v in seqs)
    certs = [pair_lp_certificate(inst)[1], pair_lp_certificate(inst, triangle_rounds=5)[1],
             sdp_certificate(inst)[1]]
    fixed = 0
    for cert in certs:
        assert cert.value <= opt + 1e-12
        for U in (opt, opt * 1.01, opt * 1.05):
            fix = fixings(inst, cert, U)
            fixed += sum(fix.counts().values())
            for seq, v in seqs:
                if v <= U:
                    assert fix.admits(inst.home, seq, inst.return_home), (seq, v, U, fix.counts())
    assert fixed > 0


def test_fixings_admits_reads_every_kind_of_fixing():
    home, seq = 0, [3, 1, 2]
    assert Fixings().admits(home, seq, True)
    for fix, closed in ((Fixings(beams_out=frozenset({1})), True),
                        (Fixings(beams_in=frozenset({4})), True),
                        (Fixings(pairs_out=frozenset({(2, 3)})), True),
                        (Fixings(pairs_in=frozenset({(1, 4)})), True),
                        (Fixings(edges_out=frozenset({(0, 2)})), True),  # the closing leg
                        (Fixings(edges_out=frozenset({(1, 3)})), True),
                        (Fixings(ends_out=frozenset({2})), False)):
        assert not fix.admits(home, seq, closed), fix
    assert Fixings(edges_out=frozenset({(0, 2)})).admits(home, seq, False)  # no closing leg
    assert Fixings(ends_out=frozenset({2})).admits(home, seq, True)
    both = Fixings(beams_out=frozenset({5})).union(Fixings(edges_out=frozenset({(1, 2)})))
    assert both.counts()["beams_out"] == 1 and both.counts()["edges_out"] == 1
