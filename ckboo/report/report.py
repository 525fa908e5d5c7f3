"""The reproduction report: ``results/report.md`` (our tables beside the paper's published values,
the derived comparisons, figures, one generated paragraph per patient) and ``results/run.json``
(what ran where: versions, commit, CPU, seed, limits, wall times, the files written).

Every number in the report is read from the harness's tables (``table1.csv``, ``table2.csv``,
``clinical_check.csv``), which are themselves recomputable from the exported sequences; the
paper's values come from :mod:`ckboo.report.paper` and are labelled with the table they are copied from.
The generalization table is read from ``results/bench/generalization.csv`` (its own benchmark).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

import solvers  # noqa: F401  (registers every solver: the report reads their metadata)
from ckboo.core.paths import DATA_ROOT, INSTANCES_DIR, output_file
from ckboo.core.registry import UnknownSolverError, headline_solver, solver_class, solvers_with_role
from ckboo.core.stop import Stop
from ckboo.data.fingerprint import current_best_known, fingerprint
from ckboo.report import paper
from ckboo.report.figures import plot_training, plot_trajectories

OAR_ORDER = ("Right Lung", "Left Lung", "Ribs", "Heart", "Esophagus", "Spinal Cord", "Trachea")
GENERALIZATION_CSV = Path("results") / "bench" / "generalization.csv"


def _first_with_role(role: str) -> str:
    return next(iter(solvers_with_role(role)), "")


def _exact() -> str:
    return _first_with_role("exact")


def _reference() -> str:
    return _first_with_role("reference")


def _primary() -> str:
    return headline_solver() or ""


def _solver_attr(method: str, attr: str) -> Any:
    """A class attribute of the solver behind ``method`` (None for a name no solver has)."""
    try:
        return getattr(solver_class(method), attr, None)
    except UnknownSolverError:
        return None


def paper_name(method: str) -> str | None:
    """The paper's name for one of our methods (via the solver's metadata), or None."""
    return _solver_attr(method, "paper_name")


def fmt_number(v: Any, fmt: str = ".2f", na: str = "NA") -> str:
    """``format(v, fmt)``, or ``na`` for a missing value (None or NaN)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return na
    return format(v, fmt)


def _pct(v: float, na: str = "NA") -> str:
    return na if v is None or math.isnan(v) else f"{v:+.1f} %"


# ---------------------------------------------------------------- derived numbers
def _rows(df: pd.DataFrame, instance: str) -> pd.DataFrame:
    return df[df["instance"] == instance]


def bound_origin(df: pd.DataFrame, instance: str, source: str) -> str:
    """Where a solver's bound came from, for the text: a bound ``cpsat`` proved is either one it
    computed before its search (its ``extras.relaxations``: the pair LP or the Shor SDP) or its
    own search's. Anything else is named as it is."""
    rows = _rows(df, instance)
    own = rows[rows["method"] == source] if "method" in rows else rows.iloc[:0]
    if own.empty:
        return source
    try:
        extras = json.loads(own["extras"].iloc[0])
        bound, relax = float(extras["bound"]), dict(extras.get("relaxations", {}))
    except (KeyError, TypeError, ValueError):
        return source
    if not relax:
        return source
    name, value = max(relax.items(), key=lambda kv: kv[1])
    if bound <= float(value) + 1e-9:
        return f"{source} (its `{name}`, computed before the search)"
    return f"{source} (its own search, above its `{name}` of {float(value):.3f})"


def _value(df: pd.DataFrame, instance: str, method: str, col: str) -> float:
    r = df[(df["instance"] == instance) & (df["method"] == method) & (df["sequence"] != "")]
    return float(r[col].iloc[0]) if len(r) else math.nan


def time_reduction_pct(df: pd.DataFrame, instance: str, method: str,
                       column: str = "treatment_time_min") -> float:
    """Against the clinical path; ``column``: the headline paper-fit time, or
    ``treatment_time_mu_min`` (beam-on from the plan's MU)."""
    if column not in df.columns:
        return math.nan
    clin = _value(df, instance, _reference(), column)
    return 100.0 * (1.0 - _value(df, instance, method, column) / clin)


