"""Train the DQN agent (paper Algorithm 1, sections 4.2-4.3), from demonstrations (DQfD).
One file, every hyperparameter below.

    python -m ckboo.training.train_dqn --minutes 30 --seed 0 --out runs/dqn
    python -m ckboo.training.train_dqn --minutes 10 --resume runs/dqn/last.pt --out runs/dqn

1. Demonstrations: ``n_demos`` fresh random instances solved by the ILS expert (stall-limited,
   so deterministic), stored as n-step transitions (Hester et al. 2018, DQfD).
2. Pre-training, ``pretrain_updates`` updates on the demonstrations alone: double-DQN TD loss
   plus the large-margin loss max_a [Q(s,a) + margin (a != a_E)] - Q(s, a_E).
3. Self-play: each round draws ``n_envs`` fresh random instances from the generator (doses
   from the phantom patients + the paper's augmentation) and plays them side by side as
   tensors, one forward pass per step for all of them, picking actions by softmax (Boltzmann)
   over Q / temperature, the temperature annealed geometrically from exploration to
   exploitation. Transitions go to a prioritized replay (proportional, alpha; importance
   weights with beta annealed to 1). Every update uses ``batch`` replayed transitions (TD loss
   weighted by the importance weights) and ``demo_batch`` demonstration transitions (TD +
   margin loss).

Targets are n-step returns (n = ``n_step`` = 25 = n_beams: Monte-Carlo) bootstrapped with double
DQN from a target network synchronized every ``target_sync`` updates; Huber loss; Adam, batch 32.
Every ``eval_every_s`` seconds the greedy policy is scored on the fixed 100 validation instances
next to random (best, worst, mean of 50), the heuristic and the demonstrator; the checkpoint
with the best validation mean is kept. At the end the best checkpoint is scored on the test
set. The budget is wall-clock and includes steps 1-2. Outputs in ``--out``: best.pt, last.pt,
train_log.csv, summary.json, training.png.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import solvers  # noqa: F401  (registers the baselines)
from ckboo.atomic import write_text_atomic
from ckboo.generator import instance_set, random_instance, training_instance
from ckboo.harness import SolverSpec, solve_all
from ckboo.report.figures import plot_training
from ckboo.rl.checkpoint import load_checkpoint, save_checkpoint
from ckboo.rl.env import BatchEnv, InstanceTensors, State, stack_instances
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import greedy_decode, objective_of, softmax_actions
from ckboo.rl.replay import PrioritizedReplay
from ckboo.stop import Stop
from ckboo.training.demonstrations import make_demonstrations, margin_loss


@dataclass
class Args:
    seed: int = 0
    minutes: float = 25.0  # wall-clock budget of this run
    out: str = "runs/dqn"
    resume: str = ""
    # model (dim 64 rather than the paper's 128: 2.2x faster on 2 cores, see the README)
    dim: int = 64
    heads: int = 4
    layers: int = 2
    ffn: int = 128
    residual: bool = True
    reward_scale: float = 0.1  # the paper's gamma: rewards near zero
    correction: float = 0.1  # bound of the learned correction to the greedy step cost
    # learning
    lr: float = 2e-4  # the paper's 4e-4 diverged here in plain DQN within 2 minutes (12.1 -> 48)
    batch: int = 32
    n_step: int = 25  # = n_beams: Monte-Carlo returns
    target_sync: int = 100  # updates
    updates_per_round: int = 25
    grad_clip: float = 5.0
    # exploration: softmax over Q / tau, tau annealed geometrically over the budget
    tau_start: float = 0.03
    tau_end: float = 0.002
    # replay
    n_envs: int = 32  # episodes played side by side
    buffer: int = 50_000
    instance_slots: int = 512  # instances kept for replayed transitions
    alpha: float = 0.6
    beta_start: float = 0.4
    # demonstrations (DQfD): expert ILS trajectories, a large-margin loss on the expert's
    # actions beside the TD loss, and a pre-training phase on them alone (0 demos: plain DQN)
    n_demos: int = 4000
    demo_max_stall: int = 20  # ILS stopping rule: ~0.1 s per 100-node instance, deterministic
    demo_batch: int = 32  # demonstration transitions in every update, beside ``batch`` own ones
    margin: float = 0.01  # scaled reward units: about a fifth of one step cost
    margin_weight: float = 1.0
    pretrain_updates: int = 3000  # the validation mean plateaus after ~2500 (8000 measured)
    workers: int = 2  # processes for the demonstrations
    # evaluation
    eval_every_s: float = 90.0
    val_size: int = 100
    train_seed_base: int = 10_000_000  # training instances never collide with val/test seeds
    lattice_fraction: float = 0.5  # share of training instances with lattice node sets (as the
    # patients have); the rest, like validation and test, quasi-random on the cap


class InstanceStore:
    """The tensors of the last ``slots`` training instances, for replayed transitions."""

    def __init__(self, slots: int, n: int):
        self.slots, self.n = slots, n
        self.dist = torch.zeros(slots, n, n, dtype=torch.float64)
        self.spread = torch.zeros(slots, n, n, dtype=torch.float64)
        self.score = torch.zeros(slots, n, dtype=torch.float64)
        self.cos = torch.zeros(slots, n, n)
        self.feats: torch.Tensor | None = None
        self.home = torch.zeros(slots, dtype=torch.long)
        self.ret = torch.zeros(slots, dtype=torch.bool)
        self.next = 0
        self.n_beams = 0

    def put(self, d: InstanceTensors) -> np.ndarray:
        idx = (self.next + np.arange(d.batch)) % self.slots
        self.next = int((self.next + d.batch) % self.slots)
        if self.feats is None:
            self.feats = torch.zeros(self.slots, self.n, d.node_feats.shape[-1])
        t = torch.as_tensor(idx)
        self.dist[t], self.spread[t], self.score[t], self.cos[t] = d.dist, d.spread, d.score, d.cos
        self.feats[t], self.home[t], self.ret[t] = d.node_feats, d.home, d.return_home
        self.n_beams = d.n_beams
        return idx

    def get(self, idx: np.ndarray) -> InstanceTensors:
        t = torch.as_tensor(idx)
        return InstanceTensors(self.dist[t], self.score[t], self.spread[t], self.cos[t],
                               self.feats[t], self.home[t], self.n_beams, self.ret[t])


# the solvers behind the baseline keys of the training summary (Figure 4 colors them so)
BASELINE_SOLVERS = {"random": "random", "heuristic": "heuristic", "expert": "ils"}


def baselines(val, expert_max_stall: int) -> dict[str, float]:
    """Random, the heuristic and the demonstrator on ``val``, through the one runner."""
    res = solve_all(val, [SolverSpec("random"), SolverSpec("heuristic"),
                          SolverSpec("ils", stops=(Stop(max_stall=expert_max_stall),), label="expert")])
    rnd = [s.extras for s in res.solutions("random")]
    heur = [s.objective for s in res.solutions("heuristic")]
    expert = [s.objective for s in res.solutions("expert")]
    return {"heuristic": float(np.mean(heur)), "random_best": float(np.mean([r["best"] for r in rnd])),
            "random_worst": float(np.mean([r["worst"] for r in rnd])),
            "random_mean": float(np.mean([r["mean"] for r in rnd])), "expert": float(np.mean(expert))}


TRANSITION_FIELDS = ("slot", "prefix", "t", "action", "ret", "t_next")


def transitions(slots: np.ndarray, seq: np.ndarray, rewards: np.ndarray, n_step: int) -> list[dict]:
    """The n-step transitions of whole episodes (one row of ``seq``/``rewards`` each)."""
    B, N = seq.shape
    out = []
    for t in range(N):
        t_next = min(t + n_step, N)
        out.append({"slot": slots, "prefix": seq, "t": np.full(B, t), "action": seq[:, t],
                    "ret": rewards[:, t:t_next].sum(axis=1).astype(np.float32),
                    "t_next": np.full(B, t_next)})
    return out


def cat_tensors(a: InstanceTensors, b: InstanceTensors) -> InstanceTensors:
    """Two batches of instance tensors as one (same node count and n_beams)."""
    return InstanceTensors(**{f.name: a.n_beams if f.name == "n_beams" else
                              torch.cat([getattr(a, f.name), getattr(b, f.name)])
                              for f in fields(InstanceTensors)})


def cat_batches(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([a[k], b[k]]) for k in TRANSITION_FIELDS}


def train(a: Args) -> dict:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    g = torch.Generator().manual_seed(a.seed)
    torch.set_num_threads(2)
    cfg = ModelConfig(dim=a.dim, heads=a.heads, layers=a.layers, ffn=a.ffn, residual=a.residual,
                      reward_scale=a.reward_scale, correction=a.correction)
    net = QNetwork(cfg)
    episodes = updates = 0
    log: list[dict] = []
    if a.resume:
        net, meta = load_checkpoint(a.resume)
        cfg = net.cfg
        episodes, updates, log = meta.get("episodes", 0), meta.get("updates", 0), meta.get("log", [])
    net.train()
    target = QNetwork(cfg)
    target.load_state_dict(net.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    t0 = time.perf_counter()
    budget = a.minutes * 60.0
    val = list(instance_set("validation", size=a.val_size))
    base = baselines(val, a.demo_max_stall)
    probe = random_instance(a.train_seed_base)
    n, N = probe.n_nodes, probe.n_beams
    store = InstanceStore(a.instance_slots, n)
    replay = PrioritizedReplay(a.buffer, {
        "slot": ((), np.int64), "prefix": ((N,), np.int64), "t": ((), np.int64),
        "action": ((), np.int64), "ret": ((), np.float32), "t_next": ((), np.int64)}, alpha=a.alpha)
    # ---- demonstrations: expert trajectories on their own instances (seeds apart from episodes) ----
    demo_seeds = [a.train_seed_base + a.seed * 1_000_000 + 900_000 + k for k in range(a.n_demos)]
    demos = (make_demonstrations(demo_seeds, a.demo_max_stall, a.workers,
                                 lattice_fraction=a.lattice_fraction) if a.n_demos else [])
    demo_store = InstanceStore(max(1, a.n_demos), n)
    demo_rows: list[dict] = []
    for s0 in range(0, len(demos), a.n_envs):
        chunk = demos[s0:s0 + a.n_envs]
        d = stack_instances([training_instance(x.seed, a.lattice_fraction) for x in chunk])
        slots = demo_store.put(d)
        env = BatchEnv(d, reward_scale=a.reward_scale)
        seq = torch.tensor([x.sequence for x in chunk])
        r = torch.stack([env.step(seq[:, t]) for t in range(N)], dim=1)
        demo_rows += transitions(slots, seq.numpy(), r.numpy(), a.n_step)
    demo_data = ({k: np.concatenate([row[k] for row in demo_rows]) for k in TRANSITION_FIELDS}
                 if demo_rows else {})
    n_demo_tr = len(demo_data["t"]) if demo_rows else 0
    demo_mean = float(np.mean([x.objective for x in demos])) if demos else float("nan")
    best = min([r["val_mean"] for r in log], default=float("inf"))
    last_eval = -1e9
    bar = tqdm(total=int(budget), desc="training", unit="s")
    loss_val = float("nan")
    pretrain_left = a.pretrain_updates if (demos and not a.resume) else 0

    def evaluate_now() -> float:
        net.eval()
        v = float(objective_of(val, greedy_decode(net, val)).mean())
        net.train()
        return v

    def learn(beta: float, own: bool) -> float:
        """One update: TD on own (PER) transitions and on demonstrations, margin on the latter."""
        nonlocal updates
        parts: list[tuple[InstanceTensors, dict]] = []
        idx = w = None
        if own:
            idx, b, w = replay.sample(rng, a.batch, beta)
            parts.append((store.get(b["slot"]), b))
        if n_demo_tr:
            k = rng.integers(0, n_demo_tr, a.demo_batch)
            parts.append((demo_store.get(demo_data["slot"][k]), {f: v[k] for f, v in demo_data.items()}))
        d_b, b = parts[0]
        for d2, b2 in parts[1:]:
            d_b, b = cat_tensors(d_b, d2), cat_batches(b, b2)
        weights = torch.ones(len(b["t"]))
        if own:
            weights[:a.batch] = torch.as_tensor(w)
        prefix = torch.as_tensor(b["prefix"])
        q_all = net(State.from_prefixes(d_b, prefix, torch.as_tensor(b["t"])))
        act = torch.as_tensor(b["action"])
        q = q_all.gather(1, act[:, None]).squeeze(1)
        with torch.no_grad():
            tn = torch.as_tensor(b["t_next"])
            done = tn >= N
            s2 = State.from_prefixes(d_b, prefix, tn.clamp(max=N - 1))
            a2 = net(s2).argmax(1)
            q2 = target(s2).gather(1, a2[:, None]).squeeze(1)
            y = torch.as_tensor(b["ret"]) + torch.where(done, torch.zeros_like(q2), q2)
        td = q - y
        loss = (weights * torch.nn.functional.smooth_l1_loss(q, y, reduction="none", beta=0.1)).mean()
        if n_demo_tr:
            m = len(b["t"]) - a.demo_batch
            loss = loss + a.margin_weight * margin_loss(q_all[m:], act[m:], a.margin).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), a.grad_clip)
        opt.step()
        if own:
            replay.update_priorities(idx, td[:a.batch].detach().numpy())
        updates += 1
        if updates % a.target_sync == 0:
            target.load_state_dict(net.state_dict())
        return float(loss.detach())

    while True:
        elapsed = time.perf_counter() - t0
        progress = min(1.0, elapsed / budget)
        if elapsed - last_eval >= a.eval_every_s or progress >= 1.0:
            last_eval = elapsed
            v = evaluate_now()
            log.append({"time_s": round(elapsed, 1), "episodes": episodes, "updates": updates,
                        "val_mean": v, "loss": loss_val,
                        "phase": "pretrain" if pretrain_left > 0 else "self-play"})
            extra = {"episodes": episodes, "updates": updates, "log": log, "args": asdict(a),
                     "baselines": base}
            if v < best:
                best = v
                save_checkpoint(out / "best.pt", net, val_mean=v, **extra)
            save_checkpoint(out / "last.pt", net, val_mean=v, **extra)
            bar.set_postfix(episodes=episodes, val=f"{v:.3f}", best=f"{best:.3f}",
                            heuristic=f"{base['heuristic']:.3f}")
            if progress >= 1.0:
                break
        beta = a.beta_start + (1.0 - a.beta_start) * progress
        if pretrain_left > 0:  # ---- pre-training on the demonstrations alone ----
            for _ in range(min(pretrain_left, a.updates_per_round)):
                loss_val = learn(beta, own=False)
            pretrain_left -= a.updates_per_round
        else:
            # ---- play a round of episodes side by side ----
            tau = a.tau_start * (a.tau_end / a.tau_start) ** progress
            seeds = a.train_seed_base + a.seed * 1_000_000 + episodes + np.arange(a.n_envs)
            d = stack_instances([training_instance(int(s), a.lattice_fraction) for s in seeds])
            slots = store.put(d)
            env = BatchEnv(d, reward_scale=a.reward_scale)
            rewards = torch.zeros(a.n_envs, N, dtype=torch.float64)
            with torch.no_grad():
                while not env.done:
                    t = env.t
                    act = softmax_actions(net(env.state()), tau, g)
                    rewards[:, t] = env.step(act)
            episodes += a.n_envs
            for row in transitions(slots, env.sequence.numpy(), rewards.numpy(), a.n_step):
                replay.add(**row)
            # ---- learn ----
            for _ in range(a.updates_per_round):
                loss_val = learn(beta, own=True)
        bar.n = int(min(budget, time.perf_counter() - t0))
        bar.refresh()
    bar.close()
    # ---- final: best checkpoint on the test set ----
    best_net, meta = load_checkpoint(out / "best.pt")
    test = list(instance_set("test", size=a.val_size))
    test_dqn = float(objective_of(test, greedy_decode(best_net, test)).mean())
    test_base = baselines(test, a.demo_max_stall)
    summary = {"best_val_mean": meta["val_mean"], "best_episodes": meta["episodes"],
               "episodes": episodes, "updates": updates, "minutes": a.minutes,
               "demonstrations": len(demos), "demonstration_mean": demo_mean,
               "validation_baselines": base, "test_dqn_mean": test_dqn, "test_baselines": test_base,
               "args": asdict(a), "torch": torch.__version__}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = ["time_s,episodes,updates,val_mean,loss,phase"] + [
        f"{r['time_s']},{r['episodes']},{r['updates']},{r['val_mean']:.6f},{r['loss']:.6g},"
        f"{r.get('phase', 'self-play')}" for r in log]
    write_text_atomic(out / "train_log.csv", "\n".join(lines) + "\n")
    plot_training(log, base, out / "training.png")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for k, v in asdict(Args()).items():
        kind = type(v)
        if kind is bool:
            p.add_argument(f"--{k.replace('_', '-')}", type=lambda s: s.lower() in ("1", "true", "yes"),
                           default=v)
        else:
            p.add_argument(f"--{k.replace('_', '-')}", type=kind, default=v)
    a = Args(**vars(p.parse_args(argv)))
    s = train(a)
    print(json.dumps({k: s[k] for k in ("best_val_mean", "test_dqn_mean", "episodes")}, indent=2))
    print(f"validation heuristic {s['validation_baselines']['heuristic']:.4f}, "
          f"random best {s['validation_baselines']['random_best']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
