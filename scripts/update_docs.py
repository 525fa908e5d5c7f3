"""Regenerate the results tables of README.md and docs/results.md from the outputs that produced
them (never typed by hand).

    python scripts/update_docs.py results [--scaling results/bench/scaling.csv]
                                          [--exact results/bench/exact600]
                                          [--generalization results/bench/generalization.csv]
                                          [--augment results/bench/dqn_augment.csv]
                                          [--sizes results/bench/sizes.csv]

Reads ``table1.csv`` and ``run.json`` (command, machine, wall time) of a ``ckboo compare`` output
folder and replaces the text between ``<!-- headline:begin -->`` and ``<!-- headline:end -->``
in README.md (one row per method over the patients) and between ``<!-- results:begin -->`` and
``<!-- results:end -->`` in docs/results.md (the tables per patient); likewise, in
docs/results.md, the scaling table (``scaling:``) from ``scripts/bench_scaling.py``'s CSV, the
exact benchmark (``exact:``) from the ``sweeps/exact600.toml`` run, and the generalization table
(``generalization:``) from ``scripts/bench_generalization.py`` (the same table report.md shows)
and its augmentation table (``augment:``); from the same CSV, ``nco``'s rows against its targets
into docs/nco.md (``nco:``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import load_instance
from ckboo.data.fingerprint import reevaluates
from ckboo.report.report import budgets_text, fmt_number, generalization_md
from ckboo.runner.bench import median_time_by_size, time_exponent

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to


def replace_block(text: str, name: str, body: str, where: Path) -> str:
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if begin not in text or end not in text:
        raise SystemExit(f"{where}: markers {begin} / {end} not found")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body}\n{end}{tail}"


def scaling_markdown(df: pd.DataFrame) -> str:
    """Median solve time (s) per solver and M at N = 25, the fitted exponent, peak memory."""
    import numpy as np

    sub = df[df["n_beams"] == 25]
    ms = sorted(sub["n_nodes"].unique())
    lines = ["| solver (N = 25) | " + " | ".join(f"M = {m}" for m in ms)
             + " | exponent k (time ~ M^k) | peak RSS at M = 1000 (MB) |",
             "|---|" + "---:|" * (len(ms) + 2)]
    for solver, g in sub.groupby("solver", sort=False):
        t, unbuilt = median_time_by_size(g)
        k = time_exponent(g)
        mem = g[g["n_nodes"] == max(ms)]["peak_rss_mb"].median()
        fails = g.groupby("n_nodes")["status"].apply(lambda s: int((s == "failed").sum()))
        cells = [fmt_number(t.get(m, float("nan")), ".3g")
                 + (f" ({fails[m]} failed)" if fails.get(m) else "")
                 + (" (no model)" if unbuilt.get(m, False) else "") for m in ms]
        lines.append(f"| {solver} | " + " | ".join(cells) + f" | {fmt_number(k, '.2f')} | "
                     f"{fmt_number(mem, ',.0f')} |")
    gap = df[(df["solver"] == "cpsat")].groupby(["n_nodes", "n_beams"])["gap"].median()
    unbuilt_cpsat = {(m, n): bool(median_time_by_size(g)[1].get(m, False))
                     for (m, n), g in df[df["solver"] == "cpsat"].groupby(["n_nodes", "n_beams"])}
    first = df[(df["solver"] == "cpsat")].groupby(["n_nodes", "n_beams"])["first_solution_s"].median()
    lines += ["", "cpsat at 60 s, median proven gap (time to CP-SAT's first own incumbent, s):", "",
              "| M \\ N | " + " | ".join(str(n) for n in sorted(df["n_beams"].unique())) + " |",
              "|---|" + "---:|" * df["n_beams"].nunique()]
    for m in sorted(df["n_nodes"].unique()):
        row = []
        for n in sorted(df["n_beams"].unique()):
            if (m, n) in gap.index and not np.isnan(gap[(m, n)]):
                row.append(f"{fmt_number(100 * gap[(m, n)], '.1f')} % "
                           f"({fmt_number(first[(m, n)], '.1f')})")
            elif (m, n) in gap.index and unbuilt_cpsat.get((m, n), False):
                row.append("no model (above its size limit; the ILS warm start)")
            elif (m, n) in gap.index:
                row.append("no bound (model not built in time)")
            else:
                row.append("–")
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _current(row: pd.Series) -> bool:
    path = Path(str(row["instance_file"]))  # absolute where the sweep ran: look in this checkout
    if "instances" in path.parts:
        path = REPO_ROOT.joinpath(*path.parts[path.parts.index("instances"):])
    if not path.is_file() or not isinstance(row["sequence"], str):
        return False
    return reevaluates(load_instance(path), row["sequence"], row["objective"])


def exact_markdown(folder: Path) -> str:
    df = pd.read_csv(folder / "table1.csv", keep_default_na=False, na_values=[""])
    ex = df[df["solver"] == "cpsat"].set_index("instance")
    ils = df[df["solver"] == "ils"].set_index("instance")
    if (folder / "run.json").is_file():
        info = json.loads((folder / "run.json").read_text())
        ex_info = info["execution"]
        workers, threads = ex_info["workers"], ex_info.get("threads_per_job")
        per_job = f", {threads} thread{'s' if threads != 1 else ''} per job" if threads else ""
        head = (f"Produced by `{info['command']}` ({info['wall_s']['total'] / 60:.0f} min, "
                f"{workers} worker{'s' if workers != 1 else ''}{per_job}).")
    else:
        head = f"From `{folder / 'table1.csv'}` (no run.json beside it)."
    stale = [name for name in ex.index if not _current(ex.loc[name])]
    if stale:
        head += (f"\n\n**Stale: {len(stale)} of {len(ex)} rows ({', '.join(stale)}) were computed on "
                 "other versions of their instance files** (their sequences no longer give these "
                 "objectives on the files in `instances/` now). Rerun the sweep.")
    lines = [head, "",
             "| instance | cpsat 600 s objective | bound | proven gap | status | ils objective |",
             "|---|---:|---:|---:|---|---:|"]
    def f4(v: float) -> str:
        return fmt_number(v, ".4f")

    for name in ex.index:
        r = ex.loc[name]
        other = ils.loc[name, "objective"] if name in ils.index else float("nan")
        lines.append(f"| {name} | {f4(r['objective'])} | {f4(r['bound'])} | "
                     f"{fmt_number(100 * r['gap'], '.1f')} % | {r['status']} | {f4(other)} |")
    lines.append(f"| **mean** | {f4(ex['objective'].mean())} | {f4(ex['bound'].mean())} | "
                 f"{fmt_number(100 * ex['gap'].mean(), '.1f')} % | | {f4(ils['objective'].mean())} |")
    return "\n".join(lines) + "\n"


def table_markdown(df: pd.DataFrame) -> str:
    lines = []
    per_instance = df["instance"].nunique() <= 6
    groups = df.groupby("instance", sort=False) if per_instance else [("mean", df)]
    for name, sub in groups:
        title = name if per_instance else f"mean over {df['instance'].nunique()} instances"
        lines += [f"**{title}**", "",
                  "| Method | Obj. | Proven gap | Execution time (s) | Total arm distance (mm) "
                  "| Time (min) | vs clinical |", "|---|---:|---:|---:|---:|---:|---:|"]
        clin = sub[sub["method"] == "clinical"]["treatment_time_min"].mean()
        for m in dict.fromkeys(sub["method"]):
            r = sub[sub["method"] == m][["objective", "gap", "exec_time_s", "arm_distance_mm",
                                         "treatment_time_min"]].mean()
            red = 100.0 * (r["treatment_time_min"] / clin - 1.0)
            gap = "" if pd.isna(r["gap"]) else f"{100 * r['gap']:.1f} %"
            lines.append(f"| {m} | {fmt_number(r['objective'], '.3f')} | {gap} | "
                         f"{fmt_number(r['exec_time_s'], '.3f')} "
                         f"| {fmt_number(r['arm_distance_mm'], ',.0f')} | "
                         f"{fmt_number(r['treatment_time_min'], '.1f')} | "
                         f"{'' if m == 'clinical' else fmt_number(red, '+.0f') + ' %'} |")
        lines.append("")
    return "\n".join(lines)


def augment_markdown(df: pd.DataFrame) -> str:
    """Plain greedy dqn against the best of k augmented views, k chosen on validation."""
    k = int(df.loc[df["chosen"].astype(bool), "k"].iloc[0])
    val = df[df["set"] == "validation"].sort_values("k")
    choice = ", ".join(f"k = {int(r.k)}: {r.gap_pct:.2f} %" for r in val.itertuples())
    lines = [f"k chosen on validation (mean gap to the best known; the smallest k within 5 %): "
             f"{choice}.", "",
             f"| set | n | `dqn` | `dqn` x{k} | `heuristic` | x{k} wins vs heuristic | "
             f"x{k} median time (s) |", "|---|--:|--:|--:|--:|--:|--:|"]
    for name, g in df.groupby("set", sort=False):
        one = g[g["k"] == 1].iloc[0]
        aug = g[g["k"] == k].iloc[0]
        lines.append(f"| {name} | {int(aug.n)} | {one['mean']:.3f} (+{one.gap_pct:.1f} %) | "
                     f"{aug['mean']:.3f} (+{aug.gap_pct:.1f} %) | {aug.heuristic_mean:.3f} | "
                     f"{int(aug.wins_vs_heuristic)}/{int(aug.n)} | {aug.median_time_s:.3f} |")
    return "\n".join(lines)


def sizes_markdown(df: pd.DataFrame) -> str:
    """Solve time per solver and size, and the largest peak memory of each size (its solver)."""
    solvers = list(dict.fromkeys(df["solver"]))
    lines = ["| nodes | " + " | ".join(solvers) + " | peak memory |", "|---|" + "---|" * (len(solvers) + 1)]
    for n, g in df.groupby("n_nodes", sort=True):
        row = g.set_index("solver")
        cells = []
        for s in solvers:
            r = row.loc[s]
            ok = r["status"] in ("feasible", "optimal")
            cells.append(f"{r['solve_s']:.3g} s" if ok else str(r["status"]))
        top = g.loc[g["peak_gb"].idxmax()]
        lines.append(f"| {n:,} | " + " | ".join(cells) + f" | {top['peak_gb']:.2f} GB ({top['solver']}) |")
    return "\n".join(lines)


def headline_markdown(df: pd.DataFrame) -> str:
    """One row per method: its objective on each patient, then its mean proven gap, treatment
    time against the clinical path and execution time over them."""
    names = list(dict.fromkeys(df["instance"]))
    head = ["Method", *names, "proven gap (mean)", "treatment time vs clinical (mean)",
            "execution time (s, mean)"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    clin = df[df["method"] == "clinical"].set_index("instance")["treatment_time_min"]
    for m in dict.fromkeys(df["method"]):
        if m == "clinical":
            continue
        sub = df[df["method"] == m].set_index("instance")
        red = (100.0 * (sub["treatment_time_min"] / clin.reindex(sub.index) - 1.0)).mean()
        lines.append(f"| {m} | " + " | ".join(fmt_number(sub["objective"].get(n), ".3f") for n in names)
                     + f" | {fmt_number(100 * sub['gap'].mean(), '.1f')} % | {fmt_number(red, '+.0f')} % | "
                     f"{fmt_number(sub['exec_time_s'].mean(), '.3f')} |")
    return "\n".join(lines)


NCO_GREEDY_TARGET, NCO_DEFAULT_IN_RANGE, NCO_DEFAULT_HELD_OUT, NCO_BELOW_HEURISTIC = 0.02, 0.01, 0.02, 0.95


def nco_markdown(g: pd.DataFrame) -> str:
    """``nco``'s rows of the generalization benchmark against its targets: greedy within 2 % of
    the best known and below the heuristic on 95 % of each set's instances; the default decoding
    within 1 % in range and 2 % held out."""
    def mark(ok: bool) -> str:
        return "yes" if ok else "**no**"

    lines = ["| set | n | for nco | greedy: gap | below heuristic | default: gap | below heuristic "
             "| greedy <= 2 % | default within target |",
             "|:--|--:|:--|--:|--:|--:|--:|:--|:--|"]
    met = {"greedy": 0, "default": 0, "below": 0}
    sets = list(dict.fromkeys(g["set"]))
    for name in sets:
        part = g[g["set"] == name].set_index("method")
        gr, de = part.loc["nco (greedy)"], part.loc["nco"]
        rng = str(part["nco_range"].iloc[0])
        target = NCO_DEFAULT_IN_RANGE if rng == "in-range" else NCO_DEFAULT_HELD_OUT
        ok_g, ok_d = gr["mean_gap"] <= NCO_GREEDY_TARGET, de["mean_gap"] <= target
        met["greedy"] += ok_g
        met["default"] += ok_d
        met["below"] += gr["beats_heuristic"] >= NCO_BELOW_HEURISTIC
        lines.append(f"| {name} | {int(gr['n_instances'])} | {rng} | {100 * gr['mean_gap']:.2f} % | "
                     f"{100 * gr['beats_heuristic']:.0f} % | {100 * de['mean_gap']:.2f} % | "
                     f"{100 * de['beats_heuristic']:.0f} % | {mark(ok_g)} | "
                     f"{mark(ok_d)} ({100 * target:.0f} %) |")
    lines += ["", f"Greedy within 2 % on {met['greedy']} of {len(sets)} sets, below the heuristic on "
                  f">= 95 % of the instances on {met['below']}; the default within its target on "
                  f"{met['default']}."]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, help="a ckboo compare output folder")
    p.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md")
    p.add_argument("--doc", type=Path, default=REPO_ROOT / "docs" / "results.md")
    p.add_argument("--scaling", type=Path, help="scripts/bench_scaling.py's CSV")
    p.add_argument("--exact", type=Path, help="the exact benchmark's ckboo compare folder")
    p.add_argument("--generalization", type=Path, help="scripts/bench_generalization.py's CSV")
    p.add_argument("--augment", type=Path, help="its augmentation CSV (dqn_augment.csv)")
    p.add_argument("--nco-doc", type=Path, default=REPO_ROOT / "docs" / "nco.md",
                   help="where --generalization also writes nco's rows against its targets")
    p.add_argument("--sizes", type=Path, help="scripts/bench_sizes.py's CSV (into docs/extending.md)")
    p.add_argument("--extending", type=Path, default=REPO_ROOT / "docs" / "extending.md")
    a = p.parse_args()
    df = pd.read_csv(a.results / "table1.csv")
    info = json.loads((a.results / "run.json").read_text())
    lim = budgets_text(info.get("budgets", {}))
    where = (f"Produced by `{info['command']}` in {info['wall_s']['total']:.0f} s on "
             f"{info['cpu']['model']} ({info['cpu']['logical_cores']} cores); {lim}.")
    readme = replace_block(a.readme.read_text(encoding="utf-8"), "headline",
                           f"{where}\n\n{headline_markdown(df)}", a.readme)
    text = replace_block(a.doc.read_text(encoding="utf-8"), "results",
                         f"{where}\n\n{table_markdown(df)}", a.doc)
    if a.scaling is not None:
        text = replace_block(text, "scaling", scaling_markdown(pd.read_csv(a.scaling)), a.doc)
    if a.exact is not None:
        text = replace_block(text, "exact", exact_markdown(a.exact), a.doc)
    if a.generalization is not None:
        text = replace_block(text, "generalization",
                             "\n".join(generalization_md(a.generalization, df)), a.doc)
        g = pd.read_csv(a.generalization)
        if (g["method"] == "nco (greedy)").any():
            nco_doc = replace_block(a.nco_doc.read_text(encoding="utf-8"), "nco", nco_markdown(g),
                                    a.nco_doc)
            write_text_atomic(a.nco_doc, nco_doc)
    if a.augment is not None:
        text = replace_block(text, "augment", augment_markdown(pd.read_csv(a.augment)), a.doc)
    write_text_atomic(a.readme, readme)
    write_text_atomic(a.doc, text)
    if a.sizes is not None:
        ext = replace_block(a.extending.read_text(encoding="utf-8"), "sizes",
                            sizes_markdown(pd.read_csv(a.sizes)), a.extending)
        write_text_atomic(a.extending, ext)
    print(f"updated {a.readme} and {a.doc}" + (f" and {a.extending}" if a.sizes is not None else ""))


if __name__ == "__main__":
    main()
