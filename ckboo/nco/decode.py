"""Decoding with the ``nco`` policy: greedy rollouts, several side by side in one batch.

``starts = 1`` is the network's own greedy rollout. The policy is exactly invariant to rotations
and mirrors of the node set (it reads costs only), so symmetric views of an instance would give
the same rollout k times; the k views of one batch are instead k different first beams, the
network's k most likely (POMO's multi-start, Kwon et al. 2020), each continued greedily, and the
best of them by the shared evaluator is kept.

A step's candidates are the ``window`` remaining nodes nearest the current one; when none of them
may follow over an allowed leg (forbidden edges), the step looks at every remaining node. A
rollout with no legal next node at all is a dead end and yields no sequence.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.nco.model import NcoLightPolicy, NcoPolicy
from ckboo.nco.reduced import Problem, Reduced, legal, static_tokens, step_tokens


class DecodeTimeout(TimeoutError):
    """The wall limit passed during decoding (checked after every step)."""


def _check(deadline: float | None, where: str) -> None:
    if deadline is not None and time.perf_counter() >= deadline:
        raise DecodeTimeout(f"wall limit reached {where}")


def collate(items: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pad a list of step_tokens outputs to one batch (tokens, glob, pairs, pad)."""
    n = max(t.shape[0] for t, _, _ in items)
    B = len(items)
    tok = np.zeros((B, n, items[0][0].shape[1]), dtype=np.float32)
    pairs = np.zeros((B, n, n, items[0][2].shape[2]), dtype=np.float32)
    pad = np.ones((B, n), dtype=bool)
    for b, (t, _, p) in enumerate(items):
        k = t.shape[0]
        tok[b, :k] = t
        pairs[b, :k, :k] = p
        pad[b, :k] = False
    glob = np.stack([g for _, g, _ in items])
    return (torch.from_numpy(tok), torch.from_numpy(glob), torch.from_numpy(pairs),
            torch.from_numpy(pad))


def _candidates(red: Reduced, window: int) -> tuple[np.ndarray, np.ndarray]:
    cand = red.window(window)
    ok = legal(red, cand)
    if not ok.any() and cand.size < red.remaining.sum():
        cand = np.flatnonzero(red.remaining)
        ok = legal(red, cand)
    return cand, ok


def light_inputs(reds: list[Reduced], steps: list[tuple[np.ndarray, np.ndarray]]
                 ) -> tuple[torch.Tensor, ...]:
    """The light decoder's batch for these steps: current ids, candidate ids, pad, step
    features, global features."""
    k = max(c.size for c, _ in steps)
    E = len(reds)
    cand = np.zeros((E, k), dtype=np.int64)
    pad = np.ones((E, k), dtype=bool)
    feats = np.zeros((E, k, 8), dtype=np.float32)
    globs = []
    for b, (r, (c, _)) in enumerate(zip(reds, steps, strict=True)):
        tok, g, _ = step_tokens(r, c, pairs=False)
        cand[b, :c.size] = c
        pad[b, :c.size] = False
        feats[b, :c.size] = tok[2:]
        globs.append(g)
    cur = torch.tensor([r.current for r in reds], dtype=torch.int64)
    return (cur, torch.from_numpy(cand), torch.from_numpy(pad), torch.from_numpy(feats),
            torch.from_numpy(np.stack(globs)))


