"""Cost growth of every solver with the instance size: M candidate nodes x N beams.

    python scripts/bench_scaling.py [--workers 2] [--instances 5] [--cpsat-instances 2]

Cells M in {50, 100, 200, 400, 1000} x N in {10, 25, 50} (N < M), random sphere instances
(fixed seeds). Solvers at their default work budgets (ils: stall 300; dqn greedy; dqn-search:
the greedy rollout + stall 100, 8 rollouts in the committed scaling.csv; heuristic) and
cpsat with a 60 s wall limit (its time to CP-SAT's first own incumbent and its proven gap at
60 s). Each job runs in a fresh worker process, so its peak
resident memory is its own (it includes ~0.4 GB of imports: torch, OR-Tools). A cell a solver
cannot run is a row with its error, not a crash. Writes results/bench/scaling.csv and
results/bench/scaling.png (log-log, with the fitted exponent of time ~ M^k per solver at
N = 25); the job store under runs/bench_scaling/ makes an interrupted run resume.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.report.figures import method_color, plt, save_figure
from ckboo.runner.bench import fresh_process_executor, median_time_by_size, time_exponent
from ckboo.runner.run import LoadedInstance, SolverSpec, make_jobs, run_jobs

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

MS = (50, 100, 200, 400, 1000)
NS = (10, 25, 50)
OUT = RESULTS_DIR / "bench" / "scaling.csv"
SEED0 = 4_000_000


def cell_instances(m: int, n: int, k: int) -> list[LoadedInstance]:
    out = []
    for i in range(k):
        inst = random_instance(SEED0 + 1000 * m + 10 * n + i, GeneratorConfig(n_beam_nodes=m, n_beams=n))
        inst = inst.with_changes(name=f"M{m}-N{n}-{i}")
        out.append(LoadedInstance(Path(f"<generated M{m} N{n} #{i}>"), inst))
    return out


def plot(df: pd.DataFrame, path) -> dict[str, float]:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    exps = {}
    for solver, sub in df[df["n_beams"] == 25].groupby("solver"):
        t = median_time_by_size(sub)[0]
        mem = sub.groupby("n_nodes")["peak_rss_mb"].median()
        exps[solver] = time_exponent(sub)
        axes[0].loglog(t.index, t.to_numpy(), "o-", color=method_color(solver),
                       label=f"{solver} (k = {exps[solver]:.2f})")
        axes[1].loglog(mem.index, mem.to_numpy(), "o-", color=method_color(solver), label=solver)
    axes[0].set(xlabel="candidate nodes M", ylabel="median solve time (s)",
                title="time ~ M^k at N = 25 (cpsat: 60 s wall limit)")
    axes[1].set(xlabel="candidate nodes M", ylabel="peak RSS of the job's process (MB)",
                title="peak memory at N = 25")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    return exps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--instances", type=int, default=5)
    p.add_argument("--cpsat-instances", type=int, default=2)
    p.add_argument("--cpsat-limit", type=float, default=60.0)
    a = p.parse_args()
    fast = [SolverSpec("heuristic"), SolverSpec("ils"), SolverSpec("dqn"), SolverSpec("dqn-search")]
    exact = [SolverSpec("cpsat", stops=(Stop(time_limit_s=a.cpsat_limit),))]
    jobs = []
    for m in MS:
        for n in NS:
            if n >= m:
                continue
            items = cell_instances(m, n, a.instances)
            jobs += make_jobs(items, fast, [0], wall_cap_s=1800.0)
            jobs += make_jobs(items[: a.cpsat_instances], exact, [0])
    res = run_jobs(jobs, REPO_ROOT / "runs" / "bench_scaling", desc="scaling",
                   executor=fresh_process_executor(a.workers, threads=None, safety_cap_s=1800.0))
    rows = []
    for job, out in res.pairs():
        s = out.solution
        extras = dict(s.extras) if s else {}
        rows.append({"n_nodes": job.instance.n_nodes - 1, "n_beams": job.instance.n_beams,
                     "instance": job.instance.name, "solver": job.solver, "stop": job.stop.label(),
                     "status": s.status if s else "failed", "error": out.error,
                     "objective": s.objective if s else math.nan, "wall_s": out.exec_time_s,
                     "peak_rss_mb": out.peak_rss_mb,
                     "first_solution_s": extras.get("first_solution_s", math.nan),
                     "gap": extras.get("gap", math.nan), "stopped_by": extras.get("stopped_by", "")})
    df = pd.DataFrame(rows)
    write_text_atomic(OUT, df.to_csv(index=False, float_format="%.6g"))
    exps = plot(df, OUT.with_suffix(".png"))
    summary = (df.groupby(["solver", "n_nodes", "n_beams"])
               .agg(median_s=("wall_s", "median"), peak_mb=("peak_rss_mb", "median"),
                    gap=("gap", "median"), first_s=("first_solution_s", "median"),
                    failed=("status", lambda s: int((s == "failed").sum())))
               .reset_index())
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print("fitted exponents of time ~ M^k at N = 25:", json.dumps({k: round(v, 2) for k, v in exps.items()}))
    print(f"wrote {OUT} and {OUT.with_suffix('.png')}")


if __name__ == "__main__":
    main()
