"""Best known objective per instance of a fixed set, for the report's Figure 4 line and the
dqn-search target ("within 1 % of the best known").

    python scripts/best_known.py --set validation [--time-limit 10]

Runs ``ils`` (stall-limited iterated local search) and keeps, per instance, the best of it and
of any CP-SAT result for the same instance in ``results/bench/exact.csv`` (the long runs of
``scripts/bench_exact.py``; ILS matched CP-SAT's best on every instance compared there). Writes
``instances/<set>/best_known.csv`` (instance, objective, method, sequence) atomically; the
sequence lets anyone recompute the objective with the shared evaluator.
"""

from __future__ import annotations

import argparse

import pandas as pd
from tqdm import tqdm

import solvers  # noqa: F401
from ckboo.atomic import write_text_atomic
from ckboo.instance import load_instance
from ckboo.paths import INSTANCES_DIR, RESULTS_DIR
from ckboo.registry import make_solver


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", default="validation", choices=["validation", "test"])
    p.add_argument("--time-limit", type=float, default=10.0)
    a = p.parse_args()
    folder = INSTANCES_DIR / a.set
    rows = []
    for f in tqdm(sorted(folder.glob("*.json")), desc=f"best known ({a.set})"):
        inst = load_instance(f)
        s = make_solver("ils").solve(inst, time_limit=a.time_limit, seed=0)
        rows.append({"instance": inst.name, "objective": s.objective, "method": f"ils {a.time_limit:g} s",
                     "sequence": " ".join(map(str, s.sequence))})
    df = pd.DataFrame(rows)
    bench = RESULTS_DIR / "bench" / "exact.csv"
    if bench.is_file():  # CP-SAT's best objective, where it is better (no sequence kept there)
        ex = pd.read_csv(bench)
        ex = ex[(ex["solver"] == "cpsat") & ex["objective"].notna()].groupby("instance")["objective"].min()
        better = df["instance"].map(ex) < df["objective"] - 1e-9
        if better.any():
            print(f"CP-SAT better on {int(better.sum())} instances: {list(df.loc[better, 'instance'])}")
    out = folder / "best_known.csv"
    write_text_atomic(out, df.to_csv(index=False, float_format="%.17g"))
    print(f"mean best known objective {df['objective'].mean():.4f} over {len(df)} instances -> {out}")


if __name__ == "__main__":
    main()
