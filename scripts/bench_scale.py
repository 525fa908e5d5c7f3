"""Where learning must pay: equal wall time at 1,000 and 2,000 nodes (a wall-clock timing study,
labelled so; the suite's results are decided by work budgets elsewhere).

    python scripts/best_known.py --set scale/scale-validation     # references first (and -test,
    python scripts/best_known.py --set generalization/M-2000      #  and the 2,000-node family)
    python scripts/bench_scale.py --sets scale-validation         # what settings are chosen on
    python scripts/bench_scale.py --sets scale-test,M-2000        # measured once, when final

``nco-search``, ``heuristic-ls``, ``dqn-search`` and ``ils`` get the same wall limits (1, 3 and
10 s), one thread each, one job at a time (nothing beside it). ``--candidates 100,200`` adds
``nco-search`` with the learned candidate list of each size (its polish's exchange brings in only
the C nodes its policy rated most likely, NeuroLKH-style), measured against the plain scan; the
size is chosen on scale-validation and then given alone for the test sets. A row with no answer within its
budget counts as a loss: its gap is shown as missing and counted in ``answered``. Writes
``results/bench/scale_study.csv`` (rows of the sets run replace their old rows), every row with
its sequence in ``scale_study_rows.csv`` (each objective recomputes from it and the instance file) and
``scale_study.png`` (mean gap to the best known against the budget, per set).
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ckboo.core.paths import INSTANCES_DIR  # noqa: E402
from ckboo.core.stop import Stop  # noqa: E402
from ckboo.runner.bench import merge_groups  # noqa: E402
from ckboo.runner.run import SolverSpec, instance_files, load_all, make_jobs, run_jobs  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
BENCH = REPO_ROOT / "results" / "bench"
SETS = {"scale-validation": INSTANCES_DIR / "scale" / "scale-validation",
        "scale-test": INSTANCES_DIR / "scale" / "scale-test",
        "M-2000": INSTANCES_DIR / "generalization" / "M-2000"}
BUDGETS_S = (1.0, 3.0, 10.0)
METHODS = ("nco-search", "heuristic-ls", "dqn-search", "ils")


def candidates_label(c: int) -> str:
    return f"nco-search ({c} candidates)"


def run_set(name: str, candidates: tuple[int, ...] = ()) -> pd.DataFrame:
    folder = SETS[name]
    bk_file = folder / "best_known.csv"
    if not bk_file.is_file():
        raise SystemExit(f"{bk_file}: no best known yet; run scripts/best_known.py --set "
                         f"{folder.relative_to(INSTANCES_DIR)} first")
    best = pd.read_csv(bk_file).set_index("instance")["objective"]
    items = load_all(instance_files(str(folder)))
    stops = tuple(Stop(time_limit_s=b) for b in BUDGETS_S)
    specs = [SolverSpec(m, {}, stops=stops, label=m) for m in METHODS]
    specs += [SolverSpec("nco-search", {"candidates": c}, stops=stops, label=candidates_label(c))
              for c in candidates]
    jobs = make_jobs(items, specs, [0])
    res = run_jobs(jobs, BENCH / "scale", workers=1, threads=1, desc=f"scale study ({name})")
    rows = []
    for job, out in res.pairs():
        sol = out.solution
        obj = sol.objective if sol is not None and sol.sequence is not None else np.nan
        rows.append({"set": name, "instance": job.instance.name, "method": job.method,
                     "budget_s": job.stop.time_limit_s, "objective": obj,
                     "gap_pct": 100 * (obj / best[job.instance.name] - 1),
                     "exec_time_s": out.exec_time_s, "cpu": platform.processor() or platform.machine(),
                     "sequence": "" if sol is None or sol.sequence is None
                     else " ".join(map(str, sol.sequence))})
    return pd.DataFrame(rows)


def summarize(t: pd.DataFrame) -> pd.DataFrame:
    g = t.groupby(["set", "method", "budget_s"])
    return pd.DataFrame({"mean_objective": g["objective"].mean(), "mean_gap_pct": g["gap_pct"].mean(),
                         "answered": g["objective"].count(), "instances": g["instance"].count()}
                        ).reset_index()


def plot(summary: pd.DataFrame, path: Path) -> None:
    sets = list(dict.fromkeys(summary["set"]))
    fig, axes = plt.subplots(1, len(sets), figsize=(4.5 * len(sets), 3.6), squeeze=False)
    for ax, s in zip(axes[0], sets, strict=True):
        for m in dict.fromkeys(summary["method"]):
            r = summary[(summary.set == s) & (summary.method == m)].sort_values("budget_s")
            if len(r):
                line, = ax.plot(r["budget_s"], r["mean_gap_pct"], marker="o", label=m)
                part = r[r["answered"] < r["instances"]]  # a mean over fewer instances: marked
                ax.scatter(part["budget_s"], part["mean_gap_pct"], s=90, facecolors="white",
                           edgecolors=line.get_color(), zorder=3)
                for _, q in part.iterrows():
                    ax.annotate(f"{int(q['answered'])}/{int(q['instances'])} answered",
                                (q["budget_s"], q["mean_gap_pct"]), textcoords="offset points",
                                xytext=(6, 4), fontsize=7, color=line.get_color())
        ax.set_xscale("log")
        ax.set_title(f"{s} (wall-clock study)")
        ax.set_xlabel("budget per instance (s, one thread)")
        ax.set_ylabel("mean gap to best known (%)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sets", default="scale-validation", help=f"comma-separated, of {list(SETS)}")
    p.add_argument("--candidates", default="",
                   help="comma-separated candidate-list sizes for extra nco-search rows (e.g. 100,200)")
    a = p.parse_args()
    try:
        cands = tuple(int(c) for c in a.candidates.split(",") if c.strip())
    except ValueError:
        p.error(f"--candidates: comma-separated integers, got {a.candidates!r}")
    if any(c < 1 for c in cands):
        p.error(f"--candidates: sizes must be >= 1, got {a.candidates!r}")
    names = [s.strip() for s in a.sets.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETS]
    if unknown:
        raise SystemExit(f"--sets: unknown {unknown}; known: {list(SETS)}")
    rows = pd.concat([run_set(s, cands) for s in names], ignore_index=True)
    summary = summarize(rows)
    merged = merge_groups(BENCH / "scale_study.csv", summary, "set", "%.6g")
    merge_groups(BENCH / "scale_study_rows.csv", rows, "set", "%.17g")
    plot(merged, BENCH / "scale_study.png")
    print(summary.to_string(index=False))


if __name__ == "__main__":
    main()
