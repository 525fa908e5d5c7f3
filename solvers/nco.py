"""``nco``: a learned solver beyond the paper, a transformer policy over the reduced instance of
every step (:mod:`ckboo.nco`), trained by imitation of the ILS (``ckboo train nco``); and
``nco-search``, its rollout polished by the ILS local search (the same polish and default budget
as ``heuristic-ls`` and ``dqn-search``).

The network is loaded once per process from ``solvers/checkpoints/nco.pt`` or ``checkpoint=...``
(tensors and JSON only: :mod:`ckboo.core.checkpoint_file`), and runs on one torch thread. An
instance outside the checkpoint's training domain is still solved; the row's
``extras['warnings']`` says what lies outside.
"""

from __future__ import annotations

import time
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import checked_bool, checked_int, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import NO_LIMIT, Stop
from ckboo.core.threads import torch_threads
from solvers.checkpointed import CheckpointSolver, dead_end, decode_timed_out, warm_up_instance
from solvers.heuristic_ls import SEARCH_STOP
from solvers.local_search import best_order, polish

DEFAULT_CHECKPOINT = Path(str(resources.files(__package__) / "checkpoints" / "nco.pt"))
INFERENCE_THREADS = 1
DEFAULT_STARTS = 1  # chosen on validation (docs/nco.md, results/bench/nco_decoding.csv)
DEFAULT_REORDER = True


def _path(checkpoint: str | Path | None) -> str:
    return str(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)


@lru_cache(maxsize=4)
def _loaded(path: str):
    """(network, training domain), loaded once per process and run once on a tiny instance, so
    torch's one-time set-up falls outside every timed solve."""
    from ckboo.nco.checkpoint import load_nco
    from ckboo.nco.decode import rollouts
    net, meta = load_nco(path)
    with torch_threads(INFERENCE_THREADS):
        rollouts(net, warm_up_instance())
    return net, meta.get("domain") or {}


def _warnings(instance: Instance, path: str, prob) -> list[str]:
    from ckboo.nco.checkpoint import outside

    domain = _loaded(path)[1]
    if not domain:
        return [f"checkpoint {Path(path).name} records no training domain: unchecked"]
    return outside(instance, domain, prob=prob)


def _decode(instance: Instance, path: str, starts: int, deadline: float | None,
            heat: np.ndarray | None = None):
    """(the best rollout or None, the instance's matrices): built once per solve, for the
    decoding and the domain check alike. ``heat``: as :func:`ckboo.nco.decode.rollouts`."""
    from ckboo.nco.decode import best_rollout
    from ckboo.nco.reduced import Problem

    prob = Problem.of(instance)
    with torch_threads(INFERENCE_THREADS):
        return best_rollout(_loaded(path)[0], instance, starts, deadline, prob, heat)[0], prob


def candidate_list(instance: Instance, heat: np.ndarray, size: int, sequence: list[int]) -> np.ndarray:
    """The search's candidate list: the ``size`` beam nodes the policy rated most likely in any
    step of its rollout (ties by node number), and the rollout's own beams."""
    beams = instance.beam_nodes
    order = beams[np.lexsort((beams, -heat[beams]))]
    mask = np.zeros(instance.n_nodes, dtype=bool)
    mask[order[:size]] = True
    mask[sequence] = True
    return mask


@register
class NcoGreedy(CheckpointSolver):
    """``starts = 1, reorder = False``: the network's own greedy rollout, no search. ``starts = k``:
    k rollouts in one batch from the network's k most likely first beams, the best kept (the
    policy is exactly invariant to rotations and mirrors, so symmetric views would repeat one
    rollout). ``reorder=True`` then puts the chosen beams in the best order that relocation,
    2-opt and or-opt reach (the set stays the network's; ``extras['rollout_*']`` keep the
    rollout). The default, ``starts = 1`` with the reorder, is the lowest validation gap within
    0.1 s per 100-node instance idle and 0.2 s beside a busy loop
    (``scripts/bench_nco.py decoding``). A wall limit is checked after every step."""

    name = "nco"
    role = "learned"
    color = "tab:pink"

    def __init__(self, checkpoint: str | Path | None = None, starts: int = DEFAULT_STARTS,
                 reorder: bool = DEFAULT_REORDER) -> None:
        self.checkpoint = _path(checkpoint)
        self.starts = checked_int(self.name, "starts", starts, 1, 256)
        self.reorder = checked_bool(self.name, "reorder", reorder)
        _loaded(self.checkpoint)  # a bad file raises here, before any work

    def solve(self, instance: Instance, stop: Stop = NO_LIMIT, seed: int = 0) -> Solution:
        from ckboo.nco.decode import DecodeTimeout

        t0 = time.perf_counter()
        deadline = stop.start(t0).deadline
        try:
            seq, prob = _decode(instance, self.checkpoint, self.starts, deadline)
        except DecodeTimeout as exc:
            return decode_timed_out(instance, self.name, t0, seed, exc)
        if seq is None:
            return dead_end(instance, self.name, t0, seed,
                            "every rollout ran into a forbidden-edge dead end")
        extras: dict[str, Any] = {"checkpoint": Path(self.checkpoint).name, "starts": self.starts}
        if self.reorder:
            extras["rollout_objective"] = evaluate(instance, seq).total
            extras["rollout_sequence"] = " ".join(map(str, seq))
            seq = best_order(instance, seq, deadline, multistart=True)
        warnings = _warnings(instance, self.checkpoint, prob)
        if warnings:
            extras["warnings"] = warnings
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)


@register
class NcoSearch(CheckpointSolver):
    """The greedy rollout, then the ILS polish until the stop says so (default: 100 kicks without
    improvement or 2,000 in all, heuristic-ls's). A wall limit counts the rollout.
    ``candidates = C > 0``: the polish's exchange brings in only the C nodes the policy rated
    most likely in its rollout (:func:`candidate_list`, NeuroLKH's idea for LKH's candidate
    sets); 0, the default, scans every unselected node."""

    name = "nco-search"
    role = "learned"
    color = "tab:purple"
    default_stop = SEARCH_STOP

    def __init__(self, checkpoint: str | Path | None = None, starts: int = 1, candidates: int = 0
                 ) -> None:
        self.checkpoint = _path(checkpoint)
        self.starts = checked_int(self.name, "starts", starts, 1, 256)
        self.candidates = checked_int(self.name, "candidates", candidates, 0, 1_000_000)
        _loaded(self.checkpoint)

    def solve(self, instance: Instance, stop: Stop = SEARCH_STOP, seed: int = 0) -> Solution:
        from ckboo.nco.decode import DecodeTimeout

        t0 = time.perf_counter()
        tracker = stop.start(t0)
        heat = np.zeros(instance.n_nodes) if self.candidates else None
        try:
            seq, prob = _decode(instance, self.checkpoint, self.starts, tracker.deadline, heat)
        except DecodeTimeout as exc:
            return decode_timed_out(instance, self.name, t0, seed, exc)
        if seq is None:
            return dead_end(instance, self.name, t0, seed,
                            "every rollout ran into a forbidden-edge dead end")
        rollout_obj = evaluate(instance, seq).total
        cands = None if heat is None else candidate_list(instance, heat, self.candidates, seq)
        seq, stats = polish(instance, seq, tracker, seed=seed, candidates=cands)
        extras: dict[str, Any] = {"rollout_objective": rollout_obj, **stats}
        warnings = _warnings(instance, self.checkpoint, prob)
        if warnings:
            extras["warnings"] = warnings
        return make_solution(instance, self.name, seq, status="feasible",
                             wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
