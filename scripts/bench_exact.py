"""Benchmark of the exact model and the ILS (issue targets; figures go into the closing note).

    python scripts/bench_exact.py small            # 30-node, N = 8: time to proven optimum
    python scripts/bench_exact.py large --instances 2 --limits 10,60,600
    python scripts/bench_exact.py ils-vs-cpsat --instances 10 --cpsat-limit 60

Rows are appended to results/bench/exact.csv as they finish (one line each, so a long run
that is interrupted keeps what it measured).
"""

from __future__ import annotations

import argparse
import csv
import time

import solvers  # noqa: F401
from ckboo.generator import GeneratorConfig, instance_set, random_instance
from ckboo.paths import RESULTS_DIR
from ckboo.registry import make_solver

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


def run(exp: str, inst, solver: str, limit: float, **params) -> dict:
    t0 = time.perf_counter()
    s = make_solver(solver, **params).solve(inst, time_limit=limit, seed=0)
    row = {"experiment": exp, "instance": inst.name, "solver": solver,
           "formulation": params.get("formulation", ""), "hint": params.get("hint", ""),
           "time_limit_s": limit, "wall_s": round(time.perf_counter() - t0, 3),
           "status": s.status, "objective": round(s.objective, 6),
           "bound": round(s.extras.get("bound", float("nan")), 6),
           "gap": round(s.extras.get("gap", float("nan")), 6)}
    record(row)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("experiment", choices=["small", "large", "ils-vs-cpsat"])
    p.add_argument("--instances", type=int, default=2)
    p.add_argument("--limits", default="10,60,600")
    p.add_argument("--cpsat-limit", type=float, default=60.0)
    a = p.parse_args()
    if a.experiment == "small":
        for seed in range(10):
            inst = random_instance(500 + seed, GeneratorConfig(n_beam_nodes=30, n_beams=8))
            run("small-30x8", inst, "cpsat", 60.0, formulation="circuit")
            run("small-30x8", inst, "cpsat", 60.0, formulation="lazy")
    elif a.experiment == "large":
        limits = [float(v) for v in a.limits.split(",")]
        for inst in instance_set("validation", size=a.instances):
            for limit in limits:
                for form in ("circuit", "lazy"):
                    for hint in (True, False):
                        if limit > 60 and not (form == "circuit" and hint):
                            continue  # the long runs: default variant only (time budget)
                        run("large-100x25", inst, "cpsat", limit, formulation=form, hint=hint)
    else:
        for inst in instance_set("validation", size=a.instances):
            run("ils-vs-cpsat", inst, "ils", 10.0)
            run("ils-vs-cpsat", inst, "cpsat", a.cpsat_limit, formulation="circuit", hint=True)


if __name__ == "__main__":
    main()
