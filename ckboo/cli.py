"""``python compare.py``: run the solvers, the fluence optimization and the report.

Writes into ``--out`` (default ``results/``): table1.csv, table2.csv, clinical_check.csv, the
figures, report.md and run.json. Every file is written atomically; files that an earlier run
listed in its run.json and this run no longer produces are removed, so a second run replaces
the first cleanly without touching anything else in the folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ckboo import harness, report
from ckboo.atomic import write_text_atomic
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
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help=f"time limit per solver and instance, seconds (default {DEFAULT_TIME_LIMIT:g})")
    p.add_argument("--exact-time-limit", type=float, default=None, metavar="S",
                   help="time limit of the exact solver (cpsat), seconds (default: --time-limit; "
                        f"{PAPER_EXACT_TIME_LIMIT:g} with --paper)")
    p.add_argument("--paper", action="store_true",
                   help=f"the paper's budgets: the exact solver runs {PAPER_EXACT_TIME_LIMIT:g} s per "
                        "patient (its Gurobi limit); about 3 h for the three patients")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR, metavar="DIR",
                   help=f"output directory (default {RESULTS_DIR})")
    p.add_argument("--no-fmo", action="store_true",
                   help="skip fluence optimization, Table 2 and the clinical check (treatment "
                        "times then use the time model's default beam-on time)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


DEFAULT_TIME_LIMIT = 10.0
PAPER_EXACT_TIME_LIMIT = 3600.0
EXACT_SOLVER = "cpsat"


def time_limits(args: argparse.Namespace, methods: list[str]) -> dict[str, float]:
    base = DEFAULT_TIME_LIMIT if args.time_limit is None else args.time_limit
    exact = args.exact_time_limit
    if exact is None:
        exact = PAPER_EXACT_TIME_LIMIT if args.paper else base
    return {m: (exact if m == EXACT_SOLVER else base) for m in methods}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    for flag, v in (("--time-limit", args.time_limit), ("--exact-time-limit", args.exact_time_limit)):
        if v is not None and not v > 0:
            print(f"compare.py: error: {flag} must be > 0 (value: {v})", file=sys.stderr)
            return 2
    try:
        methods = harness.check_solver_names(
            args.solvers.split(",") if args.solvers else solver_names())
        paths = (harness.instance_files(args.instances) if args.instances
                 else harness.patient_files(args.patients or "all"))
    except harness.SelectionError as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return 2
    limits = time_limits(args, methods)
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    items = harness.load_all(paths)
    for it in items:
        if it.error:
            print(f"compare.py: error: {it.error}", file=sys.stderr)
    df = harness.run(items, methods, time_limit=limits, seed=args.seed,
                     progress=not args.no_progress)
    wall["solve"] = time.perf_counter() - t_start
    errors: list[str] = []
    t2 = checks = None
    figures: list[Path] = []
    if not args.no_fmo:
        t0 = time.perf_counter()
        t2, checks, errors, figures = harness.add_plan_quality(df, items, args.out,
                                                               progress=not args.no_progress)
        wall["plan_quality"] = time.perf_counter() - t0
        for e in errors:
            print(f"compare.py: error: {e}", file=sys.stderr)
    written = [harness.write_table1(df, args.out)]
    print(harness.format_table1(df))
    if t2 is not None and checks is not None and len(t2):
        from ckboo.plan_quality import format_table2

        written.append(harness.write_csv(t2, args.out / "table2.csv"))
        written.append(harness.write_csv(checks, args.out / "clinical_check.csv"))
        print("\n" + format_table2(t2))
        failed_checks = checks[~checks["passed"]]
        print(f"\nclinical check: {len(checks) - len(failed_checks)}/{len(checks)} constraints met"
              + "".join(f"\n  FAIL {r.instance} / {r.method}: {r.constraint} ({r.value:.2f})"
                        for r in failed_checks.itertuples()))
    failed = df[df["status"] == "failed"]
    code = 1 if len(failed) or errors else 0
    t0 = time.perf_counter()
    report_figures = report.make_figures(df, items, args.out, figures)
    wall["report_figures"] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start
    files = [*written, *[f for fs in report_figures.values() for f in fs]]
    names = [str(Path(f).relative_to(args.out)) for f in files] + ["report.md", "run.json"]
    info = report.run_info(argv=argv, seed=args.seed, time_limits=limits, fmo=not args.no_fmo,
                           wall_s=wall, files=names, exit_code=code, out_dir=args.out)
    rel = {k: [str(Path(f).relative_to(args.out)) for f in v] for k, v in report_figures.items()}
    write_text_atomic(args.out / "report.md", report.write_report(
        df=df, t2=t2, checks=checks, info=info, figures=rel))
    report.remove_stale(args.out, keep=names)
    write_text_atomic(args.out / "run.json", json.dumps(info, indent=2) + "\n")
    print(f"\nwrote {len(names)} files to {args.out}: report.md, run.json, "
          + ", ".join(Path(f).name for f in written) + f" and {len(names) - len(written) - 2} figures"
          + f" ({wall['total']:.0f} s)")
    if code:
        print(f"compare.py: {len(failed)} job(s) failed, {len(errors)} plan-quality error(s)",
              file=sys.stderr)
    return code
