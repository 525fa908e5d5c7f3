"""The plan-quality stage in parallel: dose matrices built beside the solving, plans optimized
one patient per process.

A dose matrix needs no solver's answer, so its build starts with the run, in the cores the
solver jobs leave free; a patient's fluence optimizations start once its solver jobs are done
and its matrix is built. Each worker process optimizes one patient's plans and writes each into
the plan store (:class:`ckboo.runner.plan_store.PlanStore`); the caller then reads them all
back through the same :func:`ckboo.planning.plan_quality.plan_patient`, so a plan is the same
whether it was optimized here, in a worker, or in an earlier run. Workers run one BLAS thread
each (the fluence optimization does anyway: :mod:`ckboo.core.blas`).
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from collections.abc import Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from ckboo.core.threads import blas_limit, cores, set_job_threads
from ckboo.planning import plan_quality as pq
from ckboo.runner.plan_store import PlanStore


def _init_worker(threads: int) -> None:
    set_job_threads(threads)
    blas_limit(threads)
    _die_with_parent()


def _die_with_parent() -> None:
    """Linux: this worker gets SIGTERM when the run that started it dies (kill, a crash), instead
    of finishing a minutes-long dose build for nobody."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _build_dose(src: pq.PatientSource) -> str:
    return src.data(src.layout()).dose_hash


def _optimize_after(src: pq.PatientSource, sequences: dict[str, list[int]], out_dir: str) -> int:
    return pq.plan_patient(src, sequences, progress=False, store=PlanStore(Path(out_dir))).solved


class PlanPool:
    """Worker processes for dose builds and fluence optimizations: ``processes`` at most, and
    while the solver jobs run, only the cores they leave (``busy``) for the builds."""

    def __init__(self, processes: int | None = None, busy: int = 0):
        self.processes = max(1, processes or cores())
        self.busy = busy
        self._pools: list[ProcessPoolExecutor] = []
        self._builds: dict[str, Future] = {}
        self._queued: dict[str, pq.PatientSource] = {}
        self._build_pool: ProcessPoolExecutor | None = None

    def _new_pool(self, n: int) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(max(1, n), mp_context=mp.get_context("spawn"),
                                   initializer=_init_worker, initargs=(1,))
        self._pools.append(pool)
        return pool

    def start_dose_builds(self, sources: Mapping[str, pq.PatientSource]) -> list[str]:
        """Start building every matrix not in the user's cache; the patients started."""
        todo = {}
        for name, src in sources.items():
            try:
                if src.cached_dose_hash() is None:
                    todo[name] = src
            except Exception:  # the layout fails: the plan-quality stage reports it
                continue
        if todo:
            self._build_pool = self._new_pool(min(len(todo), self.processes))
            free = max(1, self.processes - self.busy)
            for k, (name, src) in enumerate(todo.items()):
                quiet = replace(src, progress=False)  # bars from other processes would interleave
                if k < free:
                    self._builds[name] = self._build_pool.submit(_build_dose, quiet)
                else:  # submitted once the solving is over and its cores are free
                    self._queued[name] = quiet
        return list(todo)

    def optimize(self, sources: Mapping[str, pq.PatientSource],
                 sequences: Mapping[str, dict[str, list[int]]], out_dir: Path, *,
                 progress: bool = True) -> dict[str, str]:
        """Every patient's plans into the plan store (after its dose build); errors by patient.
        With one patient and one process, nothing runs here: the caller optimizes it."""
        errors: dict[str, str] = {}
        for name, src in self._queued.items():
            self._builds[name] = self._build_pool.submit(_build_dose, src)
        self._queued = {}
        pending = {n: s for n, s in sources.items() if sequences.get(n)}
        if len(pending) > 1 and self.processes > 1:
            pool = self._new_pool(min(len(pending), self.processes))
            futures = {name: pool.submit(_optimize_after, replace(src, progress=False),
                                         dict(sequences[name]), str(out_dir))
                       for name, src in pending.items() if name not in self._builds}
        else:
            pool, futures = None, {}
        waiting = {n: f for n, f in self._builds.items() if n in pending}
        for name, fut in tqdm(waiting.items(), desc="dose matrices", unit="patient",
                              disable=not progress or not waiting, leave=False, file=sys.stderr):
            # a patient waiting for its matrix goes last
            try:
                fut.result()
            except Exception as exc:
                errors[name] = f"{name}: dose matrix failed: {type(exc).__name__}: {exc}"
                continue
            if pool is not None:
                futures[name] = pool.submit(_optimize_after, replace(pending[name], progress=False),
                                            dict(sequences[name]), str(out_dir))
        for name, fut in tqdm(futures.items(), desc="fluence optimization", unit="patient",
                              disable=not progress, leave=False, file=sys.stderr):
            try:
                fut.result()
            except Exception as exc:
                errors[name] = f"{name}: plan quality failed: {type(exc).__name__}: {exc}"
        return errors

    def close(self) -> None:
        for pool in self._pools:
            pool.shutdown(wait=True, cancel_futures=True)
        self._pools = []

    def terminate(self) -> None:
        """Stop at once (Ctrl-C): a dose build runs for minutes, and a worker left alone would
        finish it after its parent is gone. Nothing half-done is kept: the cache and the plan
        store are written atomically."""
        for pool in self._pools:
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
        self._pools = []
