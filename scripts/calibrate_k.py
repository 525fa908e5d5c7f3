"""Pick the default spread constant K: print each objective term of the greedy heuristic's
solution, averaged over validation-like instances, for a range of K.

    python scripts/calibrate_k.py [--instances 30]
"""

from __future__ import annotations

import argparse

import numpy as np

import solvers  # noqa: F401
from ckboo.data.generator import VALIDATION_SEED, GeneratorConfig, random_instance
from ckboo.runner.run import SolverSpec, solve_all


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--instances", type=int, default=30)
    p.add_argument("--mode", default="sphere", choices=["sphere", "unit"])
    a = p.parse_args()
    print(f"{'K':>8} {'distance':>9} {'dose':>7} {'spread':>7} {'total':>7}   (heuristic, "
          f"{a.instances} {a.mode} instances)")
    for K in (0.001, 0.002, 0.005, 0.01, 0.02):
        insts = [random_instance(VALIDATION_SEED + i, GeneratorConfig(mode=a.mode, spread_K=K))
                 for i in range(a.instances)]
        sols = solve_all(insts, [SolverSpec("heuristic")]).solutions("heuristic")
        terms = [(s.breakdown.distance, s.breakdown.dose, s.breakdown.spread, s.breakdown.total)
                 for s in sols]
        d, f, s, t = np.mean(terms, axis=0)
        print(f"{K:8.3f} {d:9.2f} {f:7.2f} {s:7.2f} {t:7.2f}")


if __name__ == "__main__":
    main()
