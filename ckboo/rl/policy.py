"""Decoding with a trained Q-network: greedy (the paper), greedy with backtracking out of
forbidden-edge dead ends, and sampled rollouts (dqn-search).

The decoders run under ``torch.inference_mode`` rather than ``no_grad``: the same kernels, so
the same Q-values bit for bit (2,025 decoding states of validation, generalization and patient
instances compared), without autograd's version counters and view tracking, which made a greedy
rollout about 11 % slower (paired timings, 20 validation instances). Nothing a decoder creates
leaves it as a tensor (they return node lists), so no inference tensor reaches training."""

from __future__ import annotations

import contextlib
import math
import time
from collections import defaultdict
from dataclasses import fields, replace

import numpy as np
import torch

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.rl.env import BatchEnv, InstanceTensors, stack_instances
from ckboo.rl.model import QNetwork


def softmax_actions(q: torch.Tensor, tau: float, generator: torch.Generator | None = None
                    ) -> torch.Tensor:
    """One action per row, with probability proportional to exp(Q / tau) (masked: -inf).
    A row with every action masked is a forbidden-edge dead end: ValueError, as the
    environment raises for a greedy step into one."""
    logits = q / tau
    top = logits.max(dim=1, keepdim=True).values
    if not bool(torch.isfinite(top).all()):
        raise ValueError("dead end: no allowed action left (forbidden edges)")
    logits = logits - top
    return torch.multinomial(torch.softmax(logits, dim=1), 1, generator=generator).squeeze(1)


class DecodeTimeout(TimeoutError):
    """The wall limit passed during decoding (checked after every step)."""


@torch.inference_mode()
def rollout(net: QNetwork, insts: list[Instance], tau: float = 0.0,
            generator: torch.Generator | None = None, deadline: float | None = None
            ) -> list[list[int]]:
    """One trajectory per instance (same size); greedy when tau == 0, Boltzmann otherwise."""
    return rollout_tensors(net, stack_instances(insts), tau, generator, deadline)


def decoding_env(net: QNetwork, data: InstanceTensors) -> BatchEnv:
    """The MDP the network was trained on (its config says which), for decoding."""
    return BatchEnv(data, reward_scale=net.cfg.reward_scale, insert=net.cfg.insert)


@torch.inference_mode()
def rollout_tensors(net: QNetwork, data: InstanceTensors, tau: float = 0.0,
                    generator: torch.Generator | None = None, deadline: float | None = None
                    ) -> list[list[int]]:
    env = decoding_env(net, data)
    static = net.static_inputs(env.d)  # fixed over the rollout: computed once, not per step
    while not env.done:
        if deadline is not None and time.perf_counter() >= deadline:
            raise DecodeTimeout(f"wall limit reached after {env.t} of {env.d.n_beams} steps")
        q = net(env.state(), static)
        env.step(softmax_actions(q, tau, generator) if tau > 0 else q.argmax(dim=1))
    return env.paths()


def symmetry_maps(k: int) -> np.ndarray:
    """(k, 3, 3) orthogonal maps: the identity, then fixed pseudo-random rotations, every second
    one composed with a mirror (seed 0 of numpy's PCG64: the same maps on every machine)."""
    rng = np.random.default_rng(0)
    maps = [np.eye(3)]
    while len(maps) < k:
        q, r = np.linalg.qr(rng.standard_normal((3, 3)))
        q = q * np.sign(np.diag(r))  # the Haar-uniform orthogonal matrix
        if np.linalg.det(q) < 0:
            q[:, 0] = -q[:, 0]
        maps.append(q if len(maps) % 2 == 0 else q @ np.diag([1.0, 1.0, -1.0]))
    return np.stack(maps[:k])


def augmented(data: InstanceTensors, maps: np.ndarray) -> InstanceTensors:
    """Each instance of the batch seen through each map (instance-major: row i * k + j is
    instance i under map j). Only the coordinates the network reads (x, y, z about the
    isocenter, in units of L) are mapped; every cost stays the instance's own. A rotation or a
    mirror about the isocenter keeps every distance in mm and every angle between beams, so the
    network sees a congruent copy of the node set, while each rollout is scored on the instance
    itself. (The objective's distance unit L, the largest axis-aligned extent, is not
    rotation-invariant, so the mapped copy is a view of the same problem rather than the
    rotated instance's file.) The network reads x, y, z and is not invariant to them, so each
    copy is a different greedy rollout: POMO's instance augmentation (Kwon et al. 2020)."""
    k = int(maps.shape[0])
    rep = {f.name: torch.repeat_interleave(getattr(data, f.name), k, dim=0)
           for f in fields(data) if isinstance(getattr(data, f.name), torch.Tensor)}
    feats = rep["node_feats"].clone()
    q = torch.tensor(maps, dtype=feats.dtype).repeat(data.batch, 1, 1)  # (B k, 3, 3)
    # coordinates are clipped at 10 L, far outside any node set: the map acts on the raw values
    feats[..., :3] = torch.einsum("bij,bnj->bni", q, feats[..., :3])
    rep["node_feats"] = feats
    return replace(data, **rep)


