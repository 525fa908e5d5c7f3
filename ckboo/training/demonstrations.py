"""Expert trajectories for DQN from demonstrations (DQfD, Hester et al. 2018).

The expert is the ``ils`` local search stopped by a stall count, not by a clock, so that the
demonstrations are the same on every machine. ILS at ``max_stall=20`` takes about 0.1 s on a
100-node instance (0.35 s on average over the training family, up to 0.8 s at 300 nodes) and
lands about 11 % below the heuristic on validation; the agent
learns from these trajectories through a large-margin loss beside its own TD loss, which
gives it the look-ahead that epsilon/softmax exploration alone finds too slowly on 2 cores.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.stop import Stop
from ckboo.rl.env import extended_distances, stack_instances
from solvers.ils import ils_sequence


@dataclass(frozen=True)
class Demonstration:
    name: str  # the instance's name
    sequence: tuple[int, ...]
    objective: float


def expert_sequence(instance: Instance, max_stall: int) -> list[int]:
    seq, _ = ils_sequence(instance, Stop(max_stall=max_stall).start(), seed=0)
    return seq


def _one(args: tuple[Instance, int]) -> Demonstration:
    inst, max_stall = args
    seq = expert_sequence(inst, max_stall)
    return Demonstration(inst.name, tuple(int(v) for v in seq), evaluate(inst, seq).total)


def make_demonstrations(instances: list[Instance], max_stall: int = 20, workers: int = 2,
                        progress: bool = True) -> list[Demonstration]:
    """One expert trajectory per instance, in order (deterministic: the expert stops on a
    stall count, and each instance travels to its worker whole)."""
    jobs = [(inst, max_stall) for inst in instances]
    bar = tqdm(total=len(jobs), desc="demonstrations (ILS)", unit="inst", disable=not progress)
    out: list[Demonstration] = []
    if workers <= 1:
        for j in jobs:
            out.append(_one(j))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for d in pool.map(_one, jobs, chunksize=8):
                out.append(d)
                bar.update()
    bar.close()
    return out


def _insertion_costs(D: np.ndarray, tour: list[int], x: int) -> np.ndarray:
    """What entering x on each edge of ``tour`` adds to its length (inf over a forbidden leg)."""
    t = np.asarray(tour)
    with np.errstate(invalid="ignore"):
        c = D[t[:-1], x] + D[x, t[1:]] - D[t[:-1], t[1:]]
    return np.where(np.isnan(c), np.inf, c)


def _reinsertion(D: np.ndarray, tour: list[int], i: int) -> tuple[bool, float]:
    """Would the insertion MDP put tour[i] back where it is, and what does that cost (for a
    beam it would put elsewhere: minus how much more its own place costs than the cheapest)."""
    c = _insertion_costs(D, tour[:i] + tour[i + 1:], tour[i])
    k = int(np.argmin(c))  # where the MDP would put it (the first of equals)
    if k == i - 1 and np.isfinite(c[k]):
        return True, float(c[k])
    with np.errstate(all="ignore"):
        gap = c[k] - c[i - 1]
    return False, float(-np.inf if np.isnan(gap) else gap)


def insertion_order(instance: Instance, sequence: Sequence[int], max_expansions: int = 2000
                    ) -> list[int]:
    """An order of the beams of ``sequence`` from which the insertion MDP (each beam enters the
    path where it lengthens it least) rebuilds this very path, for the margin loss to imitate.

    Many orders rebuild the same path; the one taken agrees as often as it can with the greedy
    step the network's output starts from (the cheapest step cost): each step enters, of the
    expert's beams whose cheapest place keeps the partial path in the expert's order, the one
    whose step costs least, backtracking from dead ends (at most ``max_expansions`` states; the
    partial path is then the expert's path restricted to the beams entered, so a set of beams
    is a state). Where that finds nothing, the path is taken apart backwards instead (a beam
    that would go back exactly where it was, else the one nearest to it), and the rebuilt path
    differs from the expert's from the first inexact step on. The order returned is always one
    the MDP can play (forbidden edges included). Measured on 384 training-family instances (12
    demonstration rounds, ILS at stall 3): 376 paths rebuilt exactly, +0.04 % in objective over
    all 384 on average; 40 of 40 validation paths of the stall-20 expert rebuilt exactly."""
    D = extended_distances(stack_instances([instance]))[0].numpy()  # the MDP's very matrix
    seq = [int(v) for v in sequence]
    rank = {v: k for k, v in enumerate([instance.home, *seq, D.shape[0] - 1])}
    dead: set[frozenset[int]] = set()
    expansions = 0

    def forward(tour: list[int], left: frozenset[int], ssum: np.ndarray) -> list[int] | None:
        nonlocal expansions
        if not left:
            return []
        if left in dead or expansions >= max_expansions:
            return None
        expansions += 1
        cands = []
        for x in sorted(left, key=rank.__getitem__):
            c = _insertion_costs(D, tour, x)
            k = int(np.argmin(c))
            if np.isfinite(c[k]) and rank[tour[k]] < rank[x] < rank[tour[k + 1]]:
                cands.append((float(c[k] + instance.beam_score[x] + ssum[x]), rank[x], x, k))
        for _, _, x, k in sorted(cands):
            rest = forward(tour[:k + 1] + [x] + tour[k + 1:], left - {x}, ssum + instance.spread[x])
            if rest is not None:
                return [x, *rest]
        dead.add(left)
        return None

    found = forward([instance.home, D.shape[0] - 1], frozenset(seq), np.zeros(instance.n_nodes))
    if found is not None:
        return found
    tour, taken = [instance.home, *seq, D.shape[0] - 1], []
    while len(tour) > 2:
        keys = [(*_reinsertion(D, tour, i), i) for i in range(1, len(tour) - 1)]
        _, _, i = max(keys, key=lambda k: (k[0], k[1]))
        taken.append(tour.pop(i))
    return _playable(instance, D, taken[::-1])


def _playable(instance: Instance, D: np.ndarray, order: list[int]) -> list[int]:
    """``order`` replayed forwards: each step the first beam of it that can enter the path now
    (a finite insertion), else the beam outside it that adds least to the objective."""
    tour, left, out = [instance.home, D.shape[0] - 1], list(order), []
    chosen = np.zeros(instance.n_nodes, dtype=bool)
    chosen[instance.home] = True
    for _ in range(len(order)):
        pick = next((x for x in left if np.isfinite(_insertion_costs(D, tour, x)).any()), None)
        if pick is None:
            others = [int(x) for x in instance.beam_nodes if not chosen[x] and x not in left]
            costs = [float(_insertion_costs(D, tour, x).min() + instance.beam_score[x]
                           + instance.spread[x, out].sum()) for x in others]
            if not others or not np.isfinite(min(costs)):
                raise ValueError(f"{instance.name}: no beam can enter the path (forbidden edges)")
            pick = others[int(np.argmin(costs))]
            left.pop()  # the plan's last beam makes room
        else:
            left.remove(pick)
        c = _insertion_costs(D, tour, pick)
        tour.insert(int(np.argmin(c)) + 1, pick)
        chosen[pick] = True
        out.append(pick)
    return out


def margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """Per row: max_a [Q(s, a) + margin * (a != a_E)] - Q(s, a_E) (masked actions are -inf):
    zero once the expert's action leads every other by the margin."""
    ar = torch.arange(q.shape[0])
    bonus = torch.full_like(q, margin)
    bonus[ar, expert] = 0.0
    return (q + bonus).max(dim=1).values - q[ar, expert]



def set_margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """The margin loss when the expert's decision is a set, not one action: in the insertion
    MDP every beam the expert still has to place (``expert``, a (B, n) mask) rebuilds its path
    in some order, so per row max_a [Q(s, a) + margin * (a not in the set)] - max_{a in set}
    Q(s, a): zero once the best of the set leads every beam outside it by the margin, whatever
    the order within the set. (The one-action loss would push apart beams that are equally
    right, and pull the network off the cheapest step it starts from.)"""
    bonus = torch.where(expert, torch.zeros_like(q), torch.full_like(q, margin))
    top = (q + bonus).max(dim=1).values
    best_in = q.masked_fill(~expert, float("-inf")).max(dim=1).values
    # a row with no expert beam left to take (a DAgger state cut off from the set): no label
    return top - torch.where(expert.any(dim=1), best_in, top)
