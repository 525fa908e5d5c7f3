"""The reproduction as a library function: solve -> fluence -> tables -> figures -> report.

:func:`reproduce` is what ``ckboo compare`` (and ``python compare.py``) runs, callable from a
notebook; :func:`run_sweep` runs a sweep file (:mod:`ckboo.runner.sweep`) the same way. Both
write into ``out``: ``table1.csv``, ``table2.csv``, ``clinical_check.csv``, the figures,
``report.md``, ``run.json`` and the job store ``jobs/``. The same call again reads finished
jobs back, so a killed run resumes where it stopped. ``out`` is checked and locked before any
work: a second run into the same folder is refused (:class:`OutputDirError`).

Nothing here prints tables: the caller gets a :class:`Reproduction` and shows what it wants.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.core.registry import headline_solver, solvers_with_role
from ckboo.planning import plan_quality as pq
from ckboo.report import outputs, provenance, report
from ckboo.report.plan_figures import plot_anatomy_beams, plot_dose_wash, plot_dvh
from ckboo.report.tables import table1, write_csv, write_table1
from ckboo.runner.executors import DEFAULT_SAFETY_CAP_S, make_executor
from ckboo.runner.run import (
    Interrupted,
    LoadedInstance,
    RunResult,
    SolverSpec,
    load_all,
    make_jobs,
    run_jobs,
)
from ckboo.runner.store import JobStore, OutputDirError, RunLock, prepare_out_dir
from ckboo.runner.sweep import Sweep, load_sweep

__all__ = ["Interrupted", "OutputDirError", "PlanQuality", "Reproduction", "plan_quality",
           "reproduce", "run_sweep"]


@dataclass(frozen=True)
class PlanQuality:
    table2: pd.DataFrame
    checks: pd.DataFrame
    monitor_units: dict[tuple[str, str], float]
    errors: dict[str, str]  # instance -> message
    figures: list[Path]


@dataclass
class Reproduction:
    """What a reproduction produced. ``exit_code`` is 0 when every job and every plan-quality
    step succeeded, 1 otherwise (the failed rows are in ``table1``)."""

    out: Path
    table1: pd.DataFrame
    table2: pd.DataFrame | None
    checks: pd.DataFrame | None
    info: dict[str, Any]
    exit_code: int
    load_errors: list[str] = field(default_factory=list)
    plan_errors: dict[str, str] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    computed: int = 0
    reused: int = 0


def plan_quality(result: RunResult, items: Sequence[LoadedInstance], out_dir: Path, *,
                 progress: bool = True) -> PlanQuality:
    """FMO for every method's beams on the patient instances: Table 2, the clinical check, the
    MU of each plan (for the treatment time), one error per failed patient, the figures."""
    t2, checks, figures = [], [], []
    errors: dict[str, str] = {}
    mu: dict[tuple[str, str], float] = {}
    by_instance: dict[str, dict[str, list[int]]] = {}
    for job, out in result.pairs():
        if out.solution is not None and out.solution.sequence is not None:
            by_instance.setdefault(job.instance.name, {})[job.method] = list(out.solution.sequence)
    for it in items:
        if it.instance is None or not pq.is_patient(it.name, dict(it.instance.extra)):
            continue
        seqs = by_instance.get(it.name)
        if not seqs:
            continue
        try:
            pp = pq.plan_patient(it.name, seqs, progress=progress)
        except Exception as exc:  # one patient's failure must not lose the others
            errors[it.name] = f"{it.name}: plan quality failed: {type(exc).__name__}: {exc}"
            continue
        for method, plan in pp.plans.items():
            mu[it.name, method] = plan.total_mu
        t2 += pq.table2_rows(pp)
        checks += pq.check_rows(pp)
        figures.append(plot_dvh(pp, Path(out_dir)))
        best = _dose_wash_method(list(pp.plans))
        if best is not None:
            figures.append(plot_anatomy_beams(pp, best, Path(out_dir)))
        if best is not None and pp.full_plan() is not None:
            figures.append(plot_dose_wash(pp, best, Path(out_dir)))
    return PlanQuality(pd.DataFrame(t2, columns=pq.TABLE2_COLUMNS),
                       pd.DataFrame(checks, columns=pq.CHECK_COLUMNS), mu, errors, figures)


def _dose_wash_method(methods: Sequence[str]) -> str | None:
    """The method whose dose wash the report shows: the headline solver, else the first
    optimizer by role (exact, heuristic, baseline)."""
    head = headline_solver()
    if head in methods:
        return head
    for role in ("exact", "learned", "heuristic", "baseline"):
        for m in solvers_with_role(role):
            if m in methods:
                return m
    return None


def reproduce(instances: Sequence[str | Path], solvers: Sequence[SolverSpec], *,
              seeds: Sequence[int] = (0,), out: str | Path = "results", fmo: bool = True,
              workers: int = 1, scheduler: str | None = None, threads: int | None = None,
              wall_cap_s: float = DEFAULT_SAFETY_CAP_S, fresh: bool = False, progress: bool = True,
              command: str = "") -> Reproduction:
    """Every solver on every instance file (a job per instance x solver x stop x seed),
    fluence optimization of the patients' plans, Table 1 and 2, the clinical check, the
    figures and the report, into ``out``. ``command`` is recorded in ``run.json``."""
    paths = list(dict.fromkeys(Path(p).resolve() for p in instances))  # a file given twice runs once
    out_dir = prepare_out_dir(Path(out))
    lock = RunLock(out_dir).acquire()
    try:
        return _reproduce(paths, list(solvers), tuple(seeds), out_dir, fmo=fmo, workers=workers,
                          scheduler=scheduler, threads=threads, wall_cap_s=wall_cap_s, fresh=fresh,
                          progress=progress, command=command)
    finally:
        lock.release()


def run_sweep(sweep: Sweep | str | Path, *, out: str | Path = "results", fmo: bool = True,
              wall_cap_s: float = DEFAULT_SAFETY_CAP_S, **options: Any) -> Reproduction:
    """A sweep file (or a loaded :class:`Sweep`) through :func:`reproduce`: its instances or
    patients, solvers, seeds, fluence setting and wall cap; ``fmo=False`` skips the fluence
    optimization whatever the sweep says, ``wall_cap_s`` is the cap where it names none."""
    sw = sweep if isinstance(sweep, Sweep) else load_sweep(sweep)
    return reproduce(sw.instance_files(), sw.solvers, seeds=sw.seeds, out=out, fmo=sw.fmo and fmo,
                     wall_cap_s=sw.wall_cap_s or wall_cap_s, **options)


def _solve(items: list[LoadedInstance], specs: list[SolverSpec], seeds: tuple[int, ...],
           store: JobStore, *, workers: int, scheduler: str | None, threads: int | None,
           wall_cap_s: float, progress: bool) -> tuple[RunResult, Any, list]:
    jobs = make_jobs(items, specs, seeds, wall_cap_s=wall_cap_s)
    executor = make_executor(workers, scheduler, safety_cap_s=wall_cap_s, threads=threads)
    return run_jobs(jobs, store, executor=executor, progress=progress), executor, jobs


def _reproduce(paths: list[Path], specs: list[SolverSpec], seeds: tuple[int, ...], out: Path, *,
               fmo: bool, workers: int, scheduler: str | None, threads: int | None,
               wall_cap_s: float, fresh: bool, progress: bool, command: str) -> Reproduction:
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    items = load_all(paths)
    load_errors = [it.error for it in items if it.error]
    store = JobStore(out)
    store.remove_partial_writes()  # a killed run's half-done writes; we hold the folder's lock
    warnings = []
    if fresh and (n := store.clear()):
        warnings.append(f"--fresh: removed {n} stored job(s)")
    result, executor, jobs = _solve(items, specs, seeds, store, workers=workers,
                                    scheduler=scheduler, threads=threads, wall_cap_s=wall_cap_s,
                                    progress=progress)
    wall["solve"] = time.perf_counter() - t_start
    pq_result = None
    if fmo:
        t0 = time.perf_counter()
        pq_result = plan_quality(result, items, out, progress=progress)
        wall["plan_quality"] = time.perf_counter() - t0
    errors = pq_result.errors if pq_result else {}
    df = table1(result, items, monitor_units=pq_result.monitor_units if pq_result else None,
                errors=errors)
    written = [write_table1(df, out)]
    t2 = pq_result.table2 if pq_result is not None else None
    checks = pq_result.checks if pq_result is not None else None
    if t2 is not None and checks is not None and len(t2):
        written += [write_csv(t2, out / "table2.csv"), write_csv(checks, out / "clinical_check.csv")]
    code = 1 if (df["status"] == "failed").any() or errors else 0
    t0 = time.perf_counter()
    figures = report.make_figures(df, items, out, pq_result.figures if pq_result else [])
    wall["report_figures"] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start
    files = [*written, *[f for fs in figures.values() for f in fs]]
    names = [str(Path(f).relative_to(out)) for f in files] + ["report.md"]
    budgets = {j.method: {"solver": j.solver, "kind": j.stop.kind, **j.stop.as_dict(),
                          "params": {k: str(v) for k, v in j.params.items()}} for j in jobs}
    info = provenance.run_info(
        command=command, seeds=list(seeds), budgets=budgets, fmo=fmo, wall_s=wall,
        files=[*names, "run.json"], exit_code=code, out_dir=out,
        execution={"executor": getattr(executor, "name", "serial"),
                   "workers": getattr(executor, "workers", 1), "threads_per_job": executor.threads,
                   "jobs": len({j.key for j in jobs}), "computed": result.computed,
                   "reused": result.reused})
    rel = {k: [str(Path(f).relative_to(out)) for f in v] for k, v in figures.items()}
    write_text_atomic(out / "report.md", report.write_report(df=df, t2=t2, checks=checks, info=info,
                                                             figures=rel))
    warnings += outputs.remove_stale(out, keep=[*names, "run.json"])
    info["file_hashes"] = outputs.file_hashes(out, names)
    write_text_atomic(out / "run.json", json.dumps(info, indent=2) + "\n")
    hit_cap = sum(1 for j, o in result.pairs() if j.stop.kind == "work" and o.solution is not None
                  and o.solution.extras.get("stopped_by") == "time")
    if hit_cap:
        warnings.append(f"{hit_cap} job(s) with a work budget stopped at the wall cap (--wall-cap); "
                        "their results depend on the machine's speed")
    return Reproduction(out=out, table1=df, table2=t2, checks=checks, info=info, exit_code=code,
                        load_errors=load_errors, plan_errors=errors,
                        written=[*written, out / "report.md", out / "run.json"], warnings=warnings,
                        computed=result.computed, reused=result.reused)
