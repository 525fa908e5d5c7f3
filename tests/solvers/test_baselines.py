import itertools

import numpy as np
import pytest

import solvers  # noqa: F401
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import UnknownSolverError, make_solver, solver_names
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from solvers.clinical import serpentine_order
from tests.conftest import tiny_dict

OPTIMIZERS = ["heuristic", "random"]


def test_registry_lists_optimizers_before_references():
    names = solver_names()
    assert set(OPTIMIZERS) <= set(names) and names[-1] == "clinical"
    with pytest.raises(UnknownSolverError, match="registered: "):
        make_solver("gurobi")


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_feasible_right_length_and_deterministic(name, small_random):
    a = make_solver(name).solve(small_random, Stop(time_limit_s=5), 3)
    b = make_solver(name).solve(small_random, Stop(time_limit_s=5), 3)
    assert a.status == "feasible" and len(a.sequence) == small_random.n_beams
    assert len(set(a.sequence)) == small_random.n_beams and small_random.home not in a.sequence
    assert a.sequence == b.sequence and a.objective == b.objective
    assert a.breakdown == evaluate(small_random, a.sequence)


def test_random_reports_best_mean_worst(small_random):
    s = make_solver("random").solve(small_random, Stop(time_limit_s=5), 0)
    x = s.extras
    assert x["n_samples"] == 50
    assert x["best"] <= x["mean"] <= x["worst"] and x["best"] < x["worst"]
    assert s.objective == x["best"]
    other = make_solver("random").solve(small_random, Stop(time_limit_s=5), 1)
    assert other.sequence != s.sequence


def test_heuristic_follows_the_known_greedy_choices():
    d = tiny_dict()
    d["dose"]["A"][3] = 0.0  # beam 3 now has dose score 0: the cheapest first step
    inst = Instance.from_dict(d)
    # all beams are equidistant from home; step 1 takes beam 3 (cost sqrt5/2 + 0); step 2 from 3:
    # beam 1 costs 1 + 1 + 0.25 against beam 2's 0.707 + 1.25 + 0.5 (same return leg)
    assert make_solver("heuristic").solve(inst, Stop(time_limit_s=1), 0).sequence == (3, 1)
    # with one candidate only: the first of the equidistant beams, then the nearest one (2)
    assert make_solver("heuristic", n_nearest=1).solve(inst, Stop(time_limit_s=1), 0).sequence == (1, 2)


def test_heuristic_beats_random_on_average():
    insts = [random_instance(100 + i, GeneratorConfig(n_beam_nodes=40, n_beams=10))
             for i in range(5)]
    h = np.mean([make_solver("heuristic").solve(i, Stop(time_limit_s=5), 0).objective for i in insts])
    r = np.mean([make_solver("random").solve(i, Stop(time_limit_s=5), 0).objective for i in insts])
    assert h < r


def _with_forbidden(inst: Instance, frac: float, seed: int) -> Instance:
    rng = np.random.default_rng(seed)
    edges = [list(e) for e in itertools.combinations(range(inst.n_nodes), 2) if rng.random() < frac]
    return inst.with_changes(forbidden=edges)


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_forbidden_edges_are_avoided(name, small_random):
    inst = _with_forbidden(small_random, 0.6, seed=1)
    s = make_solver(name).solve(inst, Stop(time_limit_s=5), 0)
    assert s.status == "feasible"
    assert evaluate(inst, s.sequence).feasible


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_infeasible_instances_are_reported_not_raised(name, tiny_data):
    # every beam is reachable from home only: no two beams may follow each other (the load-time
    # degree check proves it)
    tiny_data["forbidden"] = [[1, 2], [1, 3], [2, 3]]
    s = make_solver(name).solve(Instance.from_dict(tiny_data), Stop(time_limit_s=1), 0)
    assert s.status == "infeasible" and s.sequence is None and "fewer than two" in s.extras["reason"]
    # an open path through all three beams, where node 3 touches only home: every cheap check
    # passes and the exhaustive search proves it
    open_path = {**tiny_data, "forbidden": [[1, 3], [2, 3]], "n_beams": 3, "return_home": False}
    s = make_solver(name).solve(Instance.from_dict(open_path), Stop(time_limit_s=1), 0)
    assert s.status == "infeasible" and s.sequence is None and "exhaustive" in s.extras["reason"]
    tiny_data["forbidden"] = [[0, 1], [0, 2], [0, 3]]
    s = make_solver(name).solve(Instance.from_dict(tiny_data), Stop(time_limit_s=1), 0)
    assert s.status == "infeasible" and "reachable" in s.extras["reason"]


def test_clinical_uses_given_order_or_serpentine(tiny_data, small_random):
    tiny_data["clinical_order"] = [3, 1, 2]
    s = make_solver("clinical").solve(Instance.from_dict(tiny_data), Stop(time_limit_s=1), 0)
    assert s.sequence == (3, 1, 2) and s.status == "reference"
    order = serpentine_order(small_random)
    assert sorted(order) == small_random.beam_nodes.tolist()
    s2 = make_solver("clinical").solve(small_random, Stop(time_limit_s=1), 0)
    assert list(s2.sequence) == order and s2.breakdown.n_nodes == small_random.n_nodes - 1


def test_serpentine_is_shorter_than_a_random_full_tour():
    inst = random_instance(9)
    serp = evaluate(inst, serpentine_order(inst), full_length=False).arm_distance_mm
    rnd = evaluate(inst, np.random.default_rng(0).permutation(inst.beam_nodes).tolist(),
                   full_length=False).arm_distance_mm
    assert serp < 0.5 * rnd


def test_clinical_order_over_forbidden_edge_is_infeasible(tiny_data):
    tiny_data["clinical_order"] = [1, 2, 3]
    tiny_data["forbidden"] = [[2, 3]]
    s = make_solver("clinical").solve(Instance.from_dict(tiny_data), Stop(time_limit_s=1), 0)
    assert s.status == "infeasible" and s.sequence is None
