"""Benchmark of the baselines on the fixed validation set (wall time and objective).

    python scripts/bench_baselines.py                  # random + heuristic, 100 instances
    python scripts/bench_baselines.py --tune-heuristic # mean objective for several n
"""

from __future__ import annotations

import argparse

import numpy as np

from ckboo.data.generator import instance_set
from ckboo.runner.run import SolverSpec, solve_all


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=100)
    p.add_argument("--tune-heuristic", action="store_true")
    a = p.parse_args()
    insts = list(instance_set("validation", size=a.size))
    if a.tune_heuristic:
        print(f"{'n_nearest':>9} {'mean objective':>15}")
        specs = [SolverSpec("heuristic", params={"n_nearest": n}, label=str(n))
                 for n in (1, 3, 5, 10, 20, 100)]
        res = solve_all(insts, specs, progress=True)
        for sp in specs:
            print(f"{sp.label:>9} {np.mean([s.objective for s in res.solutions(sp.label)]):15.4f}")
        return
    print(f"{'solver':<10} {'mean obj':>9} {'mean s/inst':>12} {'max s/inst':>11}")
    res = solve_all(insts, [SolverSpec("random"), SolverSpec("heuristic")], progress=True)
    for name in ("random", "heuristic"):
        pairs = [(j, o) for j, o in res.pairs() if j.method == name]
        objs = [o.solution.objective for _, o in pairs]
        times = [o.exec_time_s for _, o in pairs]
        print(f"{name:<10} {np.mean(objs):9.4f} {np.mean(times):12.5f} {np.max(times):11.5f}")


if __name__ == "__main__":
    main()
