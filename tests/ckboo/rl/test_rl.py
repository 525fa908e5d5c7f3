"""The RL groundwork: environment returns, masking, replay sampling, the network, decoding, checkpoints."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

import solvers  # noqa: F401
from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.data.fuzz import TINY
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.rl.env import BatchEnv, State, stack_instances
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import greedy_decode, sample_decode
from ckboo.rl.replay import PrioritizedReplay, SumTree
from tests.conftest import brute_force_feasible

SMALL = ModelConfig(dim=16, heads=2, layers=1, ffn=32)


@pytest.mark.parametrize("ret", [True, False])
def test_episode_return_is_minus_the_evaluator_total(ret):
    from ckboo.rl.gym_env import BeamOrientationEnv

    inst = random_instance(3, GeneratorConfig(n_beam_nodes=30, n_beams=8, return_home=ret))
    env = BeamOrientationEnv(inst)
    obs, info = env.reset(seed=1)
    total, done = 0.0, False
    while not done:
        a = int(env.np_random.choice(np.flatnonzero(info["action_mask"])))
        obs, r, done, _, info = env.step(a)
        total += r
    assert total == pytest.approx(-evaluate(inst, env.sequence).total, rel=1e-12)


def test_shaped_and_unshaped_returns_are_equal_for_every_trajectory():
    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=25, n_beams=6)) for s in range(4)]
    d = stack_instances(insts)
    rng = np.random.default_rng(0)
    acts = [torch.tensor(rng.permutation(np.arange(1, 26))[:6]) for _ in range(4)]
    rets = []
    for shaped in (True, False):
        env = BatchEnv(d, shaped=shaped)
        total = torch.zeros(4, dtype=torch.float64)
        for t in range(6):
            total += env.step(torch.stack([a[t] for a in acts]))
        rets.append(total)
    assert torch.allclose(rets[0], rets[1], rtol=1e-12)


def test_masking_never_allows_selected_or_forbidden():
    inst = random_instance(5, GeneratorConfig(n_beam_nodes=12, n_beams=5))
    inst = inst.with_changes(forbidden=[[0, 3], [0, 4]])
    env = BatchEnv(stack_instances([inst]))
    m = env.action_mask()[0]
    assert not m[0] and not m[3] and not m[4] and m[1]
    env.step(torch.tensor([1]))
    assert not env.action_mask()[0, 1]
    with pytest.raises(ValueError, match="visited node or crosses a forbidden edge"):
        env.step(torch.tensor([1]))


def test_state_from_prefixes_matches_stepping():
    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=20, n_beams=5)) for s in range(2)]
    d = stack_instances(insts)
    env = BatchEnv(d)
    for a in ([3, 4], [7, 9], [1, 2]):
        env.step(torch.tensor(a))
    s = State.from_prefixes(d, env.sequence, torch.tensor([3, 3]))
    assert torch.equal(s.selected, env.selected) and torch.equal(s.current, env.current)
    assert torch.allclose(s.spread_acc, env.spread_acc)


@pytest.mark.parametrize("ret", [True, False])
def test_insertion_mdp_return_is_minus_the_evaluator_total_of_the_path_it_built(ret):
    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=30, n_beams=8, return_home=ret))
             for s in range(3)]
    insts[0] = insts[0].with_changes(forbidden=[[0, 3], [4, 5], [6, 9]])
    env = BatchEnv(stack_instances(insts), insert=True, normalized=False)
    g = torch.Generator().manual_seed(0)
    total = torch.zeros(3, dtype=torch.float64)
    while not env.done:
        total += env.step(torch.multinomial(env.action_mask().double(), 1, generator=g).squeeze(1))
    paths = env.paths()
    assert sorted(paths[0]) == sorted(env.sequence[0].tolist()) and paths != env.sequence.tolist()
    for inst, path, r in zip(insts, paths, total.tolist(), strict=True):
        assert r == pytest.approx(-evaluate(inst, path).total, rel=1e-12)


def test_insertion_enters_each_beam_where_it_lengthens_the_path_least():
    inst = random_instance(2, GeneratorConfig(n_beam_nodes=20, n_beams=6, return_home=False))
    env = BatchEnv(stack_instances([inst]), insert=True)
    for a in (3, 11, 7):
        env.step(torch.tensor([a]))
    ins, _ = env.state().insertion()
    path = env.paths()[0]
    for x in inst.beam_nodes[~np.isin(inst.beam_nodes, path)]:
        best = min(evaluate(inst, path[:k] + [int(x)] + path[k:], full_length=False).distance
                   for k in range(len(path) + 1))
        assert float(ins[0, x]) == pytest.approx(best - evaluate(inst, path, full_length=False).distance,
                                                 abs=1e-12)


def test_insertion_state_from_prefixes_matches_stepping():
    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=20, n_beams=5, return_home=s == 0))
             for s in range(2)]
    d = stack_instances(insts)
    env = BatchEnv(d, insert=True)
    for a in ([3, 4], [7, 9], [1, 2]):
        env.step(torch.tensor(a))
    s = State.from_prefixes(d, env.sequence, torch.tensor([3, 3]), insert=True)
    assert torch.equal(s.tour, env.tour) and torch.equal(s.selected, env.selected)
    assert torch.allclose(s.step_costs(), env.step_costs())
    s1 = State.from_prefixes(d, env.sequence, torch.tensor([1, 3]), insert=True)
    assert s1.tour[0, :3].tolist() == [insts[0].home, 3, d.n] and torch.equal(s1.tour[1], env.tour[1])


def test_sum_tree_and_prioritized_sampling_proportions():
    tree = SumTree(4)
    tree.update(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    assert tree.total == 10.0 and tree.find(np.array([0.5, 1.5, 9.9])).tolist() == [0, 1, 3]
    rb = PrioritizedReplay(4, {"x": ((), np.int64)}, alpha=1.0, eps=0.0)
    rb.add(x=np.arange(4))
    rb.update_priorities(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    rng = np.random.default_rng(0)
    counts = np.zeros(4)
    for _ in range(2000):
        idx, batch, w = rb.sample(rng, 8, beta=1.0)
        counts += np.bincount(idx, minlength=4)
    assert counts / counts.sum() == pytest.approx([0.1, 0.2, 0.3, 0.4], abs=0.01)
    assert w.max() == 1.0


def test_network_handles_any_size_and_starts_greedy():
    net = QNetwork(SMALL)
    for nodes, N in ((20, 5), (60, 12), (200, 25)):
        inst = random_instance(nodes, GeneratorConfig(n_beam_nodes=nodes, n_beams=N))
        seq = greedy_decode(net, [inst])[0]
        assert len(set(seq)) == N and evaluate(inst, seq).feasible
    # residual head at init: Q = -scale * step cost + V(s): the greedy step-cost policy
    inst = random_instance(1, GeneratorConfig(n_beam_nodes=30, n_beams=6))
    env = BatchEnv(stack_instances([inst]))
    q = net(env.state())
    cost = env.step_costs()
    assert int(q.argmax()) == int(torch.where(env.action_mask(), cost, torch.inf).argmin())


def test_a_rollouts_static_inputs_are_contiguous_and_give_the_same_q_values():
    """What a rollout computes once (edge bias, home, dose term, return leg) gives, bit for bit,
    the Q-values of computing it in every call, at every step."""
    net = QNetwork(SMALL)
    env = BatchEnv(stack_instances([random_instance(2, GeneratorConfig(n_beam_nodes=30, n_beams=6))]))
    with torch.no_grad():  # as in decoding (a mask that needs grad takes another kernel)
        static = net.static_inputs(env.d)
        assert static.bias.is_contiguous()
        # the layout edge_bias had before: the same values, strided (B, n, n, heads) -> (B, heads, n, n)
        dist = torch.nan_to_num(env.d.dist.float(), posinf=2.0).clamp(max=2.0)
        strided = net.edge(torch.stack([dist, env.d.cos], dim=-1)).permute(0, 3, 1, 2)
        assert not strided.is_contiguous()
        while not env.done:
            q = net(env.state(), static)
            assert torch.equal(q, net(env.state()))
            assert torch.equal(q, net(env.state(), dataclasses.replace(static, bias=strided)))
            env.step(q.argmax(dim=1))


def test_attention_block_equals_its_modules_called_in_turn():
    """The block calls its layers functionally (no nn.Module dispatch); the values must be the
    modules' own."""
    torch.manual_seed(0)
    net = QNetwork(SMALL)
    blk = net.blocks[0]
    h = torch.randn(3, 17, SMALL.dim)
    bias = torch.randn(3, SMALL.heads, 17, 17)
    B, n, d = h.shape
    q, k, v = blk.qkv(blk.norm1(h)).view(B, n, 3, blk.heads, d // blk.heads).unbind(2)
    a = torch.nn.functional.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=bias)
    ref = h + blk.out(a.transpose(1, 2).reshape(B, n, d))
    ref = ref + blk.ff(blk.norm2(ref))
    with torch.no_grad():
        assert torch.equal(blk(h, bias), ref.detach())
        ctx, step = torch.randn(3, 3 * SMALL.dim), torch.randn(3, 17, 5)
        full = net.head(torch.cat([h, ctx[:, None, :].expand(3, 17, -1), step], dim=-1)).squeeze(-1)
        assert torch.allclose(net._head(h, ctx, step), full, atol=1e-6)


