"""Expert trajectories for DQN from demonstrations (DQfD, Hester et al. 2018).

The expert is the ``ils`` local search stopped by a stall count, not by a clock, so that the
demonstrations are the same on every machine. ILS at ``max_stall=20`` takes about 0.1 s on a
100-node instance (0.35 s on average over the training family, up to 0.8 s at 300 nodes) and
lands about 11 % below the heuristic on validation; the agent
learns from these trajectories through a large-margin loss beside its own TD loss, which
gives it the look-ahead that epsilon/softmax exploration alone finds too slowly on 2 cores.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import torch
from tqdm import tqdm

from ckboo.instance import Instance
from ckboo.objective import evaluate


@dataclass(frozen=True)
class Demonstration:
    name: str  # the instance's name
    sequence: tuple[int, ...]
    objective: float


def expert_sequence(instance: Instance, max_stall: int) -> list[int]:
    from ckboo.stop import Stop
    from solvers.ils import ils_sequence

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


def margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """Per row: max_a [Q(s, a) + margin * (a != a_E)] - Q(s, a_E) (masked actions are -inf):
    zero once the expert's action leads every other by the margin."""
    ar = torch.arange(q.shape[0])
    bonus = torch.full_like(q, margin)
    bonus[ar, expert] = 0.0
    return (q + bonus).max(dim=1).values - q[ar, expert]

