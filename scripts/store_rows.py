"""The rows of a job store as a CSV, without running anything: for a sweep cut short (its
finished jobs are in its store) or read back after the code changed.

Each row's objective is re-evaluated from its stored sequence with the one evaluator, and its
proven gap is against the certified reporting bound (:func:`ckboo.bounds.reporting.reporting_bound`),
so every number recomputes from the CSV and the instance files. A solver-reported bound in the
row's extras (``solver_bound``, e.g. ``highs``'s) is copied beside it, never into the gap.

    python scripts/store_rows.py results/bench/highs600/jobs --out results/bench/highs600/table1.csv
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from ckboo.report.tables import proven_gaps

EXTRAS = ("solver_bound", "solver_bound_source", "rounds", "subtour_cuts", "stopped_by")


def _shown(path: Path) -> str:
    """The instance file as the tables name it: relative to the package's sets where it is one."""
    try:
        return str(path.resolve().relative_to(INSTANCES_DIR.parent.resolve()))
    except ValueError:
        return str(path)


def store_rows(store: Path) -> pd.DataFrame:
    rows, instances = [], {}
    for f in tqdm(sorted(Path(store).glob("*.json")), desc="jobs", unit="job"):
        d = json.loads(f.read_text())
        path = Path(d["instance_file"])
        if not path.exists():  # a store written in another checkout: the same set, found here
            path = INSTANCES_DIR / path.parent.name / path.name
        inst = instances.setdefault(d["instance"], load_instance(path))
        seq = d.get("sequence")
        extras = d.get("extras", {})
        rows.append({"instance": d["instance"], "method": d["method"], "status": d["status"],
                     "objective": evaluate(inst, seq).total if seq else math.nan,
                     "bound": math.nan, "bound_source": "", "gap": math.nan,
                     **{k: extras.get(k) for k in EXTRAS}, "wall_time_s": d.get("wall_time_s"),
                     "sequence": " ".join(map(str, seq or [])),
                     "instance_file": _shown(path)})
    proven_gaps(rows, instances)  # the tables' rule: certified bounds only (no "bound" in extras)
    return pd.DataFrame(rows).sort_values(["instance", "method"]).reset_index(drop=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store", type=Path, help="a job store folder (OUT/jobs)")
    ap.add_argument("--out", type=Path, required=True, help="the CSV to write")
    a = ap.parse_args(argv)
    df = store_rows(a.store)
    write_text_atomic(a.out, df.to_csv(index=False, float_format="%.10g"))
    print(df.drop(columns=["sequence", "instance_file"]).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
