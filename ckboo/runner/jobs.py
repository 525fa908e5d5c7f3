"""One unit of work of a sweep: an instance, a solver with parameters, a stop and a seed.

A :class:`Job` carries its :class:`Instance` itself (not a path), so a worker on another
machine needs no shared file system. Its :attr:`Job.key` names the result in the job store: a
hash of the instance's content, the solver, its resolved parameters and fingerprint (e.g. the
checkpoint's hash), the stop, the seed and the code version (a hash of the code that solver
runs, wherever it lives: :func:`solver_code_version`).
Change any of them and the job is computed again; change none and it is read back.

:func:`execute` is what a worker runs, in this process, a local worker process or a Dask
worker alike; it returns a :class:`JobOutcome` and never raises for a solver's failure.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import resource
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path
from typing import Any

import solvers  # noqa: F401  (registers every solver, also in a fresh worker process)
from ckboo.core.code_version import code_version, package_dirs
from ckboo.core.instance import Instance
from ckboo.core.registry import make_solver, resolved_parameters, solver_class
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import Stop
from ckboo.core.threads import blas_limit, set_job_threads


@cache
def solver_code_version(solver: str) -> str:
    """The code key of ``solver``'s jobs: what its module runs with, and what runs every job
    (this module's closure: the instance, the evaluator, the stop, the registry). A solver
    defined outside the project packages (a plugin) adds its own file."""
    cls = solver_class(solver)
    own = Path(inspect.getfile(cls)).resolve()
    in_project = any(d in own.parents for d in package_dirs().values())
    return code_version(cls.__module__, __name__, extra_files=() if in_project else (own,))


@dataclass(frozen=True)
class Job:
    instance: Instance
    instance_file: str
    solver: str
    stop: Stop
    seed: int
    params: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""  # the method name in the tables (default: the solver's name)
    fingerprint: Mapping[str, Any] = field(default_factory=dict)

    @property
    def method(self) -> str:
        return self.label or self.solver

    def key_fields(self) -> dict[str, Any]:
        return {"instance": self.instance.content_hash, "solver": self.solver,
                "params": {k: _jsonable(v) for k, v in resolved_parameters(self.solver,
                                                                          dict(self.params)).items()},
                "fingerprint": dict(self.fingerprint), "stop": self.stop.as_dict(),
                "seed": self.seed, "code": solver_code_version(self.solver)}

    @cached_property
    def key(self) -> str:
        blob = json.dumps(self.key_fields(), sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:32]

    def overrun_limit_s(self, fallback_s: float, grace_s: float = 30.0) -> float:
        """Wall seconds after which the runner gives up on this job: 2x its wall limit (or
        ``fallback_s`` for a budget without one) + ``grace_s``."""
        limit = self.stop.time_limit_s if self.stop.time_limit_s is not None else fallback_s
        return 2.0 * limit + grace_s


def _jsonable(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


@dataclass(frozen=True)
class JobOutcome:
    """A finished job: the solution (None when it failed), the solve's wall time, the error."""

    solution: Solution | None
    exec_time_s: float
    error: str = ""
    optimizes: bool = True
    peak_rss_mb: float = math.nan  # the worker process's peak resident memory so far

    @property
    def failed(self) -> bool:
        return self.solution is None


def execute(job: Job, threads: int | None = None) -> JobOutcome:
    """Run one job (the worker side). Constructing the solver (loading a checkpoint) is not
    timed; the solve is."""
    set_job_threads(threads)
    if threads is not None:
        blas_limit(threads)
    try:
        optimizes = solver_class(job.solver).optimizes
        solver = make_solver(job.solver, **dict(job.params))
        t0 = time.perf_counter()
        sol = solver.solve(job.instance, job.stop, job.seed)
        elapsed = time.perf_counter() - t0
    except Exception as exc:  # a broken solver is a failed row, not a crash of the sweep
        return JobOutcome(None, math.nan, f"{type(exc).__name__}: {exc}", peak_rss_mb=_peak_rss_mb())
    return JobOutcome(sol, elapsed, optimizes=optimizes, peak_rss_mb=_peak_rss_mb())


def _peak_rss_mb(status: Path = Path("/proc/self/status")) -> float:
    """This process's own peak resident memory. Linux's ``VmHWM`` is that of the current address
    space; ``ru_maxrss``, the fallback elsewhere, survives ``execve``, so in a freshly spawned
    worker it reports the parent's resident memory at the spawn whenever that was larger."""
    try:
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# ----- the stored form of an outcome -------------------------------------------------------
def outcome_to_record(job: Job, out: JobOutcome) -> dict[str, Any]:
    sol = out.solution
    assert sol is not None, "failed jobs are not stored"
    return {"format": "ckboo-job/1", "key": job.key, "key_fields": job.key_fields(),
            "instance": job.instance.name, "instance_file": job.instance_file,
            "method": job.method, "sequence": None if sol.sequence is None else list(sol.sequence),
            "status": sol.status, "wall_time_s": sol.wall_time_s, "exec_time_s": out.exec_time_s,
            "extras": json.loads(json.dumps(dict(sol.extras), default=str)),
            "optimizes": out.optimizes, "full_length": sol.status != "reference",
            # a memory study reads it back with the rest (JSON has no NaN: unknown is null)
            "peak_rss_mb": None if math.isnan(out.peak_rss_mb) else out.peak_rss_mb}


def record_to_outcome(job: Job, rec: Mapping[str, Any]) -> JobOutcome:
    """Rebuild the outcome with the one evaluator (the stored record holds no objective)."""
    sol = make_solution(job.instance, job.solver, rec["sequence"], status=rec["status"],
                        wall_time_s=rec["wall_time_s"], seed=job.seed, extras=rec["extras"],
                        full_length=rec.get("full_length", True))
    rss = rec.get("peak_rss_mb")  # records from before it was stored have none
    return JobOutcome(sol, float(rec["exec_time_s"]), optimizes=bool(rec["optimizes"]),
                      peak_rss_mb=math.nan if rss is None else float(rss))
