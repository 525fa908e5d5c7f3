"""Where jobs run: in this process, in N local worker processes, or on a Dask cluster.

Every executor has one method, ``run(jobs, done)``: it runs each job through
:func:`ckboo.runner.jobs.execute` and calls ``done(job, outcome)`` in this process as each finishes,
in completion order. The runner (:func:`ckboo.runner.run.run`) stores each outcome at once.

- :class:`SerialExecutor`: one job at a time in this process, all cores for it.
- :class:`ProcessExecutor`: N worker processes (spawned: no inherited torch or OR-Tools
  state), each job with cores // N threads so N jobs never oversubscribe the machine. A
  watchdog kills a worker whose job overruns 2x its wall limit + 30 s (``failed: timeout``) or
  that dies (``failed: worker died``) and starts a fresh one; the sweep goes on.
- :class:`DaskExecutor`: an existing ``distributed`` cluster (``dask scheduler`` +
  ``dask worker`` processes; SLURM/PBS users start one with ``dask-jobqueue``). At most as
  many jobs are in flight as the cluster has worker threads, so a job's submission is its
  start, and one that overruns is recorded as ``failed: timeout`` and cancelled.

Ctrl-C in any of them stops the workers and raises KeyboardInterrupt to the runner, which has
stored every finished job already.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

import solvers  # noqa: F401  (registers every solver, in each spawned worker too)
from ckboo.core.threads import threads_per_job
from ckboo.runner.jobs import Job, JobOutcome, execute

Done = Callable[[Job, JobOutcome], None]
DEFAULT_SAFETY_CAP_S = 600.0  # a work budget's wall cap, for the overrun watchdog
OVERRUN_GRACE_S = 30.0  # a job is given up after 2 x its wall limit + this


def _timed_out(elapsed: float, limit: float, grace_s: float) -> JobOutcome:
    return JobOutcome(None, float("nan"), f"timeout: no result after {elapsed:.0f} s (limit "
                                          f"{limit:.0f} s = 2 x the budget + {grace_s:g} s)")


class SerialExecutor:
    name = "serial"
    workers = 1

    def __init__(self, threads: int | None = None):
        self.threads = threads or threads_per_job(self.workers)

    def run(self, jobs: Sequence[Job], done: Done) -> None:
        for job in jobs:
            done(job, execute(job, self.threads))


def _worker_main(conn: Connection, threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        conn.send(execute(job, threads))


class _Worker:
    def __init__(self, ctx: Any, threads: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, threads), daemon=True)
        self.proc.start()
        child.close()
        self.job: Job | None = None
        self.started = 0.0

    def give(self, job: Job) -> None:
        self.job, self.started = job, time.perf_counter()
        self.conn.send(job)

    def stop(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


class ProcessExecutor:
    name = "processes"

    def __init__(self, workers: int, threads: int | None = None,
                 safety_cap_s: float = DEFAULT_SAFETY_CAP_S, poll_s: float = 0.2,
                 grace_s: float = OVERRUN_GRACE_S, fresh_process_per_job: bool = False):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.grace_s = grace_s
        # a new process for every job: its peak memory is then that job's (benchmarks)
        self.fresh_process_per_job = fresh_process_per_job
        self.threads = threads or threads_per_job(workers)
        self.safety_cap_s = safety_cap_s
        self.poll_s = poll_s

    def run(self, jobs: Sequence[Job], done: Done) -> None:
        ctx = mp.get_context("spawn")
        queue = list(jobs)[::-1]
        pool = [_Worker(ctx, self.threads) for _ in range(min(self.workers, len(queue)))]
        try:
            while queue or any(w.job is not None for w in pool):
                for w in pool:
                    if w.job is None and queue:
                        w.give(queue.pop())
                busy = [w for w in pool if w.job is not None]
                ready = wait([w.conn for w in busy], timeout=self.poll_s)
                for k, w in enumerate(pool):
                    if w.job is None:
                        continue
                    job = w.job
                    if w.conn in ready:
                        try:
                            outcome = w.conn.recv()
                        except (EOFError, OSError):
                            w.proc.join(1)
                            outcome = JobOutcome(None, float("nan"),
                                                 f"worker died (exit code {w.proc.exitcode})")
                            pool[k] = self._replace(ctx, w)
                        else:
                            w.job = None
                            if self.fresh_process_per_job:
                                pool[k] = self._replace(ctx, w)
                        done(job, outcome)
                        continue
                    limit = job.overrun_limit_s(self.safety_cap_s, self.grace_s)
                    elapsed = time.perf_counter() - w.started
                    if elapsed > limit or not w.proc.is_alive():
                        outcome = (_timed_out(elapsed, limit, self.grace_s) if w.proc.is_alive()
                                   else JobOutcome(None, float("nan"),
                                                   f"worker died (exit code {w.proc.exitcode})"))
                        pool[k] = self._replace(ctx, w)
                        done(job, outcome)
        finally:
            for w in pool:
                w.stop()

    def _replace(self, ctx: Any, w: _Worker) -> _Worker:
        w.stop()
        return _Worker(ctx, self.threads)


class DaskExecutor:
    name = "dask"

    def __init__(self, address: str, threads: int = 1, safety_cap_s: float = DEFAULT_SAFETY_CAP_S,
                 connect_timeout_s: float = 30.0):
        from distributed import Client  # distributed: imported only for a Dask cluster

        self.address = address
        try:
            self.client = Client(address, timeout=connect_timeout_s)
        except OSError as exc:
            raise OSError(f"--scheduler {address}: cannot connect ({exc})") from None
        self.threads = threads
        self.safety_cap_s = safety_cap_s
        self.workers = max(1, sum(self.client.nthreads().values()))

    def run(self, jobs: Sequence[Job], done: Done) -> None:
        from distributed import wait as dask_wait  # (as above)

        queue = list(jobs)[::-1]
        running: dict[Any, tuple[Job, float]] = {}
        try:
            while queue or running:
                while queue and len(running) < self.workers:
                    job = queue.pop()
                    fut = self.client.submit(execute, job, self.threads, pure=False,
                                             key=f"ckboo-{job.key}-{time.monotonic_ns()}")
                    running[fut] = (job, time.perf_counter())
                try:
                    finished = dask_wait(list(running), timeout=1.0,
                                         return_when="FIRST_COMPLETED").done
                except TimeoutError:  # nothing finished within the poll interval
                    finished = set()
                for fut in finished:
                    job, _ = running.pop(fut)
                    try:
                        outcome = fut.result()
                    except Exception as exc:  # the worker process died under the job
                        outcome = JobOutcome(None, float("nan"), f"dask: {type(exc).__name__}: {exc}")
                    done(job, outcome)
                now = time.perf_counter()
                for fut, (job, t0) in list(running.items()):
                    limit = job.overrun_limit_s(self.safety_cap_s, OVERRUN_GRACE_S)
                    if now - t0 > limit:
                        running.pop(fut)
                        fut.cancel()
                        done(job, _timed_out(now - t0, limit, OVERRUN_GRACE_S))
        except BaseException:
            for fut in running:
                fut.cancel()
            raise

    def close(self) -> None:
        self.client.close()


def make_executor(workers: int = 1, scheduler: str | None = None,
                  safety_cap_s: float = DEFAULT_SAFETY_CAP_S, threads: int | None = None):
    """``threads`` per job; default: the cores divided by ``workers`` (1 on a Dask cluster)."""
    if scheduler:
        return DaskExecutor(scheduler, threads=threads or 1, safety_cap_s=safety_cap_s)
    if workers == 1:
        return SerialExecutor(threads)
    return ProcessExecutor(workers, threads=threads, safety_cap_s=safety_cap_s)


__all__ = ["DaskExecutor", "ProcessExecutor", "SerialExecutor", "make_executor"]
