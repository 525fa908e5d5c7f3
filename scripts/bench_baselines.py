"""Benchmark of the baselines on the fixed validation set (wall time and objective).

    python scripts/bench_baselines.py                  # random + heuristic, 100 instances
    python scripts/bench_baselines.py --tune-heuristic # mean objective for several n
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

import solvers  # noqa: F401
from ckboo.generator import instance_set
from ckboo.registry import make_solver


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=100)
    p.add_argument("--tune-heuristic", action="store_true")
    a = p.parse_args()
    insts = list(instance_set("validation", size=a.size))
    if a.tune_heuristic:
        print(f"{'n_nearest':>9} {'mean objective':>15}")
        for n in (1, 3, 5, 10, 20, 100):
            objs = [make_solver("heuristic", n_nearest=n).solve(i, time_limit=10, seed=0).objective
                    for i in insts]
            print(f"{n:>9} {np.mean(objs):15.4f}")
        return
    print(f"{'solver':<10} {'mean obj':>9} {'mean s/inst':>12} {'max s/inst':>11}")
    for name in ("random", "heuristic"):
        objs, times = [], []
        for inst in tqdm(insts, desc=name, leave=False):
            t0 = time.perf_counter()
            objs.append(make_solver(name).solve(inst, time_limit=10, seed=0).objective)
            times.append(time.perf_counter() - t0)
        print(f"{name:<10} {np.mean(objs):9.4f} {np.mean(times):12.5f} {np.max(times):11.5f}")


if __name__ == "__main__":
    main()