def test_inference_mode_decoding_gives_no_grads_q_values_and_leaves_training_working():
    """The decoders run under inference_mode: the greedy path is the one a no_grad rollout
    takes, with the same Q-values at every step, and a gradient step on the same instance
    afterwards still works (no inference tensor leaks out of a decoder)."""
    torch.manual_seed(0)
    net = QNetwork(SMALL)
    inst = random_instance(4, GeneratorConfig(n_beam_nodes=30, n_beams=6))
    path = greedy_decode(net, [inst])[0]
    envs = [BatchEnv(stack_instances([inst])) for _ in range(2)]
    while not envs[0].done:
        with torch.no_grad():
            q0 = net(envs[0].state())
        with torch.inference_mode():
            q1 = net(envs[1].state())
        assert torch.equal(q0, q1)
        for env in envs:
            env.step(q0.argmax(dim=1))
    assert envs[0].paths()[0] == path
    env = BatchEnv(stack_instances([inst]))
    loss = net(env.state()).masked_fill(~env.action_mask(), 0.0).pow(2).sum()
    loss.backward()
    assert all(p.grad is not None for p in net.head.parameters())


def test_sampled_decoding_is_seeded():
    net = QNetwork(SMALL)
    inst = random_instance(2, GeneratorConfig(n_beam_nodes=30, n_beams=6))
    a = sample_decode(net, inst, k=8, tau=0.05, seed=3)
    b = sample_decode(net, inst, k=8, tau=0.05, seed=3)
    assert a == b and len(a) == 8


