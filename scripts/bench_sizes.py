"""Time and peak memory of each solver across the supported instance sizes.

Each (size, solver) is a job of the one runner in a fresh worker process (so peak memory is
that solver's alone), on one thread: solved once with the solver's default work budget; the
row holds the solve's wall time, the worker's peak resident memory and the status. The job
store (``runs/bench_sizes``, not in git) makes a killed run resume; ``--fresh`` measures again.
Targets (docs/reproducibility.md, "Inputs"): every solver answers at the largest supported size
(2,000 nodes) and no process needs more than 3 GB.

    python scripts/bench_sizes.py                  # results/bench/sizes.csv
    python scripts/bench_sizes.py --sizes 100,300 --solvers heuristic,cpsat
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.runner.bench import fresh_process_executor, merge_groups
from ckboo.runner.run import LoadedInstance, SolverSpec, make_jobs, run_jobs
from ckboo.runner.store import JobStore

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

MEMORY_TARGET_GB = 3.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,300,1000,2000", help="node counts, home included")
    ap.add_argument("--solvers", default="heuristic,random,ils,cpsat,dqn,dqn-search")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "bench" / "sizes.csv")
    ap.add_argument("--timeout", type=float, default=900.0, help="wall cap per run, seconds")
    ap.add_argument("--fresh", action="store_true", help="measure again (clear the job store)")
    a = ap.parse_args(argv)
    sizes = [int(v) for v in a.sizes.split(",")]
    names = [v.strip() for v in a.solvers.split(",")]
    items = [LoadedInstance(Path(f"n{n}.json"),
                            random_instance(1, GeneratorConfig(n_beam_nodes=n - 1, n_beams=min(25, n - 1))))
             for n in sizes]
    jobs = make_jobs(items, [SolverSpec(name) for name in names], [0], wall_cap_s=a.timeout)
    store = REPO_ROOT / "runs" / "bench_sizes"
    if a.fresh:
        JobStore(store).clear()
    res = run_jobs(jobs, store, desc="sizes",
                   executor=fresh_process_executor(1, threads=1, safety_cap_s=a.timeout))
    rows = []
    for job, out in res.pairs():
        sol = out.solution
        rows.append({"n_nodes": job.instance.n_nodes, "solver": job.solver,
                     "status": sol.status if sol else "failed", "objective": sol.objective if sol else None,
                     "solve_s": out.exec_time_s, "peak_gb": out.peak_rss_mb / 1024.0,
                     "warnings": list(sol.extras.get("warnings", [])) if sol else [], "error": out.error})
        r = rows[-1]
        print(f"{r['n_nodes']:5d} {r['solver']:12s} {r['status']:10s} {r['solve_s']:7.2f} s "
              f"{r['peak_gb']:5.2f} GB")
    df = pd.DataFrame(rows)
    merge_groups(a.out, df, "n_nodes", "%.17g", keep_others=False)  # every size: the whole file
    ok = df["status"].isin(["feasible", "optimal"]).all()
    peak = float(df["peak_gb"].max())
    print(f"every solver answered at every size: {ok}; peak memory {peak:.2f} GB "
          f"(target <= {MEMORY_TARGET_GB:g} GB); wrote {a.out}")
    return 0 if ok and peak <= MEMORY_TARGET_GB else 1


if __name__ == "__main__":
    sys.exit(main())
