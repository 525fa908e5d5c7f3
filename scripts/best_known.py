"""Best known objective per instance of a fixed set, for the report's Figure 4 line and the
dqn-search target ("within 1 % of the best known").

    python scripts/best_known.py --set validation [--time-limit 10]

Runs ``ils`` (stall-limited iterated local search) and keeps, per instance, the best of it and
of any CP-SAT result for the same instance in ``results/bench/exact.csv`` (the long runs of
``scripts/bench_exact.py``). Writes ``instances/<set>/best_known.csv`` (instance, objective,
method, sequence) atomically; the sequence, where the row comes from ILS, lets anyone recompute
the objective with the shared evaluator.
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
    if bench.is_file():  # CP-SAT's best objective where it beat ILS (that CSV keeps no sequence)
        ex = pd.read_csv(bench)
        ex = ex[(ex["solver"] == "cpsat") & ex["objective"].notna()]
        best = ex.loc[ex.groupby("instance")["objective"].idxmin()].set_index("instance")
        for k, r in df.iterrows():
            if r["instance"] in best.index and best.loc[r["instance"], "objective"] < r["objective"] - 1e-9:
                b = best.loc[r["instance"]]
                df.loc[k, ["objective", "method", "sequence"]] = [
                    float(b["objective"]), f"cpsat {b['time_limit_s']:g} s (results/bench/exact.csv)", ""]
                print(f"{r['instance']}: CP-SAT {b['objective']:.6f} < ILS {r['objective']:.6f}")
    out = folder / "best_known.csv"
    write_text_atomic(out, df.to_csv(index=False, float_format="%.17g"))
    print(f"mean best known objective {df['objective'].mean():.4f} over {len(df)} instances -> {out}")


if __name__ == "__main__":
    main()
