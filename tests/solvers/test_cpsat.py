"""CP-SAT against independent exhaustive enumeration and a Held-Karp TSP."""

import itertools
import math
import time

import numpy as np
import pytest

import solvers  # noqa: F401
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from solvers.cpsat import MAX_EXACT_BEAM_NODES

TOL = 1e-4  # coefficients are floored at 1e-6 per unit: <= ~30 terms here


def brute_force(inst: Instance) -> float:
    """Min over all subsets of dose + spread + the best order (all permutations, vectorized)."""
    n = inst.n_nodes
    D = np.where(inst.allowed, inst.dist, np.inf)
    best = np.inf
    N = inst.n_beams
    for subset in itertools.combinations(inst.beam_nodes.tolist(), N):
        sub = np.array(subset)
        fixed = inst.beam_score[sub].sum() + np.triu(inst.spread[np.ix_(sub, sub)], 1).sum()
        if fixed >= best:
            continue
        P = np.array(list(itertools.permutations(subset)))
        cost = D[inst.home, P[:, 0]] + D[P[:, :-1], P[:, 1:]].sum(axis=1)
        if inst.return_home:
            cost = cost + D[P[:, -1], inst.home]
        best = min(best, fixed + cost.min())
    assert n > 0
    return best


def held_karp(inst: Instance) -> float:
    """Shortest tour from home through all beams (and back when return_home), by DP."""
    beams = inst.beam_nodes.tolist()
    m = len(beams)
    d = inst.dist
    dp = {(1 << k, k): d[inst.home, beams[k]] for k in range(m)}
    for size in range(2, m + 1):
        for combo in itertools.combinations(range(m), size):
            mask = sum(1 << k for k in combo)
            for k in combo:
                prev = mask & ~(1 << k)
                dp[mask, k] = min(dp[prev, j] + d[beams[j], beams[k]] for j in combo if j != k)
    full = (1 << m) - 1
    back = [d[beams[k], inst.home] if inst.return_home else 0.0 for k in range(m)]
    return min(dp[full, k] + back[k] for k in range(m))


def _forbid(inst: Instance, frac: float, seed: int) -> Instance:
    rng = np.random.default_rng(seed)
    edges = [list(e) for e in itertools.combinations(range(inst.n_nodes), 2) if rng.random() < frac]
    return inst.with_changes(forbidden=edges)


CASES = [
    # (seed, beam nodes, N, K, forbidden fraction, return_home)
    (1, 10, 4, 0.002, 0.0, True),
    (2, 12, 5, 0.0, 0.0, True),
    (3, 11, 5, 0.02, 0.0, False),
    (4, 12, 6, 0.002, 0.3, True),
    (5, 13, 4, 0.05, 0.4, False),
    (6, 13, 6, 0.0, 0.2, True),
]


def _case(seed, nodes, N, K, frac, ret) -> Instance:
    inst = random_instance(seed, GeneratorConfig(n_beam_nodes=nodes, n_beams=N, spread_K=K,
                                                 return_home=ret))
    return _forbid(inst, frac, seed) if frac else inst


@pytest.mark.parametrize("case", CASES, ids=[f"seed{c[0]}-n{c[1]}-N{c[2]}-K{c[3]}-f{c[4]}-r{c[5]}"
                                             for c in CASES])
@pytest.mark.parametrize("formulation,hint", [("circuit", False), ("circuit", True), ("lazy", True)])
def test_optimal_equals_enumeration(case, formulation, hint):
    """With a warm start, the model is also reduced by the pair LP's reduced-cost fixing: it must
    still prove the enumerated optimum."""
    inst = _case(*case)
    opt = brute_force(inst)
    s = make_solver("cpsat", formulation=formulation, hint=hint).solve(
        inst, Stop(time_limit_s=60), 0)
    if hint:
        assert "fixed" in s.extras and "pair-lp" in s.extras["relaxations"]
    assert s.status == "optimal"
    assert s.objective == pytest.approx(opt, abs=TOL)
    assert evaluate(inst, s.sequence).feasible
    assert s.extras["bound"] <= s.objective + 1e-12
    assert s.extras["bound"] >= opt - TOL and s.extras["gap"] < 1e-4


