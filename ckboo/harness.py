"""The one runner: jobs (instances x solvers x stops x seeds) through an executor and the job
store, then the paper's Table 1 built once from the outcomes, one row per job.

compare.py, every benchmark script, best_known and the DQN trainer's baselines run through
:func:`run`. Every number in a row comes from the shared evaluator applied to the row's
``sequence`` on the row's ``instance_file``, so the CSV can be re-checked without rerunning
anything. A solver that raises is a ``failed`` row with its error; the other jobs still run.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

import solvers  # noqa: F401  (registers every solver)
from ckboo.atomic import write_text_atomic
from ckboo.executors import SerialExecutor
from ckboo.instance import Instance, InstanceError, load_instance
from ckboo.jobs import Job, JobOutcome
from ckboo.jobstore import JobStore
from ckboo.paths import PATIENTS_DIR
from ckboo.registry import (
    headline_solver,
    make_solver,
    solver_class,
    solver_names,
    solvers_with_role,
)
from ckboo.solution import Solution
from ckboo.stop import Stop
from ckboo.treatment_time import DEFAULT_TIME_MODEL, TreatmentTimeModel

TABLE1_COLUMNS = [
    "instance", "method", "objective", "distance_term", "dose_term", "spread_term",
    "exec_time_s", "arm_distance_mm", "treatment_time_min", "treatment_time_mu_min", "n_beams",
    "n_nodes_visited",
    "sequence", "status", "seed", "bound", "gap", "bound_source", "mu_per_fraction", "time_limit_s",
    "instance_file", "error", "extras", "solver", "params", "stop", "budget_kind",
]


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


def check_solver_names(names: Sequence[str]) -> list[str]:
    known = solver_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SelectionError(f"unknown solver(s) {unknown}; registered: {', '.join(known)}")
    return list(names)


def _fmt_seq(seq: Sequence[int] | None) -> str:
    return "" if seq is None else " ".join(str(v) for v in seq)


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


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run; ``result`` holds the jobs that finished (all stored)."""

    def __init__(self, result: RunResult):
        super().__init__("interrupted")
        self.result = result


# ----- Table 1, built once from the outcomes ----------------------------------------------
def table1(result: RunResult, items: Sequence[LoadedInstance] = (), *,
           monitor_units: Mapping[tuple[str, str], float] | None = None,
           errors: Mapping[str, str] | None = None,
           time_model: TreatmentTimeModel = DEFAULT_TIME_MODEL) -> pd.DataFrame:
    """One row per job (and one failed row per instance that did not load), every number from
    the one evaluator; ``monitor_units[(instance, method)]`` from plan quality, where known;
    ``errors[instance]`` (a failed plan quality) goes on that instance's rows."""
    rows = []
    methods = {j.method: j.solver for j in result.jobs} or {"": ""}
    for it in items:  # an instance that did not load: a failed row per method
        if it.instance is None:
            for method, solver in methods.items():
                row = dict.fromkeys(TABLE1_COLUMNS, math.nan)
                row.update(instance=it.name, method=method, solver=solver,
                           instance_file=str(it.path), sequence="", status="failed",
                           error=it.error, extras="{}", params="{}", stop="", budget_kind="")
                rows.append(row)
    mu = monitor_units or {}
    instances: dict[str, Instance] = {}
    for job, out in result.pairs():
        row = _row(job, out, mu.get((job.instance.name, job.method)), time_model)
        if errors and job.instance.name in errors:
            row["error"] = errors[job.instance.name]
        rows.append(row)
        instances.setdefault(job.instance.name, job.instance)
    _proven_gaps(rows, instances)
    return pd.DataFrame(rows, columns=TABLE1_COLUMNS)


def _proven_gaps(rows: list[dict[str, Any]], instances: Mapping[str, Instance]) -> None:
    """Every row with an objective gets the best certified bound known for its instance and its gap
    to it: the instance's own bound (:func:`ckboo.lp_bounds.reporting_bound`: the pair LP or the
    solver-free bounds, whichever is higher) or a bound an exact
    solver proved in this run (its row's ``extras``), whichever is higher; ``bound_source``
    says which, so that the number can be recomputed from the instance file or that row."""
    from tqdm import tqdm

    from ckboo.lp_bounds import reporting_bound

    best: dict[str, tuple[float, str]] = {}
    for name, inst in tqdm(instances.items(), desc="bounds", unit="instance", leave=False,
                           disable=len(instances) < 10):
        b = reporting_bound(inst)
        best[name] = (b.value, b.method)
    for row in rows:
        own = row.get("bound")
        name = row["instance"]
        if name in best and isinstance(own, float) and math.isfinite(own) and own > best[name][0]:
            best[name] = (own, row["method"])
    for row in rows:  # rows with an objective: not the reference, not a failed or empty row
        name, obj = row["instance"], row.get("objective")
        if name not in best or not math.isfinite(best[name][0]) or not (
                isinstance(obj, float) and math.isfinite(obj)):
            continue
        value, source = best[name]
        row["bound"], row["bound_source"] = value, source
        row["gap"] = max(0.0, (obj - value) / max(abs(obj), 1e-12))


