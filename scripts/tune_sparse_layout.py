"""How many neighbours per beam the sparse layout keeps (``pair_lp.SPARSE_NEIGHBOURS``), chosen
on validation draws, never on the held-out families.

Above 160 beams the tables' bound is the pair LP and its Shor SDP over a sparse layout: each
beam paired with its k highest-spread and k nearest partners, the far pairs and edges counted
per beam (:func:`ckboo.bounds.pair_lp.sparse_pair_layout`). More neighbours tighten the far
terms and cost time. The draws: the 300-node setting of the M-300 family with the trainer's
in-family validation seeds (``FAMILY_VALIDATION_SEED``), apart from every held-out seed. Each
draw's incumbent is ILS at its default work budget, so the gaps are upper estimates.

    python scripts/tune_sparse_layout.py --workers 2     # results/bench/sparse_layout.csv
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import Instance

NODES = 300
DRAWS = 3
NEIGHBOURS = (20, 40, 80)
REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout this script belongs to
OUT = REPO_ROOT / "results" / "bench" / "sparse_layout.csv"


def tuning_draws(count: int = DRAWS, nodes: int = NODES) -> list[Instance]:
    """Validation draws of the large-M setting (seeds apart from the held-out families')."""
    from dataclasses import replace

    from ckboo.data.family import BASE, FAMILY_VALIDATION_SEED, build_instance

    draw = replace(BASE, n_beam_nodes=nodes)  # the draw is fixed; each seed draws the instance
    return [build_instance(FAMILY_VALIDATION_SEED + 100_000 + i, draw, f"sparse-val-{nodes}-{i:03d}",
                           family="sparse-tuning") for i in range(count)]


def _incumbent(inst: Instance) -> float:
    from ckboo.core.objective import evaluate
    from solvers.ils import DEFAULT_STOP, ils_sequence

    seq, _ = ils_sequence(inst, DEFAULT_STOP.start(time.perf_counter()), seed=0)
    return evaluate(inst, seq).total


def _one(inst: Instance, k: int) -> list[dict]:
    from ckboo.bounds.pair_lp import REPORTING_LP_ITERATIONS, pair_lp_bound
    from ckboo.bounds.scs_sdp import scs_sdp_bound
    from ckboo.core.threads import blas_limit

    blas_limit(1)
    rows = []
    for method, run in (("pair-lp-sparse", lambda: pair_lp_bound(
            inst, iteration_limit=REPORTING_LP_ITERATIONS, neighbours=k)),
            ("pair-sdp-scs-sparse", lambda: scs_sdp_bound(inst, neighbours=k))):
        t = time.perf_counter()
        b = run()
        rows.append({"instance": inst.name, "neighbours": k, "method": method, "value": b.value,
                     "pairs": b.detail.get("pairs"), "t_s": round(time.perf_counter() - t, 1)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    draws = tuning_draws()
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        best = dict(zip([d.name for d in draws], pool.map(_incumbent, draws), strict=True))
        futures = [pool.submit(_one, d, k) for d in draws for k in NEIGHBOURS]
        rows = [r for f in tqdm(futures, desc="sparse layouts", unit="job") for r in f.result()]
    df = pd.DataFrame(rows)
    df["incumbent"] = df["instance"].map(best)
    df["gap"] = ((df["incumbent"] - df["value"]) / df["incumbent"]).clip(lower=0.0)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(a.out, df.to_csv(index=False, float_format="%.6g"))
    summary = df.groupby(["method", "neighbours"])[["gap", "t_s"]].mean()
    print(summary.to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
