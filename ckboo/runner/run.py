"""The one runner: jobs (instances x solvers x stops x seeds) through an executor and the job
store.

``compare``, every benchmark script, best_known and the DQN trainer's baselines run through
:func:`run`. A solver that raises is a failed outcome with its error; the other jobs still run.
Ctrl-C raises :class:`Interrupted` with every finished job stored.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

import solvers  # noqa: F401  (registers every solver)
from ckboo.core.instance import Instance, InstanceError, load_instance
from ckboo.core.paths import PATIENTS_DIR
from ckboo.core.registry import make_solver, solver_class, solver_names
from ckboo.core.solution import Solution
from ckboo.core.stop import Stop
from ckboo.runner.executors import SerialExecutor, make_executor
from ckboo.runner.jobs import Job, JobOutcome
from ckboo.runner.store import JobStore


class SelectionError(ValueError):
    """A user asked for a patient, instance path or solver that does not exist."""


@dataclass(frozen=True)
class LoadedInstance:
    path: Path
    instance: Instance | None
    error: str | None = None

    @property
    def name(self) -> str:
        return self.instance.name if self.instance is not None else self.path.stem


def available_patients(patients_dir: Path = PATIENTS_DIR) -> list[str]:
    return sorted(p.stem for p in patients_dir.glob("*.json")) if patients_dir.is_dir() else []


def patient_files(spec: str, patients_dir: Path = PATIENTS_DIR) -> list[Path]:
    known = available_patients(patients_dir)
    if not known:
        raise SelectionError(f"no phantom patient instances under {patients_dir}; "
                             "pass --instances PATH instead")
    names = known if spec == "all" else [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SelectionError(f"unknown patient(s) {unknown}; available: {', '.join(known)}")
    return [patients_dir / f"{n}.json" for n in names]


def instance_files(spec: str) -> list[Path]:
    paths: list[Path] = []
    for part in (s.strip() for s in spec.split(",") if s.strip()):
        p = Path(part)
        if p.is_dir():
            found = sorted(p.glob("*.json"))
            if not found:
                raise SelectionError(f"--instances {p}: directory holds no *.json instance files")
            paths.extend(found)
        elif p.is_file():
            paths.append(p)
        else:
            raise SelectionError(f"--instances {p}: no such file or directory")
    if not paths:
        raise SelectionError("--instances: no instance files given")
    return paths


def load_all(paths: Sequence[Path]) -> list[LoadedInstance]:
    """Load every file; one that fails becomes an error row and the others still run.

    Rows, figures and the plan quality are keyed by the instance's ``name``, so a second file
    with a name already taken is refused (its rows would merge into the first one's)."""
    out = []
    owner: dict[str, Path] = {}
    for p in paths:
        try:
            inst = load_instance(p)
        except InstanceError as exc:
            out.append(LoadedInstance(p, None, str(exc)))
            continue
        except Exception as exc:  # a loader bug must cost this file's rows only
            out.append(LoadedInstance(p, None, f"{p}: could not be loaded ({type(exc).__name__}: "
                                               f"{exc}); please report this file"))
            continue
        if inst.name in owner:
            out.append(LoadedInstance(p, None, str(InstanceError(
                str(p), "name", f"already used by {owner[inst.name]} in this run; instance names "
                "must be unique (rename one)", inst.name))))
            continue
        owner[inst.name] = p
        out.append(LoadedInstance(p, inst))
    return out


def default_solver_names() -> list[str]:
    """What ``compare.py`` runs without ``--solvers``: every registered solver whose default
    budget is work, not a wall clock (the same tables idle or loaded). A wall-clock-only solver
    (``highs``) runs where it is named."""
    return [n for n in solver_names() if solver_class(n).default_stop.kind != "time"]


def check_solver_names(names: Sequence[str]) -> list[str]:
    known = solver_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SelectionError(f"unknown solver(s) {unknown}; registered: {', '.join(known)}")
    return list(names)


# ----- building the jobs ---------------------------------------------------------------------
@dataclass(frozen=True)
class SolverSpec:
    """One solver entry of a sweep: the registry name, parameters, the stops to run it with
    (its default work budget when none are given) and the label its rows carry."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    stops: tuple[Stop, ...] = ()
    label: str = ""


def make_jobs(items: Sequence[LoadedInstance], specs: Sequence[SolverSpec], seeds: Sequence[int],
              *, wall_cap_s: float | None = None) -> list[Job]:
    """instances x solvers x stops x seeds, in that order. ``wall_cap_s`` caps every work
    budget's wall time (a safety net that should never fire)."""
    jobs = []
    fingerprints: dict[int, dict] = {}
    for it in items:
        if it.instance is None:
            continue
        for k, spec in enumerate(specs):
            if k not in fingerprints:
                fingerprints[k] = dict(make_solver(spec.name, **dict(spec.params)).fingerprint())
            stops = spec.stops or (solver_class(spec.name).default_stop,)
            for stop in stops:
                run_stop = stop.with_wall_cap(wall_cap_s) if stop.kind == "work" else stop
                label = spec.label or spec.name
                if len(stops) > 1 and not spec.label:
                    label = f"{spec.name} [{stop.label()}]"
                for seed in seeds:
                    jobs.append(Job(instance=it.instance, instance_file=str(it.path), solver=spec.name,
                                    stop=run_stop, seed=int(seed), params=dict(spec.params),
                                    label=label, fingerprint=fingerprints[k]))
    return jobs


# ----- the one runner -----------------------------------------------------------------------
@dataclass
class RunResult:
    """What a run produced, in job order: each job's outcome (None: not run, interrupted)."""

    jobs: list[Job]
    outcomes: dict[str, JobOutcome] = field(default_factory=dict)
    reused: int = 0
    computed: int = 0

    def pairs(self) -> list[tuple[Job, JobOutcome]]:
        return [(j, self.outcomes[j.key]) for j in self.jobs if j.key in self.outcomes]

    @property
    def finished(self) -> int:
        return len(self.outcomes)

    def solutions(self, method: str) -> list[Solution | None]:
        """``method``'s solutions in job order (None for a failed job)."""
        return [o.solution for j, o in self.pairs() if j.method == method]


def solve_all(instances: Sequence[Instance], specs: Sequence[SolverSpec], seeds: Sequence[int] = (0,),
              executor: Any = None, *, progress: bool = False, desc: str = "solving") -> RunResult:
    """The runner for code that holds instances in memory (benchmarks, the trainer's baselines)."""
    items = [LoadedInstance(Path(i.source), i) for i in instances]
    return run(make_jobs(items, specs, seeds), executor, progress=progress, desc=desc)


def run(jobs: Sequence[Job], executor: Any = None, *, store: JobStore | None = None,
        progress: bool = True, desc: str = "solving") -> RunResult:
    """Run every job not already in ``store`` on ``executor`` (default: in this process),
    storing each as it finishes. Ctrl-C raises :class:`Interrupted` carrying what finished."""
    executor = executor or SerialExecutor()
    res = RunResult(list(jobs))
    todo = []
    seen: set[str] = set()
    for job in jobs:
        if job.key in seen:
            continue
        seen.add(job.key)
        cached = store.load(job) if store is not None else None
        if cached is not None:
            res.outcomes[job.key] = cached
            res.reused += 1
        else:
            todo.append(job)
    bar = tqdm(total=len(seen), initial=res.reused, desc=desc, unit="job", disable=not progress,
               file=sys.stderr)

    def done(job: Job, outcome: JobOutcome) -> None:
        if store is not None:
            store.save(job, outcome)
        res.outcomes[job.key] = outcome
        res.computed += 1
        bar.set_postfix_str(f"{job.instance.name} / {job.method}", refresh=False)
        bar.update(1)

    try:
        if todo:
            executor.run(todo, done)
    except KeyboardInterrupt:
        raise Interrupted(res) from None
    finally:
        bar.close()
    return res


def run_jobs(jobs: Sequence[Job], store: JobStore | str | Path | None, *, workers: int = 1,
             threads: int | None = None, executor: Any = None, desc: str = "solving",
             progress: bool = True) -> RunResult:
    """:func:`run` on ``executor`` (default: ``workers`` local processes, ``threads`` each),
    closed afterwards, each job stored in ``store`` (a job store or its folder; None: no store)
    as it finishes."""
    executor = executor or make_executor(workers, threads=threads)
    if store is not None and not isinstance(store, JobStore):
        store = JobStore(store)
    try:
        return run(jobs, executor, store=store, progress=progress, desc=desc)
    finally:
        if hasattr(executor, "close"):
            executor.close()


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run; ``result`` holds the jobs that finished (all stored)."""

    def __init__(self, result: RunResult):
        super().__init__("interrupted")
        self.result = result
