"""Train the DQN agent (paper Algorithm 1, sections 4.2-4.3), from demonstrations (DQfD).
One file, every hyperparameter below.

    ckboo train dqn --seed 0 --out runs/dqn            # 150 rounds, ~30-50 min on 2 cores
    ckboo train dqn --rounds 300 --resume runs/dqn/last.pt --out runs/dqn

(``--resume`` goes on to ``--rounds`` self-play rounds in all, with a fresh replay and without
demonstrations: neither is stored in the checkpoint.) ``--insert true`` trains on the insertion
MDP (:class:`ckboo.rl.env.State`); the expert's paths then become orders of their beams that
rebuild them by insertion (:func:`ckboo.training.demonstrations.insertion_order`).

Instances come from the training family (:mod:`ckboo.data.family`: 50-300 nodes, N 10-40, dose
scale x0.1-x10, 1-5 OARs, K 0-0.02, caps down to -15 degrees, offsets, forbidden edges, open and
closed paths), a quarter of the rounds from the paper's distribution (the validation setting).
Each round is ``n_envs`` instances of one size, played side by side.

1. Demonstrations: ``n_demos`` fresh family instances solved by the ILS expert (stall-limited,
   so deterministic), stored as n-step transitions (Hester et al. 2018, DQfD).
2. Pre-training, ``pretrain_updates`` updates on the demonstrations alone: double-DQN TD loss
   plus the large-margin loss max_a [Q(s,a) + margin (a != a_E)] - Q(s, a_E).
3. Self-play: each round draws ``n_envs`` fresh instances of one size from the family and
   plays them side by side as tensors, one forward pass per step for all of them, picking
   actions by softmax (Boltzmann) over Q / temperature, the temperature annealed
   geometrically from exploration to exploitation. Transitions go to the round's prioritized
   replay (proportional, alpha; importance weights with beta annealed to 1); the last
   ``replay_rounds`` rounds are kept. Every update draws one stored round uniformly and
   ``batch`` transitions from it by priority (TD loss weighted by the importance weights), and
   ``demo_batch`` transitions from one demonstration round (TD + margin loss): a batch is one
   size, so it is one forward pass.

Targets are n-step returns (n = ``n_step`` = 40 >= every N: Monte-Carlo) bootstrapped with
double DQN from a target network synchronized every ``target_sync`` updates; Huber loss; Adam,
batch 32. Every ``eval_every_rounds`` rounds (and after pre-training) the greedy policy is
scored on the fixed 100 validation instances next to random (best, worst, mean of 50), the
heuristic and the demonstrator, and on ``family_val_size`` in-family validation draws (their
own seeds); the checkpoint with the best selection score, the mean ratio to the heuristic over
both, is kept (the policy is scored as ``dqn`` decodes it by default, ``reorder=True``: its
beams in the order ``best_order(multistart=True)`` finds; ``--reorder false`` scores the plain
rollout). Nothing held out (test, generalization suite, patients) is looked at during training.
The checkpoint records the range of every domain descriptor over the instances it trained on
(:mod:`ckboo.rl.domain`), which the solvers check. The budget is work (``rounds`` of
self-play after the ``pretrain_updates``), so the checkpoint does not depend on how fast or busy
the machine is; ``minutes`` only caps the wall time. Outputs in ``--out``: best.pt,
last.pt, train_log.csv, summary.json, training.png.
"""

from __future__ import annotations

import argparse
import inspect
import json
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import solvers  # noqa: F401  (registers the baselines)
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import Instance
from ckboo.core.stop import Stop
from ckboo.data.family import FAMILY_VALIDATION_SEED, family_instance, training_round
from ckboo.data.generator import instance_set
from ckboo.report.figures import TRAINING_BASELINES, plot_training
from ckboo.rl.checkpoint import load_checkpoint, save_checkpoint
from ckboo.rl.domain import DomainRecorder
from ckboo.rl.env import BatchEnv, InstanceTensors, State, stack_instances
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import greedy_decode, objective_of, softmax_actions
from ckboo.rl.replay import PrioritizedReplay
from ckboo.runner.run import SolverSpec, solve_all
from ckboo.training.demonstrations import (
    insertion_order,
    make_demonstrations,
    margin_loss,
    set_margin_loss,
)
from solvers.local_search import best_order


