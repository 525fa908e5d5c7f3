"""Train ``nco`` by imitation of the ILS expert: every suffix of every expert sequence is one
example (``ckboo train nco``). One readable file; every hyperparameter is a field of :class:`Args`.

    ckboo train nco --phase labels --labels 6000 --workers 2   # expert labels (resumable)
    ckboo train nco --phase train --updates 20000               # training (resumable)

**Data.** ``labels.csv`` (:mod:`ckboo.training.nco_labels`) holds, per training-family draw, its
seed and the expert's sequence. Update u of epoch e takes the draws ``perm_e[u G : (u + 1) G]``
(``G = instances_per_update``), regenerates them from their seeds, and makes every suffix an
example: the reduced instance after the expert's first t beams, whose label is the expert's
beam t + 1. A closed path is the same tour read backwards, so both directions are examples. An
update is a function of (seed, update index) alone, made in a data-loader process beside the
optimizer, so a resumed run continues the same stream.

**Budget.** Work, not wall time: ``updates`` optimizer steps. Every ``eval_every`` updates the
network decodes greedily the 100 validation instances (gap to their best known) and 32 in-family
validation draws (gap to the expert's label); ``best.pt`` is the lowest mean of the two gaps,
``last.pt`` the latest; ``state.pt`` holds the optimizer and the random state for ``--resume``.
Nothing held out is read.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ckboo.core.atomic import write_text_atomic
from ckboo.core.checkpoint_file import CheckpointError, load_checkpoint_file, save_checkpoint_file
from ckboo.core.instance import Instance, load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.stop import Stop
from ckboo.data.nco_family import NCO_FAMILY, NCO_VALIDATION_SEED, NcoFamily, nco_family_instance
from ckboo.nco.checkpoint import instance_domain_values, load_nco, save_nco
from ckboo.nco.decode import best_rollout, collate, light_inputs
from ckboo.nco.model import NcoConfig, NcoLightPolicy, NcoPolicy, grow_from, make_policy
from ckboo.nco.reduced import Problem, Reduced, legal, static_tokens, step_tokens
from ckboo.training.nco_labels import Label, generate_labels, read_labels
from solvers.ils import ils_sequence


@dataclass
class Args:
    seed: int = 0
    out: str = "runs/nco"
    phase: str = "all"  # labels, train or all
    # labels (the expert: ILS stopped after `label_stall` kicks without improvement)
    labels: int = 6000
    label_stall: int = 100
    workers: int = 1
    scheduler: str = ""
    # the network
    dim: int = 64
    heads: int = 4
    layers: int = 4
    ffn: int = 128
    pair_hidden: int = 16
    window: int = 64
    decoder: str = "heavy"  # or "light" (encoder once, POMO style): the alternative measured
    # optimization
    updates: int = 20000
    instances_per_update: int = 4
    max_examples: int = 256  # per update, subsampled when the draws give more
    lr: float = 5e-4
    lr_final: float = 5e-5
    warmup: int = 200
    weight_decay: float = 1e-5
    grad_clip: float = 1.0
    threads: int = 1
    data_workers: int = 1
    # evaluation and checkpoints
    eval_every: int = 1000
    val_size: int = 100
    family_val_size: int = 32
    domain_sample: int = 300  # family draws whose term scales bound the recorded training domain
    stop_after: int = 0  # > 0: end this sitting after so many updates (checkpointed; --resume goes on)
    resume: bool = False
    init_from: str = ""  # an nco checkpoint to start from (fine-tuning); extra layers start as the identity

    def model_config(self) -> NcoConfig:
        return NcoConfig(dim=self.dim, heads=self.heads, layers=self.layers, ffn=self.ffn,
                         pair_hidden=self.pair_hidden, window=self.window, decoder=self.decoder)


# ----- examples ----------------------------------------------------------------------------------
def expert_steps(prob: Problem, sequence: tuple[int, ...], window: int
                 ) -> Iterator[tuple[Reduced, np.ndarray, np.ndarray, int]]:
    """The expert's walk: for every suffix of ``sequence`` (and of its reverse on a closed path,
    the same tour read backwards) the reduced instance before its first beam, the candidate
    window, which candidates are legal, and the index of the expert's beam among them. The
    reduced instance is extended after the consumer has read it."""
    orders = [list(sequence)] + ([list(sequence)[::-1]] if prob.inst.return_home else [])
    for seq in orders:
        red = Reduced(prob)
        for nxt in seq:
            cand = red.window(window, must=nxt)
            yield red, cand, legal(red, cand), int(np.flatnonzero(cand == nxt)[0])
            red.add(nxt)


def examples_of(inst: Instance, sequence: tuple[int, ...], window: int
                ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    """The heavy decoder's examples: (tokens, glob, pairs, legal, target token index) per step
    of :func:`expert_steps` (tokens 0 and 1 are the current node and the global token)."""
    out = []
    for red, cand, ok, target in expert_steps(Problem.of(inst), sequence, window):
        tok, g, pairs = step_tokens(red, cand)
        out.append((tok, g, pairs, ok, 2 + target))
    return out


def light_examples_of(inst: Instance, sequence: tuple[int, ...], window: int) -> tuple:
    """The light decoder's data of one instance: its static inputs once, and every step of
    :func:`expert_steps` as candidate ids and step features."""
    prob = Problem.of(inst)
    static = tuple(torch.from_numpy(x) for x in static_tokens(prob))
    reds, steps, targets = [], [], []
    for red, cand, ok, target in expert_steps(prob, sequence, window):
        reds.append(red.copy())
        steps.append((cand, ok))
        targets.append(target)
    cur, cand, pad, feats, glob = light_inputs(reds, steps)
    ok = torch.zeros(pad.shape, dtype=torch.bool)
    for b, (_, legal_b) in enumerate(steps):
        ok[b, :legal_b.size] = torch.from_numpy(legal_b)
    return static, (cur, cand, pad, feats, glob), ok, torch.tensor(targets)


class UpdateStream(torch.utils.data.IterableDataset):
    """The batches of updates ``start, start + 1, ...``; batch u is a function of (seed, u)."""

    def __init__(self, labels: list[Label], a: Args, start: int):
        self.labels, self.a, self.start = labels, a, start

    def batch(self, u: int):
        a = self.a
        per_epoch = max(1, len(self.labels) // a.instances_per_update)
        epoch, k = divmod(u, per_epoch)
        perm = np.random.default_rng([a.seed, 11, epoch]).permutation(len(self.labels))
        picked = perm[k * a.instances_per_update:(k + 1) * a.instances_per_update]
        rng = np.random.default_rng([a.seed, 12, u])
        if a.decoder == "light":
            return [light_examples_of(nco_family_instance(self.labels[int(i)].seed),
                                      self.labels[int(i)].sequence, a.window) for i in picked]
        ex = []
        for i in picked:
            lb = self.labels[int(i)]
            ex.extend(examples_of(nco_family_instance(lb.seed), lb.sequence, a.window))
        if len(ex) > a.max_examples:
            ex = [ex[j] for j in np.sort(rng.choice(len(ex), a.max_examples, replace=False))]
        tok, glob, pairs, pad = collate([(t, g, p) for t, g, p, _, _ in ex])
        ok = torch.zeros(pad.shape, dtype=torch.bool)
        for b, (_, _, _, legal_b, _) in enumerate(ex):
            ok[b, 2:2 + legal_b.size] = torch.from_numpy(legal_b)
        target = torch.tensor([e[4] for e in ex])
        return tok, glob, pairs, pad, ok, target

    def __iter__(self):
        torch.set_num_threads(1)
        u = self.start
        while True:
            yield self.batch(u)
            u += 1


# ----- evaluation --------------------------------------------------------------------------------
def validation_sets(a: Args, out: Path) -> tuple[list[Instance], np.ndarray, list[Instance], np.ndarray]:
    """The validation instances with their best known, and in-family draws with the expert's
    objective (computed once, stored in ``out/family_val.csv``)."""
    val_dir = INSTANCES_DIR / "validation"
    best = {}
    with open(val_dir / "best_known.csv", encoding="utf-8", newline="") as fh:
        for row in csv.DictReader(fh):
            best[row["instance"]] = float(row["objective"])
    val = [load_instance(p) for p in sorted(val_dir.glob("val-*.json"))[:a.val_size]]
    val_ref = np.array([best[i.name] for i in val])
    fam = [nco_family_instance(NCO_VALIDATION_SEED + k) for k in range(a.family_val_size)]
    cache = out / "family_val.csv"
    ref: dict[int, float] = {}
    if cache.exists():
        with open(cache, encoding="utf-8", newline="") as fh:
            ref = {int(r["seed"]): float(r["objective"]) for r in csv.DictReader(fh)}
    for k, inst in enumerate(tqdm(fam, desc="in-family validation references", unit="inst")):
        s = NCO_VALIDATION_SEED + k
        if s not in ref:
            seq, _ = ils_sequence(inst, Stop(max_stall=a.label_stall).start(), seed=0)
            ref[s] = evaluate(inst, seq).total
    write_text_atomic(cache, "seed,objective\n" + "".join(f"{s},{v!r}\n" for s, v in sorted(ref.items())))
    fam_ref = np.array([ref[NCO_VALIDATION_SEED + k] for k in range(a.family_val_size)])
    return val, val_ref, fam, fam_ref


def mean_gap(net: NcoPolicy, insts: list[Instance], ref: np.ndarray) -> float:
    net.eval()
    objs = np.array([best_rollout(net, inst)[1] for inst in insts])
    net.train()
    return float(np.mean(np.where(np.isfinite(objs), objs / ref - 1.0, 1.0)) * 100)


# ----- training ----------------------------------------------------------------------------------
def training_domain(family: NcoFamily, labels: list[Label], sample: int = 300) -> dict[str, list[float]]:
    """The family's documented ranges, and the scale features' range over family draws."""
    vals = [instance_domain_values(nco_family_instance(NCO_VALIDATION_SEED + 10_000 + k))
            for k in range(sample)]
    dom = {"nodes": [float(family.nodes[0]), float(family.nodes[1])],
           "n_beams": [float(family.n_beams[0]), float(family.n_beams[1])],
           "spread_K": [0.0, float(family.spread_K[1])],
           "forbidden_share": [0.0, float(family.forbidden_fraction[1])]}
    for k in ("dose_scale", "leg_scale", "spread_scale"):
        x = np.array([v[k] for v in vals])
        dom[k] = [float(x.min()), float(x.max())]
    dom["labels"] = [float(len(labels)), float(len(labels))]
    return dom



def lr_at(a: Args, u: int) -> float:
    if u < a.warmup:
        return a.lr * (u + 1) / a.warmup
    t = min(1.0, (u - a.warmup) / max(1, a.updates - a.warmup))
    return a.lr_final + 0.5 * (a.lr - a.lr_final) * (1 + math.cos(math.pi * t))


def batch_loss(net: NcoPolicy | NcoLightPolicy, batch) -> torch.Tensor:
    """Mean cross-entropy of the expert's next beam over the update's examples."""
    if isinstance(net, NcoLightPolicy):
        total, count = 0.0, 0
        for static, inputs, ok, target in batch:
            logits = net.decode(net.encode(*static), *inputs).masked_fill(~ok, float("-inf"))
            total = total + F.cross_entropy(logits, target, reduction="sum")
            count += int(target.numel())
        return total / count
    tok, glob, pairs, pad, ok, target = batch
    return F.cross_entropy(net(tok, glob, pairs, pad).masked_fill(~ok, float("-inf")), target)


def train(a: Args) -> dict:
    out = Path(a.out)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    labels = read_labels(out / "labels.csv")
    if not labels:
        raise SystemExit(f"{out / 'labels.csv'}: no labels; run --phase labels first")
    cfg = a.model_config()
    net = make_policy(cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=a.weight_decay)
    start, log, best_score, domain = 0, [], math.inf, None
    resuming = a.resume and (out / "state.pt").exists()
    if a.init_from and not resuming:
        try:
            grow_from(net, load_nco(a.init_from)[0])
        except (CheckpointError, ValueError) as exc:
            raise SystemExit(f"--init-from {a.init_from}: {exc}") from None
    if resuming:
        try:
            st = load_checkpoint_file(out / "state.pt", "nco-state")
        except CheckpointError as exc:
            raise SystemExit(str(exc)) from None
        net.load_state_dict({k[4:]: v for k, v in st.tensors.items() if k.startswith("net.")})
        opt_state = torch.load(out / "optimizer.pt", map_location="cpu", weights_only=True)
        opt.load_state_dict(opt_state)
        start, log, best_score = st.meta["updates"], st.meta["log"], st.meta["best_score"]
        domain = st.meta.get("domain")  # a state written before it kept the domain: rebuilt
        torch.set_rng_state(st.tensors["torch_rng"])
    val, val_ref, fam, fam_ref = validation_sets(a, out)
    if domain is None:  # about a minute of family draws: once per run, kept in state.pt
        domain = training_domain(NCO_FAMILY, labels, a.domain_sample)
    stream = torch.utils.data.DataLoader(UpdateStream(labels, a, start), batch_size=None,
                                         num_workers=a.data_workers)
    t0 = time.perf_counter()
    bar = tqdm(total=a.updates, initial=start, desc="nco imitation", unit="update")
    net.train()
    u = start
    for batch in stream:
        if u >= a.updates:
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(a, u)
        loss = batch_loss(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), a.grad_clip)
        opt.step()
        u += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        sitting_over = a.stop_after > 0 and u - start >= a.stop_after
        if u % a.eval_every == 0 or u == a.updates or sitting_over:
            gv, gf = mean_gap(net, val, val_ref), mean_gap(net, fam, fam_ref)
            score = 0.5 * (gv + gf)
            log.append({"updates": u, "loss": float(loss.item()), "val_gap_pct": gv,
                        "family_val_gap_pct": gf, "time_s": time.perf_counter() - t0})
            tqdm.write(f"update {u}: loss {loss.item():.3f}, validation gap {gv:.2f} %, "
                       f"in-family {gf:.2f} %")
            meta = {"args": asdict(a), "updates": u, "log": log, "domain": domain,
                    "val_gap_pct": gv, "family_val_gap_pct": gf}
            if score < best_score:
                best_score = score
                save_nco(out / "best.pt", net, **meta)
            save_nco(out / "last.pt", net, **meta)
            save_checkpoint_file(out / "state.pt", "nco-state", {},
                                 {**{f"net.{k}": v for k, v in net.state_dict().items()},
                                  "torch_rng": torch.get_rng_state()},
                                 {"updates": u, "log": log, "best_score": best_score,
                                  "domain": domain})
            _save_optimizer(out / "optimizer.pt", opt)
        if sitting_over:
            break
    bar.close()
    return {"updates": u, "best_score": best_score, "log": log, "net": net}


def _save_optimizer(path: Path, opt: torch.optim.Optimizer) -> None:
    import io

    from ckboo.core.atomic import write_bytes_atomic

    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)  # tensors, numbers and lists only: loads with weights_only
    write_bytes_atomic(path, buf.getvalue())


def parse_args(argv: list[str], prog: str) -> Args:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action="store_true")
        else:
            name = f.type if isinstance(f.type, str) else f.type.__name__
            p.add_argument(flag, type={"int": int, "float": float, "str": str}[name], default=f.default)
    ns = p.parse_args(argv)
    a = Args(**vars(ns))
    if a.phase not in ("labels", "train", "all"):
        p.error(f"--phase must be labels, train or all (value: {a.phase!r})")
    return a


def main(argv: list[str] | None = None, prog: str = "ckboo train nco") -> int:
    a = parse_args(list(argv or []), prog)
    out = Path(a.out)
    if a.phase in ("labels", "all"):
        generate_labels(out, a.labels, stall=a.label_stall, workers=a.workers,
                        scheduler=a.scheduler or None)
    if a.phase in ("train", "all"):
        train(a)
    return 0
