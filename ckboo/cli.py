"""``python compare.py``: run the solvers, the fluence optimization and the report.

Writes into ``--out`` (default ``results/``): table1.csv, table2.csv, clinical_check.csv, the
figures, report.md, run.json and the job store ``jobs/`` (one file per finished job, written
as it finishes). The same command again reads finished jobs back instead of solving them, so a
killed or interrupted run resumes where it stopped (``--fresh`` recomputes everything).

Default budgets are each solver's own deterministic work budget (``Solver.default_stop``): the
same command gives the same objectives and sequences on any machine, busy or idle.
``--time-limit`` makes it a wall-clock study instead. Every command-line value is checked and
the output folder is prepared and locked before any work starts.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

from ckboo import harness
from ckboo.atomic import write_text_atomic
from ckboo.executors import DEFAULT_SAFETY_CAP_S, OVERRUN_GRACE_S, make_executor
from ckboo.jobstore import JobStore, OutputDirError, RunLock, prepare_out_dir
from ckboo.registry import solver_names, solvers_with_role
from ckboo.report import report
from ckboo.stop import Stop

PAPER_EXACT_TIME_LIMIT = 3600.0
EXIT_BAD_USAGE = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare.py",
        description="Compare beam-orientation/trajectory solvers on CyberKnife instances.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--patients", metavar="all|NAME,...",
                     help="phantom patients under instances/patients (default: all)")
    src.add_argument("--instances", metavar="PATH",
                     help="an instance file, a directory of them, or a comma-separated list")
    src.add_argument("--config", type=Path, metavar="SWEEP.toml",
                     help="a sweep: instances x solvers (parameters, stops) x seeds (ckboo/sweep.py)")
    p.add_argument("--solvers", metavar="NAME,...",
                   help=f"solvers to run (default: all registered: {', '.join(solver_names())})")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="a wall-clock study: every solver gets S seconds instead of its work "
                        "budget (results then depend on the machine's speed and load)")
    p.add_argument("--exact-time-limit", type=float, default=None, metavar="S",
                   help="wall-clock limit of the exact solver only (cpsat), seconds")
    p.add_argument("--paper", action="store_true",
                   help=f"the paper's budget: the exact solver runs {PAPER_EXACT_TIME_LIMIT:g} s per "
                        "patient (its Gurobi limit); about 3 h for the three patients")
    p.add_argument("--seed", type=int, default=0, help="random seed, 0 <= seed < 2^31 (default 0)")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="output directory (default: results/ in the current folder)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="run jobs in N local processes (default 1: in this process)")
    p.add_argument("--threads", type=int, default=None, metavar="T",
                   help="threads per job (CP-SAT workers, torch threads); default: the cores "
                        "divided by --workers. A timing study beside other work needs it set")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="send the jobs to this Dask distributed scheduler instead")
    p.add_argument("--wall-cap", type=float, default=DEFAULT_SAFETY_CAP_S, metavar="S",
                   help="safety cap on the wall time of a work budget; a job that runs past "
                        f"2x its limit + {OVERRUN_GRACE_S:g} s is recorded as failed: timeout "
                        f"(default {DEFAULT_SAFETY_CAP_S:g})")
    p.add_argument("--fresh", action="store_true", help="recompute every job (clear the job store)")
    p.add_argument("--no-fmo", action="store_true",
                   help="skip fluence optimization, Table 2 and the clinical check (treatment "
                        "times then use the time model's default beam-on time)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


class UsageError(ValueError):
    pass


def _positive_seconds(flag: str, v: float | None) -> None:
    if v is not None and not (math.isfinite(v) and v > 0):
        raise UsageError(f"{flag} must be a finite number of seconds > 0 (value: {v})")


def check_args(args: argparse.Namespace) -> None:
    for flag, v in (("--time-limit", args.time_limit), ("--exact-time-limit", args.exact_time_limit),
                    ("--wall-cap", args.wall_cap)):
        _positive_seconds(flag, v)
    if not 0 <= args.seed < 2**31:
        raise UsageError(f"--seed must be an integer in [0, 2^31) (value: {args.seed})")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1 (value: {args.workers})")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1 (value: {args.threads})")
    if args.scheduler is not None and not args.scheduler.strip():
        raise UsageError("--scheduler: empty address")
    if not str(args.out).strip():
        raise UsageError("--out: empty path")
    for flag in ("instances", "patients", "solvers"):
        v = getattr(args, flag)
        if v is not None and not v.strip(" ,"):
            raise UsageError(f"--{flag}: empty value")
    if args.config is not None and (args.solvers or args.time_limit or args.paper):
        raise UsageError("--config names its own solvers and stops; drop --solvers, --time-limit "
                         "and --paper")


def solver_specs(args: argparse.Namespace) -> list[harness.SolverSpec]:
    names = [s.strip() for s in args.solvers.split(",") if s.strip()] if args.solvers else solver_names()
    names = list(dict.fromkeys(names))  # a name given twice runs once
    harness.check_solver_names(names)
    exact = set(solvers_with_role("exact"))
    exact_limit = args.exact_time_limit
    if exact_limit is None and args.paper:
        exact_limit = PAPER_EXACT_TIME_LIMIT
    specs = []
    for n in names:
        stop = None
        if args.time_limit is not None:
            stop = Stop(time_limit_s=args.time_limit)
        if n in exact and exact_limit is not None:
            stop = Stop(time_limit_s=exact_limit)
        specs.append(harness.SolverSpec(n, stops=(stop,) if stop is not None else ()))
    return specs


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must reach the runner as KeyboardInterrupt, also where the shell started this
        # process with SIGINT ignored (a background job of a script)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        check_args(args)
        fmo = not args.no_fmo
        seeds: tuple[int, ...] = (args.seed,)
        wall_cap = args.wall_cap
        if args.config is not None:
            from ckboo.sweep import SweepError, load_sweep

            try:
                sweep = load_sweep(args.config)
            except SweepError as exc:
                raise UsageError(str(exc)) from None
            specs = list(sweep.solvers)
            paths = (harness.instance_files(",".join(sweep.instances)) if sweep.instances
                     else harness.patient_files(sweep.patients or "all"))
            seeds, fmo = sweep.seeds, sweep.fmo and not args.no_fmo
            wall_cap = sweep.wall_cap_s or wall_cap
        else:
            specs = solver_specs(args)
            paths = (harness.instance_files(args.instances) if args.instances
                     else harness.patient_files(args.patients or "all"))
        paths = list(dict.fromkeys(Path(p).resolve() for p in paths))  # a file given twice runs once
        out = prepare_out_dir(Path(args.out))
        lock = RunLock(out).acquire()
    except (UsageError, harness.SelectionError, OutputDirError) as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    try:
        return _run(argv, args, specs, paths, seeds, fmo, wall_cap, out)
    except KeyboardInterrupt:  # after the solving (plan quality, report): every job is stored
        print(f"\ncompare.py: interrupted; the finished jobs are kept in {out / 'jobs'}; run the "
              "same command again to finish", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        lock.release()


def _run(argv, args, specs, paths, seeds, fmo, wall_cap, out: Path) -> int:
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    items = harness.load_all(paths)
    for it in items:
        if it.error:
            print(f"compare.py: error: {it.error}", file=sys.stderr)
    store = JobStore(out)
    store.remove_partial_writes()  # a killed run's half-done writes; we hold the folder's lock
    if args.fresh:
        n = store.clear()
        if n:
            print(f"--fresh: removed {n} stored job(s)", file=sys.stderr)
    jobs = harness.make_jobs(items, specs, seeds, wall_cap_s=wall_cap)
    n_jobs = len({j.key for j in jobs})
    try:
        executor = make_executor(args.workers, args.scheduler, safety_cap_s=wall_cap,
                                 threads=args.threads)
    except OSError as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    try:
        result = harness.run(jobs, executor, store=store, progress=not args.no_progress)
    except harness.Interrupted as exc:
        r = exc.result
        print(f"\ncompare.py: interrupted: {r.finished} of {n_jobs} jobs finished "
              f"and are kept in {store.dir}; run the same command again to resume "
              "(--fresh to start over)", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if hasattr(executor, "close"):
            executor.close()
    wall["solve"] = time.perf_counter() - t_start
    errors: dict[str, str] = {}
    pq = None
    if fmo:
        t0 = time.perf_counter()
        pq = harness.plan_quality(result, items, out, progress=not args.no_progress)
        errors = pq.errors
        wall["plan_quality"] = time.perf_counter() - t0
        for e in errors.values():
            print(f"compare.py: error: {e}", file=sys.stderr)
    df = harness.table1(result, items, monitor_units=pq.monitor_units if pq else None,
                        errors=errors)
    written = [harness.write_table1(df, out)]
    print(harness.format_table1(df))
    t2 = pq.table2 if pq is not None else None
    checks = pq.checks if pq is not None else None
    if t2 is not None and checks is not None and len(t2):
        from ckboo.planning.plan_quality import format_table2

        written.append(harness.write_csv(t2, out / "table2.csv"))
        written.append(harness.write_csv(checks, out / "clinical_check.csv"))
        print("\n" + format_table2(t2))
        failed_checks = checks[~checks["passed"]]
        print(f"\nclinical check: {len(checks) - len(failed_checks)}/{len(checks)} constraints met"
              + "".join(f"\n  FAIL {r.instance} / {r.method}: {r.constraint} ({r.value:.2f})"
                        for r in failed_checks.itertuples()))
    failed = df[df["status"] == "failed"]
    code = 1 if len(failed) or errors else 0
    t0 = time.perf_counter()
    report_figures = report.make_figures(df, items, out, pq.figures if pq else [])
    wall["report_figures"] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start
    files = [*written, *[f for fs in report_figures.values() for f in fs]]
    names = [str(Path(f).relative_to(out)) for f in files] + ["report.md"]
    budgets = {j.method: {"solver": j.solver, "kind": j.stop.kind, **j.stop.as_dict(),
                          "params": {k: str(v) for k, v in j.params.items()}} for j in jobs}
    info = report.run_info(argv=argv, seeds=list(seeds), budgets=budgets, fmo=fmo, wall_s=wall,
                           files=[*names, "run.json"], exit_code=code, out_dir=out,
                           execution={"executor": getattr(executor, "name", "serial"),
                                      "workers": getattr(executor, "workers", 1),
                                      "threads_per_job": executor.threads,
                                      "jobs": n_jobs,
                                      "computed": result.computed, "reused": result.reused})
    rel = {k: [str(Path(f).relative_to(out)) for f in v] for k, v in report_figures.items()}
    write_text_atomic(out / "report.md", report.write_report(
        df=df, t2=t2, checks=checks, info=info, figures=rel))
    for warning in report.remove_stale(out, keep=[*names, "run.json"]):
        print(f"compare.py: warning: {warning}", file=sys.stderr)
    info["file_hashes"] = report.file_hashes(out, names)
    write_text_atomic(out / "run.json", json.dumps(info, indent=2) + "\n")
    n_fig = len(names) - len(written) - 1
    print(f"\nwrote {len(names) + 1} files to {out}: report.md, run.json, "
          + ", ".join(Path(f).name for f in written) + f" and {n_fig} figures"
          + f" ({wall['total']:.0f} s; {result.computed} jobs solved, {result.reused} read back "
            f"from {out / 'jobs'})")
    hit_cap = sum(1 for j, o in result.pairs() if j.stop.kind == "work" and o.solution is not None
                  and o.solution.extras.get("stopped_by") == "time")
    if hit_cap:
        print(f"compare.py: warning: {hit_cap} job(s) with a work budget stopped at the wall "
              "cap (--wall-cap); their results depend on the machine's speed", file=sys.stderr)
    if code:
        print(f"compare.py: {len(failed)} job(s) failed, {len(errors)} plan-quality error(s)",
              file=sys.stderr)
    return code

