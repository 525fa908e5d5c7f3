"""Runs solvers over instances and builds the paper's Table 1 as one row per (instance, method).

Every number in a row comes from the shared evaluator applied to the row's ``sequence`` on the
row's ``instance_file``, so the CSV can be re-checked without rerunning anything. A solver that
raises is reported as a ``failed`` row with its error; the other jobs still run.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

import solvers  # noqa: F401  (registers every solver)
from ckboo.atomic import write_text_atomic
from ckboo.instance import Instance, InstanceError, load_instance
from ckboo.paths import PATIENTS_DIR
from ckboo.registry import make_solver, solver_names
from ckboo.treatment_time import DEFAULT_TIME_MODEL, TreatmentTimeModel

TABLE1_COLUMNS = [
    "instance", "method", "objective", "distance_term", "dose_term", "spread_term",
    "exec_time_s", "arm_distance_mm", "treatment_time_min", "n_beams", "n_nodes_visited",
    "sequence", "status", "seed", "bound", "gap", "mu_per_fraction", "time_limit_s",
    "instance_file", "error", "extras",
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
    out = []
    for p in paths:
        try:
            out.append(LoadedInstance(p, load_instance(p)))
        except InstanceError as exc:
            out.append(LoadedInstance(p, None, str(exc)))
    return out


def check_solver_names(names: Sequence[str]) -> list[str]:
    known = solver_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SelectionError(f"unknown solver(s) {unknown}; registered: {', '.join(known)}")
    return list(names)


def _fmt_seq(seq: Sequence[int] | None) -> str:
    return "" if seq is None else " ".join(str(v) for v in seq)


def _row(item: LoadedInstance, method: str, seed: int, time_limit: float) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(TABLE1_COLUMNS, math.nan)
    row.update(instance=item.name, method=method, seed=seed, time_limit_s=time_limit,
               instance_file=str(item.path), sequence="", error="", extras="{}")
    return row


def run_job(item: LoadedInstance, method: str, *, time_limit: float, seed: int,
            time_model: TreatmentTimeModel = DEFAULT_TIME_MODEL) -> dict[str, Any]:
    row = _row(item, method, seed, time_limit)
    if item.instance is None:
        row.update(status="failed", error=item.error)
        return row
    inst = item.instance
    row["n_beams"] = inst.n_beams
    try:
        solver = make_solver(method)
        t0 = time.perf_counter()
        sol = solver.solve(inst, time_limit=time_limit, seed=seed)
        elapsed = time.perf_counter() - t0
    except Exception as exc:  # a broken solver is a row, not a crash of the whole run
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        return row
    row.update(status=sol.status, sequence=_fmt_seq(sol.sequence),
               extras=json.dumps(dict(sol.extras), sort_keys=True, default=str))
    for key in ("bound", "gap"):
        if key in sol.extras:
            row[key] = float(sol.extras[key])
    if sol.breakdown is not None:
        b = sol.breakdown
        row.update(arm_distance_mm=b.arm_distance_mm, n_nodes_visited=b.n_nodes,
                   treatment_time_min=time_model.minutes(b.arm_distance_mm, b.n_nodes))
        if solver.optimizes:
            row.update(objective=b.total, distance_term=b.distance, dose_term=b.dose,
                       spread_term=b.spread)
    if solver.optimizes:
        row["exec_time_s"] = elapsed
    if "reason" in sol.extras and sol.sequence is None:
        row["error"] = str(sol.extras["reason"])
    return row


def run(items: Sequence[LoadedInstance], methods: Sequence[str], *,
        time_limit: float | Mapping[str, float], seed: int, progress: bool = True) -> pd.DataFrame:
    """Every method on every instance; ``time_limit`` is one limit or one per method."""
    limits = time_limit if isinstance(time_limit, Mapping) else dict.fromkeys(methods, time_limit)
    jobs = [(it, m) for it in items for m in methods]
    rows = []
    bar = tqdm(jobs, desc="solving", unit="job", disable=not progress, file=sys.stderr)
    for it, m in bar:
        bar.set_postfix_str(f"{it.name} / {m}", refresh=False)
        rows.append(run_job(it, m, time_limit=float(limits[m]), seed=seed))
    return pd.DataFrame(rows, columns=TABLE1_COLUMNS)


def write_csv(df: pd.DataFrame, path: Path) -> Path:
    # repr-exact floats so that recomputing from the CSV matches to the last bit
    return write_text_atomic(path, df.to_csv(index=False, float_format="%.17g"))


def write_table1(df: pd.DataFrame, out_dir: Path) -> Path:
    return write_csv(df, Path(out_dir) / "table1.csv")


def add_plan_quality(df: pd.DataFrame, items: Sequence[LoadedInstance], out_dir: Path, *,
                     progress: bool = True, time_model: TreatmentTimeModel = DEFAULT_TIME_MODEL
                     ) -> tuple[pd.DataFrame, pd.DataFrame, list[str], list[Path]]:
    """FMO for every method's beams on the patient instances; fills MU and treatment time.

    Returns table 2, the clinical check, the errors (one per failed patient) and the figures."""
    from ckboo import plan_quality as pq

    t2, checks, errors, figures = [], [], [], []
    for it in items:
        if it.instance is None or not pq.is_patient(it.name, dict(it.instance.extra)):
            continue
        rows = df[(df["instance"] == it.name) & (df["sequence"] != "")]
        seqs = {r["method"]: [int(v) for v in r["sequence"].split()] for _, r in rows.iterrows()}
        if not seqs:
            continue
        try:
            pp = pq.plan_patient(it.name, seqs, progress=progress)
        except Exception as exc:  # one patient's failure must not lose the others
            errors.append(f"{it.name}: plan quality failed: {type(exc).__name__}: {exc}")
            df.loc[df["instance"] == it.name, "error"] = errors[-1]
            continue
        for idx, r in rows.iterrows():
            plan = pp.plans[r["method"]]
            df.loc[idx, "mu_per_fraction"] = plan.total_mu
            df.loc[idx, "treatment_time_min"] = time_model.minutes(
                r["arm_distance_mm"], int(r["n_nodes_visited"]), monitor_units=plan.total_mu)
        t2 += pq.table2_rows(pp)
        checks += pq.check_rows(pp)
        figures.append(pq.plot_dvh(pp, Path(out_dir)))
        best = next((m for m in ("dqn", "cpsat", "ils", "heuristic", "random") if m in pp.plans),
                    None)
        if best is not None and "clinical" in pp.plans:
            figures.append(pq.plot_dose_wash(pp, best, Path(out_dir)))
    return (pd.DataFrame(t2, columns=pq.TABLE2_COLUMNS),
            pd.DataFrame(checks, columns=pq.CHECK_COLUMNS), errors, figures)


def _cell(v: Any, fmt: str) -> str:
    """Format a number with ``fmt`` (e.g. '9.3f'); NA, right-aligned to the same width."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        width = int("".join(ch for ch in fmt.split(".")[0] if ch.isdigit()) or 0)
        return "NA".rjust(width)
    return format(v, fmt)


def format_table1(df: pd.DataFrame, *, max_instances: int = 12) -> str:
    """The paper's layout: per instance, Method | Obj. | Execution time | Arm distance | Time."""
    lines: list[str] = []
    head = f"{'Method':<12} {'Obj.':>9} {'Exec. time (s)':>15} {'Arm distance (mm)':>18} " \
           f"{'Time (min)':>11}  Status"
    names = list(dict.fromkeys(df["instance"]))
    for name in names[:max_instances]:
        lines += [f"\n{name}", head, "-" * len(head)]
        for _, r in df[df["instance"] == name].iterrows():
            status = r["status"] if not r["error"] else f"{r['status']}: {r['error']}"
            lines.append(f"{r['method']:<12} {_cell(r['objective'], '9.3f')} "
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
            lines.append(f"{m:<12} {_cell(mean['objective'], '9.3f')} "
                         f"{_cell(mean['exec_time_s'], '15.3f')} "
                         f"{_cell(mean['arm_distance_mm'], '18,.0f')} "
                         f"{_cell(mean['treatment_time_min'], '11.1f')}  "
                         f"{int(ok.sum())}/{len(sub)}")
    return "\n".join(lines).lstrip("\n")
