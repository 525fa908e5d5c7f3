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


def _solve_once(patient, proto, beams, from_zero=False):
    """One round; ``from_zero`` builds the Clarabel path's first working set from the plan x = 0
    itself (no predictor)."""
    if from_zero:
        proto = replace(proto, predictor_iter=0)
    opt = FluenceOptimizer(patient, replace(proto, max_rounds=1))
    cols, _ = opt.beam_columns(beams)
    x, status = opt._solve_once(cols, opt.protocol, np.zeros(cols.size) if from_zero else None)
    return opt, x, status


def test_clarabel_working_set_reaches_the_full_problems_optimum(mini_patient):
    """The working set drops rows whose terms vanish; the optimum must be the full problem's.
    A margin this large puts every row in the first working set: the full problem itself."""
    base = replace(default_protocol(60.0), backend="clarabel")
    beams = [1, 3, 5, 7]
    ws, x_ws, s_ws = _solve_once(mini_patient, base, beams)
    full, x_full, s_full = _solve_once(mini_patient, replace(base, working_set_margin=1e9), beams)
    assert s_ws == s_full == "optimal"
    assert full.last_stats["working_terms"] == [full.last_stats["total_terms"]]
    assert ws.last_stats["working_terms"][-1] < full.last_stats["working_terms"][0]
    # accepted within working_set_tol (+ Clarabel's gap) of the full optimum, as certified
    assert ws.last_stats["certified_gap"] <= base.working_set_tol + 1e-6
    # the lower bound is one: below the full problem's optimum and below what L-BFGS-B reaches
    bound = ws.last_stats["lower_bound"]
    assert bound <= full.last_objective
    lb, _, _ = _solve_once(mini_patient, replace(base, backend="lbfgs"), beams)
    assert bound <= lb.last_objective <= bound * (1 + 1e-3)  # certified within 0.1 %
    assert ws.last_objective == pytest.approx(full.last_objective, rel=base.working_set_tol + 1e-6)


def test_clarabel_working_set_grows_from_a_bad_start_until_nothing_omitted_is_active(mini_patient):
    """From x = 0 only the target's under-dose rows are active: the first working set has no
    over-dose row, Clarabel's answer overdoses rows it did not see, they join, and the loop
    ends at the full problem's optimum with no omitted row active."""
    base = replace(default_protocol(60.0), backend="clarabel")
    beams = [1, 3, 5, 7]
    opt, x, status = _solve_once(mini_patient, base, beams, from_zero=True)
    assert status == "optimal"
    assert opt.last_stats["rounds"] >= 2
    sizes = opt.last_stats["working_terms"]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1]
    ref, _, _ = _solve_once(mini_patient, replace(base, working_set_margin=1e9), beams)
    assert opt.last_objective == pytest.approx(ref.last_objective, rel=base.working_set_tol + 1e-6)


def test_clarabel_working_set_keeps_omitted_hard_limits(mini_patient):
    """A hard target maximum below the unconstrained plan's, from x = 0 (no row near the limit
    there, so the first working set holds none of them): every row must still meet it."""
    base = replace(default_protocol(60.0), backend="clarabel")
    beams = [1, 3, 5, 7]
    free, x_free, _ = _solve_once(mini_patient, base, beams)
    cols, _ = free.beam_columns(beams)
    dose = mini_patient.dose.dose(x_free, cols) / 100.0
    target = free.rows_excl["Target"].rows
    limit = 0.97 * float(dose[target].max())
    capped, x, status = _solve_once(mini_patient, replace(base, hard_max_gy={"Target": limit}), beams,
                                    from_zero=True)
    assert capped.last_stats["rounds"] >= 2
    assert status == "optimal"
    dose = mini_patient.dose.dose(x, cols) / 100.0
    assert float(dose[target].max()) <= limit * (1 + 1e-5)
    assert capped.last_objective >= free.last_objective


def test_voxel_sample_is_even_and_stable():
    """About k voxels, spread through the structure, and one voxel more or less changes at most
    one sampled voxel (what keeps an imported copy of a patient on the same plan), unless the
    count crosses a step of the lattice (here 31 steps of 1,000: at 31,000 and 29,000)."""
    from ckboo.planning.fmo import _sample

    shape = (60, 80, 50)
    rng = np.random.default_rng(0)
    voxels = np.sort(rng.choice(np.prod(shape), 30_500, replace=False))
    picked = voxels[_sample(voxels, 1000, shape)]
    assert 600 <= picked.size <= 1400
    i = np.unravel_index(picked, shape)[0]
    assert np.histogram(i, bins=6, range=(0, 60))[0].min() > 0.6 * picked.size / 6  # even in x
    fewer = np.delete(voxels, 12_345)
    again = fewer[_sample(fewer, 1000, shape)]
    assert len(np.setxor1d(picked, again)) <= 1
    assert _sample(voxels[:500], 1000, shape).size == 500  # small structures: every voxel