@dataclass
class Args:
    seed: int = 0
    rounds: int = 150  # the work budget: self-play rounds (schedules anneal over it); ~30 min here
    minutes: float = 180.0  # wall-clock cap (safety only: a run stopped by it says so)
    out: str = "runs/dqn"
    resume: str = ""
    # model (dim 64 rather than the paper's 128: 2.2x faster on 2 cores, docs/learned.md)
    dim: int = 64
    heads: int = 4
    layers: int = 2
    ffn: int = 128
    residual: bool = True
    reward_scale: float = 0.05  # the paper's gamma, per unit of the instance's typical step cost
    correction: float = 0.1  # bound of the learned correction (about two step costs)
    insert: bool = False  # the insertion MDP: each beam enters the path where it adds least
    # learning
    lr: float = 2e-4  # the paper's 4e-4 diverged here in plain DQN within 2 minutes (12.1 -> 48)
    batch: int = 32
    n_step: int = 40  # >= the largest N: Monte-Carlo returns
    target_sync: int = 100  # updates
    updates_per_round: int = 25
    grad_clip: float = 5.0
    # exploration: softmax over Q / tau, tau annealed geometrically over the budget
    tau_start: float = 0.03
    tau_end: float = 0.002
    # replay
    n_envs: int = 32  # episodes played side by side (one round, one size)
    replay_rounds: int = 64  # rounds kept for replay (2,048 episodes)
    alpha: float = 0.6
    beta_start: float = 0.4
    # training distribution
    p_paper: float = 0.25  # share of rounds from the paper's distribution (the validation setting)
    lattice_fraction: float = 0.5  # of those: lattice node sets (as the patients have)
    # demonstrations (DQfD): expert ILS trajectories, a large-margin loss on the expert's
    # actions beside the TD loss, and a pre-training phase on them alone (0 demos: plain DQN)
    n_demos: int = 1536  # 48 rounds; ILS stall 20 takes 0.35 s per family instance
    demo_max_stall: int = 20  # ILS stopping rule, deterministic
    demo_batch: int = 32  # demonstration transitions in every update, beside ``batch`` own ones
    margin: float = 0.01  # scaled reward units: about a fifth of one step cost
    margin_weight: float = 1.0
    set_margin: bool = False  # the margin asks for the expert's remaining set, not its next beam
    # DAgger (Ross et al. 2011) with the expert's set as the label: every self-play round also
    # replays one demonstration round's instances by the current policy (softmax at the round's
    # tau) and adds those states to the demonstrations, each labelled with the expert's beams it
    # has not visited yet (the set margin), so that the network learns to come back to the
    # expert's set from its own mistakes, not only to follow the expert's own states
    dagger: bool = False
    pretrain_updates: int = 1500  # 3000 plateaued at ~2500 at 100 nodes; the family costs 2x per update
    workers: int = 2  # processes for the demonstrations
    threads: int = 2  # torch threads (1 leaves a core free: 2 beside a busy process run ~4x slower)
    # evaluation (validation only: test, generalization and patients stay held out)
    eval_every_rounds: int = 10
    reorder: bool = True  # score the greedy policy as ``dqn`` decodes it (reorder=True, its default)
    val_size: int = 100
    family_val_size: int = 48
    train_seed_base: int = 10_000_000  # training rounds never collide with val/test seeds


