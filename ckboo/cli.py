"""``python compare.py``: run the solvers, print Table 1, write ``table1.csv``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ckboo import harness
from ckboo.paths import RESULTS_DIR
from ckboo.registry import solver_names


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare.py",
        description="Compare beam-orientation/trajectory solvers on CyberKnife instances.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--patients", metavar="all|NAME,...",
                     help="phantom patients under instances/patients (default: all)")
    src.add_argument("--instances", metavar="PATH",
                     help="an instance file, a directory of them, or a comma-separated list")
    p.add_argument("--solvers", metavar="NAME,...",
                   help=f"solvers to run (default: all registered: {', '.join(solver_names())})")
    p.add_argument("--time-limit", type=float, default=10.0, metavar="S",
                   help="time limit per solver and instance, seconds (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR, metavar="DIR",
                   help=f"output directory (default {RESULTS_DIR})")
    p.add_argument("--no-fmo", action="store_true",
                   help="skip fluence optimization, Table 2 and the clinical check (treatment "
                        "times then use the time model's default beam-on time)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.time_limit <= 0:
        print("compare.py: error: --time-limit must be > 0", file=sys.stderr)
        return 2
    try:
        methods = harness.check_solver_names(
            args.solvers.split(",") if args.solvers else solver_names())
        paths = (harness.instance_files(args.instances) if args.instances
                 else harness.patient_files(args.patients or "all"))
    except harness.SelectionError as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return 2
    items = harness.load_all(paths)
    for it in items:
        if it.error:
            print(f"compare.py: error: {it.error}", file=sys.stderr)
    df = harness.run(items, methods, time_limit=args.time_limit, seed=args.seed,
                     progress=not args.no_progress)
    errors: list[str] = []
    t2 = None
    if not args.no_fmo:
        t2, checks, errors = harness.add_plan_quality(df, items, args.out,
                                                      progress=not args.no_progress)
        for e in errors:
            print(f"compare.py: error: {e}", file=sys.stderr)
    out = harness.write_table1(df, args.out)
    print(harness.format_table1(df))
    written = [out]
    if t2 is not None and len(t2):
        from ckboo.plan_quality import format_table2

        written.append(harness.write_csv(t2, args.out / "table2.csv"))
        written.append(harness.write_csv(checks, args.out / "clinical_check.csv"))
        print("\n" + format_table2(t2))
        failed_checks = checks[~checks["passed"]]
        print(f"\nclinical check: {len(checks) - len(failed_checks)}/{len(checks)} constraints met"
              + "".join(f"\n  FAIL {r.instance} / {r.method}: {r.constraint} ({r.value:.2f})"
                        for r in failed_checks.itertuples()))
    print("\nwrote " + ", ".join(str(p) for p in written))
    failed = df[df["status"] == "failed"]
    if len(failed) or errors:
        print(f"compare.py: {len(failed)} job(s) failed, {len(errors)} plan-quality error(s)",
              file=sys.stderr)
        return 1
    return 0