def _ring_with_forbidden_edges(rng: np.random.Generator, n: int = 7) -> Instance:
    """A small node set with a random forbidden-edge graph: greedy walks often dead-end here."""
    ang = np.linspace(0, 2 * np.pi, n - 1, endpoint=False)
    coords = [[0.0, 0.0, 2.0]] + [[float(np.cos(t)), float(np.sin(t)), 0.1 * i] for i, t in enumerate(ang)]
    pairs = list(itertools.combinations(range(n), 2))
    keep = rng.random(len(pairs)) < rng.uniform(0.2, 0.6)
    return Instance.from_dict({
        **TINY, "coords_mm": coords, "n_beams": int(rng.integers(3, n)),
        "dose": {s: [0.0, *rng.uniform(0.5, 3.0, n - 1).tolist()] for s in TINY["dose"]},
        "forbidden": [list(p) for p, f in zip(pairs, keep, strict=True) if f],
        "return_home": bool(rng.integers(2)), "clinical_order": list(range(1, n))})


def test_backtracking_decode_is_greedy_where_greedy_finishes():
    from ckboo.rl.policy import backtracking_decode, greedy_or_backtrack

    torch.manual_seed(0)
    net = QNetwork(SMALL)
    for s in range(3):
        inst = random_instance(s, GeneratorConfig(n_beam_nodes=30, n_beams=8))
        greedy = greedy_decode(net, [inst])[0]
        assert backtracking_decode(net, inst) == (greedy, 0)
        assert greedy_or_backtrack(net, inst) == (greedy, 0)


def test_backtracking_decode_finds_a_path_exactly_when_one_exists():
    """Against brute force on random forbidden-edge graphs: with a budget large enough to try
    every branch, a path whenever one exists and None when none does; greedy dead-ends on some."""
    from ckboo.rl.policy import backtracking_decode, greedy_or_backtrack

    torch.manual_seed(0)
    net = QNetwork(SMALL)
    rng = np.random.default_rng(1)
    greedy_dead_ends = rescued = infeasible = 0
    for _ in range(60):
        inst = _ring_with_forbidden_edges(rng)
        exists = brute_force_feasible(inst)
        seq, backtracks = backtracking_decode(net, inst, evals_per_beam=10_000)
        assert (seq is not None) == exists
        if seq is not None:
            assert evaluate(inst, seq).feasible and len(seq) == inst.n_beams
        else:
            infeasible += 1
        try:
            greedy_decode(net, [inst])
        except ValueError:
            greedy_dead_ends += 1
            if exists:
                rescued += 1
                assert backtracks > 0 and greedy_or_backtrack(net, inst) == (seq, backtracks)
    assert rescued >= 3 and infeasible >= 3, (greedy_dead_ends, rescued, infeasible)


def test_backtracking_decode_stops_at_its_work_budget_and_honors_the_wall_limit():
    from ckboo.rl.policy import DecodeTimeout, backtracking_decode

    torch.manual_seed(0)
    net = QNetwork(SMALL)
    rng = np.random.default_rng(1)
    while True:  # an instance that needs backtracking
        inst = _ring_with_forbidden_edges(rng)
        seq, backtracks = backtracking_decode(net, inst, evals_per_beam=10_000)
        if seq is not None and backtracks > 0:
            break
    # one evaluation per beam is exactly the greedy walk's: it cannot step back and still finish
    assert backtracking_decode(net, inst, evals_per_beam=1)[0] is None
    with pytest.raises(DecodeTimeout):
        backtracking_decode(net, inst, deadline=0.0)