class Round:
    """One played (or demonstrated) round: the instances' tensors and their n-step transitions
    under a prioritized replay of their own."""

    def __init__(self, d: InstanceTensors, seq: np.ndarray, rewards: np.ndarray, n_step: int,
                 alpha: float, expert: np.ndarray | None = None):
        self.d = d
        B, N = seq.shape
        self.expert = seq if expert is None else expert  # a demonstration's label: the expert's path
        self.replay = PrioritizedReplay(B * N, {
            "row": ((), np.int64), "prefix": ((N,), np.int64), "t": ((), np.int64),
            "action": ((), np.int64), "ret": ((), np.float32), "t_next": ((), np.int64)}, alpha=alpha)
        for tr in transitions(np.arange(B), seq, rewards, n_step):
            self.replay.add(**tr)

    def tensors(self, rows: np.ndarray) -> InstanceTensors:
        t = torch.as_tensor(rows)
        d = self.d
        return InstanceTensors(d.dist[t], d.score[t], d.spread[t], d.cos[t], d.node_feats[t],
                               d.home[t], d.n_beams, d.return_home[t], d.cost_scale[t])


def baselines(val, expert_max_stall: int) -> dict[str, float]:
    """Random, the heuristic and the demonstrator on ``val``, through the one runner."""
    solver = TRAINING_BASELINES  # summary key -> solver
    res = solve_all(val, [SolverSpec(solver["random"]), SolverSpec(solver["heuristic"]),
                          SolverSpec(solver["expert"], stops=(Stop(max_stall=expert_max_stall),),
                                     label="expert")])
    rnd = [s.extras for s in res.solutions("random")]
    heur = [s.objective for s in res.solutions("heuristic")]
    expert = [s.objective for s in res.solutions("expert")]
    return {"heuristic": float(np.mean(heur)), "random_best": float(np.mean([r["best"] for r in rnd])),
            "random_worst": float(np.mean([r["worst"] for r in rnd])),
            "random_mean": float(np.mean([r["mean"] for r in rnd])), "expert": float(np.mean(expert))}


def transitions(rows: np.ndarray, seq: np.ndarray, rewards: np.ndarray, n_step: int) -> list[dict]:
    """The n-step transitions of whole episodes (one row of ``seq``/``rewards`` each)."""
    B, N = seq.shape
    out = []
    for t in range(N):
        t_next = min(t + n_step, N)
        out.append({"row": rows, "prefix": seq, "t": np.full(B, t), "action": seq[:, t],
                    "ret": rewards[:, t:t_next].sum(axis=1).astype(np.float32),
                    "t_next": np.full(B, t_next)})
    return out


def remaining_expert_set(q: torch.Tensor, prefix: torch.Tensor, t: torch.Tensor, expert: torch.Tensor
                         ) -> torch.Tensor:
    """(B, n) mask of the expert path's beams (``expert``, (B, N)) that the state's prefix (its
    first ``t`` beams) has not visited and that can still be taken (finite Q: not forbidden from
    here). On the expert's own states this is exactly the rest of its path."""
    rows = torch.arange(len(t))[:, None]
    before = torch.arange(prefix.shape[1])[None, :] < t[:, None]
    mask = torch.zeros_like(q, dtype=torch.bool)
    mask[rows.expand_as(expert), expert] = True
    mask[rows.expand_as(prefix)[before], prefix[before]] = False
    return mask & torch.isfinite(q)


def ratio_to(objs: np.ndarray, ref: np.ndarray) -> float:
    return float(np.mean(objs / ref))


@dataclass
class Agent:
    """The online and target networks, their optimizer, and the counts a checkpoint records."""

    net: QNetwork
    target: QNetwork
    opt: torch.optim.Optimizer
    episodes: int = 0
    updates: int = 0
    rounds: int = 0

    @property
    def cfg(self) -> ModelConfig:
        return self.net.cfg


def make_agent(a: Args, domain: DomainRecorder) -> tuple[Agent, list[dict]]:
    """A fresh network (or ``a.resume``'s, with its counts, log and training domain), its target
    copy and Adam. Seeds the global torch generator first: both networks draw their weights
    from it, in this order."""
    torch.manual_seed(a.seed)
    cfg = ModelConfig(dim=a.dim, heads=a.heads, layers=a.layers, ffn=a.ffn, residual=a.residual,
                      reward_scale=a.reward_scale, correction=a.correction, insert=a.insert)
    net, meta = QNetwork(cfg), {}
    if a.resume:
        net, meta = load_checkpoint(a.resume)
        for k, (lo, hi) in meta.get("domain", {}).items():
            domain.lo[k], domain.hi[k] = lo, hi
        domain.count = int(meta.get("domain_count", 0))
    net.train()
    target = QNetwork(net.cfg)
    target.load_state_dict(net.state_dict())
    agent = Agent(net, target, torch.optim.Adam(net.parameters(), lr=a.lr),
                  episodes=meta.get("episodes", 0), updates=meta.get("updates", 0),
                  rounds=meta.get("rounds", 0))
    return agent, list(meta.get("log", []))