def test_k0_all_beams_is_the_tsp_optimum():
    inst = random_instance(8, GeneratorConfig(n_beam_nodes=10, n_beams=10, spread_K=0.0))
    zero = {k: (list(v) if k == "Target" else [0.0] * inst.n_nodes)
            for k, v in inst.to_dict()["dose"].items()}
    inst = inst.with_changes(dose=zero)
    tsp = held_karp(inst)
    for formulation in ("circuit", "lazy"):
        s = make_solver("cpsat", formulation=formulation, hint=False).solve(inst, Stop(time_limit_s=60), 0)
        assert s.status == "optimal" and s.objective == pytest.approx(tsp, abs=TOL)


def test_infeasible_is_reported():
    inst = random_instance(9, GeneratorConfig(n_beam_nodes=6, n_beams=3))
    edges = [[a, b] for a, b in itertools.combinations(range(1, 7), 2)]  # beams never adjacent
    inst = inst.with_changes(forbidden=edges)
    for formulation in ("circuit", "lazy"):
        for hint in (True, False):
            s = make_solver("cpsat", formulation=formulation, hint=hint).solve(
                inst, Stop(time_limit_s=10), 0)
            assert s.status == "infeasible" and s.sequence is None


def test_time_limit_honored_and_bound_below_objective():
    inst = random_instance(10)  # 100 nodes, N = 25: far from provable in 3 s
    for formulation in ("circuit", "lazy"):
        t0 = time.perf_counter()
        s = make_solver("cpsat", formulation=formulation).solve(inst, Stop(time_limit_s=3.0), 0)
        wall = time.perf_counter() - t0
        assert wall <= 1.1 * 3.0 + 0.5, f"{formulation} took {wall:.2f} s for a 3 s limit"
        assert s.status == "feasible" and evaluate(inst, s.sequence).feasible
        assert s.extras["bound"] <= s.objective and 0 <= s.extras["gap"] <= 1


def test_solver_parameters_are_checked():
    with pytest.raises(ValueError, match="formulation"):
        make_solver("cpsat", formulation="mtz")


def test_model_building_counts_against_the_wall_limit():
    """300 beam nodes, the largest exact model: the z variables alone are ~45,000; building
    used to run past any limit, and CP-SAT's load and presolve of it past its own (a 3 s limit
    took 4.05 s in CI). At 6 s the search starts, on what the build left it."""
    inst = random_instance(3, GeneratorConfig(n_beam_nodes=MAX_EXACT_BEAM_NODES, n_beams=25))
    for formulation, limit in (("circuit", 1.0), ("circuit", 3.0), ("lazy", 3.0), ("circuit", 6.0)):
        t0 = time.perf_counter()
        s = make_solver("cpsat", formulation=formulation).solve(inst, Stop(time_limit_s=limit), 0)
        wall = time.perf_counter() - t0
        assert wall <= 1.1 * limit + 0.5, f"{wall:.2f} s for a {limit} s limit"
        assert s.extras["stopped_by"] == "time"
        assert s.status in ("feasible", "unknown")  # the warm start, if it finished in time


def test_work_budget_is_deterministic_for_any_worker_count():
    inst = random_instance(11, GeneratorConfig(n_beam_nodes=60, n_beams=15))
    stop = Stop(deterministic_time=0.5)
    runs = [make_solver("cpsat", workers=w).solve(inst, stop, 0) for w in (1, 2, 2)]
    assert {(r.sequence, r.extras["bound"]) for r in runs} == {(runs[0].sequence, runs[0].extras["bound"])}
    assert runs[0].extras["search"] == "interleaved"