def augmented_decode(net: QNetwork, inst: Instance, k: int, deadline: float | None = None
                     ) -> list[list[int]]:
    """Greedy rollouts of ``k`` views of the instance (:func:`augmented` with
    :func:`symmetry_maps`), in one batch; the identity comes first, its rollout is ``dqn``'s. A
    forbidden-edge dead end in any view raises ValueError, as a single rollout does."""
    return rollout_tensors(net, augmented(stack_instances([inst]), symmetry_maps(k)),
                           deadline=deadline)


def greedy_decode(net: QNetwork, insts: list[Instance], batch: int = 128,
                  deadline: float | None = None) -> list[list[int]]:
    """Greedy sequences for instances of any sizes (batched per size)."""
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for k, inst in enumerate(insts):
        groups[inst.n_nodes, inst.n_beams].append(k)
    out: list[list[int]] = [[] for _ in insts]
    for idx in groups.values():
        for s in range(0, len(idx), batch):
            chunk = idx[s:s + batch]
            for k, seq in zip(chunk, rollout(net, [insts[i] for i in chunk], deadline=deadline),
                              strict=True):
                out[k] = seq
    return out


BACKTRACK_EVALS_PER_BEAM = 20


@torch.inference_mode()
def backtracking_decode(net: QNetwork, inst: Instance, evals_per_beam: int = BACKTRACK_EVALS_PER_BEAM,
                        deadline: float | None = None) -> tuple[list[int] | None, int]:
    """Greedy, but a forbidden-edge dead end sends it back to the latest step that still has an
    allowed action it has not tried, taken in the network's own Q order (depth first).

    Why: on an instance with forbidden edges the greedy walk can reach a state with no allowed
    action although a path exists; the paper's decoding then has no answer at all. Where greedy
    finishes, this returns the greedy rollout exactly (the first try at every step is the
    argmax). Bounded by work, not a clock: at most ``evals_per_beam`` network evaluations per
    beam, so the same instance gets the same answer on any machine; the wall limit is still
    checked after every evaluation. Returns (sequence, backtracks); the sequence is None when
    the budget ran out or every branch was tried (no path exists)."""
    env = decoding_env(net, stack_instances([inst]))
    static = net.static_inputs(env.d)
    budget = evals_per_beam * env.d.n_beams
    untried: list[list[int]] = []  # per step taken: its allowed actions not tried yet, best first
    evals = backtracks = 0
    while not env.done:
        if deadline is not None and time.perf_counter() >= deadline:
            raise DecodeTimeout(f"wall limit reached after {env.t} of {env.d.n_beams} steps "
                                f"({backtracks} backtracks)")
        if evals >= budget:
            return None, backtracks
        q = net(env.state(), static)[0]
        evals += 1
        order = [a for a in torch.argsort(q, descending=True, stable=True).tolist()
                 if math.isfinite(q[a])]
        if order:
            untried.append(order[1:])
            env.step(torch.tensor([order[0]]))
            continue
        while untried and not untried[-1]:
            untried.pop()
        if not untried:
            return None, backtracks
        depth = len(untried) - 1
        replay = [*env.sequence[0, :depth].tolist(), untried[-1].pop(0)]
        backtracks += 1
        env.reset()
        for a in replay:
            env.step(torch.tensor([a]))
    return env.paths()[0], backtracks


def greedy_or_backtrack(net: QNetwork, inst: Instance, deadline: float | None = None
                        ) -> tuple[list[int] | None, int]:
    """The paper's greedy rollout; only where it runs into a dead end,
    :func:`backtracking_decode` (so the common path stays one batched rollout)."""
    try:
        return greedy_decode(net, [inst], deadline=deadline)[0], 0
    except ValueError:
        return backtracking_decode(net, inst, deadline=deadline)


def sample_decode(net: QNetwork, inst: Instance, k: int, tau: float, seed: int,
                  deadline: float | None = None) -> list[list[int]]:
    """The greedy trajectory plus k - 1 Boltzmann samples (one batch). The greedy one comes
    first and must finish (backtracking out of a dead end, :func:`greedy_or_backtrack`; ValueError
    when that finds no path); samples cut short by the wall limit or by a forbidden-edge dead end
    (in any row of the batch) are dropped."""
    g = torch.Generator().manual_seed(int(seed))
    greedy, _ = greedy_or_backtrack(net, inst, deadline)
    if greedy is None:
        raise ValueError("dead end: greedy decoding and its backtracking found no path")
    seqs = [greedy]
    if k > 1:
        with contextlib.suppress(DecodeTimeout, ValueError):
            seqs += rollout(net, [inst] * (k - 1), tau, g, deadline=deadline)
    return [s for s in seqs if len(set(s)) == len(s)]


def objective_of(insts: list[Instance], seqs: list[list[int]]) -> np.ndarray:
    return np.array([evaluate(i, s).total for i, s in zip(insts, seqs, strict=True)])