def _row(job: Job, out: JobOutcome, mu: float | None, time_model: TreatmentTimeModel
         ) -> dict[str, Any]:
    inst = job.instance
    row: dict[str, Any] = dict.fromkeys(TABLE1_COLUMNS, math.nan)
    row.update(instance=inst.name, method=job.method, solver=job.solver, seed=job.seed,
               time_limit_s=job.stop.time_limit_s if job.stop.time_limit_s is not None else math.nan,
               stop=job.stop.label(), budget_kind=job.stop.kind,
               params=json.dumps({k: str(v) for k, v in job.params.items()}, sort_keys=True),
               instance_file=job.instance_file, sequence="", error=out.error, extras="{}",
               n_beams=inst.n_beams)
    sol = out.solution
    if sol is None:
        row["status"] = "failed"
        return row
    row.update(status=sol.status, sequence=_fmt_seq(sol.sequence),
               extras=json.dumps(dict(sol.extras), sort_keys=True, default=str))
    for key in ("bound", "gap"):
        if key in sol.extras:
            row[key] = float(sol.extras[key])
    if sol.breakdown is not None:
        b = sol.breakdown
        # like-for-like with the paper: its fitted fixed part, beam-on included, unchanged
        row.update(arm_distance_mm=b.arm_distance_mm, n_nodes_visited=b.n_nodes,
                   treatment_time_min=time_model.minutes(b.arm_distance_mm, b.n_nodes))
        if mu is not None:  # ours: the fixed part's beam-on share replaced by this plan's MU
            row["mu_per_fraction"] = mu
            row["treatment_time_mu_min"] = time_model.minutes(b.arm_distance_mm, b.n_nodes,
                                                              monitor_units=mu)
        if out.optimizes:
            row.update(objective=b.total, distance_term=b.distance, dose_term=b.dose,
                       spread_term=b.spread)
    if out.optimizes:
        row["exec_time_s"] = out.exec_time_s
    if "reason" in sol.extras and sol.sequence is None:
        row["error"] = str(sol.extras["reason"])
    return row


def write_csv(df: pd.DataFrame, path: Path) -> Path:
    # repr-exact floats so that recomputing from the CSV matches to the last bit
    return write_text_atomic(path, df.to_csv(index=False, float_format="%.17g"))


def write_table1(df: pd.DataFrame, out_dir: Path) -> Path:
    return write_csv(df, Path(out_dir) / "table1.csv")


def plan_quality(result: RunResult, items: Sequence[LoadedInstance], out_dir: Path, *,
                 progress: bool = True) -> PlanQuality:
    """FMO for every method's beams on the patient instances: Table 2, the clinical check, the
    MU of each plan (for the treatment time), one error per failed patient, the figures."""
    from ckboo.planning import plan_quality as pq
    from ckboo.report.plan_figures import plot_anatomy_beams, plot_dose_wash, plot_dvh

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


@dataclass(frozen=True)
class PlanQuality:
    table2: pd.DataFrame
    checks: pd.DataFrame
    monitor_units: dict[tuple[str, str], float]
    errors: dict[str, str]  # instance -> message
    figures: list[Path]


def _cell(v: Any, fmt: str) -> str:
    """Format a number with ``fmt`` (e.g. '9.3f'); NA, right-aligned to the same width."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        width = int("".join(ch for ch in fmt.split(".")[0] if ch.isdigit()) or 0)
        return "NA".rjust(width)
    return format(v, fmt)


def format_table1(df: pd.DataFrame, *, max_instances: int = 12) -> str:
    """The paper's layout: per instance, Method | Obj. | Execution time | Arm distance | Time."""
    lines: list[str] = []
    w = max([12, *(len(str(m)) for m in df["method"])])
    head = f"{'Method':<{w}} {'Obj.':>9} {'Exec. time (s)':>15} {'Arm distance (mm)':>18} " \
           f"{'Time (min)':>11}  Status"
    names = list(dict.fromkeys(df["instance"]))
    for name in names[:max_instances]:
        lines += [f"\n{name}", head, "-" * len(head)]
        for _, r in df[df["instance"] == name].iterrows():
            status = r["status"] if not r["error"] else f"{r['status']}: {r['error']}"
            lines.append(f"{r['method']:<{w}} {_cell(r['objective'], '9.3f')} "
                         f"{_cell(r['exec_time_s'], '15.3f')} "
                         f"{_cell(r['arm_distance_mm'], '18,.0f')} "
                         f"{_cell(r['treatment_time_min'], '11.1f')}  {status}")
    if len(names) > max_instances:
        lines.append(f"\n({len(names) - max_instances} more instances in table1.csv)")
    if len(names) > 1:
        lines.append(f"\nMean over {len(names)} instances (solved rows only)")
        lines += [head.replace("  Status", "  Solved"), "-" * len(head)]
        for m in dict.fromkeys(df["method"]):
            sub = df[df["method"] == m]
            ok = sub["sequence"] != ""
            mean = sub[ok][["objective", "exec_time_s", "arm_distance_mm",
                            "treatment_time_min"]].mean()
            lines.append(f"{m:<{w}} {_cell(mean['objective'], '9.3f')} "
                         f"{_cell(mean['exec_time_s'], '15.3f')} "
                         f"{_cell(mean['arm_distance_mm'], '18,.0f')} "
                         f"{_cell(mean['treatment_time_min'], '11.1f')}  "
                         f"{int(ok.sum())}/{len(sub)}")
    return "\n".join(lines).lstrip("\n")
