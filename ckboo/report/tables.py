"""Table 1 of the paper, built once from a run's outcomes: one row per job, every number from the
one evaluator applied to the row's ``sequence`` on the row's ``instance_file``, so the CSV can be
re-checked without rerunning anything; each row's proven gap against the best certified bound.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

from ckboo.bounds.reporting import reporting_bound
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import Instance
from ckboo.report.treatment_time import DEFAULT_TIME_MODEL, TreatmentTimeModel
from ckboo.runner.jobs import Job, JobOutcome
from ckboo.runner.run import LoadedInstance, RunResult

TABLE1_COLUMNS = [
    "instance", "method", "objective", "distance_term", "dose_term", "spread_term",
    "exec_time_s", "arm_distance_mm", "treatment_time_min", "treatment_time_mu_min", "n_beams",
    "n_nodes_visited",
    "sequence", "status", "seed", "bound", "gap", "bound_source", "mu_per_fraction", "time_limit_s",
    "instance_file", "error", "extras", "solver", "params", "stop", "budget_kind",
]


def _fmt_seq(seq: Sequence[int] | None) -> str:
    return "" if seq is None else " ".join(str(v) for v in seq)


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
    proven_gaps(rows, instances)
    return pd.DataFrame(rows, columns=TABLE1_COLUMNS)


def proven_gaps(rows: list[dict[str, Any]], instances: Mapping[str, Instance]) -> None:
    """Every row with an objective gets the best certified bound known for its instance and its gap
    to it: the instance's own bound (:func:`ckboo.bounds.reporting.reporting_bound`: the best of
    the solver-free bounds, the pair LP and its Shor SDP) or a bound an exact solver proved in this run
    (its row's ``extras``), whichever is higher; ``bound_source``
    says which, so that the number can be recomputed from the instance file or that row."""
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
