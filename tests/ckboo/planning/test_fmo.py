from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import nnls

from ckboo.planning.dvh import dose_at_volume
from ckboo.planning.fmo import (
    FluenceOptimizer,
    Penalty,
    Protocol,
    default_protocol,
    mu_per_beam,
    solve_penalized,
)


def _tiny_system():
    rng = np.random.default_rng(1)
    P = sp.csr_matrix(rng.uniform(0.0, 1.0, (12, 4)))
    S = sp.csr_matrix(np.zeros((12, 1)))
    B = sp.csr_matrix(np.ones((1, 4)) / 4)
    return P, S, B


@pytest.mark.parametrize("backend", ["lbfgs", "clarabel"])
def test_fmo_reaches_the_known_optimum_on_a_tiny_matrix(backend):
    """Under and over penalties at the same level = nonnegative least squares: nnls knows x*."""
    P, S, B = _tiny_system()
    rx = 60.0
    idx = np.arange(12)
    w = np.full(12, 1 / 12)
    terms = [(Penalty("Target", "under", rx, 1.0), idx, w),
             (Penalty("Target", "over", rx, 1.0), idx, w)]
    proto = Protocol(penalties=(), mu_weight=0.0, smooth_weight=0.0, backend=backend)
    x, status, obj = solve_penalized(P, S, B, terms, rx, proto, sp.csr_matrix((0, 4)))
    ref, _ = nnls(P.toarray(), np.full(12, rx))
    assert status == "optimal"
    assert x == pytest.approx(ref, rel=1e-4, abs=1e-4)
    assert obj == pytest.approx(float(np.sum((P @ ref - rx) ** 2)) / 12 / rx**2, rel=1e-4)


def test_sliding_window_mu():
    rects = np.array([[0, 5, 0, 7.7], [5, 10, 0, 7.7], [10, 15, 0, 7.7], [0, 5, 7.7, 15.4]])
    w = np.array([2.0, 1.0, 3.0, 4.0])
    # row 1: rises 2 + 0 + 2 = 4; row 2: 4 -> beam MU 4
    assert mu_per_beam(w, rects, np.zeros(4, int), 1).tolist() == [4.0]


def test_normalization_gives_d95_equal_prescription(mini_patient):
    opt = FluenceOptimizer(mini_patient)
    plan = opt.solve([1, 3, 5])
    tr = opt.rows_full["Target"]
    d95 = dose_at_volume(plan.dose_gy[tr.rows], 95, tr.volume)
    assert d95 == pytest.approx(60.0, rel=1e-12)
    assert plan.normalization > 0 and plan.total_mu > 0
    assert plan.beam_on_min == pytest.approx(plan.total_mu / 1000)
    assert len(plan.checks) == 8 and plan.status == "optimal"


def test_more_beams_never_make_the_optimum_worse(mini_patient):
    proto = Protocol(penalties=default_protocol(60.0).penalties, max_rounds=1)
    opt = FluenceOptimizer(mini_patient, proto)
    few = opt.solve([1, 3, 5]).objective
    more = opt.solve([1, 3, 5, 7]).objective
    everything = opt.solve(list(range(1, 9))).objective
    assert everything <= more * (1 + 1e-6) and more <= few * (1 + 1e-6)


def test_escalation_raises_the_failing_structures_penalty(mini_patient):
    opt = FluenceOptimizer(mini_patient)
    new = opt._escalate(opt.protocol, {"Ribs", "Lungs-GTV"})
    old = {(p.structure, p.kind): p for p in opt.protocol.penalties}
    for p in new.penalties:
        o = old[p.structure, p.kind]
        if p.structure in ("Ribs", "Right Lung", "Left Lung"):
            assert p.weight == 5 * o.weight and p.threshold_gy == pytest.approx(0.9 * o.threshold_gy)
        else:
            assert p == o


def test_bad_inputs_are_named(mini_patient):
    with pytest.raises(ValueError, match="backend"):
        Protocol(penalties=(), backend="ipopt")
    with pytest.raises(ValueError, match="not beam nodes"):
        FluenceOptimizer(mini_patient).solve([0, 1])


def test_same_beams_same_dose_and_dvh_columns(mini_patient):
    """Reproducibility of the plan-quality stage: same beams (in any order) -> bit-identical
    dose and DVH metrics, from a fresh optimizer each time."""
    a_opt, b_opt = FluenceOptimizer(mini_patient), FluenceOptimizer(mini_patient)
    a, b = a_opt.solve([1, 3, 5]), b_opt.solve([5, 1, 3])
    assert np.array_equal(a.dose_gy, b.dose_gy) and a.total_mu == b.total_mu
    assert a_opt.metrics(a.dose_gy) == b_opt.metrics(b.dose_gy)


def test_clarabel_certifies_the_lbfgs_optimum(mini_patient):
    """The same FMO problem (volume-weighted penalties, MU limits, smoothing) solved by the
    conic interior-point path: L-BFGS-B's objective lies within 0.1 % of Clarabel's."""
    base = default_protocol(60.0)
    objs = {}
    for backend in ("lbfgs", "clarabel"):
        opt = FluenceOptimizer(mini_patient, replace(base, backend=backend, max_rounds=1))
        plan = opt.solve([1, 3, 5, 7])
        assert plan.status == "optimal", (backend, plan.status)
        objs[backend] = plan.objective
    assert objs["lbfgs"] == pytest.approx(objs["clarabel"], rel=1e-3)
    assert objs["lbfgs"] >= objs["clarabel"] * (1 - 1e-4)  # a local method cannot beat the optimum


def test_per_node_mu_limit_binds(mini_patient):
    tight = replace(default_protocol(60.0), max_mu_per_node=1.0, max_rounds=1)
    opt = FluenceOptimizer(mini_patient, tight)
    plan = opt.solve([1, 3, 5])
    x = plan.weights / plan.normalization  # the solve's beamlet MU, before D95 scaling
    assert x.max() <= 1.0 * 5 * (1 + 1e-9)  # per fraction x 5 fractions
