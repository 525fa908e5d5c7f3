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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import save_instance
from ckboo.core.paths import safe_component
from ckboo.core.registry import headline_solver, solvers_with_role
from ckboo.planning import plan_quality as pq
from ckboo.planning.ct_calibration import CalibrationError
from ckboo.planning.dicom_import import DicomImportError, ImportOptions, import_patient
from ckboo.planning.structure_map import StructureMapError
from ckboo.report import html_report, outputs, provenance, report
from ckboo.report.plan_figures import plot_anatomy_beams, plot_dose_wash, plot_dvh
from ckboo.report.tables import table1, write_csv, write_table1
from ckboo.runner.executors import DEFAULT_SAFETY_CAP_S, make_executor
from ckboo.runner.plan_pool import PlanPool
from ckboo.runner.plan_store import PlanStore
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
    views: list[html_report.PatientView] = field(default_factory=list)  # for report.html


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


def patient_sources(items: Sequence[LoadedInstance], *, progress: bool = True,
                    prepared: Mapping[str, pq.PatientSource] | None = None
                    ) -> tuple[dict[str, pq.PatientSource], dict[str, str]]:
    """The patients among the instances (phantom or imported), and one error per patient whose
    source cannot be made."""
    sources: dict[str, pq.PatientSource] = {}
    errors: dict[str, str] = {}
    for it in items:
        if it.instance is None or not pq.is_patient(it.name, dict(it.instance.extra)):
            continue
        try:
            sources[it.name] = (prepared or {}).get(it.name) or pq.source_for(
                it.name, dict(it.instance.extra), progress=progress)
        except Exception as exc:
            errors[it.name] = f"{it.name}: plan quality failed: {type(exc).__name__}: {exc}"
    return sources, errors


def plan_quality(result: RunResult, items: Sequence[LoadedInstance], out_dir: Path, *,
                 progress: bool = True, store: PlanStore | None = None,
                 pool: PlanPool | None = None,
                 sources: tuple[dict[str, pq.PatientSource], dict[str, str]] | None = None
                 ) -> PlanQuality:
    """FMO for every method's beams on the patient instances: Table 2, the clinical check, the
    MU of each plan (for the treatment time), one error per failed patient, the figures. Plans
    optimized before on the same dose matrix are read back from ``store``; with a ``pool``
    the patients' plans are optimized in its worker processes first. ``sources``: the
    patients as :func:`patient_sources` gives them (default: made from ``items``)."""
    t2, checks, figures, views = [], [], [], []
    mu: dict[tuple[str, str], float] = {}
    by_instance: dict[str, dict[str, list[int]]] = {}
    for job, out in result.pairs():
        if out.solution is not None and out.solution.sequence is not None:
            by_instance.setdefault(job.instance.name, {})[job.method] = list(out.solution.sequence)
    found, errors = sources or patient_sources(items, progress=progress)
    errors = dict(errors)
    sources_used = {n: s for n, s in found.items() if by_instance.get(n)}
    if pool is not None and store is not None:
        errors.update(pool.optimize(sources_used, by_instance, out_dir, progress=progress))
    for name, src in sources_used.items():
        if name in errors:
            continue
        try:
            pp = pq.plan_patient(src, by_instance[name], progress=progress, store=store)
        except Exception as exc:  # one patient's failure must not lose the others
            errors[name] = f"{name}: plan quality failed: {type(exc).__name__}: {exc}"
            continue
        for method, plan in pp.plans.items():
            mu[name, method] = plan.total_mu
        t2 += pq.table2_rows(pp)
        checks += pq.check_rows(pp)
        views.append(html_report.patient_view(pp))
        figures.append(plot_dvh(pp, Path(out_dir)))
        best = _dose_wash_method(list(pp.plans))
        if best is not None:
            figures.append(plot_anatomy_beams(pp, best, Path(out_dir)))
        if best is not None and pp.full_plan() is not None:
            figures.append(plot_dose_wash(pp, best, Path(out_dir)))
    return PlanQuality(pd.DataFrame(t2, columns=pq.TABLE2_COLUMNS),
                       pd.DataFrame(checks, columns=pq.CHECK_COLUMNS), mu, errors, figures,
                       views)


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


@dataclass(frozen=True)
class DicomPatient:
    """A patient to import from a DICOM folder (``compare.py --dicom``); ``files`` are the
    structure map's and CT curve's paths, recorded in the instance file."""

    folder: Path
    options: ImportOptions = field(default_factory=ImportOptions)
    files: Mapping[str, str | None] = field(default_factory=dict)


def import_dicom_patients(requests: Sequence[DicomPatient], out_dir: Path, *,
                          progress: bool = True
                          ) -> tuple[list[Path], dict[str, pq.PatientSource], list[str], list[str]]:
    """Each folder imported (dose matrix built or read from the cache) and its instance file
    written to ``out/patients/``: the files, the patients, one error per failed folder (the
    others still run) and the importer's warnings."""
    paths, sources, errors, warnings = [], {}, [], []
    for req in requests:
        try:
            imp = import_patient(req.folder, req.options, paths=dict(req.files), progress=progress)
        except (DicomImportError, StructureMapError, CalibrationError) as exc:
            errors.append(str(exc))
            continue
        name = imp.image.name
        if name in sources:
            errors.append(f"{req.folder}: a second patient named {name!r}; give --name")
            continue
        path = save_instance(imp.instance, out_dir / "patients" / f"{safe_component(name)}.json")
        src = pq.PatientSource.loaded(name, dict(imp.instance.extra["patient"]["source"]),
                                      imp.patient, imp.constraints, progress=progress)
        paths.append(path)
        sources[name] = src
        warnings += [f"{name}: {w}" for w in imp.image.warnings]
        if imp.image.ignored:
            warnings.append(f"{name}: structures with no role, left out: "
                            + ", ".join(imp.image.ignored))
    return paths, sources, errors, warnings


