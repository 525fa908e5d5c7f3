"""Training the DQN: demonstrations and their labels, the losses, tiny runs that learn and checkpoint."""


import numpy as np
import pytest
import torch

import solvers  # noqa: F401
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.rl.checkpoint import load_checkpoint
from ckboo.rl.env import BatchEnv, State, stack_instances
from ckboo.rl.model import ModelConfig, QNetwork

SMALL = ModelConfig(dim=16, heads=2, layers=1, ffn=32)


def test_insertion_order_rebuilds_the_paths_the_insertion_mdp_builds():
    from ckboo.training.demonstrations import insertion_order

    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=30, n_beams=10, return_home=s % 2 == 0))
             for s in range(6)]
    d = stack_instances(insts)
    env = BatchEnv(d, insert=True)
    g = torch.Generator().manual_seed(1)
    while not env.done:
        env.step(torch.multinomial(env.action_mask().double(), 1, generator=g).squeeze(1))
    orders = [insertion_order(i, p) for i, p in zip(insts, env.paths(), strict=True)]
    again = BatchEnv(d, insert=True)
    for t in range(d.n_beams):
        again.step(torch.tensor([o[t] for o in orders]))
    assert again.paths() == env.paths()


def test_insertion_order_of_any_path_is_playable_with_forbidden_edges():
    from ckboo.training.demonstrations import insertion_order

    rng = np.random.default_rng(0)
    insts = []
    for s in range(6):
        inst = random_instance(s, GeneratorConfig(n_beam_nodes=30, n_beams=10, return_home=s % 2 == 0))
        pairs = [[int(a), int(b)] for a in range(31) for b in range(a + 1, 31) if rng.random() < 0.3]
        insts.append(inst.with_changes(forbidden=pairs))
    d = stack_instances(insts)
    walk = BatchEnv(d)  # paths the append MDP builds: mostly not ones insertion can
    g = torch.Generator().manual_seed(2)
    while not walk.done:
        walk.step(torch.multinomial(walk.action_mask().double(), 1, generator=g).squeeze(1))
    orders = [insertion_order(i, p) for i, p in zip(insts, walk.paths(), strict=True)]
    env = BatchEnv(d, insert=True)
    for t in range(d.n_beams):  # raises if any step is not allowed
        env.step(torch.tensor([o[t] for o in orders]))
    assert all(np.isfinite(evaluate(i, p).total) for i, p in zip(insts, env.paths(), strict=True))
    assert env.paths() != walk.paths()


@pytest.mark.parametrize("insert, reorder, dagger", [(False, True, False), (True, False, False),
                                                     (False, True, True)])
def test_tiny_training_run_over_the_family_learns_and_checkpoints(tmp_path, insert, reorder, dagger):
    from ckboo.training.train_dqn import Args, train

    s = train(Args(rounds=3, out=str(tmp_path), dim=16, heads=2, layers=1, ffn=32, n_envs=4,
                   updates_per_round=5, eval_every_rounds=2, val_size=4, family_val_size=3,
                   replay_rounds=4, n_demos=8, demo_max_stall=2, pretrain_updates=10, workers=1,
                   insert=insert, reorder=reorder, set_margin=dagger, dagger=dagger))
    net, _ = load_checkpoint(tmp_path / "best.pt")
    assert net.cfg.insert is insert
    assert s["demonstrations"] == 8 and np.isfinite(s["demonstration_mean"])
    assert s["episodes"] == 12 and s["rounds"] == 3 and s["stopped_by"] == "rounds"
    for f in ("best.pt", "last.pt", "train_log.csv", "summary.json", "training.png"):
        assert (tmp_path / f).exists()
    log = (tmp_path / "train_log.csv").read_text().splitlines()
    assert len(log) >= 3 and np.isfinite([float(r.split(",")[4]) for r in log[1:]]).all()
    _, meta = load_checkpoint(tmp_path / "best.pt")
    # the domain covers every instance trained on (8 demonstrations + 12 episodes)
    assert meta["domain_count"] >= 8 and meta["domain"]["nodes"][0] <= meta["domain"]["nodes"][1]


def test_zero_rounds_pretrains_on_the_demonstrations_and_scores_once(tmp_path):
    """``--rounds 0`` is pre-training alone (how a demonstration-loss change is compared):
    it must still pre-train, evaluate and write its checkpoint, not stop before it starts."""
    from ckboo.training.train_dqn import Args, train

    s = train(Args(rounds=0, out=str(tmp_path), dim=16, heads=2, layers=1, ffn=32, n_envs=4,
                   val_size=4, family_val_size=3, n_demos=8, demo_max_stall=2, pretrain_updates=6,
                   workers=1, set_margin=True))
    assert s["episodes"] == 0 and s["updates"] == 6 and s["rounds"] == 0
    assert len((tmp_path / "train_log.csv").read_text().splitlines()) == 2
    assert (tmp_path / "best.pt").exists()


