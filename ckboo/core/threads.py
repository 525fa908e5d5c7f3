"""How many threads one job may use, set once by the runner for the process that runs it.

N jobs side by side on C cores get C // N threads each (at least 1), so that parallel runs
never oversubscribe the machine: with one busy process beside it, torch's default thread
count made greedy inference 0.08 -> 0.93 s. Thread counts change speed only, never results:
the DQN's small batched inference always runs on one thread, and CP-SAT's deterministic
(interleaved) search gives the same answer for any worker count.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

_job_threads: int | None = None


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def set_job_threads(n: int | None) -> None:
    global _job_threads
    _job_threads = None if n is None else max(1, int(n))


def job_threads() -> int:
    """Threads this process's job may use (all cores unless the runner said otherwise)."""
    return _job_threads if _job_threads is not None else cores()


def threads_per_job(workers: int) -> int:
    return max(1, cores() // max(1, workers))


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` torch intra-op threads, then restore the caller's setting."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def blas_limit(n: int) -> None:
    """This process's BLAS (OpenBLAS, MKL) threads. Set per job, as torch's and CP-SAT's are:
    N jobs side by side otherwise each start a thread per core; and a threaded dot product
    splits its sum by thread, so the count changes the last bits of a result."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=max(1, int(n)), user_api="blas")


@contextmanager
def blas_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` BLAS threads, then restore the caller's setting. The fluence
    optimization runs on one, so that its plans are the same on any core count."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=max(1, int(n)), user_api="blas"):
        yield