def reproduce(instances: Sequence[str | Path], solvers: Sequence[SolverSpec], *,
              seeds: Sequence[int] = (0,), out: str | Path = "results", fmo: bool = True,
              workers: int = 1, scheduler: str | None = None, threads: int | None = None,
              wall_cap_s: float = DEFAULT_SAFETY_CAP_S, fresh: bool = False, progress: bool = True,
              command: str = "", dicom: Sequence[DicomPatient] = (),
              fmo_workers: int | None = None) -> Reproduction:
    """Every solver on every instance file (a job per instance x solver x stop x seed),
    fluence optimization of the patients' plans, Table 1 and 2, the clinical check, the
    figures and the report, into ``out``. ``dicom``: patients imported from DICOM folders
    first, their instance files written to ``out/patients/``. ``fmo_workers``: processes for the
    dose builds and fluence optimizations (default: the machine's cores). ``command`` is
    recorded in ``run.json``."""
    paths = list(dict.fromkeys(Path(p).resolve() for p in instances))  # a file given twice runs once
    out_dir = prepare_out_dir(Path(out))
    lock = RunLock(out_dir).acquire()
    try:
        imported = import_dicom_patients(dicom, out_dir, progress=progress) if dicom else None
        return _reproduce(paths, list(solvers), tuple(seeds), out_dir, fmo=fmo, workers=workers,
                          scheduler=scheduler, threads=threads, wall_cap_s=wall_cap_s, fresh=fresh,
                          progress=progress, command=command, imported=imported,
                          fmo_workers=fmo_workers)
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
               wall_cap_s: float, fresh: bool, progress: bool, command: str,
               imported: tuple | None = None, fmo_workers: int | None = None) -> Reproduction:
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    dicom_paths, prepared, dicom_errors, warnings = imported or ([], {}, [], [])
    items = load_all([*paths, *dicom_paths])
    load_errors = [*dicom_errors, *(it.error for it in items if it.error)]
    store = JobStore(out)
    store.remove_partial_writes()  # a killed run's half-done writes; we hold the folder's lock
    plans = PlanStore(out)
    if fresh and (n := store.clear() + plans.clear()):
        warnings.append(f"--fresh: removed {n} stored job(s) and plan(s)")
    pool = sources = None
    if fmo:  # the dose matrices build beside the solving, in the cores its jobs leave
        pool = PlanPool(fmo_workers, busy=0 if scheduler else workers)
        sources = patient_sources(items, progress=progress, prepared=prepared)
        pool.start_dose_builds(sources[0])
    try:
        result, executor, jobs = _solve(items, specs, seeds, store, workers=workers,
                                        scheduler=scheduler, threads=threads,
                                        wall_cap_s=wall_cap_s, progress=progress)
        wall["solve"] = time.perf_counter() - t_start
        pq_result = None
        if fmo:
            t0 = time.perf_counter()
            pq_result = plan_quality(result, items, out, progress=progress, store=plans,
                                     pool=pool, sources=sources)
            wall["plan_quality"] = time.perf_counter() - t0
    except BaseException:  # Ctrl-C or a failure: the workers stop now, not after their builds
        if pool is not None:
            pool.terminate()
        raise
    finally:
        if pool is not None:
            pool.close()
    errors = pq_result.errors if pq_result else {}
    df = table1(result, items, monitor_units=pq_result.monitor_units if pq_result else None,
                errors=errors)
    written = [write_table1(df, out)]
    t2 = pq_result.table2 if pq_result is not None else None
    checks = pq_result.checks if pq_result is not None else None
    if t2 is not None and checks is not None and len(t2):
        written += [write_csv(t2, out / "table2.csv"), write_csv(checks, out / "clinical_check.csv")]
    code = 1 if (df["status"] == "failed").any() or errors or dicom_errors else 0
    t0 = time.perf_counter()
    figures = report.make_figures(df, items, out, pq_result.figures if pq_result else [])
    wall["report_figures"] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start
    files = [*written, *[f for fs in figures.values() for f in fs]]
    html_page = html_report.write_html_report(out, df, t2, pq_result.views if pq_result else [],
                                              headline_solver(), {"command": command})
    html_files = [html_page, out / html_report.plotly_asset(out)]
    names = [str(Path(f).relative_to(out)) for f in [*files, *dicom_paths, *html_files]] + [
        "report.md"]
    budgets = {j.method: {"solver": j.solver, "kind": j.stop.kind, **j.stop.as_dict(),
                          "params": {k: str(v) for k, v in j.params.items()}} for j in jobs}
    info = provenance.run_info(
        command=command, seeds=list(seeds), budgets=budgets, fmo=fmo, wall_s=wall,
        files=[*names, "run.json"], exit_code=code, out_dir=out,
        execution={"fmo_workers": pool.processes if pool is not None else 0,
                   "executor": getattr(executor, "name", "serial"),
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
