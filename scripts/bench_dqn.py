"""Benchmark of the DQN solvers against the baselines (issue targets; figures in the note).

    python scripts/bench_dqn.py [--size 100] [--checkpoint solvers/checkpoints/dqn.pt]

Prints, per instance set, the mean objective of dqn, dqn-search, heuristic, heuristic-ls, random
(best of 50) and ils (its default work budget, the best known here), the mean solve time,
dqn-search's mean gap to ils, and the greedy inference time on 100-node instances; then
generalization sets (50 and 150 nodes, log-normal doses, K = 0.01). Writes results/bench/dqn.csv.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ckboo.atomic import write_text_atomic
from ckboo.generator import (
    GeneratorConfig,
    LogNormalDoseSource,
    default_source,
    instance_set,
    random_instance,
)
from ckboo.harness import SolverSpec, solve_all
from ckboo.instance import load_instance
from ckboo.paths import PATIENTS_DIR, RESULTS_DIR
from solvers.dqn import DEFAULT_CHECKPOINT

METHODS = ("dqn", "dqn-search", "heuristic", "heuristic-ls", "random", "ils")


ROWS: list[dict] = []


def run_set(name: str, insts, ckpt: str, methods=METHODS) -> dict[str, tuple[float, float]]:
    """Every method at its default (work) budget on ``insts``, through the one runner."""
    out = {}
    objs = {}
    specs = [SolverSpec(m, params={"checkpoint": ckpt} if m.startswith("dqn") else {}) for m in methods]
    res = solve_all(insts, specs, progress=True, desc=name)
    for m in methods:
        pairs = [(j, o) for j, o in res.pairs() if j.method == m]
        vals = [o.solution.objective for _, o in pairs]
        times = [o.exec_time_s for _, o in pairs]
        objs[m] = np.array(vals)
        out[m] = (float(np.mean(vals)), float(np.mean(times)))
        ROWS.append({"set": name, "method": m, "n_instances": len(insts), "mean_objective": out[m][0],
                     "mean_time_s": out[m][1], "max_time_s": float(np.max(times))})
    line = "  ".join(f"{m} {v:.4f} ({t:.3f}s)" for m, (v, t) in out.items())
    print(f"{name:<22} {line}")
    if "ils" in objs and "dqn-search" in objs:
        gap = (objs["dqn-search"] - objs["ils"]) / objs["ils"]
        print(f"{'':<22} dqn-search vs ils: mean gap {100 * gap.mean():.2f} %, max {100 * gap.max():.2f} %,"
              f" within 1 % on {int((gap <= 0.01).sum())}/{gap.size}")
        ROWS.append({"set": name, "method": "dqn-search gap to ils", "n_instances": gap.size,
                     "mean_objective": float(gap.mean()), "mean_time_s": float("nan"),
                     "max_time_s": float("nan"), "within_1pct": int((gap <= 0.01).sum())})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=100)
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    a = p.parse_args()
    from ckboo.rl.policy import greedy_decode
    from solvers.dqn import _network

    net = _network(a.checkpoint)
    val = list(instance_set("validation", size=a.size))
    greedy_decode(net, [val[0]])  # warm-up: the first forward pass pays torch's one-time set-up
    times = []
    for inst in val[:20]:
        t0 = time.perf_counter()
        greedy_decode(net, [inst])
        times.append(time.perf_counter() - t0)
    print(f"greedy inference, 100-node instances: mean {np.mean(times):.3f} s, max {np.max(times):.3f} s")
    ROWS.append({"set": "validation[:20]", "method": "dqn greedy inference", "n_instances": len(times),
                 "mean_objective": float("nan"), "mean_time_s": float(np.mean(times)),
                 "max_time_s": float(np.max(times))})
    run_set("validation", val, a.checkpoint)
    run_set("test", list(instance_set("test", size=a.size)), a.checkpoint)
    for f in sorted(PATIENTS_DIR.glob("*.json")):
        run_set(f.stem, [load_instance(f)], a.checkpoint)
    few = ("dqn", "heuristic", "random", "ils")
    run_set("gen: 50 nodes", [random_instance(3_000_000 + i, GeneratorConfig(n_beam_nodes=50, n_beams=12))
                              for i in range(20)], a.checkpoint, few)
    run_set("gen: 150 nodes", [random_instance(3_100_000 + i, GeneratorConfig(n_beam_nodes=150))
                               for i in range(20)], a.checkpoint, few)
    logn = LogNormalDoseSource.from_pool(default_source())
    run_set("gen: log-normal doses", [random_instance(3_200_000 + i, source=logn) for i in range(20)],
            a.checkpoint, few)
    run_set("gen: K = 0.01", [random_instance(3_300_000 + i, GeneratorConfig(spread_K=0.01))
                              for i in range(20)], a.checkpoint, few)
    import pandas as pd

    out = RESULTS_DIR / "bench" / "dqn.csv"
    write_text_atomic(out, pd.DataFrame(ROWS).to_csv(index=False, float_format="%.6g"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