def objective_vs_exact_pct(df: pd.DataFrame, instance: str, method: str) -> float:
    return 100.0 * (_value(df, instance, method, "objective") / _value(df, instance, _exact(), "objective")
                    - 1.0)


# ---------------------------------------------------------------- markdown pieces
def budgets_text(budgets: Mapping[str, Mapping[str, Any]]) -> str:
    """'work budgets: ils stall 300, iterations 5000; cpsat dtime 5' or '10 s per solver'."""
    if not budgets:
        return "none"
    stops = {m: Stop(**{k: v for k, v in b.items() if k in Stop.__dataclass_fields__})
             for m, b in budgets.items()}
    kinds = {s.kind for s in stops.values()}
    labels = {m: s.label() for m, s in stops.items() if s.kind != "none"}
    if kinds == {"time"} and len(set(labels.values())) == 1:
        return f"{next(iter(labels.values()))} per solver (wall clock)"
    head = "work budgets" if "time" not in kinds else "budgets"
    return f"{head}: " + "; ".join(f"{m} {v}" for m, v in labels.items()) if labels else "none"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str = "r") -> list[str]:
    out = ["| " + " | ".join(header) + " |",
           "|" + "|".join([":--"] + [("--:" if align == "r" else ":--")] * (len(header) - 1)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def table1_md(df: pd.DataFrame, instance: str) -> list[str]:
    header = ["Method", "Obj.", "Proven gap", "Exec. time (s)", "Arm distance (mm)", "Time (min)",
              "Time, plan MU (min)", "Status", "paper Obj.", "paper exec. (s)", "paper arm (mm)",
              "paper time (min)"]
    rows = []
    for _, r in _rows(df, instance).iterrows():
        pname = paper_name(r["solver"]) if isinstance(r.get("solver"), str) else None
        p = paper.table1(instance, pname) or {}
        status = r["status"] + (f": {r['error']}" if isinstance(r["error"], str) and r["error"] else "")
        rows.append([f"{r['method']}" + (f" ({pname})" if pname else ""),
                     fmt_number(r["objective"], ".3f"),
                     fmt_number(100 * r["gap"], ".1f", "–") + (" %" if pd.notna(r.get("gap")) else ""),
                     fmt_number(r["exec_time_s"], ".3f"),
                     fmt_number(r["arm_distance_mm"], ",.0f"),
                     fmt_number(r["treatment_time_min"], ".1f"),
                     fmt_number(r.get("treatment_time_mu_min", math.nan), ".1f", "–"), status,
                     fmt_number(p.get("objective"), ".2f", "–"), fmt_number(p.get("exec_time_s"), ".2f", "–"),
                     fmt_number(p.get("arm_distance_mm"), ",.0f", "–"),
                     fmt_number(p.get("treatment_time_min"), ".0f", "–")])
    return _table(header, rows)


def derived_md(df: pd.DataFrame, instance: str) -> list[str]:
    header = ["Method", "time vs clinical", "paper", "time vs clinical, plan MU",
              f"objective vs exact ({_exact()})", "paper (vs Gurobi)"]
    rows = []
    for _, r in _rows(df, instance).iterrows():
        m = r["method"]
        if r["solver"] == _reference():
            continue
        pname = paper_name(r["solver"])
        rows.append([m, _pct(-time_reduction_pct(df, instance, m)),
                     _pct(-paper.time_reduction_pct(instance, pname), "–"),
                     _pct(-time_reduction_pct(df, instance, m, "treatment_time_mu_min"), "–"),
                     _pct(objective_vs_exact_pct(df, instance, m)),
                     _pct(paper.objective_vs_exact_pct(instance, pname), "–")])
    return _table(header, rows)


def table2_md(t2: pd.DataFrame, instance: str, methods: Sequence[str]) -> list[str]:
    sub = t2[(t2["instance"] == instance) & (t2["structure"] != "Plan")]
    src = paper.TABLE2_SOURCE.get(instance, "")
    header = ["Structure", "Metric"]
    cols: list[tuple[str, bool]] = []
    # the paper's plans first, in its order, then ours beyond the paper
    names = {m: paper_name(m) for m in methods}
    methods = ([m for p in paper.METHODS for m in methods if names[m] == p]
               + [m for m in methods if names[m] is None])
    for m in methods:
        if m not in set(sub["method"]):
            continue
        cols.append((m, False))
        header.append(m if m != _reference() else f"{m} (full plan)")
        if names[m] is not None:
            cols.append((m, True))
            header.append(f"paper {paper.plan_name(names[m])}")
    rows = []
    structures = ["Target", *[s for s in OAR_ORDER if s in set(sub["structure"])]]
    for s in structures:
        for metric in (["D95", "D98", "Dmax", "Dmean"] if s == "Target" else ["Dmax", "Dmean", "V20Gy"]):
            cells = sub[(sub["structure"] == s) & (sub["metric"] == metric)].set_index("method")["value"]
            if not len(cells):
                continue
            unit = "%" if metric.startswith("V") else "Gy"
            row = [s, f"{metric} ({unit})"]
            for m, is_paper in cols:
                if is_paper:
                    row.append(fmt_number(paper.table2_value(instance, names[m], s, metric), ".2f", "–"))
                else:
                    row.append(fmt_number(float(cells.get(m, math.nan)), ".2f"))
            rows.append(row)
    return [f"Paper values from its {src} (real CT patient; ours: phantom)."] + [""] + _table(header, rows)


OPTIMIZING_ROLES = ("exact", "learned", "heuristic")


def differences_md(df: pd.DataFrame, t2: pd.DataFrame, checks: pd.DataFrame | None,
                   instance: str) -> str:
    """Whether the patient tells the methods apart (what makes a patient a benchmark): how
    close the best plan comes to an organ's limit, how far the optimized methods' organ Dmax lie
    apart, and where random's plan stands. Empty when the run has no Table 2 for it."""
    sub = t2[(t2["instance"] == instance) & (t2["metric"] == "Dmax")
             & t2["structure"].isin(OAR_ORDER)]
    rows = _rows(df, instance)
    roles = {m: _solver_attr(m, "role") for m in rows["method"]}
    opt = rows[rows["method"].map(roles).isin(OPTIMIZING_ROLES) & rows["objective"].notna()]
    if not len(sub) or not len(opt):
        return ""
    best = opt.sort_values("objective", kind="stable").iloc[0]
    parts = []
    if checks is not None and len(checks):
        c = checks[(checks["instance"] == instance) & (checks["method"] == best["method"])
                   & checks["constraint"].str.contains("<=")
                   & ~checks["constraint"].str.startswith("Target")]
        if len(c):
            top = c.assign(r=c["value"] / c["limit"]).sort_values("r", kind="stable").iloc[-1]
            parts.append(f"the best plan ({best['method']}, objective {best['objective']:.3f}) "
                         f"comes closest to {top['constraint']}: {top['value']:.2f}, "
                         f"{top['r']:.2f} of the limit")
    dmax = sub[sub["method"].isin(opt["method"])].pivot_table(
        index="structure", columns="method", values="value")
    spread = (dmax.max(axis=1) - dmax.min(axis=1)).sort_values(kind="stable")
    organ = spread.index[-1]
    lo, hi = dmax.loc[organ].idxmin(), dmax.loc[organ].idxmax()
    parts.append(f"the optimized methods' {organ} Dmax ranges from {dmax.loc[organ, lo]:.2f} Gy "
                 f"({lo}) to {dmax.loc[organ, hi]:.2f} Gy ({hi}), {spread.iloc[-1]:.2f} Gy apart "
                 "(the largest OAR Dmax difference)")
    for base in rows[rows["method"].map(roles) == "baseline"]["method"]:
        b = sub[sub["method"] == base].set_index("structure")["value"]
        above = [o for o in dmax.index if o in b.index and b[o] > dmax.loc[o].max()]
        parts.append(f"{base}'s OAR Dmax lies above every optimized plan's in {len(above)} of "
                     f"{len(dmax.index)} organs" + (f" ({', '.join(f'{o} {b[o]:.1f} Gy' for o in above)})"
                                                      if above else ""))
    text = "; ".join(parts) + "."
    return text[0].upper() + text[1:]


def paragraph(df: pd.DataFrame, checks: pd.DataFrame | None, instance: str) -> str:
    """A generated summary of one patient: reductions, objective vs exact, the clinical check."""
    parts = []
    PRIMARY, EXACT = _primary(), _exact()
    clin = _value(df, instance, _reference(), "treatment_time_min")
    n_nodes = _value(df, instance, _reference(), "n_nodes_visited")
    t = _value(df, instance, PRIMARY, "treatment_time_min")
    if not math.isnan(t) and not math.isnan(clin):
        parts.append(f"On {instance}, the {PRIMARY} plan delivers 25 beams in {t:.1f} min against "
                     f"{clin:.1f} min for the clinical path over all {int(n_nodes)} nodes, a "
                     f"{time_reduction_pct(df, instance, PRIMARY):.0f} % reduction (paper: "
                     f"{paper.STATED_TIME_REDUCTION_PCT.get(instance, math.nan)} %).")
    elif math.isnan(t):
        parts.append(f"On {instance}, the {PRIMARY} solver produced no plan.")
    solved = _rows(df, instance)
    solved = solved[(solved["sequence"] != "") & solved["objective"].notna()]
    if len(solved):
        best = solved.loc[solved["objective"].idxmin()]
        tied = sorted(solved[solved["objective"] <= best["objective"] + 1e-9]["method"])
        parts.append(f"The lowest objective, {best['objective']:.3f}, comes from {', '.join(tied)} "
                     f"({best['treatment_time_min']:.1f} min, "
                     f"{time_reduction_pct(df, instance, best['method']):.0f} % shorter than clinical).")
    ex = _value(df, instance, EXACT, "objective")
    if not math.isnan(ex):
        gap = _value(df, instance, EXACT, "gap")
        parts.append(f"{PRIMARY}'s objective is {objective_vs_exact_pct(df, instance, PRIMARY):.1f} % above "
                     f"the exact solver's {ex:.3f} ({EXACT}, proven gap "
                     f"{fmt_number(100 * gap, '.1f')} %; paper: DQN "
                     f"{paper.objective_vs_exact_pct(instance, paper_name(PRIMARY)):.0f} % above "
                     f"{paper.EXACT}).")
    if checks is not None and len(checks[checks["instance"] == instance]):
        c = checks[checks["instance"] == instance]
        bad = c[~c["passed"].astype(bool)]
        if len(bad):
            parts.append(f"{len(bad)} of {len(c)} clinical constraints failed: " + "; ".join(
                f"{r.method}: {r.constraint} ({r.value:.2f})" for r in bad.itertuples()) + ".")
        else:
            parts.append(f"Every clinical constraint held for every plan ({len(c)} checks, "
                         f"{c['method'].nunique()} plans).")
    else:
        parts.append("Plan quality was not computed in this run (--no-fmo).")
    failed = _rows(df, instance)
    failed = failed[failed["status"] == "failed"]
    if len(failed):
        parts.append("Failed: " + "; ".join(f"{r.method} ({r.error})" for r in failed.itertuples()) + ".")
    return " ".join(parts)


def warnings_md(df: pd.DataFrame) -> list[str]:
    """One bullet per row whose solver warned (e.g. the DQN on an instance outside its training
    domain): the answer is still in the tables, and this says how far to trust it."""
    out = []
    for r in df.itertuples():
        try:
            extras = json.loads(r.extras) if isinstance(r.extras, str) and r.extras else {}
        except json.JSONDecodeError:
            continue
        for w in extras.get("warnings", []) if isinstance(extras, dict) else []:
            out.append(f"- {r.instance} / `{r.method}`: {w}")
    return out or ["No solver warned: every learned-solver answer came from inside its "
                   "checkpoint's training domain."]


def stale_sets(g: pd.DataFrame, df: pd.DataFrame | None = None) -> list[str]:
    """Sets of the generalization table made on other instance files than those on disk now:
    the fingerprint it recorded differs from the files' (or it recorded none: tables from
    before fingerprints), or, with ``df`` (this run's Table 1), a one-instance set's objective
    disagrees with this run's for the same method."""
    out = []
    for name, part in g.groupby("set", sort=False):
        recorded = part["instances_sha256"].iloc[0] if "instances_sha256" in part else None
        where = part["instances"].iloc[0] if "instances" in part else None
        if (not isinstance(recorded, str) or not isinstance(where, str)
                or fingerprint(DATA_ROOT / where) != recorded):
            out.append(str(name))
    if df is not None:
        for (inst, method), obj in df.set_index(["instance", "method"])["objective"].items():
            part = g[(g["set"] == inst) & (g["method"] == method) & (g["n_instances"] == 1)]
            # the table is written to 6 significant digits: agree to that
            if len(part) and pd.notna(obj) and (abs(float(part["mean_objective"].iloc[0]) - obj)
                                                > 1e-5 * max(1.0, abs(obj))):
                out.append(str(inst))
    return list(dict.fromkeys(out))


def generalization_md(path: Path, df: pd.DataFrame | None = None) -> list[str]:
    """The generalization benchmark's table (``scripts/bench_generalization.py``), if it ran;
    with ``df`` (this run's Table 1), a warning naming the sets it is stale for."""
    if not path.is_file():
        return [f"Not run (`python scripts/bench_generalization.py` writes `{path.name}`)."]
    g = pd.read_csv(path)
    stale = stale_sets(g, df)
    methods = list(dict.fromkeys(g["method"]))
    ranged = "nco_range" in g.columns and g["nco_range"].notna().all()
    header = ["Set", "n"] + (["for nco"] if ranged else []) + [f"{m}" for m in methods]
    rows = []
    for name, part in g.groupby("set", sort=False):
        cells = {r.method: f"{r.mean_objective:.3f} ({100 * r.mean_gap:+.1f} %)" for r in part.itertuples()}
        rows.append([str(name), str(int(part["n_instances"].iloc[0]))]
                    + ([str(part["nco_range"].iloc[0])] if ranged else [])
                    + [cells.get(m, "–") for m in methods])
    warn = ([f"**Stale rows: {', '.join(stale)}.** They were computed on other versions of those "
             "instance files than the ones in `instances/` now (the files' fingerprint, or the "
             "patients' objectives in Table 1, differ). Rerun "
             "`python scripts/bench_generalization.py`.", ""] if stale else [])
    return (["Mean objective per set (mean gap to the best known in brackets), every method at its "
             "default work budget.", ""] + warn + _table(header, rows))


def method_mapping(methods: Sequence[str]) -> str:
    """'The paper's DQN is `dqn`, its Gurobi is `cpsat`, ...; `ils` goes beyond the paper.'"""
    ours = [(m, paper_name(m)) for m in methods]
    mapped = [f"its {p} is `{m}`" for m, p in ours if p]
    beyond = [f"`{m}`" for m, p in ours if not p]
    text = ("Of the paper's methods, " + ", ".join(mapped) + ".") if mapped else ""
    if beyond:
        text += f" {', '.join(beyond)} go{'es' if len(beyond) == 1 else ''} beyond the paper."
    return text.strip()


def code_source(info: Mapping[str, Any]) -> str:
    """'commit `abc...`' for a git checkout, 'installed package ckboo 0.1.0' otherwise."""
    commit = info.get("git", {}).get("commit")
    if commit:
        return f"commit `{commit[:12]}`" + (" (uncommitted changes)" if info["git"].get("dirty") else "")
    version = info.get("package", {}).get("version")
    return f"installed package ckboo {version}" if version else "code of unknown origin"


def write_report(*, df: pd.DataFrame, t2: pd.DataFrame | None, checks: pd.DataFrame | None,
                 info: Mapping[str, Any], figures: Mapping[str, list[str]]) -> str:
    """Markdown text of the report (written by the caller, atomically)."""
    instances = list(dict.fromkeys(df["instance"]))
    methods = list(dict.fromkeys(df["method"]))
    lim = budgets_text(info.get("budgets", {}))
    L = ["# ckboo reproduction report", "",
         f"Command: `{info['command']}` · seeds {', '.join(map(str, info['seeds']))} · {lim} · "
         + code_source(info)
         + f" · {info['cpu']['model']} ({info['cpu']['logical_cores']} logical cores) · "
           f"total wall time {info['wall_s'].get('total', math.nan):.0f} s. Details: `run.json`. "
           "To turn the anatomy and robot paths in 3-D and hover over the DVHs: "
           "[report.html](report.html) (offline).", "",
         "Our patients are phantoms with a pencil-beam dose engine, the paper's are CHUM CT cases "
         "planned in a clinical system, so absolute values differ; the comparisons meant to transfer "
         "are the reduction of treatment time against the clinical path and the objective against "
         f"the exact solver. {method_mapping(methods)} "
         "Objectives are comparable within a patient only (our dose score and spread penalty "
         "K differ from the paper's).", ""]
    L += ["## Summary per patient", ""]
    for inst in instances:
        L += [f"- **{inst}.** {paragraph(df, checks, inst)}"]
    L += ["", "## Warnings", ""] + warnings_md(df)
    L += ["", "## Generalization: held-out instance families", ""]
    L += generalization_md(Path(info.get("generalization_csv", GENERALIZATION_CSV)), df)
    L += ["", "## Table 1: objective, execution time, arm distance, treatment time", "",
          "Paper values copied from its Table 1. *Time* is the headline, like-for-like with the "
          "paper: its Table 1 fit (set-up and beam-on in one fixed part per patient, 20 mm/s, 5.85 s "
          "per node) unchanged. *Time, plan MU* replaces the fit's assumed 12 min of beam-on by "
          "this plan's MU at 1000 MU/min (`ckboo/report/treatment_time.py`).", ""]
    for inst in instances:
        L += [f"### {inst}", ""] + table1_md(df, inst) + [""]
        ex_gap = _value(df, inst, _exact(), "gap")
        bound = _value(df, inst, _exact(), "bound")
        rows = _rows(df, inst)
        src = next((str(v) for v in rows.get("bound_source", pd.Series(dtype=str)) if isinstance(v, str)),
                   "none")
        src = bound_origin(df, inst, src)
        L += [f"Proven gap: each row's objective against the best certified lower bound on this "
              f"instance, {fmt_number(bound, '.3f')}, from {src} (`pair-lp`: the LP over chosen "
              "pairs of `ckboo/bounds/pair_lp.py`, `pair-sdp` its Shor SDP; `qcr`: the convex "
              "reformulation bound of `ckboo/bounds/solver_free.py`; all recomputable from the instance "
              "file; a "
              "solver name: the bound that solver proved in this run). `routing` (OR-Tools) "
              "cannot see the spread term; its row is scored with the full objective.", "",
              "Derived: treatment time and objective relative to the clinical path and the exact "
              "solver (negative = shorter/lower). Exact solver's proven gap: "
              f"{fmt_number(100 * ex_gap, '.1f')} %.", ""]
        L += derived_md(df, inst) + [""]
    L += ["## Table 2: dose-volume parameters", ""]
    if t2 is None or not len(t2):
        L += ["Not computed in this run (`--no-fmo`).", ""]
    else:
        for inst in instances:
            if len(t2[t2["instance"] == inst]):
                L += [f"### {inst}", ""] + table2_md(t2, inst, methods) + [""]
        L += ["### Where the methods differ", "",
              "Per patient, from Table 2 and the clinical check: the best plan's organ constraint "
              "closest to its limit, the largest difference in an organ's Dmax between the "
              "optimized methods (roles exact, learned, heuristic), and the baseline's plan "
              "against them.", ""]
        L += [f"- **{inst}.** {d}" for inst in instances if (d := differences_md(df, t2, checks, inst))]
        L += [""]
    L += ["## Figures", ""]
    for title, files in figures.items():
        if files:
            L += [f"### {title}", ""] + [f"![{Path(f).stem}]({f})" for f in files] + [""]
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------- the report's figures
FIGURE_TITLES = {
    "anatomy": "The phantom patients: anatomy and the headline method's beams",
    "dvh": "Figure 3 analog: cumulative DVH per patient, 25-beam plans vs the full plan",
    "training": "Figure 4 analog: validation objective during training (shipped checkpoint's log)",
    "trajectory": "Figure 5 analog: DQN trajectory vs the clinical path on the node sphere",
    "dose_wash": "Figure A3 analog: axial dose wash, DQN plan vs the full plan",
}
MAX_TRAJECTORY_FIGURES = 12


def best_known_validation(path: Path | None = None) -> float | None:
    """Mean best-known objective of the validation set (``scripts/best_known.py``), if it is
    computed for every instance file there now (rows from earlier versions do not count)."""
    p = path or INSTANCES_DIR / "validation" / "best_known.csv"
    known = current_best_known(p)
    if not known or len(known) < len(list(p.parent.glob("*.json"))):
        return None
    return sum(known.values()) / len(known)


def training_figure(out_dir: Path, checkpoint_dir: Path) -> Path | None:
    log_p, sum_p = checkpoint_dir / "train_log.csv", checkpoint_dir / "summary.json"
    if not (log_p.is_file() and sum_p.is_file()):
        return None
    log = pd.read_csv(log_p).to_dict("records")
    base = json.loads(sum_p.read_text())["validation_baselines"]
    return plot_training(log, base, out_dir / "training.png", best_known=best_known_validation())


def _training_dir(method: str) -> Path | None:
    """Where a learned solver keeps its training log (its class's ``training_dir``)."""
    d = _solver_attr(method, "training_dir")
    return Path(d) if d is not None else None


def make_figures(df: pd.DataFrame, items: Sequence[Any], out_dir: Path, plan_figures: Sequence[Path]
                 ) -> dict[str, list[Path]]:
    """The report's figures by kind: the plan-quality ones already drawn, plus the training
    curve (when ``dqn`` ran) and one trajectory figure per instance with dqn and clinical paths."""
    figs: dict[str, list[Path]] = {k: [] for k in FIGURE_TITLES}
    figs["anatomy"] = [p for p in plan_figures if p.name.startswith("anatomy_")]
    figs["dvh"] = [p for p in plan_figures if p.name.startswith("dvh_")]
    figs["dose_wash"] = [p for p in plan_figures if p.name.startswith("dose_wash_")]
    PRIMARY, REF = _primary(), _reference()
    train_dir = _training_dir(PRIMARY)
    if PRIMARY in set(df["method"]) and train_dir is not None:
        p = training_figure(out_dir, train_dir)
        figs["training"] = [p] if p is not None else []
    for it in items[:MAX_TRAJECTORY_FIGURES]:
        if it.instance is None:
            continue
        rows = df[(df["instance"] == it.name) & (df["sequence"] != "")
                  & df["method"].isin([PRIMARY, REF])]
        seqs = {r["method"]: [int(v) for v in r["sequence"].split()] for _, r in rows.iterrows()}
        if PRIMARY in seqs:
            seqs = dict(sorted(seqs.items(), key=lambda kv: kv[0] != REF))  # DQN drawn on top
            path = output_file(out_dir, "trajectory", it.name, suffix=".png")
            figs["trajectory"].append(plot_trajectories(it.instance, seqs, path))
    return {FIGURE_TITLES[k]: v for k, v in figs.items()}
