"""One unit of work of a sweep: an instance, a solver with parameters, a stop and a seed.

A :class:`Job` carries its :class:`Instance` itself (not a path), so a worker on another
machine needs no shared file system. Its :attr:`Job.key` names the result in the job store: a
hash of the instance's content, the solver, its resolved parameters and fingerprint (e.g. the
checkpoint's hash), the stop, the seed and the code version (a hash of the sources that solver
depends on: :func:`solver_code`).
Change any of them and the job is computed again; change none and it is read back.

:func:`execute` is what a worker runs, in this process, a local worker process or a Dask
worker alike; it returns a :class:`JobOutcome` and never raises for a solver's failure.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path
from typing import Any

from ckboo.instance import Instance
from ckboo.solution import Solution, make_solution
from ckboo.stop import Stop
from ckboo.threads import set_job_threads

REPO = Path(__file__).resolve().parent.parent
# The code every job's result depends on. Beyond it, a job depends on its solver's module and on
# what that imports from this repository, transitively (``solver_code``): editing the exact
# solver re-keys its jobs, not the DQN's. Editing the report or the runner re-keys nothing.
CORE_CODE = ("ckboo/instance.py", "ckboo/objective.py", "ckboo/solution.py", "ckboo/stop.py",
             "ckboo/registry.py", "ckboo/threads.py", "ckboo/jobs.py", "ckboo/feasibility.py")
LOCAL_PACKAGES = ("ckboo", "solvers")


def _module_file(name: str) -> Path | None:
    """The source file of a module of this repository (a package's ``__init__.py``), or None."""
    if name.split(".")[0] not in LOCAL_PACKAGES:
        return None
    base = REPO.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _imports(f: Path) -> set[Path]:
    """The repository files that ``f``'s import statements name, anywhere in it (also those
    inside functions): a module, or a package and the submodules imported from it."""
    import ast

    # the package relative imports start from: a module's parent; for __init__, its own package
    package = ".".join(f.relative_to(REPO).with_suffix("").parts).rpartition(".")[0]
    found: set[Path] = set()
    for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*parent, *([base] if base else [])])
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        for name in names:
            target = _module_file(name)
            if target is not None:
                found.add(target)
    return found


@cache
def solver_code(module: str) -> tuple[str, ...]:
    """The files a solver's module depends on: the core, the module, what it imports from the
    repository (transitively), and the packages' ``__init__`` files on the way (read, not
    followed: ``solvers/__init__`` imports every solver). Sorted repository paths."""
    start = _module_file(module)
    files = {REPO / c for c in CORE_CODE}
    todo = [start] if start is not None else []
    seen: set[Path] = set()
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        todo += sorted(_imports(f) - seen)
    for f in list(seen):
        for parent in f.relative_to(REPO).parents:
            init = REPO / parent / "__init__.py"
            if parent.parts and init.is_file():
                files.add(init)
    return tuple(sorted(str(f.relative_to(REPO)) for f in files | seen))


@cache
def code_version(solver: str) -> str:
    """sha256 over the sources a solver's results depend on (:func:`solver_code`: sorted paths
    and contents), so results of edited code are never mistaken for the current code's. A
    solver defined outside this repository (a plugin) adds its own file."""
    import inspect

    from ckboo.registry import solver_class

    cls = solver_class(solver)
    paths = [REPO / p for p in solver_code(cls.__module__)]
    own = Path(inspect.getfile(cls)).resolve()
    if own not in paths:
        paths.append(own)
    h = hashlib.sha256()
    for f in paths:
        h.update(str(f.relative_to(REPO) if REPO in f.parents else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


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
        from ckboo.registry import resolved_parameters

        return {"instance": self.instance.content_hash, "solver": self.solver,
                "params": {k: _jsonable(v) for k, v in resolved_parameters(self.solver,
                                                                          dict(self.params)).items()},
                "fingerprint": dict(self.fingerprint), "stop": self.stop.as_dict(),
                "seed": self.seed, "code": code_version(self.solver)}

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
    import solvers  # noqa: F401  (registers every solver in a fresh worker process)
    from ckboo.registry import make_solver, solver_class

    set_job_threads(threads)
    try:
        optimizes = solver_class(job.solver).optimizes
        solver = make_solver(job.solver, **dict(job.params))
        t0 = time.perf_counter()
        sol = solver.solve(job.instance, job.stop, job.seed)
        elapsed = time.perf_counter() - t0
    except Exception as exc:  # a broken solver is a failed row, not a crash of the sweep
        return JobOutcome(None, math.nan, f"{type(exc).__name__}: {exc}", peak_rss_mb=_peak_rss_mb())
    return JobOutcome(sol, elapsed, optimizes=optimizes, peak_rss_mb=_peak_rss_mb())


def _peak_rss_mb() -> float:
    import resource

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
