"""Best known objective per instance of a fixed set: the reference for every "gap to the best
known" in the suite (report, Figure 4, the DQN benchmarks).

    python scripts/best_known.py --set validation [--workers 2] [--stall 1000]
    python scripts/best_known.py --set generalization        # every held-out family's folder

Runs ``ils`` with a long stall (1,000 kicks without improvement, a work budget: the same
numbers on any machine) through the one runner, and keeps per instance the best of it and of
every CP-SAT row with a sequence in ``results/bench/exact600/table1.csv`` (the 600 s exact
benchmark, ``sweeps/exact600.toml``). Writes ``instances/<set>/best_known.csv`` (instance,
objective, method, sequence, bound, bound_method) atomically; every objective recomputes from its
sequence with the shared evaluator, and ``bound`` is the best certified lower bound known: CP-SAT's
or the one every table reports (:func:`ckboo.bounds.reporting.reporting_bound`), as
``bound_method`` says.

``--reuse`` keeps the ILS rows of the existing ``best_known.csv`` that are current (their sequence
gives their objective on today's file, :func:`ckboo.data.fingerprint.reevaluates`) and were made with
the same stopping rule, and runs ILS only for the others (an instance whose row CP-SAT had taken
over, or a changed file). Why: the ILS part of a 100-instance set is 40-45 minutes on two cores,
and folding in a new exact benchmark, the usual reason to rerun, needs none of it again. While
``solvers/ils.py`` is unchanged the result is the file a fresh run gives (ILS's rows are
work-budget results: the same sequence on any machine); after a change to it, the reused rows
are still valid best-known sequences, from the earlier ILS. Bounds are taken afresh either way.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.bounds.reporting import reporting_bound
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import Instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.stop import Stop
from ckboo.data.fingerprint import current_rows, reevaluates
from ckboo.runner.run import SolverSpec, load_all, make_jobs, run_jobs

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

EXACT_TABLE = RESULTS_DIR / "bench" / "exact600" / "table1.csv"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", default="validation",
                   help="a folder under instances/ (validation, test, generalization/M-300, ...); "
                        "'generalization' runs every family of the suite")
    p.add_argument("--stall", type=int, default=1000)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--reuse", action="store_true",
                   help="keep the current ILS rows of the existing best_known.csv (same stall)")
    a = p.parse_args()
    if a.set == "generalization":
        for family in sorted(d.name for d in (INSTANCES_DIR / "generalization").iterdir() if d.is_dir()):
            best_known(f"generalization/{family}", a.stall, a.workers, a.reuse)
    else:
        best_known(a.set, a.stall, a.workers, a.reuse)


def reusable_ils_rows(csv: Path, by_name: dict[str, Instance], method: str) -> dict[str, dict]:
    """The current rows of an existing best_known.csv (:func:`ckboo.data.fingerprint.current_rows`)
    made by ``method`` (the ILS label): instance name -> row."""
    return {str(r["instance"]): {"instance": str(r["instance"]), "objective": float(r["objective"]),
                                 "method": method, "sequence": str(r["sequence"]), "bound": math.nan}
            for r in current_rows(csv, by_name) if r["method"] == method}


def best_known(which: str, stall: int, workers: int, reuse: bool = False) -> None:
    folder = INSTANCES_DIR / which
    files = sorted(folder.glob("*.json"))
    if not files:
        raise SystemExit(f"best_known: no instance files in {folder}")
    items = load_all(files)
    by_name = {it.instance.name: it.instance for it in items}
    stop = Stop(max_stall=stall, max_iterations=20 * stall)
    method = f"ils ({stop.label()})"
    reused = reusable_ils_rows(folder / "best_known.csv", by_name, method) if reuse else {}
    if reuse:
        print(f"{which}: {len(reused)} of {len(items)} ILS rows reused from best_known.csv")
    rows = list(reused.values())
    todo = [it for it in items if it.instance.name not in reused]
    if todo:
        jobs = make_jobs(todo, [SolverSpec("ils", stops=(stop,))], [0])
        # resumable; not in git
        res = run_jobs(jobs, REPO_ROOT / "runs" / f"best_known_{which.replace('/', '_')}",
                       workers=workers, desc=f"best known ({which})")
        for job, out in res.pairs():
            s = out.solution
            rows.append({"instance": job.instance.name, "objective": s.objective, "method": method,
                         "sequence": " ".join(map(str, s.sequence)), "bound": math.nan})
    df = pd.DataFrame(rows).set_index("instance").sort_index()
    if EXACT_TABLE.is_file():
        ex = pd.read_csv(EXACT_TABLE, keep_default_na=False, na_values=[""])
        ex = ex[(ex["solver"] == "cpsat") & (ex["sequence"] != "") & ex["instance"].isin(df.index)]
        for _, r in ex.iterrows():
            name = r["instance"]
            # a row from another version of the file (the sets are regenerated when the dose
            # pool changes) would bring a bound and a sequence that belong to other data
            if not reevaluates(by_name[name], r["sequence"], r["objective"]):
                print(f"{name}: the row in {EXACT_TABLE.relative_to(REPO_ROOT)} is from another "
                      "version of the instance (its sequence no longer gives its objective): skipped")
                continue
            if not math.isnan(r["bound"]):
                old = df.loc[name, "bound"]
                df.loc[name, "bound"] = r["bound"] if math.isnan(old) else max(old, r["bound"])
            if r["objective"] < df.loc[name, "objective"] - 1e-9:
                print(f"{name}: {r['method']} {r['objective']:.6f} < ILS {df.loc[name, 'objective']:.6f}")
                df.loc[name, ["objective", "method", "sequence"]] = [
                    float(r["objective"]), f"{r['method']} ({EXACT_TABLE.relative_to(REPO_ROOT)})",
                    r["sequence"]]
    # the certified bound every table reports (pair LP or QCR, cached) where it beats CP-SAT's
    df["bound_method"] = ["cpsat" if not math.isnan(b) else "" for b in df["bound"]]
    for name in tqdm(df.index, desc="bounds", unit="instance"):
        b = reporting_bound(by_name[name])
        if math.isfinite(b.value) and (math.isnan(df.loc[name, "bound"]) or b.value > df.loc[name, "bound"]):
            df.loc[name, ["bound", "bound_method"]] = [b.value, b.method]
    out = folder / "best_known.csv"
    write_text_atomic(out, df.reset_index().to_csv(index=False, float_format="%.17g"))
    print(f"mean best known objective {df['objective'].mean():.4f} over {len(df)} instances -> {out}")


if __name__ == "__main__":
    main()