class _Scorer:
    """Candidate logits for a batch of steps, whichever decoder the network has (the light one
    encodes the instance once, here)."""

    def __init__(self, net: NcoPolicy | NcoLightPolicy, prob: Problem, deadline: float | None):
        self.net = net
        self.emb = None
        if isinstance(net, NcoLightPolicy):
            tok, g, pairs = static_tokens(prob)
            _check(deadline, "before the encoder")
            self.emb = net.encode(torch.from_numpy(tok), torch.from_numpy(g), torch.from_numpy(pairs),
                                  check=lambda: _check(deadline, "in the encoder"))

    def __call__(self, reds: list[Reduced], steps: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        if self.emb is not None:
            return self.net.decode(self.emb, *light_inputs(reds, steps)).numpy()
        out = self.net(*collate([step_tokens(r, c) for r, (c, _) in zip(reds, steps, strict=True)]))
        return out[:, 2:].numpy()


def _raise_heat(heat: np.ndarray, cand: np.ndarray, logits: np.ndarray) -> None:
    """heat[cand] = max(heat[cand], the step's probabilities) (illegal candidates: -inf, 0)."""
    e = np.exp(logits - logits.max())
    np.maximum.at(heat, cand, e / e.sum())


@torch.inference_mode()
def rollouts(net: NcoPolicy | NcoLightPolicy, inst: Instance, starts: int = 1,
             deadline: float | None = None, prob: Problem | None = None,
             heat: np.ndarray | None = None) -> list[list[int] | None]:
    """``starts`` greedy rollouts (the first forced to the k most likely first beams); ``prob``:
    the instance's matrices when the caller has them already. ``heat`` (one entry per node), if
    given, is raised to each node's highest probability under the policy in any step: how
    likely the network thought a beam, the learned candidate list of a search."""
    prob = prob or Problem.of(inst)
    _check(deadline, "before the first step")
    window = net.cfg.window
    score = _Scorer(net, prob, deadline)
    first = Reduced(prob)
    cand, ok = _candidates(first, window)
    reds: list[Reduced | None] = []
    if starts > 1:
        logits = np.where(ok, score([first], [(cand, ok)])[0, :cand.size], -np.inf)
        if heat is not None and np.isfinite(logits).any():
            _raise_heat(heat, cand, logits)
        order = [int(i) for i in np.argsort(-logits, kind="stable") if np.isfinite(logits[i])]
        for i in order[:starts]:
            r = Reduced(prob)
            r.add(int(cand[i]))
            reds.append(r)
    else:
        reds.append(Reduced(prob))
    while True:
        live = [r for r in reds if r is not None and r.beams_left > 0]
        if not live:
            break
        if deadline is not None and time.perf_counter() >= deadline:
            raise DecodeTimeout(f"wall limit reached after {len(live[0].prefix)} of {inst.n_beams} steps")
        steps = [_candidates(r, window) for r in live]
        logits = score(live, steps)
        for b, (r, (c, ok)) in enumerate(zip(live, steps, strict=True)):
            row = np.where(ok, logits[b, :c.size], -np.inf)
            if not np.isfinite(row).any():
                reds[reds.index(r)] = None
                continue
            if heat is not None:
                _raise_heat(heat, c, row)
            r.add(int(c[int(np.argmax(row))]))
    return [None if r is None else list(r.prefix) for r in reds]


@torch.inference_mode()
def backtracking_rollout(net: NcoPolicy | NcoLightPolicy, inst: Instance, max_steps: int,
                         deadline: float | None = None, prob: Problem | None = None
                         ) -> list[int] | None:
    """The greedy rollout, but at a dead end (no allowed next beam) it goes back to the last
    step that had an untried candidate and takes the network's next choice there; depth first,
    at most ``max_steps`` network steps (a work budget). None: no sequence within it."""
    prob = prob or Problem.of(inst)
    score = _Scorer(net, prob, deadline)
    red = Reduced(prob)
    stack: list[list[int]] = []  # per depth: the untried candidates, best last
    steps = 0
    while red.beams_left > 0:
        if steps >= max_steps:
            return None
        if deadline is not None and time.perf_counter() >= deadline:
            raise DecodeTimeout(f"wall limit reached after {len(red.prefix)} of {inst.n_beams} steps")
        cand, ok = _candidates(red, net.cfg.window)
        steps += 1
        row = np.where(ok, score([red], [(cand, ok)])[0, :cand.size], -np.inf)
        order = [int(cand[i]) for i in np.argsort(row, kind="stable") if np.isfinite(row[i])]
        stack.append(order)
        while stack and not stack[-1]:  # dead end: undo steps until one has a choice left
            stack.pop()
            if red.prefix:
                red = Reduced(prob, red.prefix[:-1])
        if not stack:
            return None
        red.add(stack[-1].pop())
    return list(red.prefix)


def best_rollout(net: NcoPolicy, inst: Instance, starts: int = 1, deadline: float | None = None,
                 prob: Problem | None = None, heat: np.ndarray | None = None
                 ) -> tuple[list[int] | None, float]:
    """The best of the rollouts by the shared evaluator, and its objective (inf: none). When
    every rollout ran into a forbidden-edge dead end, the greedy rollout backtracks
    (:func:`backtracking_rollout`, at most 20 N network steps)."""
    prob = prob or Problem.of(inst)
    best, best_obj = None, math.inf
    for seq in rollouts(net, inst, starts, deadline, prob, heat):
        if seq is None:
            continue
        obj = evaluate(inst, seq).total
        if obj < best_obj:
            best, best_obj = seq, obj
    if best is None:
        best = backtracking_rollout(net, inst, 20 * inst.n_beams, deadline, prob)
        best_obj = math.inf if best is None else evaluate(inst, best).total
    return best, best_obj
