"""The nco solvers: feasible answers at any size and with forbidden edges, the polish never worse
than its start, wall limits honored, the out-of-domain warning where it belongs."""

import time

import numpy as np
import pytest

import solvers  # noqa: F401
from ckboo.core.instance import load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.registry import make_solver
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.data.nco_family import NCO_FAMILY, nco_family_instance, nco_held_out_instances
from ckboo.nco.checkpoint import load_nco, save_nco
from ckboo.nco.decode import rollouts
from ckboo.nco.model import NcoConfig, make_policy
from ckboo.nco.reduced import Problem
from ckboo.training.train_nco import training_domain
from solvers.local_search import TourState


@pytest.fixture(scope="module", params=["heavy", "light"])
def ckpt(tmp_path_factory, request):
    net = make_policy(NcoConfig(dim=16, heads=2, layers=1, ffn=32, window=24, decoder=request.param))
    return save_nco(tmp_path_factory.mktemp("ck") / "tiny.pt", net,
                    domain=training_domain(NCO_FAMILY, [], sample=20))


@pytest.mark.parametrize("nodes, N", [(20, 5), (91, 25), (150, 40)])
def test_nco_solvers_return_feasible_sequences(ckpt, nodes, N):
    inst = random_instance(nodes, GeneratorConfig(n_beam_nodes=nodes, n_beams=N))
    for name, params in (("nco", {}), ("nco", {"starts": 3}), ("nco", {"reorder": True}),
                         ("nco-search", {})):
        s = make_solver(name, checkpoint=ckpt, **params).solve(inst, seed=0)
        assert s.status == "feasible" and len(s.sequence) == N
        assert s.breakdown == evaluate(inst, s.sequence)


def test_forbidden_edges_are_respected(ckpt):
    for seed in range(6):
        inst = nco_family_instance(seed)
        if inst.forbidden:
            s = make_solver("nco", checkpoint=ckpt).solve(inst, seed=0)
            assert s.status in ("feasible", "unknown")
            if s.status == "feasible":
                assert evaluate(inst, s.sequence).feasible


def test_more_starts_reorder_and_polish_never_worse(ckpt):
    inst = random_instance(4, GeneratorConfig(n_beam_nodes=60, n_beams=15))
    greedy = make_solver("nco", checkpoint=ckpt, starts=1, reorder=False).solve(inst, seed=0)
    multi = make_solver("nco", checkpoint=ckpt, starts=4, reorder=False).solve(inst, seed=0)
    reordered = make_solver("nco", checkpoint=ckpt, starts=1, reorder=True).solve(inst, seed=0)
    search = make_solver("nco-search", checkpoint=ckpt).solve(inst, seed=0)
    assert reordered.objective <= greedy.objective + 1e-12
    assert reordered.extras["rollout_objective"] == greedy.objective
    assert search.objective <= search.extras["rollout_objective"] + 1e-12
    assert search.extras["rollout_objective"] == greedy.objective
    assert multi.objective <= greedy.objective + 1e-9  # its starts include the greedy first beam
    again = make_solver("nco", checkpoint=ckpt, starts=1, reorder=False).solve(inst, seed=0)
    assert again.sequence == greedy.sequence


def test_wall_limit_counts_the_decoding(ckpt):
    """A limit of a third of the rollouts' own time on this machine (hosts differ threefold)."""
    inst = nco_held_out_instances("M-2000", 1)[0]
    solver = make_solver("nco", checkpoint=ckpt, starts=8)
    net, prob = load_nco(ckpt)[0], Problem.of(inst)
    t0 = time.perf_counter()
    rollouts(net, inst, 8, prob=prob)
    limit = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    s = solver.solve(inst, Stop(time_limit_s=limit), 0)
    assert time.perf_counter() - t0 <= 1.1 * limit + 0.5
    assert s.status == "unknown" and "wall limit" in s.extras["reason"]


def test_out_of_domain_warning_fires_on_a_planted_instance_and_not_on_validation(ckpt):
    val = load_instance(INSTANCES_DIR / "validation" / "val-000.json")
    assert "warnings" not in make_solver("nco", checkpoint=ckpt).solve(val, seed=0).extras
    planted = val.with_changes(spread_K=0.5)
    w = make_solver("nco", checkpoint=ckpt).solve(planted, seed=0).extras["warnings"]
    assert any("spread_K" in x for x in w)


def test_a_bad_checkpoint_is_a_clear_error(tmp_path):
    from ckboo.core.checkpoint_file import CheckpointError

    with pytest.raises(CheckpointError, match="no such checkpoint"):
        make_solver("nco", checkpoint=tmp_path / "none.pt")


@pytest.mark.parametrize("decoder", ["heavy", "light"])
def test_dead_ends_backtrack_in_the_networks_order(decoder):
    """Closed paths with home reachable over four legs only: greedy walks can strand; the
    backtracking rollout rescues some within its budget (a depth-first search in the network's
    order is no complete method), and where the plain rollout succeeded the two agree."""
    import torch

    from ckboo.nco.decode import backtracking_rollout, rollouts

    torch.manual_seed(2)  # an untrained network that strands on some of these (checked)
    net = make_policy(NcoConfig(dim=16, heads=2, layers=1, ffn=32, window=24, decoder=decoder)).eval()
    stranded = rescued = 0
    for seed in range(12):  # home reachable over four legs only, and a share of the others forbidden
        inst = random_instance(seed, GeneratorConfig(n_beam_nodes=14, n_beams=12, return_home=True))
        h = inst.home
        keep = set([j for j in range(15) if j != h][:4])
        forbidden = [[min(h, j), max(h, j)] for j in range(15) if j != h and j not in keep]
        forbidden += [[a, b] for a in range(15) for b in range(a + 1, 15)
                      if h not in (a, b) and (a * 7 + b * 3 + seed) % 5 < 2]
        inst = inst.with_changes(forbidden=forbidden)
        if inst.infeasibility is not None:
            continue
        plain = rollouts(net, inst)[0]
        back = backtracking_rollout(net, inst, 2000)
        if plain is None:
            stranded += 1
            rescued += back is not None
        else:
            assert back == plain
        if back is not None:
            assert evaluate(inst, back).feasible
    assert stranded >= 1 and rescued >= 1


def test_the_learned_candidate_list_bounds_what_the_exchange_brings_in(ckpt):
    from ckboo.nco.checkpoint import load_nco
    from ckboo.nco.decode import best_rollout
    from solvers.nco import candidate_list

    inst = random_instance(7, GeneratorConfig(n_beam_nodes=120, n_beams=20))
    heat = np.zeros(inst.n_nodes)
    seq, _ = best_rollout(load_nco(ckpt)[0], inst, heat=heat)
    assert heat[seq].min() > 0 and heat.max() <= 1.0 + 1e-12 and heat[inst.home] == 0
    mask = candidate_list(inst, heat, 10, seq)
    assert mask[seq].all() and mask.sum() <= 10 + len(seq) and not mask[inst.home]
    # the descent alone (no kicks: they draw from every node) stays inside the list
    st = TourState(inst, seq, mask)
    st.descend()
    assert set(st.seq) <= set(np.flatnonzero(mask).tolist())
    assert st.cost == pytest.approx(evaluate(inst, st.seq).total)
    s = make_solver("nco-search", checkpoint=ckpt, candidates=10).solve(inst, seed=0)
    assert s.breakdown == evaluate(inst, s.sequence)
    assert s.objective <= s.extras["rollout_objective"] + 1e-12
    with pytest.raises(ValueError, match="candidates"):
        TourState(inst, seq, mask[:-1])
