"""Benchmark of the runner: store overhead, resume, parallel speed-up, Dask, the same table under load.

    python scripts/bench_runner.py [--size 100] [--skip-dask]

1. Speed-up: the validation set x {heuristic, ils, dqn} with --workers 1 and --workers 2, in
   one run (target: >= 1.7x), and the job store's overhead (the same serial run without a
   store; target: <= 5 %).
2. Load: the default budgets of every solver on a few validation instances, idle and with one
   busy-loop process beside the run: identical objectives and sequences (target).
3. kill -9 at a random moment of a compare.py run, then the same command: the jobs it had
   finished are not recomputed (counted) and the final table equals an uninterrupted run's.
4. Dask: a real local scheduler + 2 workers give the same table as --workers 2.

Writes results/bench/runner.csv (one row per measurement).
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.core.paths import INSTANCES_DIR
from ckboo.report.tables import table1
from ckboo.runner.bench import busy_loop
from ckboo.runner.dask_local import local_dask_cluster
from ckboo.runner.executors import DaskExecutor, ProcessExecutor, SerialExecutor
from ckboo.runner.run import SolverSpec, default_solver_names, load_all, make_jobs, run
from ckboo.runner.store import JobStore

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench" / "runner.csv"
KEY_COLS = ["instance", "method", "objective", "sequence", "status"]
ROWS: list[dict] = []


def note(what: str, value, unit: str = "", target: str = "", met: bool | None = None) -> None:
    ROWS.append({"measurement": what, "value": value, "unit": unit, "target": target,
                 "met": "" if met is None else ("yes" if met else "no")})
    print(f"{what}: {value}{(' ' + unit) if unit else ''}"
          + (f"  (target {target}: {'met' if met else 'NOT met'})" if target else ""), flush=True)


def key_table(res, items) -> pd.DataFrame:
    df = table1(res, items)
    return df[KEY_COLS].sort_values(["instance", "method"]).reset_index(drop=True)


def timed(jobs, executor, store=None):
    t0 = time.perf_counter()
    res = run(jobs, executor, store=store, progress=False)
    return res, time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=100)
    p.add_argument("--load-instances", type=int, default=4)
    p.add_argument("--skip-dask", action="store_true")
    a = p.parse_args()
    files = sorted((INSTANCES_DIR / "validation").glob("*.json"))[: a.size]
    items = load_all(files)
    specs = [SolverSpec("heuristic"), SolverSpec("ils"), SolverSpec("dqn")]
    jobs = make_jobs(items, specs, [0])
    tmp = Path(tempfile.mkdtemp(prefix="bench_runner_"))

    # 1. speed-up and store overhead
    ProcessExecutor(2).run(jobs[:2], lambda j, o: None)  # warm the page cache / imports once
    serial, t1 = timed(jobs, SerialExecutor())
    note(f"{len(jobs)} jobs, --workers 1, no store", round(t1, 2), "s")
    stored, t1s = timed(jobs, SerialExecutor(), JobStore(tmp / "store1"))
    overhead = 100 * (t1s / t1 - 1)
    note("job store overhead (serial)", round(overhead, 2), "%", "<= 5 %", overhead <= 5)
    par, t2 = timed(jobs, ProcessExecutor(2), JobStore(tmp / "store2"))
    note(f"{len(jobs)} jobs, --workers 2, with store", round(t2, 2), "s")
    note("speed-up --workers 2 vs --workers 1 (both with store)", round(t1s / t2, 2), "x", ">= 1.7x",
         t1s / t2 >= 1.7)
    same = key_table(serial, items).equals(key_table(par, items))
    note("--workers 2 table equals --workers 1", same, target="identical", met=same)

    # 2. default budgets, idle vs one busy-loop process beside
    few = items[: a.load_instances]
    all_specs = [SolverSpec(n) for n in default_solver_names()]
    ljobs = make_jobs(few, all_specs, [0])
    idle, ti = timed(ljobs, SerialExecutor())
    with busy_loop(settle_s=0.0):
        busy, tb = timed(ljobs, SerialExecutor())
    same = key_table(idle, few).equals(key_table(busy, few))
    note(f"default budgets, {len(ljobs)} jobs ({', '.join(default_solver_names())}): idle", round(ti, 1), "s")
    note("same jobs with a busy-loop process beside", round(tb, 1), "s")
    note("idle and busy: identical objectives and sequences", same, target="identical", met=same)

    # 3. kill -9 at a random moment, then the same command
    kill_files = ",".join(str(f) for f in files[:20])
    out = tmp / "killed"
    cmd = [sys.executable, "compare.py", "--instances", kill_files, "--solvers", "ils,heuristic",
           "--no-fmo", "--no-progress", "--out", str(out)]
    at = random.Random(2026).uniform(3.0, 12.0)
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(at)
    proc.kill()
    proc.wait()
    kept = len(list((out / "jobs").glob("*.json")))
    done = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
    computed_again = next((int(w) for w, nxt in zip(done.stdout.split(), done.stdout.split()[1:],
                                                     strict=False) if nxt == "jobs" and w.isdigit()), -1)
    ref = tmp / "ref"
    subprocess.run([*cmd[:-1], str(ref)], cwd=REPO_ROOT, capture_output=True, check=True)

    def csv_key(d: Path) -> pd.DataFrame:
        df = pd.read_csv(d / "table1.csv", keep_default_na=False, na_values=[""])
        return df[KEY_COLS].sort_values(["instance", "method"]).reset_index(drop=True)

    same = done.returncode == 0 and csv_key(out).equals(csv_key(ref))
    note(f"kill -9 after {at:.1f} s: jobs kept", kept, f"of 40 (resume solved {computed_again})",
         "none recomputed", computed_again == 40 - kept)
    note("resumed table equals an uninterrupted run", same, target="identical", met=same)

    # 4. Dask
    if not a.skip_dask:
        with local_dask_cluster(2) as address:
            ex = DaskExecutor(address)
            dres, td = timed(jobs, ex)
            ex.close()
        same = key_table(dres, items).equals(key_table(par, items))
        note(f"{len(jobs)} jobs on a local Dask cluster (2 workers)", round(td, 2), "s")
        note("Dask table equals --workers 2", same, target="identical", met=same)
    write_text_atomic(OUT, pd.DataFrame(ROWS).to_csv(index=False))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