def test_anytime_profile_records_the_certified_bound_then_cpsat_progress():
    from ckboo.bounds.solver_free import instance_bound

    inst = random_instance(4, GeneratorConfig(n_beam_nodes=30, n_beams=8))
    sol = make_solver("cpsat", profile=True).solve(inst, Stop(time_limit_s=5.0), 0)
    prof = sol.extras["profile"]
    times = [t for t, _, _ in prof]
    assert times == sorted(times) and {w for _, w, _ in prof} == {"incumbent", "bound"}
    first_bound = next(v for _, w, v in prof if w == "bound")
    assert first_bound == instance_bound(inst).value
    assert max(v for _, w, v in prof if w == "bound") <= sol.objective + 1e-6


def test_reduced_cost_fixing_shrinks_the_model_and_keeps_the_optimum():
    """On a 40-node instance the pair LP closes most of the gap: fixing drops many edges, and the
    search on what is left still ends at the enumeration-free reference (no fixing)."""
    inst = random_instance(601, GeneratorConfig(n_beam_nodes=40, n_beams=6))
    stop = Stop(deterministic_time=20.0)
    fixed = make_solver("cpsat").solve(inst, stop, 0)
    plain = make_solver("cpsat", fixing=False).solve(inst, stop, 0)
    assert fixed.extras["fixed"]["edges_out"] > 0 and "fixed" not in plain.extras
    assert fixed.status == plain.status == "optimal"
    assert fixed.objective == pytest.approx(plain.objective, abs=TOL)


def test_relaxation_choice_and_the_sdp_under_a_long_wall_limit():
    inst = random_instance(4, GeneratorConfig(n_beam_nodes=30, n_beams=8))
    qcr = make_solver("cpsat", relaxation="qcr").solve(inst, Stop(deterministic_time=0.5), 0)
    assert set(qcr.extras["relaxations"]) <= {"qcr", "combinatorial"} and "fixed" in qcr.extras
    sdp = make_solver("cpsat", relaxation="sdp").solve(inst, Stop(deterministic_time=0.5), 0)
    assert {"pair-lp", "pair-sdp"} <= set(sdp.extras["relaxations"])
    assert sdp.extras["relaxations"]["pair-sdp"] <= sdp.objective + 1e-9
    scs = make_solver("cpsat", relaxation="sdp-scs").solve(inst, Stop(deterministic_time=0.5), 0)
    found = scs.extras["relaxations"]
    assert found["pair-sdp-scs"] >= found["pair-lp"] - 1e-6
    assert found["pair-sdp-scs"] <= scs.objective + 1e-9 and "fixed" in scs.extras
    with pytest.raises(ValueError, match="relaxation"):
        make_solver("cpsat", relaxation="gurobi")


def test_the_scs_sdp_keeps_to_a_short_wall_limit():
    """SCS runs on its own clock: on a 100-node instance (40 s of SDP at the work budget) a
    10 s limit holds, with a certified SDP bound from the rounds that fit."""
    inst = random_instance(10)
    t0 = time.perf_counter()
    s = make_solver("cpsat", relaxation="sdp-scs").solve(inst, Stop(time_limit_s=10.0), 0)
    wall = time.perf_counter() - t0
    assert wall <= 1.1 * 10.0 + 0.5, f"{wall:.2f} s for a 10 s limit"
    assert s.objective >= s.extras["relaxations"].get("pair-sdp-scs", -math.inf)


def test_the_sdp_is_skipped_when_too_little_time_is_left():
    """Clarabel's set-up is not interruptible: under a short wall limit the SDP must not start,
    or the limit would be overrun by its set-up alone."""
    inst = random_instance(10)  # 100 nodes
    t0 = time.perf_counter()
    s = make_solver("cpsat", relaxation="sdp").solve(inst, Stop(time_limit_s=5.0), 0)
    wall = time.perf_counter() - t0
    assert wall <= 1.1 * 5.0 + 0.5, f"{wall:.2f} s for a 5 s limit"
    assert "pair-sdp" not in s.extras["relaxations"] and "pair-lp" in s.extras["relaxations"]
