"""The OR-Tools routing peer: a valid sequence scored by the one evaluator, deterministic under
its work budget, forbidden edges and open paths respected, blind to the spread term."""

from __future__ import annotations

import pytest

import solvers  # noqa: F401  (registers every solver)
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance


@pytest.fixture(scope="module")
def inst():
    return random_instance(5, GeneratorConfig(n_beam_nodes=30, n_beams=8))


def test_visits_exactly_n_beams_and_is_scored_with_the_full_objective(inst):
    sol = make_solver("routing").solve(inst, Stop(max_iterations=30))
    assert sol.status == "feasible" and len(set(sol.sequence)) == inst.n_beams
    b = evaluate(inst, sol.sequence)
    assert sol.objective == b.total and b.spread > 0
    # what it optimized is travel + dose only: its own objective omits the spread term
    assert sol.extras["routing_objective"] == pytest.approx(b.distance + b.dose, abs=1e-4)
    assert sol.extras["sees_spread"] is False


def test_work_budget_is_deterministic(inst):
    s = make_solver("routing")
    assert s.solve(inst, Stop(max_iterations=30)).sequence == s.solve(inst, Stop(max_iterations=30)).sequence


@pytest.mark.parametrize("return_home", [True, False])
def test_forbidden_edges_and_open_paths(inst, return_home):
    home = inst.home
    forbidden = [[home, int(b)] for b in inst.beam_nodes[:10]] + [[1, 2], [3, 4]]
    case = inst.with_changes(forbidden=forbidden, return_home=return_home)
    sol = make_solver("routing").solve(case, Stop(max_iterations=30))
    assert sol.status == "feasible" and evaluate(case, sol.sequence).feasible
    assert sol.sequence[0] not in set(inst.beam_nodes[:10].tolist())
    if return_home:
        assert sol.sequence[-1] not in set(inst.beam_nodes[:10].tolist())


def test_wall_limit_counts_model_building(inst):
    import time

    t0 = time.perf_counter()
    sol = make_solver("routing").solve(inst, Stop(time_limit_s=0.5))
    assert time.perf_counter() - t0 <= 0.5 * 1.1 + 0.3 and sol.status in ("feasible", "unknown")


@pytest.mark.parametrize("stop", [Stop(max_stall=5), Stop(deterministic_time=1.0), Stop()])
def test_a_stop_it_cannot_honour_is_refused_by_name(inst, stop):
    with pytest.raises(ValueError, match="routing: "):
        make_solver("routing").solve(inst, stop)


def test_a_search_that_cannot_reach_its_solution_limit_still_ends(tmp_path, monkeypatch):
    """A 5-node fuzz instance with most arcs forbidden: guided local search finds every route
    and then never a new one, so 100 solutions are never reached. Without a wall limit in the
    stop, the safety cap ends it, and the row says it stopped on time."""
    import json
    import random

    import solvers.routing as routing
    from ckboo.core.instance import load_instance
    from ckboo.core.objective import evaluate
    from ckboo.core.registry import make_solver
    from ckboo.data.fuzz import TINY, mutated_file

    path = tmp_path / "m.json"
    path.write_bytes(mutated_file(json.loads(json.dumps(TINY)), random.Random(33)))
    inst = load_instance(path)
    monkeypatch.setattr(routing, "SAFETY_CAP_S", 1.0)
    solver = make_solver("routing")
    sol = solver.solve(inst, solver.default_stop, seed=0)
    assert sol.wall_time_s < 5.0
    assert sol.extras.get("stopped_by") == "time"
    assert sol.objective == evaluate(inst, sol.sequence).total