def round_instances(a: Args, domain: DomainRecorder, k: int) -> list[Instance]:
    """Round ``k``'s ``n_envs`` training-family instances (one size), recorded in the domain."""
    insts = training_round(a.train_seed_base + a.seed * 1_000_000 + k, a.n_envs, p_paper=a.p_paper,
                           lattice_fraction=a.lattice_fraction)
    for inst in insts:
        domain.add(inst)
    return insts


def play_back(a: Args, cfg: ModelConfig, insts: list[Instance], seqs: np.ndarray) -> Round:
    """The expert's paths replayed through the environment: a demonstration round."""
    d = stack_instances(insts)
    env = BatchEnv(d, reward_scale=a.reward_scale, insert=cfg.insert)
    if cfg.insert:  # the expert's beams in an order that rebuilds its path by insertion
        seqs = np.array([insertion_order(i, s) for i, s in zip(insts, seqs, strict=True)])
    r = torch.stack([env.step(torch.as_tensor(seqs[:, t])) for t in range(d.n_beams)], dim=1)
    return Round(d, env.sequence.numpy(), r.numpy(), a.n_step, a.alpha)


def play(a: Args, agent: Agent, d: InstanceTensors, tau: float, g: torch.Generator,
         expert: np.ndarray | None = None) -> Round:
    """The instances of ``d`` played side by side by the current policy (softmax over
    Q / tau), one forward pass per step for all of them."""
    env = BatchEnv(d, reward_scale=a.reward_scale, insert=agent.cfg.insert)
    rewards = torch.zeros(d.batch, d.n_beams, dtype=torch.float64)
    with torch.no_grad():
        while not env.done:
            t = env.t
            rewards[:, t] = env.step(softmax_actions(agent.net(env.state()), tau, g))
    return Round(d, env.sequence.numpy(), rewards.numpy(), a.n_step, a.alpha, expert=expert)


