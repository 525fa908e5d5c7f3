"""Train the DQN agent (paper Algorithm 1, sections 4.2-4.3). One file, every hyperparameter below.

    python -m ckboo.rl.train_dqn --minutes 25 --seed 0 --out runs/dqn
    python -m ckboo.rl.train_dqn --minutes 10 --resume runs/dqn/last.pt --out runs/dqn

Each round draws ``n_envs`` fresh random instances from the generator (doses from the phantom
patients + the paper's augmentation) and plays them side by side as tensors, one forward pass
per step for all of them, picking actions by softmax (Boltzmann) over Q / temperature with the
temperature annealed geometrically from exploration to exploitation. Transitions go to a
prioritized replay (proportional, alpha; importance weights with beta annealed to 1). Targets
are n-step returns (n = ``n_step``) bootstrapped with double DQN from a target network
synchronized every ``target_sync`` updates; Huber loss weighted by the importance weights;
Adam (1e-4: the paper's 4e-4 diverged here), batch 32. Every ``eval_every_s`` seconds the
greedy policy is scored on the fixed 100 validation instances next to random (best, worst,
mean of 50) and the heuristic; the
checkpoint with the best validation mean is kept. At the end the best checkpoint is scored on
the test set. Outputs in ``--out``: best.pt, last.pt, train_log.csv, summary.json, training.png.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import solvers  # noqa: F401  (registers the baselines)
from ckboo.atomic import write_text_atomic
from ckboo.generator import instance_set, random_instance
from ckboo.registry import make_solver
from ckboo.rl.checkpoint import load_checkpoint, save_checkpoint
from ckboo.rl.env import BatchEnv, InstanceTensors, State, stack_instances
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import greedy_decode, objective_of, softmax_actions
from ckboo.rl.replay import PrioritizedReplay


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
    correction: float = 0.05  # bound of the learned correction to the greedy step cost
    # learning
    lr: float = 1e-4  # the paper's 4e-4 diverged here within 2 minutes (val 12.1 -> 48)
    batch: int = 32
    n_step: int = 5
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
    # evaluation
    eval_every_s: float = 90.0
    val_size: int = 100
    train_seed_base: int = 10_000_000  # training instances never collide with val/test seeds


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


def baselines(val) -> dict[str, float]:
    rnd = [make_solver("random").solve(i, time_limit=10, seed=0).extras for i in val]
    heur = [make_solver("heuristic").solve(i, time_limit=10, seed=0).objective for i in val]
    return {"heuristic": float(np.mean(heur)), "random_best": float(np.mean([r["best"] for r in rnd])),
            "random_worst": float(np.mean([r["worst"] for r in rnd])),
            "random_mean": float(np.mean([r["mean"] for r in rnd]))}


def plot_log(log: list[dict], base: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["episodes"] for r in log]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.fill_between([0, max(ep + [1])], base["random_best"], base["random_worst"], color="tab:gray",
                    alpha=0.25, label="random: best to worst of 50")
    ax.axhline(base["random_mean"], color="tab:gray", lw=1, ls=":", label="random: mean of 50")
    ax.axhline(base["heuristic"], color="tab:orange", lw=1.5, label="heuristic")
    if "ils" in base:
        ax.axhline(base["ils"], color="tab:green", lw=1.5, ls="--", label="ILS (near-optimal)")
    ax.plot(ep, [r["val_mean"] for r in log], "o-", color="tab:blue", ms=3, label="DQN (greedy)")
    ax.set_yscale("log")  # the random band spans an order of magnitude above the other lines
    ax.set(xlabel="training episodes", ylabel="mean validation objective (log scale, lower is better)",
           title="Validation objective during training (paper Figure 4 analog)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    val = list(instance_set("validation", size=a.val_size))
    base = baselines(val)
    probe = random_instance(a.train_seed_base)
    n, N = probe.n_nodes, probe.n_beams
    store = InstanceStore(a.instance_slots, n)
    replay = PrioritizedReplay(a.buffer, {
        "slot": ((), np.int64), "prefix": ((N,), np.int64), "t": ((), np.int64),
        "action": ((), np.int64), "ret": ((), np.float32), "t_next": ((), np.int64)}, alpha=a.alpha)
    best = min([r["val_mean"] for r in log], default=float("inf"))
    budget = a.minutes * 60.0
    t0 = time.perf_counter()
    last_eval = -1e9
    bar = tqdm(total=int(budget), desc="training", unit="s")
    loss_val = float("nan")

    def evaluate_now() -> float:
        net.eval()
        v = float(objective_of(val, greedy_decode(net, val)).mean())
        net.train()
        return v

    while True:
        elapsed = time.perf_counter() - t0
        progress = min(1.0, elapsed / budget)
        if elapsed - last_eval >= a.eval_every_s or progress >= 1.0:
            last_eval = elapsed
            v = evaluate_now()
            log.append({"time_s": round(elapsed, 1), "episodes": episodes, "updates": updates,
                        "val_mean": v, "loss": loss_val})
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
        # ---- play a round of episodes side by side ----
        tau = a.tau_start * (a.tau_end / a.tau_start) ** progress
        seeds = a.train_seed_base + a.seed * 1_000_000 + episodes + np.arange(a.n_envs)
        d = stack_instances([random_instance(int(s)) for s in seeds])
        slots = store.put(d)
        env = BatchEnv(d, reward_scale=a.reward_scale)
        rewards = torch.zeros(a.n_envs, N, dtype=torch.float64)
        with torch.no_grad():
            while not env.done:
                t = env.t
                act = softmax_actions(net(env.state()), tau, g)
                rewards[:, t] = env.step(act)
        episodes += a.n_envs
        seq = env.sequence.numpy()
        r = rewards.numpy()
        for t in range(N):
            t_next = min(t + a.n_step, N)
            replay.add(slot=slots, prefix=seq, t=np.full(a.n_envs, t), action=seq[:, t],
                       ret=r[:, t:t_next].sum(axis=1).astype(np.float32),
                       t_next=np.full(a.n_envs, t_next))
        # ---- learn ----
        beta = a.beta_start + (1.0 - a.beta_start) * progress
        for _ in range(a.updates_per_round):
            idx, b, w = replay.sample(rng, a.batch, beta)
            d_b = store.get(b["slot"])
            prefix = torch.as_tensor(b["prefix"])
            s = State.from_prefixes(d_b, prefix, torch.as_tensor(b["t"]))
            q = net(s).gather(1, torch.as_tensor(b["action"])[:, None]).squeeze(1)
            with torch.no_grad():
                tn = torch.as_tensor(b["t_next"])
                done = tn >= N
                s2 = State.from_prefixes(d_b, prefix, tn.clamp(max=N - 1))
                a2 = net(s2).argmax(1)
                q2 = target(s2).gather(1, a2[:, None]).squeeze(1)
                y = torch.as_tensor(b["ret"]) + torch.where(done, torch.zeros_like(q2), q2)
            td = q - y
            loss = (torch.as_tensor(w) * torch.nn.functional.smooth_l1_loss(q, y, reduction="none",
                                                                            beta=0.1)).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), a.grad_clip)
            opt.step()
            replay.update_priorities(idx, td.detach().numpy())
            updates += 1
            loss_val = float(loss.detach())
            if updates % a.target_sync == 0:
                target.load_state_dict(net.state_dict())
        bar.n = int(min(budget, time.perf_counter() - t0))
        bar.refresh()
    bar.close()
    # ---- final: best checkpoint on the test set ----
    best_net, meta = load_checkpoint(out / "best.pt")
    test = list(instance_set("test", size=a.val_size))
    test_dqn = float(objective_of(test, greedy_decode(best_net, test)).mean())
    test_base = baselines(test)
    summary = {"best_val_mean": meta["val_mean"], "best_episodes": meta["episodes"],
               "episodes": episodes, "updates": updates, "minutes": a.minutes,
               "validation_baselines": base, "test_dqn_mean": test_dqn, "test_baselines": test_base,
               "args": asdict(a), "torch": torch.__version__}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    lines = ["time_s,episodes,updates,val_mean,loss"] + [
        f"{r['time_s']},{r['episodes']},{r['updates']},{r['val_mean']:.6f},{r['loss']:.6g}" for r in log]
    write_text_atomic(out / "train_log.csv", "\n".join(lines) + "\n")
    plot_log(log, base, out / "training.png")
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
