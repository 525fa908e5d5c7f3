"""The Deep Q-Network agent as solvers: ``dqn`` (greedy decoding, the paper's) and ``dqn-search``
(sampled rollouts + the ILS polish; ``heuristic-ls`` in :mod:`solvers.heuristic_ls` runs the
same polish after the greedy heuristic, for a fair comparison).

The network is loaded once per process from the shipped checkpoint
(``solvers/checkpoints/dqn.pt``) or from ``checkpoint=...``; torch is imported only when a DQN
solver runs. Inference runs on one torch thread (set, then restored): for a batch this small,
more threads only add synchronization, and on a busy machine they made it ten times slower.
The job store's key holds the checkpoint's content hash, so a new checkpoint is a new job.

An instance outside the checkpoint's training domain (:mod:`ckboo.rl.domain`: node count, N, K,
the normalized feature ranges) is still solved, and the row's ``extras['warnings']`` says what
lies outside (report.md lists them).
"""

from __future__ import annotations

import contextlib
import time
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import checked_bool, checked_float, checked_int, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import NO_LIMIT, Stop
from ckboo.core.threads import torch_threads
from solvers.checkpointed import CheckpointSolver, dead_end, decode_timed_out, warm_up_instance
from solvers.heuristic_ls import SEARCH_STOP
from solvers.local_search import best_order, polish

# the shipped checkpoint, package data (a regular install unpacks it: a real file to load)
DEFAULT_CHECKPOINT = Path(str(resources.files(__package__) / "checkpoints" / "dqn.pt"))


def _checkpoint_path(checkpoint: str | Path | None) -> str:
    """None is the shipped checkpoint: a job's key then holds no file path of this machine,
    only the checkpoint's content hash (the fingerprint)."""
    return str(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)


@lru_cache(maxsize=4)
def _loaded(path: str):
    """(network, training-domain ranges) of a checkpoint, loaded once per process, then run
    once on a tiny instance: torch's one-time set-up (0.3-0.8 s on the first forward pass)
    happens here, outside every timed solve, not inside the first job's time limit."""
    # torch is imported only when a DQN solver is built, not by every `import solvers`
    from ckboo.rl.checkpoint import load_checkpoint
    from ckboo.rl.policy import greedy_decode

    net, meta = load_checkpoint(path)
    with torch_threads(INFERENCE_THREADS):
        greedy_decode(net, [warm_up_instance()])
    return net, meta.get("domain") or {}


def _network(path: str):
    return _loaded(path)[0]


def domain_warnings(instance: Instance, checkpoint: str) -> list[str]:
    """What of ``instance`` lies outside the checkpoint's training domain (empty: nothing)."""
    from ckboo.rl.domain import outside  # torch, as above

    ranges = _loaded(checkpoint)[1]
    if not ranges:
        return [f"checkpoint {Path(checkpoint).name} records no training domain: unchecked"]
    return outside(instance, ranges)


INFERENCE_THREADS = 1


def _extras(instance: Instance, checkpoint_path: str, **extras: Any) -> dict[str, Any]:
    warnings = domain_warnings(instance, checkpoint_path)
    return {**extras, "warnings": warnings} if warnings else extras