def test_the_expert_label_of_a_state_is_its_unvisited_reachable_expert_beams():
    from ckboo.training.train_dqn import remaining_expert_set

    q = torch.zeros(2, 6)
    q[1, 4] = float("-inf")  # forbidden from where the second state stands
    expert = torch.tensor([[0, 1, 2], [0, 1, 4]])
    # row 0: the expert's own state after two steps; row 1: a DAgger state that went 5, 0
    prefix = torch.tensor([[0, 1, 2], [5, 0, 3]])
    mask = remaining_expert_set(q, prefix, torch.tensor([2, 2]), expert)
    assert mask[0].nonzero().flatten().tolist() == [2]
    assert mask[1].nonzero().flatten().tolist() == [1]  # 0 visited, 4 unreachable, 5 not the expert's
    with pytest.raises(ValueError, match="--set-margin true"):
        from ckboo.training.train_dqn import Args, train
        train(Args(dagger=True))


def test_set_margin_loss_gives_no_label_to_a_state_with_no_expert_beam_left():
    from ckboo.training.demonstrations import set_margin_loss

    q = torch.tensor([[1.0, 0.5, 0.2]], requires_grad=True)
    loss = set_margin_loss(q, torch.zeros(1, 3, dtype=torch.bool), 0.01)
    assert loss.item() == 0.0
    loss.sum().backward()
    assert torch.isfinite(q.grad).all()


def test_td_updates_decrease_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    insts = [random_instance(s, GeneratorConfig(n_beam_nodes=20, n_beams=5)) for s in range(8)]
    d = stack_instances(insts)
    env = BatchEnv(d, reward_scale=0.1)
    rewards = []
    while not env.done:
        rewards.append(env.step(env.step_costs().masked_fill(~env.action_mask(), np.inf).argmin(1)))
    ret = torch.stack(rewards, 1).flip(1).cumsum(1).flip(1)  # Monte-Carlo return-to-go
    t = torch.arange(5).repeat(8)
    rows = torch.arange(8).repeat_interleave(5)
    sub = stack_instances([insts[i] for i in rows.tolist()])
    s = State.from_prefixes(sub, env.sequence[rows], t)
    a, y = env.sequence[rows, t], ret[rows, t].float()
    net = QNetwork(SMALL)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        loss = ((net(s).gather(1, a[:, None]).squeeze(1) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.2 * losses[0]


def test_margin_loss_is_zero_only_when_the_expert_leads_by_the_margin():
    from ckboo.training.demonstrations import margin_loss

    q = torch.tensor([[1.0, 0.5, float("-inf")], [1.0, 0.995, 0.0]])
    loss = margin_loss(q, torch.tensor([0, 0]), margin=0.01)
    assert loss[0] == 0.0  # leads by 0.5 > margin; the masked action never counts
    assert loss[1] == pytest.approx(0.005)
    assert margin_loss(q, torch.tensor([1, 1]), 0.01)[0] == pytest.approx(0.51)


def test_set_margin_loss_asks_only_that_the_best_of_the_set_leads_the_rest():
    from ckboo.training.demonstrations import set_margin_loss

    q = torch.tensor([[1.0, 0.2, 0.5, float("-inf")], [0.3, 1.0, 0.995, 0.0]])
    expert = torch.tensor([[True, True, False, False], [True, False, False, False]])
    loss = set_margin_loss(q, expert, margin=0.01)
    assert loss[0] == 0.0  # beam 1 is in the set and below beam 2: no matter, beam 0 leads
    assert loss[1] == pytest.approx(0.71)  # the set's best (0.3) against 1.0 + the margin
    both = torch.tensor([[True, True, False, False], [False, True, True, False]])
    assert set_margin_loss(q, both, 0.01)[1] == 0.0


def test_demonstrations_are_deterministic_and_evaluated():
    from ckboo.core.objective import evaluate
    from ckboo.training.demonstrations import make_demonstrations

    insts = [random_instance(s) for s in (5, 6, 7)]
    a = make_demonstrations(insts, max_stall=3, workers=1, progress=False)
    b = make_demonstrations(insts, max_stall=3, workers=2, progress=False)
    assert a == b and [d.name for d in a] == [i.name for i in insts]
    for d, inst in zip(a, insts, strict=True):
        assert evaluate(inst, list(d.sequence)).total == d.objective
        heur = make_solver("heuristic").solve(inst, Stop(time_limit_s=5), 0).objective
        assert d.objective < heur  # the expert is worth imitating


def test_margin_loss_training_imitates_the_expert():
    from ckboo.training.demonstrations import margin_loss
    from solvers.ils import ils_sequence

    torch.manual_seed(0)
    cfg = GeneratorConfig(n_beam_nodes=20, n_beams=5)
    insts = [random_instance(s, cfg) for s in range(8)]
    seqs = torch.tensor([ils_sequence(i, Stop(max_stall=5).start(), seed=0)[0] for i in insts])
    rows = torch.arange(8).repeat_interleave(5)
    t = torch.arange(5).repeat(8)
    s = State.from_prefixes(stack_instances([insts[i] for i in rows.tolist()]), seqs[rows], t)
    a = seqs[rows, t]
    net = QNetwork(ModelConfig(dim=16, heads=2, layers=1, ffn=32, residual=False))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def agreement() -> float:
        with torch.no_grad():
            return float((net(s).argmax(1) == a).float().mean())

    before = agreement()
    for _ in range(150):
        loss = margin_loss(net(s), a, 0.05).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert agreement() >= 0.9 > before
