import time

import pytest

import solvers  # noqa: F401
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.rl.checkpoint import save_checkpoint
from ckboo.rl.model import ModelConfig, QNetwork


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt",
                           QNetwork(ModelConfig(dim=16, heads=2, layers=1, ffn=32)))


@pytest.mark.parametrize("nodes, N", [(20, 5), (91, 25), (150, 25)])
def test_dqn_solvers_return_feasible_sequences_of_any_size(ckpt, nodes, N):
    inst = random_instance(nodes, GeneratorConfig(n_beam_nodes=nodes, n_beams=N))
    for name, params in (("dqn", {"checkpoint": ckpt}), ("dqn-search", {"checkpoint": ckpt}),
                         ("heuristic-ls", {})):
        s = make_solver(name, **params).solve(inst, seed=0)
        assert s.status == "feasible" and len(s.sequence) == N
        assert s.breakdown == evaluate(inst, s.sequence)


def test_search_and_polish_never_worse_than_their_starts(ckpt):
    inst = random_instance(4, GeneratorConfig(n_beam_nodes=50, n_beams=12))
    greedy = make_solver("dqn", checkpoint=ckpt, reorder=False).solve(inst, seed=0)
    search = make_solver("dqn-search", checkpoint=ckpt).solve(inst, seed=0)
    assert search.objective <= search.extras["rollout_objective"] <= greedy.objective + 1e-12
    hls = make_solver("heuristic-ls").solve(inst, seed=0)
    assert hls.objective <= hls.extras["start_objective"]
    again = make_solver("dqn-search", checkpoint=ckpt).solve(inst, seed=0)
    assert again.sequence == search.sequence  # deterministic given the seed


def test_augmented_dqn_is_the_best_of_its_copies_and_never_worse_than_dqn(ckpt):
    inst = random_instance(6, GeneratorConfig(n_beam_nodes=60, n_beams=12))
    one = make_solver("dqn", checkpoint=ckpt).solve(inst, seed=0)
    aug = make_solver("dqn", checkpoint=ckpt, augment=8).solve(inst, seed=0)
    assert aug.status == "feasible" and aug.breakdown == evaluate(inst, aug.sequence)
    assert aug.extras["identity_objective"] == pytest.approx(one.objective, rel=1e-12)
    assert aug.objective <= one.objective + 1e-12
    again = make_solver("dqn", checkpoint=ckpt, augment=8).solve(inst, seed=3)
    assert again.sequence == aug.sequence  # no randomness: the maps are fixed
    with pytest.raises(ValueError, match="augment"):
        make_solver("dqn", checkpoint=ckpt, augment=0)


@pytest.mark.parametrize("augment", [1, 4])
def test_reordered_dqn_keeps_the_networks_beams_and_never_travels_further(ckpt, augment):
    inst = random_instance(8, GeneratorConfig(n_beam_nodes=60, n_beams=15))
    plain = make_solver("dqn", checkpoint=ckpt, augment=augment, reorder=False).solve(inst, seed=0)
    re = make_solver("dqn", checkpoint=ckpt, augment=augment, reorder=True).solve(inst, seed=0)
    assert re.status == "feasible" and re.breakdown == evaluate(inst, re.sequence)
    assert re.objective <= plain.objective + 1e-12
    one = make_solver("dqn", checkpoint=ckpt, reorder=False).solve(inst, seed=0)
    assert re.extras["rollout_objective"] == pytest.approx(one.objective, rel=1e-12)
    # the plain rollout is recomputable from the exported row, not only stated
    rollout = [int(v) for v in re.extras["rollout_sequence"].split()]
    assert evaluate(inst, rollout).total == re.extras["rollout_objective"]
    assert tuple(rollout) == one.sequence
    if augment == 1:  # the set is the rollout's; only the order (so the travel) changes
        assert sorted(re.sequence) == sorted(plain.sequence)
        assert re.breakdown.dose == pytest.approx(plain.breakdown.dose)
        assert re.breakdown.distance <= plain.breakdown.distance + 1e-12
    with pytest.raises(ValueError, match="reorder"):
        make_solver("dqn", checkpoint=ckpt, reorder="yes")


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    from ckboo.rl.checkpoint import CheckpointError

    inst = random_instance(1, GeneratorConfig(n_beam_nodes=20, n_beams=5))
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        make_solver("dqn", checkpoint=tmp_path / "none.pt").solve(inst, seed=0)


def test_wall_limit_counts_the_decoding():
    """1000 nodes: the greedy decode takes seconds; a 0.3 s limit is honored within 10 % + 0.5 s."""
    from ckboo.core.stop import Stop

    inst = random_instance(2, GeneratorConfig(n_beam_nodes=1000, n_beams=50))
    for name in ("dqn", "dqn-search"):
        solver = make_solver(name)  # loading the checkpoint is not part of a solve
        t0 = time.perf_counter()
        s = solver.solve(inst, Stop(time_limit_s=0.3), 0)
        assert time.perf_counter() - t0 <= 1.1 * 0.3 + 0.5
        assert s.status == "unknown" and "wall limit" in s.extras["reason"]