@register
class DqnGreedy(CheckpointSolver):
    """The paper's DQN: one greedy rollout (no budget to spend; a wall limit is checked after
    every decoding step, and a decode it cuts short gives status ``unknown``).

    ``augment=k`` > 1 decodes k views of the instance in one batch (the node coordinates the
    network reads, rotated or mirrored about the isocenter; the costs stay the instance's:
    :func:`ckboo.rl.policy.augmented`) and keeps the best rollout: POMO's instance
    augmentation, greedy in each view. The default 1 is the paper's method. Measured on
    validation and per set in ``results/bench/dqn_augment.csv``
    (``scripts/bench_generalization.py --parts augment``); the cost grows about linearly in k.

    ``reorder=True`` (the default; the checkpoint was selected decoded so) keeps the network's
    beams and puts them in the best of the orders that relocation, 2-opt and or-opt reach from
    the rollout's order and from four classical constructions of a path through the same beams
    (:func:`solvers.local_search.best_order` with ``multistart``; with ``augment``, every view's
    rollout before the best is kept). The set is the network's decision; the order of 25 points
    is a small path problem that a local search settles in milliseconds, and the paper's MDP,
    which only appends, cannot repair it: on validation the shipped checkpoint's plain rollout
    is 10.4 % above the best known, its own beams descended from the rollout's order 5.0 %, the
    best of the five descents 4.4 % (docs/learned.md). The row's
    ``extras['rollout_objective']`` and ``extras['rollout_sequence']`` are the plain rollout's
    (the paper's method, ``reorder=False``), so it can be recomputed from the exported row.

    A greedy walk that runs into a forbidden-edge dead end backtracks in the network's Q order
    (:func:`ckboo.rl.policy.backtracking_decode`, a work budget); ``extras['backtracks']`` says
    when it did."""

    name = "dqn"
    role = "learned"
    paper_name = "DQN"
    color = "tab:blue"
    headline = True
    training_dir = DEFAULT_CHECKPOINT.parent  # the shipped checkpoint's log (report Figure 4)

    def __init__(self, checkpoint: str | Path | None = None, augment: int = 1,
                 reorder: bool = True) -> None:
        self.checkpoint = _checkpoint_path(checkpoint)
        self.augment = checked_int(self.name, "augment", augment, 1, 1024)
        self.reorder = checked_bool(self.name, "reorder", reorder)
        _network(self.checkpoint)  # loaded once, outside the timed solve; a bad file raises here

    def solve(self, instance: Instance, stop: Stop = NO_LIMIT, seed: int = 0) -> Solution:
        from ckboo.rl.policy import (  # torch, as above
            DecodeTimeout,
            augmented_decode,
            greedy_or_backtrack,
            objective_of,
        )

        t0 = time.perf_counter()
        net = _network(self.checkpoint)
        deadline = stop.start(t0).deadline
        extras: dict[str, Any] = {"checkpoint": Path(self.checkpoint).name}
        seqs: list[list[int]] | None = None
        try:
            with torch_threads(INFERENCE_THREADS):
                if self.augment > 1:
                    # a view that runs into a dead end drops the batch: the paper's rollout alone
                    with contextlib.suppress(ValueError):
                        seqs = augmented_decode(net, instance, self.augment, deadline=deadline)
                if seqs is None:
                    seq, backtracks = greedy_or_backtrack(net, instance, deadline)
                    if seq is None:
                        return dead_end(instance, self.name, t0, seed,
                                         "greedy decoding ran into a forbidden-edge dead end and "
                                         f"backtracking found no path within its budget ({backtracks} "
                                         "backtracks)")
                    seqs = [seq]
                    if backtracks:
                        extras["backtracks"] = backtracks
        except DecodeTimeout as exc:
            return decode_timed_out(instance, self.name, t0, seed, exc)
        if self.reorder:
            extras["rollout_objective"] = evaluate(instance, seqs[0]).total
            extras["rollout_sequence"] = " ".join(map(str, seqs[0]))
            seqs = [best_order(instance, s, deadline, multistart=True) for s in seqs]
        if self.augment > 1:
            totals = objective_of([instance] * len(seqs), seqs)
            seq = seqs[int(np.argmin(totals))]  # the first of equals: deterministic
            extras.update(augment=self.augment, identity_objective=float(totals[0]))
        else:
            seq = seqs[0]
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras=_extras(instance, self.checkpoint, **extras))


@register
class DqnSearch(CheckpointSolver):
    """Best of ``k`` rollouts (the greedy one and k - 1 Boltzmann samples in one batch),
    then the ILS polish on the best, until the stop says so. Default budget: 100 kicks without
    improvement or 2,000 in all (work, so the result depends on the seed, not the machine),
    heuristic-ls's. A wall limit counts the rollouts.

    k = 1 (the greedy rollout alone) by default, chosen on validation: at k = 8 and tau = 0.01
    no sample ever beat the greedy rollout (0 of 100), so they only cost time; at tau = 0.001
    the samples do beat it (87 of 100) and the polish still ends on the same plateau (10.7562
    against 10.7536). tau = 0.001 is the default for k > 1: samples near the greedy rollout
    that differ from it (docs/learned.md)."""

    name = "dqn-search"
    role = "learned"
    color = "tab:cyan"
    default_stop = SEARCH_STOP

    def __init__(self, checkpoint: str | Path | None = None, k: int = 1, tau: float = 0.001
                 ) -> None:
        self.k = checked_int(self.name, "k", k, 1, 4096)
        self.tau = checked_float(self.name, "tau", tau, 0.0, 1e6, open_low=True)
        self.checkpoint = _checkpoint_path(checkpoint)
        _network(self.checkpoint)  # loaded once, outside the timed solve; a bad file raises here

    def solve(self, instance: Instance, stop: Stop = SEARCH_STOP, seed: int = 0) -> Solution:
        from ckboo.rl.policy import DecodeTimeout, sample_decode  # torch, as above

        t0 = time.perf_counter()
        tracker = stop.start(t0)
        net = _network(self.checkpoint)
        try:
            with torch_threads(INFERENCE_THREADS):
                seqs = sample_decode(net, instance, self.k, self.tau, seed, deadline=tracker.deadline)
        except DecodeTimeout as exc:
            return decode_timed_out(instance, self.name, t0, seed, exc)
        except ValueError as exc:
            return dead_end(instance, self.name, t0, seed, f"rollouts: {exc}")
        best = min(seqs, key=lambda s: evaluate(instance, s).total)
        rollout_obj = evaluate(instance, best).total
        seq, stats = polish(instance, best, tracker, seed=seed)
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed,
                             extras=_extras(instance, self.checkpoint, rollouts=len(seqs),
                                            rollout_objective=rollout_obj, **stats))