def demonstrations(a: Args, cfg: ModelConfig, domain: DomainRecorder) -> tuple[list[Round], list[float]]:
    """``n_demos`` family instances solved by the ILS expert, on rounds of their own (seeds
    apart from the self-play episodes), and the expert's objectives."""
    chunks = [round_instances(a, domain, 900_000 + k) for k in range(max(1, a.n_demos // a.n_envs))]
    demos = make_demonstrations([i for c in chunks for i in c], a.demo_max_stall, a.workers)
    rounds = [play_back(a, cfg, c, np.array([x.sequence for x in demos[k * a.n_envs:(k + 1) * a.n_envs]]))
              for k, c in enumerate(chunks)]
    return rounds, [x.objective for x in demos]


def evaluate_policy(a: Args, net: QNetwork, insts: list[Instance], n_val: int, heur_ref: np.ndarray
                    ) -> tuple[float, float]:
    """(mean objective on the first ``n_val`` instances, the validation set; the selection
    score: the mean ratio to the heuristic over all), the greedy policy decoded as ``dqn``
    decodes it."""
    net.eval()
    seqs = greedy_decode(net, insts)
    if a.reorder:
        seqs = [best_order(i, q, multistart=True) for i, q in zip(insts, seqs, strict=True)]
    objs = objective_of(insts, seqs)
    net.train()
    return float(objs[:n_val].mean()), ratio_to(objs, heur_ref)


def td_loss(a: Args, agent: Agent, rnd: Round, b: dict, weights: torch.Tensor, demo: bool
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Double-DQN n-step TD loss (Huber) of a batch, plus the margin loss on a demonstration
    batch; and the TD errors (the new priorities)."""
    net, cfg = agent.net, agent.cfg
    d_b = rnd.tensors(b["row"])
    N = d_b.n_beams
    prefix = torch.as_tensor(b["prefix"])
    q_all = net(State.from_prefixes(d_b, prefix, torch.as_tensor(b["t"]), cfg.insert))
    act = torch.as_tensor(b["action"])
    q = q_all.gather(1, act[:, None]).squeeze(1)
    with torch.no_grad():
        tn = torch.as_tensor(b["t_next"])
        done = tn >= N
        s2 = State.from_prefixes(d_b, prefix, tn.clamp(max=N - 1), cfg.insert)
        a2 = net(s2).argmax(1)
        q2 = agent.target(s2).gather(1, a2[:, None]).squeeze(1)
        y = torch.as_tensor(b["ret"]) + torch.where(done, torch.zeros_like(q2), q2)
    loss = (weights * torch.nn.functional.smooth_l1_loss(q, y, reduction="none", beta=0.1)).mean()
    if demo and (cfg.insert or a.set_margin):  # the expert's decision: the beams still to place
        expert = remaining_expert_set(q_all, prefix, torch.as_tensor(b["t"]),
                                      torch.as_tensor(rnd.expert[b["row"]]))
        loss = loss + a.margin_weight * set_margin_loss(q_all, expert, a.margin).mean()
    elif demo:
        loss = loss + a.margin_weight * margin_loss(q_all, act, a.margin).mean()
    return loss, (q - y).detach()


def learn(a: Args, agent: Agent, rng: np.random.Generator, own: list[Round], demo_rounds: list[Round],
          beta: float, use_own: bool) -> float:
    """One update: TD on one own round's transitions (PER) and on one demonstration round's,
    the margin loss on the latter; the target network follows every ``target_sync`` updates."""
    loss = torch.zeros(())
    if use_own:
        rnd = own[int(rng.integers(len(own)))]
        idx, b, w = rnd.replay.sample(rng, a.batch, beta)
        part, td = td_loss(a, agent, rnd, b, torch.as_tensor(w), demo=False)
        loss = loss + part
    if demo_rounds:
        drnd = demo_rounds[int(rng.integers(len(demo_rounds)))]
        k = rng.integers(0, drnd.replay.size, a.demo_batch)
        part, _ = td_loss(a, agent, drnd, {f: v[k] for f, v in drnd.replay.data.items()},
                          torch.ones(a.demo_batch), demo=True)
        loss = loss + part
    agent.opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(agent.net.parameters(), a.grad_clip)
    agent.opt.step()
    if use_own:
        rnd.replay.update_priorities(idx, td.numpy())
    agent.updates += 1
    if agent.updates % a.target_sync == 0:
        agent.target.load_state_dict(agent.net.state_dict())
    return float(loss.detach())


def checkpoint_fields(a: Args, agent: Agent, log: list[dict], base: dict, domain: DomainRecorder
                      ) -> dict:
    """What a checkpoint records beside the weights: counts, log, arguments, baselines and the
    training domain (the solvers warn outside it)."""
    return {"episodes": agent.episodes, "updates": agent.updates, "rounds": agent.rounds, "log": log,
            "args": asdict(a), "baselines": base, "domain": domain.ranges(),
            "domain_count": domain.count}


def write_summary(a: Args, out: Path, log: list[dict], base: dict, agent: Agent, domain: DomainRecorder,
                  demo_objs: list[float], stopped_by: str, minutes: float) -> dict:
    """summary.json, train_log.csv and training.png beside the checkpoints."""
    _, meta = load_checkpoint(out / "best.pt")
    summary = {"best_val_mean": meta["val_mean"], "best_score": meta["score"],
               "best_episodes": meta["episodes"], "episodes": agent.episodes, "updates": agent.updates,
               "rounds": agent.rounds, "stopped_by": stopped_by,
               "minutes": round(minutes, 2), "demonstrations": len(demo_objs),
               "demonstration_mean": float(np.mean(demo_objs)) if demo_objs else float("nan"),
               "validation_baselines": base, "domain": domain.ranges(), "args": asdict(a),
               "torch": torch.__version__}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = ["time_s,episodes,updates,val_mean,score,loss,phase"] + [
        f"{r['time_s']},{r['episodes']},{r['updates']},{r['val_mean']:.6f},"
        f"{r.get('score', float('nan')):.6f},{r['loss']:.6g},{r.get('phase', 'self-play')}" for r in log]
    write_text_atomic(out / "train_log.csv", "\n".join(lines) + "\n")
    plot_training(log, base, out / "training.png")
    return summary


def train(a: Args) -> dict:
    if a.dagger and not (a.set_margin or a.insert):
        raise ValueError("--dagger true labels a state with the expert's remaining set: it needs "
                         "--set-margin true (or --insert true)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(a.seed)
    g = torch.Generator().manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    domain = DomainRecorder()
    agent, log = make_agent(a, domain)
    t0 = time.perf_counter()
    val = list(instance_set("validation", size=a.val_size))
    fam_val = [family_instance(FAMILY_VALIDATION_SEED + k, name=f"family-val-{k:03d}")
               for k in range(a.family_val_size)]
    base = baselines(val, a.demo_max_stall)
    heur_ref = np.array([s.objective for s in solve_all(val + fam_val, [SolverSpec("heuristic")])
                         .solutions("heuristic")])
    demo_rounds, demo_objs = ([], []) if not a.n_demos or a.resume else demonstrations(a, agent.cfg, domain)
    expert_rounds = list(demo_rounds)  # the expert's own states; DAgger rounds join demo_rounds
    own: list[Round] = []
    best = min([r.get("score", r["val_mean"]) for r in log], default=float("inf"))
    bar = tqdm(total=a.rounds, initial=agent.rounds, desc="self-play", unit="round")
    loss_val = float("nan")
    pretrain_left = a.pretrain_updates if (demo_rounds and not a.resume) else 0
    evaluated_at, stopped_by = None, "rounds"
    while True:
        elapsed = time.perf_counter() - t0
        progress = min(1.0, agent.rounds / max(1, a.rounds))
        finished = (agent.rounds >= a.rounds and pretrain_left <= 0) or elapsed >= a.minutes * 60.0
        due = pretrain_left <= 0 and (agent.rounds % a.eval_every_rounds == 0 or finished)
        if due and evaluated_at != agent.rounds:  # ---- score the greedy policy, keep the best ----
            evaluated_at = agent.rounds
            v, score = evaluate_policy(a, agent.net, val + fam_val, len(val), heur_ref)
            log.append({"time_s": round(elapsed, 1), "episodes": agent.episodes, "updates": agent.updates,
                        "val_mean": v, "score": score, "loss": loss_val, "phase": "self-play"})
            fields = checkpoint_fields(a, agent, log, base, domain)
            if score < best:
                best = score
                save_checkpoint(out / "best.pt", agent.net, val_mean=v, score=score, **fields)
            save_checkpoint(out / "last.pt", agent.net, val_mean=v, score=score, **fields)
            bar.set_postfix(episodes=agent.episodes, val=f"{v:.3f}", ratio=f"{score:.4f}",
                            heuristic=f"{base['heuristic']:.3f}")
        if finished:
            stopped_by = "rounds" if agent.rounds >= a.rounds else "wall-clock cap"
            break
        beta = a.beta_start + (1.0 - a.beta_start) * progress
        if pretrain_left > 0:  # ---- pre-training on the demonstrations alone ----
            for _ in tqdm(range(pretrain_left), desc="pre-training", unit="update", leave=False):
                loss_val = learn(a, agent, rng, own, demo_rounds, beta, use_own=False)
            pretrain_left = 0
            continue
        # ---- play a round of episodes side by side ----
        tau = a.tau_start * (a.tau_end / a.tau_start) ** progress
        own.append(play(a, agent, stack_instances(round_instances(a, domain, agent.rounds)), tau, g))
        agent.episodes += a.n_envs
        agent.rounds += 1
        bar.update()
        if len(own) > a.replay_rounds:
            own.pop(0)
        if a.dagger and expert_rounds:  # ---- the policy's own states, the expert's labels ----
            drnd = expert_rounds[(agent.rounds - 1) % len(expert_rounds)]
            demo_rounds.append(play(a, agent, drnd.d, tau, g, expert=drnd.expert))
        for _ in range(a.updates_per_round):  # ---- learn ----
            loss_val = learn(a, agent, rng, own, demo_rounds, beta, use_own=True)
    bar.close()
    return write_summary(a, out, log, base, agent, domain, demo_objs, stopped_by,
                         (time.perf_counter() - t0) / 60.0)


# The accepted range of each numeric hyperparameter (inclusive; None: unbounded); --help shows them.
RANGES: dict[str, tuple[float | None, float | None]] = {
    "seed": (0, 2**31 - 1), "rounds": (0, None), "minutes": (1e-3, None), "dim": (1, None),
    "heads": (1, None), "layers": (1, None), "ffn": (1, None), "reward_scale": (1e-9, None),
    "correction": (0, None), "lr": (1e-12, 1.0), "batch": (1, None), "n_step": (1, None),
    "target_sync": (1, None), "updates_per_round": (0, None), "grad_clip": (1e-12, None),
    "tau_start": (1e-12, None), "tau_end": (1e-12, None), "n_envs": (1, 64), "replay_rounds": (1, None),
    "alpha": (0, None), "beta_start": (0, 1), "p_paper": (0, 1), "lattice_fraction": (0, 1),
    "n_demos": (0, None), "demo_max_stall": (1, None), "demo_batch": (1, None), "margin": (0, None),
    "margin_weight": (0, None), "pretrain_updates": (0, None), "workers": (1, None),
    "threads": (1, None), "eval_every_rounds": (1, None), "val_size": (1, 100),
    "family_val_size": (0, None), "train_seed_base": (0, None),
}


def _comments() -> dict[str, str]:
    """Each field's comment in the class body above: its --help text."""
    found = re.findall(r"^    (\w+): [^=]+= [^#\n]+#\s*(.+)$", inspect.getsource(Args), re.M)
    return dict(found)


def _range_text(name: str) -> str:
    lo, hi = RANGES.get(name, (None, None))
    if lo is None and hi is None:
        return ""
    return f"{lo:g} to {hi:g}" if hi is not None else f">= {lo:g}"


def _checked(name: str, kind: type, text: str) -> float | int:
    try:
        v = kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None
    lo, hi = RANGES.get(name, (None, None))
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise argparse.ArgumentTypeError(f"{v:g} is outside the accepted range {_range_text(name)}")
    return v


def _truth(text: str) -> bool:
    if text.lower() not in ("1", "true", "yes", "0", "false", "no"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() in ("1", "true", "yes")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    comments = _comments()
    for k, v in asdict(Args()).items():
        kind = type(v)
        rng = _range_text(k)
        what = "; ".join(x for x in (comments.get(k, ""), rng and f"range {rng}", f"default {v!r}") if x)
        if kind is bool:
            p.add_argument(f"--{k.replace('_', '-')}", type=_truth, default=v, metavar="true|false",
                           help=what)
        elif kind in (int, float):
            p.add_argument(f"--{k.replace('_', '-')}", type=lambda t, k=k, kind=kind: _checked(k, kind, t),
                           default=v, metavar=kind.__name__.upper(), help=what)
        else:
            p.add_argument(f"--{k.replace('_', '-')}", type=kind, default=v, help=what)
    a = Args(**vars(p.parse_args(argv)))
    if a.dim % a.heads:
        p.error(f"--dim {a.dim} must be a multiple of --heads {a.heads}")
    if a.tau_end > a.tau_start:
        p.error(f"--tau-end {a.tau_end:g} must not exceed --tau-start {a.tau_start:g}")
    s = train(a)
    print(json.dumps({k: s[k] for k in ("best_val_mean", "best_score", "episodes")}, indent=2))
    print(f"validation heuristic {s['validation_baselines']['heuristic']:.4f}, "
          f"random best {s['validation_baselines']['random_best']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
