"""FMO speed and agreement: L-BFGS-B (the default) against cvxpy + Clarabel (the certifying path)
on the same problem, one planning round, for each patient's 25-beam plans in results/table1.csv.

Target: Clarabel solves the same problem within 2x L-BFGS-B's time, exploiting the
engine's structure (dose = P x + S t, t = B x: the per-beam scatter stays a factor, so the KKT
system stays sparse), and L-BFGS-B's objective lies within 0.1 % of Clarabel's optimum.
Clarabel solves over a working set of rows, grown until no omitted row is active, which makes
its answer the full problem's optimum to ``certified_gap`` (``ckboo.planning.fmo._solve_working_set``);
``lbfgs_certified_gap_pct`` bounds L-BFGS-B's distance to the optimum with it. Two ratios:
per plan (``time_ratio``: the whole ``FluenceOptimizer.solve``, system and metrics included,
as a planner waits for it) and per solve (``solve_time_ratio``: the optimizer alone).

    python scripts/bench_fmo.py                 # results/bench/fmo.csv, Clarabel on 1 thread
    python scripts/bench_fmo.py --methods ils,heuristic --patients patient1

A run on some patients replaces their rows and keeps the others' (``ckboo.runner.bench``); each
row names the machine that timed it.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.core.threads import set_job_threads
from ckboo.planning.fmo import FluenceOptimizer, default_protocol
from ckboo.planning.patients import PATIENTS, load_patient
from ckboo.report.provenance import cpu_model
from ckboo.runner.bench import merge_groups

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench" / "fmo.csv"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", default=",".join(PATIENTS))
    ap.add_argument("--methods", default="ils,heuristic,dqn")
    ap.add_argument("--results", default=str(RESULTS_DIR / "table1.csv"))
    ap.add_argument("--threads", type=int, default=1,
                    help="Clarabel's threads (faer); L-BFGS-B's sparse products run on one")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    set_job_threads(a.threads)
    t1 = pd.read_csv(a.results, keep_default_na=False)
    rows = []
    jobs = [(p, m) for p in a.patients.split(",") for m in a.methods.split(",")]
    patients = {}
    for name, method in tqdm(jobs, desc="FMO backends", unit="plan"):
        sel = t1[(t1["instance"] == name) & (t1["method"] == method)]
        if not len(sel) or not sel["sequence"].iloc[0]:
            continue
        beams = [int(v) for v in str(sel["sequence"].iloc[0]).split()]
        patient = patients.setdefault(name, load_patient(name, progress=False))
        rx = float(patient.case.spec.prescription_gy)
        out = {}
        for backend in ("lbfgs", "clarabel"):
            proto = replace(default_protocol(rx), backend=backend, max_rounds=1)
            opt = FluenceOptimizer(patient, proto)
            t0 = time.perf_counter()
            plan = opt.solve(beams)
            out[backend] = (time.perf_counter() - t0, plan.objective, plan.status, opt.last_stats)
        (tl, ol, sl, stl), (tc, oc, sc, stc) = out["lbfgs"], out["clarabel"]
        rows.append({"patient": name, "method": method, "beams": len(beams),
                     "lbfgs_s": tl, "clarabel_s": tc, "time_ratio": tc / tl,
                     "lbfgs_solve_s": stl["solve_s"], "clarabel_solve_s": stc["solve_s"],
                     "solve_time_ratio": stc["solve_s"] / stl["solve_s"],
                     "clarabel_rounds": stc["rounds"],
                     "clarabel_working_terms": stc["working_terms"][-1],
                     "total_terms": stc["total_terms"],
                     "lbfgs_objective": ol, "clarabel_objective": oc,
                     "objective_gap_pct": 100.0 * (ol - oc) / abs(oc),
                     # min F >= Clarabel's lower bound: how far each answer can be from it
                     "clarabel_certified_gap_pct": 100.0 * stc["certified_gap"],
                     "lbfgs_certified_gap_pct": 100.0 * (ol / stc["lower_bound"] - 1.0),
                     "lbfgs_status": sl, "clarabel_status": sc, "threads": a.threads,
                     "cpu": cpu_model()})
    out_path = Path(a.out)
    df = merge_groups(out_path, pd.DataFrame(rows), "patient", "%.6g")
    print(df.to_string(index=False))
    print(f"median Clarabel / L-BFGS-B time {df['time_ratio'].median():.2f}x per plan, "
          f"{df['solve_time_ratio'].median():.2f}x per solve; "
          f"largest objective gap {df['objective_gap_pct'].abs().max():.3f} %, L-BFGS-B certified "
          f"within {df['lbfgs_certified_gap_pct'].max():.3f} % of the optimum; wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
