"""``highs``, the generic-MIP peer: optimal on the small exact cases (brute force decides, open
and closed paths, forbidden edges, several K), subtours cut in rounds, a wall-clock solver that
refuses work budgets, and a solver-reported bound kept apart from the certified ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

import solvers  # noqa: F401  (registers every solver)
from ckboo.bounds.pair_lp import MAX_BEAMS, pair_program, sequence_point
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver, solver_names
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.runner.run import default_solver_names
from tests.ckboo.bounds.test_solver_free import CASES, _small, brute_force_optimum

WALL = Stop(time_limit_s=30.0)


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES)
def test_optimal_on_the_small_exact_cases(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    sol = make_solver("highs").solve(inst, WALL, 0)
    if not math.isfinite(opt):
        assert sol.status == "infeasible" and sol.sequence is None
        return
    assert sol.status == "optimal", sol.extras
    assert sol.objective == pytest.approx(opt, rel=1e-9, abs=1e-12)
    assert sol.objective == evaluate(inst, sol.sequence).total
    assert sol.extras["solver_bound"] <= sol.objective + 1e-12


def test_subtours_are_cut_in_rounds_until_one_path_is_left():
    rounds = []
    for c in CASES:
        inst = _small(*c)
        if not math.isfinite(brute_force_optimum(inst)):
            continue
        sol = make_solver("highs").solve(inst, WALL, 0)
        rounds.append(sol.extras.get("rounds", 0))
        if sol.extras.get("subtour_cuts", 0):
            assert sol.extras["rounds"] >= 2 and sol.status == "optimal"
    assert max(rounds) >= 2  # some first answer held a subtour: the loop is exercised


def test_a_100_node_instance_under_a_short_wall_limit_answers_in_time():
    inst = random_instance(5, GeneratorConfig(n_beam_nodes=100, n_beams=25))
    sol = make_solver("highs").solve(inst, Stop(time_limit_s=8.0), 0)
    assert sol.wall_time_s < 8.0 + 2.0  # HiGHS checks its clock between its own steps
    assert sol.sequence is not None and len(sol.sequence) == 25
    assert sol.objective == evaluate(inst, sol.sequence).total
    assert sol.extras["solver_bound"] <= sol.objective


def test_work_budgets_are_refused_with_the_reason():
    inst = _small(*CASES[0])
    for stop in (Stop(max_stall=10), Stop(max_iterations=3), Stop(deterministic_time=1.0)):
        with pytest.raises(ValueError, match="highs: .*time_limit_s"):
            make_solver("highs").solve(inst, stop, 0)
    sol = make_solver("highs").solve(inst, Stop(time_limit_s=10.0, max_iterations=1), 0)
    assert sol.extras["rounds"] <= 1  # max_iterations caps the rounds beside a wall limit


def test_its_bound_is_the_solvers_own_and_never_a_certified_one():
    """The proven gap of every table reads ``extras['bound']`` (cpsat's) and the certified bounds;
    HiGHS's dual bound is only ever reported apart, as what the solver says."""
    sol = make_solver("highs").solve(_small(*CASES[4]), WALL, 0)
    assert "bound" not in sol.extras and "gap" not in sol.extras
    assert "not certified" in sol.extras["solver_bound_source"]


def test_above_the_pair_models_size_it_says_so():
    inst = random_instance(0, GeneratorConfig(n_beam_nodes=MAX_BEAMS + 5, n_beams=5))
    sol = make_solver("highs").solve(inst, Stop(time_limit_s=5.0), 0)
    assert sol.status == "unknown" and sol.sequence is None and str(MAX_BEAMS) in sol.extras["reason"]


def test_registered_but_not_in_the_default_work_budget_run():
    assert "highs" in solver_names() and "highs" not in default_solver_names()
    assert "cpsat" in default_solver_names()


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES[::5])
def test_a_sequences_point_satisfies_the_model_at_its_objective(seed, nb, N, K, rh, nf):
    """The MIP start each round gets: feasible for every row, of cost c'v = the objective where
    legs are symmetric (these cases' are)."""
    inst = _small(seed, nb, N, K, rh, nf)
    sol = make_solver("ils").solve(inst, make_solver("ils").default_stop, 0)
    if sol.sequence is None or N == 1:
        pytest.skip("infeasible, or one beam (enumerated, no point)")
    c, A, lo, hi, lay = pair_program(inst)
    v = sequence_point(inst, lay, list(sol.sequence))
    assert set(np.unique(v)) <= {0.0, 1.0}
    Av = A @ v
    assert np.all(Av >= lo - 1e-9) and np.all(Av <= hi + 1e-9)
    assert float(c @ v) == pytest.approx(sol.objective, rel=1e-12, abs=1e-12)
