"""Time and peak memory of each solver across the supported instance sizes.

Each (size, solver) runs in a fresh process (so peak RSS is that solver's alone): load the
instance file, solve once with the solver's default work budget, report the solve's wall time,
the process's peak resident memory and the status. Targets (README, "Inputs"): every solver
answers at the largest supported size (2,000 nodes) and no process needs more than 3 GB.

    python scripts/bench_sizes.py                  # results/bench/sizes.csv
    python scripts/bench_sizes.py --sizes 100,300 --solvers heuristic,cpsat
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.atomic import write_text_atomic
from ckboo.generator import GeneratorConfig, random_instance
from ckboo.instance import save_instance

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

MEMORY_TARGET_GB = 3.0
CHILD = r"""
import json, resource, sys, time
import solvers
from ckboo.instance import load_instance
from ckboo.registry import make_solver
from ckboo.threads import set_job_threads

set_job_threads(1)
inst = load_instance(sys.argv[1])
s = make_solver(sys.argv[2])
t0 = time.perf_counter()
sol = s.solve(inst, s.default_stop, seed=0)
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KB -> GB
print(json.dumps({"status": sol.status, "objective": sol.objective, "solve_s": wall,
                  "peak_gb": peak, "warnings": list(sol.extras.get("warnings", []))}))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,300,1000,2000", help="node counts, home included")
    ap.add_argument("--solvers", default="heuristic,random,ils,cpsat,dqn,dqn-search")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "bench" / "sizes.csv")
    ap.add_argument("--timeout", type=float, default=900.0, help="per run, seconds")
    a = ap.parse_args(argv)
    sizes = [int(v) for v in a.sizes.split(",")]
    names = [v.strip() for v in a.solvers.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for n in sizes:
            inst = random_instance(1, GeneratorConfig(n_beam_nodes=n - 1, n_beams=min(25, n - 1)))
            files[n] = save_instance(inst, Path(tmp) / f"n{n}.json")
        for n, name in tqdm([(n, s) for n in sizes for s in names], desc="sizes", unit="run"):
            try:
                r = subprocess.run([sys.executable, "-c", CHILD, str(files[n]), name], cwd=REPO_ROOT,
                                   capture_output=True, text=True, timeout=a.timeout)
                out = (json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0
                       else {"status": "failed", "error": r.stderr.strip().splitlines()[-1:]})
            except subprocess.TimeoutExpired:
                out = {"status": "timeout"}
            rows.append({"n_nodes": n, "solver": name, **out})
            secs, gb = out.get("solve_s", float("nan")), out.get("peak_gb", float("nan"))
            tqdm.write(f"{n:5d} {name:12s} {out.get('status'):10s} {secs:7.2f} s {gb:5.2f} GB")
    df = pd.DataFrame(rows)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(a.out, df.to_csv(index=False))
    ok = df["status"].isin(["feasible", "optimal"]).all()
    peak = float(df["peak_gb"].max()) if "peak_gb" in df else float("nan")
    print(f"every solver answered at every size: {ok}; peak memory {peak:.2f} GB "
          f"(target <= {MEMORY_TARGET_GB:g} GB); wrote {a.out}")
    return 0 if ok and peak <= MEMORY_TARGET_GB else 1


if __name__ == "__main__":
    sys.exit(main())
