"""Benchmark of the exact model and the ILS: time to a proven optimum, proven gaps by time limit.

    python scripts/bench_exact.py small            # 30-node, N = 8: time to proven optimum
    python scripts/bench_exact.py large --instances 2 --limits 10,60,600
    python scripts/bench_exact.py ils-vs-cpsat --instances 10 --cpsat-limit 60

Rows are appended to results/bench/exact.csv, one batch (solver, limit) at a time, through the
one runner. The long exact benchmark (CP-SAT 600 s on 10 validation instances, resumable, in
parallel) is a sweep instead: ``python compare.py --config sweeps/exact600.toml --workers 2
--out results/bench/exact600``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from ckboo.core.stop import Stop
from ckboo.data.generator import GeneratorConfig, instance_set, random_instance
from ckboo.runner.run import SolverSpec, solve_all

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench" / "exact.csv"
FIELDS = ["experiment", "instance", "solver", "formulation", "hint", "time_limit_s", "wall_s",
          "status", "objective", "bound", "gap"]


def record(row: dict) -> None:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    new = not OUT.exists()
    with open(OUT, "a", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        if new:
            w.writeheader()
        w.writerow(row)
    print(" ".join(f"{k}={row[k]}" for k in FIELDS), flush=True)


def run(exp: str, insts, solver: str, limit: float, **params) -> None:
    """Every instance with one solver and wall limit, through the one runner."""
    spec = SolverSpec(solver, params=params, stops=(Stop(time_limit_s=limit),))
    res = solve_all(list(insts), [spec], progress=True, desc=f"{exp} {solver} {limit:g} s")
    for job, out in res.pairs():
        s = out.solution
        nan = float("nan")
        record({"experiment": exp, "instance": job.instance.name, "solver": solver,
                "formulation": params.get("formulation", ""), "hint": params.get("hint", ""),
                "time_limit_s": limit, "wall_s": round(out.exec_time_s, 3),
                "status": s.status if s else f"failed: {out.error}",
                "objective": round(s.objective, 6) if s else nan,
                "bound": round(s.extras.get("bound", nan), 6) if s else nan,
                "gap": round(s.extras.get("gap", nan), 6) if s else nan})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("experiment", choices=["small", "large", "ils-vs-cpsat"])
    p.add_argument("--instances", type=int, default=2)
    p.add_argument("--limits", default="10,60,600")
    p.add_argument("--cpsat-limit", type=float, default=60.0)
    a = p.parse_args()
    if a.experiment == "small":
        insts = [random_instance(500 + seed, GeneratorConfig(n_beam_nodes=30, n_beams=8))
                 for seed in range(10)]
        for form in ("circuit", "lazy"):
            run("small-30x8", insts, "cpsat", 60.0, formulation=form)
    elif a.experiment == "large":
        insts = list(instance_set("validation", size=a.instances))
        for limit in (float(v) for v in a.limits.split(",")):
            for form in ("circuit", "lazy"):
                for hint in (True, False):
                    if limit > 60 and not (form == "circuit" and hint):
                        continue  # the long runs: default variant only (time budget)
                    run("large-100x25", insts, "cpsat", limit, formulation=form, hint=hint)
    else:
        insts = list(instance_set("validation", size=a.instances))
        run("ils-vs-cpsat", insts, "ils", 10.0)
        run("ils-vs-cpsat", insts, "cpsat", a.cpsat_limit, formulation="circuit", hint=True)


if __name__ == "__main__":
    main()
