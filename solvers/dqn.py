"""The Deep Q-Network agent as solvers: ``dqn`` (greedy decoding, the paper's), ``dqn-search``
(sampled rollouts + the ILS polish) and ``heuristic-ls`` (the same polish after the greedy
heuristic, for a fair comparison).

The network is loaded once per process from the shipped checkpoint
(``solvers/checkpoints/dqn.pt``) or from ``checkpoint=...``; torch is imported only when a DQN
solver runs.
"""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path

from ckboo.instance import Instance
from ckboo.objective import evaluate
from ckboo.registry import Solver, register
from ckboo.solution import Solution, make_solution
from solvers.construct import packaged, sequence_or_raise
from solvers.heuristic import NearestNHeuristic
from solvers.ils import polish

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "dqn.pt"


@lru_cache(maxsize=4)
def _network(path: str):
    from ckboo.rl.checkpoint import load_checkpoint

    net, _ = load_checkpoint(path)
    return net


def _dead_end(instance: Instance, solver: str, t0: float, seed: int, why: str) -> Solution:
    """Decoding hit a forbidden-edge dead end: infeasible if the backtracking search proves
    that no path exists, unknown otherwise."""
    proof = NearestNHeuristic().solve(instance, time_limit=5.0, seed=seed)
    status = "infeasible" if proof.status == "infeasible" else "unknown"
    reason = proof.extras.get("reason", why) if status == "infeasible" else why
    return make_solution(instance, solver, None, status=status,
                         wall_time_s=time.perf_counter() - t0, seed=seed, extras={"reason": reason})


@register
class DqnGreedy(Solver):
    name = "dqn"

    def __init__(self, checkpoint: str | Path = DEFAULT_CHECKPOINT) -> None:
        self.checkpoint = str(checkpoint)
        _network(self.checkpoint)  # loaded once, outside the timed solve; a bad file raises here

    def solve(self, instance: Instance, *, time_limit: float, seed: int) -> Solution:
        from ckboo.rl.policy import greedy_decode

        t0 = time.perf_counter()
        net = _network(self.checkpoint)
        try:
            seq = greedy_decode(net, [instance])[0]
        except ValueError as exc:  # the greedy walk ran into a forbidden-edge dead end
            return _dead_end(instance, self.name, t0, seed, f"greedy decoding: {exc}")
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras={"checkpoint": Path(self.checkpoint).name})


@register
class DqnSearch(Solver):
    """Best of ``k`` rollouts (the greedy one and k - 1 Boltzmann samples in one batch),
    then the ILS polish on the best: it stops after ``max_stall`` kicks without improvement
    (so the result depends on the seed, not the machine), or when the whole solve reaches
    ``budget_s`` seconds (the issue's 1 s per instance; 0.95 leaves room for packaging).
    k = 8 and max_stall = 100 measured best on the validation set among (16, 50), (16, 100),
    (32, 50), (8, 100): mean gap to the best known 0.10 %."""

    name = "dqn-search"

    def __init__(self, checkpoint: str | Path = DEFAULT_CHECKPOINT, k: int = 8, tau: float = 0.01,
                 budget_s: float = 0.95, max_stall: int = 100) -> None:
        self.checkpoint, self.k, self.tau = str(checkpoint), k, tau
        self.budget_s, self.max_stall = budget_s, max_stall
        _network(self.checkpoint)  # loaded once, outside the timed solve; a bad file raises here

    def solve(self, instance: Instance, *, time_limit: float, seed: int) -> Solution:
        from ckboo.rl.policy import sample_decode

        t0 = time.perf_counter()
        net = _network(self.checkpoint)
        try:
            seqs = sample_decode(net, instance, self.k, self.tau, seed)
        except ValueError as exc:
            return _dead_end(instance, self.name, t0, seed, f"rollouts: {exc}")
        best = min(seqs, key=lambda s: evaluate(instance, s).total)
        rollout_obj = evaluate(instance, best).total
        budget = max(0.0, min(self.budget_s, time_limit) - (time.perf_counter() - t0))
        seq, stats = polish(instance, best, time_limit=budget, seed=seed, max_stall=self.max_stall)
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras={"rollouts": len(seqs), "rollout_objective": rollout_obj,
                                     **stats})


@register
class HeuristicLocalSearch(Solver):
    """The greedy heuristic followed by the same polish as ``dqn-search`` (same stall count,
    same total budget)."""

    name = "heuristic-ls"

    def __init__(self, budget_s: float = 0.95, max_stall: int = 100) -> None:
        self.budget_s, self.max_stall = budget_s, max_stall

    def solve(self, instance: Instance, *, time_limit: float, seed: int) -> Solution:
        t0 = time.perf_counter()

        def build():
            start = NearestNHeuristic().solve(instance, time_limit=time_limit, seed=seed)
            first = sequence_or_raise(start)
            budget = max(0.0, min(self.budget_s, time_limit) - (time.perf_counter() - t0))
            seq, stats = polish(instance, first, time_limit=budget, seed=seed,
                                max_stall=self.max_stall)
            return seq, {"start_objective": start.objective, **stats}

        return packaged(instance, self.name, seed, build)
