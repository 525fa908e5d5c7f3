"""``ckboo``: one command with subcommands (``python -m ckboo`` is the same).

    ckboo compare --patients all          the comparison, tables and report (= python compare.py)
    ckboo export-dicom patient1 --method ils --out DIR
    ckboo train dqn --seed 0 --out runs/dqn
    ckboo generate --set validation --out instances/validation
    ckboo patients --write

This module only parses and checks the command line and calls the library: the comparison is
:func:`ckboo.pipeline.reproduce`, the rest as each subcommand says. A bad command line exits 2
before any work starts; a failed job or plan exits 1; Ctrl-C exits 130 with every finished
job kept.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from collections.abc import Callable
from functools import partial
from pathlib import Path

from ckboo.core.defaults import DEFAULT_K
from ckboo.core.instance import load_instance, save_instance
from ckboo.core.paths import PATIENTS_DIR, safe_component
from ckboo.core.registry import solver_names, solvers_with_role
from ckboo.core.stop import Stop
from ckboo.core.validation import MAX_NODES
from ckboo.data.family import FAMILY_SIZE, GENERALIZATION_DIR, write_generalization_suite
from ckboo.data.generator import MODES, SET_SIZE, GeneratorConfig, write_set
from ckboo.pipeline import (
    DicomPatient,
    Interrupted,
    OutputDirError,
    Reproduction,
    reproduce,
    run_sweep,
)
from ckboo.planning.ct_calibration import CalibrationError, CTCalibration
from ckboo.planning.dicom_export import export_plan, sequence_from_results
from ckboo.planning.dicom_import import DicomImportError, ImportOptions, import_patient
from ckboo.planning.fmo import FluenceOptimizer
from ckboo.planning.patients import PATIENTS, load_patient, patient_instance
from ckboo.planning.plan_quality import format_table2, phantom_source, source_for
from ckboo.planning.structure_map import StructureMap, StructureMapError
from ckboo.report.agreement import ReferenceFolderError, check_reference, compare_results
from ckboo.report.tables import format_table1, write_csv
from ckboo.runner.executors import DEFAULT_SAFETY_CAP_S, OVERRUN_GRACE_S
from ckboo.runner.run import (
    SelectionError,
    SolverSpec,
    check_solver_names,
    default_solver_names,
    instance_files,
    patient_files,
)
from ckboo.runner.sweep import SweepError, load_sweep

PAPER_EXACT_TIME_LIMIT = 3600.0
EXIT_BAD_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(ValueError):
    pass


# ----- compare ----------------------------------------------------------------------------------
def compare_parser(prog: str = "ckboo compare") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog, description="Compare beam-orientation/trajectory solvers on CyberKnife "
        "instances: Table 1 and 2, the clinical check, figures and report.md in --out.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--patients", metavar="all|NAME,...",
                     help=f"phantom patients shipped in {PATIENTS_DIR.name}/ (default: all)")
    src.add_argument("--instances", metavar="PATH",
                     help="an instance file, a directory of them, or a comma-separated list")
    src.add_argument("--config", type=Path, metavar="SWEEP.toml",
                     help="a sweep: instances x solvers (parameters, stops) x seeds "
                          "(format: ckboo/runner/sweep.py)")
    p.add_argument("--dicom", action="append", type=Path, metavar="DIR", default=None,
                   help="a patient as a DICOM folder (one CT series + RTSTRUCT); repeatable, and "
                        "beside --patients/--instances (see 'ckboo import-dicom --help')")
    add_import_options(p)
    p.add_argument("--solvers", metavar="NAME,...",
                   help=f"solvers to run (default: {', '.join(default_solver_names())}; also "
                        f"registered, wall-clock only: {', '.join(_wall_clock_only()) or 'none'})")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="S > 0: a wall-clock study, every solver gets S seconds instead of its "
                        "work budget (results then depend on the machine's speed and load)")
    p.add_argument("--exact-time-limit", type=float, default=None, metavar="S",
                   help="S > 0: wall-clock limit of the exact solvers only (cpsat; highs where "
                        "named), seconds")
    p.add_argument("--paper", action="store_true",
                   help=f"the paper's budget: the exact solver runs {PAPER_EXACT_TIME_LIMIT:g} s per "
                        "patient (its Gurobi limit); about 3 h for the three patients")
    p.add_argument("--seed", type=int, default=0, help="random seed, 0 <= seed < 2^31 (default 0)")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="output directory (default: results/ in the current folder)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="N >= 1: run jobs in N local processes (default 1: in this process)")
    p.add_argument("--threads", type=int, default=None, metavar="T",
                   help="T >= 1 threads per job (CP-SAT workers, torch threads); default: the "
                        "cores divided by --workers. A timing study beside other work needs it set")
    p.add_argument("--fmo-workers", type=int, default=None, metavar="P",
                   help="P >= 1 processes for the dose-matrix builds and fluence optimizations "
                        "(default: the machine's cores; the builds start beside the solving, in "
                        "the cores --workers leaves)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="send the jobs to this Dask distributed scheduler instead")
    p.add_argument("--wall-cap", type=float, default=DEFAULT_SAFETY_CAP_S, metavar="S",
                   help="S > 0: safety cap on the wall time of a work budget; a job that runs past "
                        f"2x its limit + {OVERRUN_GRACE_S:g} s is recorded as failed: timeout "
                        f"(default {DEFAULT_SAFETY_CAP_S:g})")
    p.add_argument("--fresh", action="store_true", help="recompute every job (clear the job store)")
    p.add_argument("--no-fmo", action="store_true",
                   help="skip fluence optimization, Table 2 and the clinical check (treatment "
                        "times then use the time model's default beam-on time)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--check-against", type=Path, default=None, metavar="DIR",
                   help="after the run, compare every number with DIR's tables (e.g. the "
                        "committed results/): sequences and objectives exactly, doses within "
                        "1 Gy, volumes 1 point, ratios and MU 1 %%; writes check_against.csv, "
                        "exit 1 if any differs (tolerances: ckboo/report/agreement.py)")
    return p


def add_import_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("DICOM import (--dicom)")
    g.add_argument("--rx", type=float, default=None, metavar="GY",
                   help="prescription dose, Gy (default: the folder's RTPLAN, if it has one)")
    g.add_argument("--structures", type=Path, default=None, metavar="MAP.toml",
                   help="structure names -> roles, weights, protocol and limits "
                        "(format: ckboo/planning/structure_map.py)")
    g.add_argument("--ct-curve", type=Path, default=None, metavar="CURVE.csv",
                   help="HU -> density calibration, columns hu,density (default: "
                        "ckboo/planning/ct_calibration.py)")
    g.add_argument("--nodes", type=int, default=100, metavar="M",
                   help="beam nodes in the robot's workspace (default 100)")
    g.add_argument("--node-phase", type=float, default=0.0, metavar="RAD",
                   help="rotation of the node lattice about the vertical, radians (default 0)")
    g.add_argument("--n-beams", type=int, default=25, metavar="N",
                   help="beams to select (default 25)")
    g.add_argument("--K", type=float, default=DEFAULT_K, dest="spread_K",
                   help=f"beam-spread penalty weight (default {DEFAULT_K:g})")
    g.add_argument("--grid-mm", type=float, default=3.0, metavar="MM",
                   help="the dose grid's voxel, mm (default 3, the phantoms')")


def import_options(args: argparse.Namespace, name: str | None = None
                   ) -> tuple[ImportOptions, dict[str, str | None]]:
    """The import options of the command line (a bad structure map or CT curve: UsageError)."""
    if args.rx is not None and not (math.isfinite(args.rx) and args.rx > 0):
        raise UsageError(f"--rx must be a dose in Gy > 0 (value: {args.rx})")
    if not 2 <= args.nodes <= MAX_NODES - 1:
        raise UsageError(f"--nodes must be in [2, {MAX_NODES - 1}] (value: {args.nodes})")
    if not 1 <= args.n_beams < args.nodes:
        raise UsageError(f"--n-beams must be in [1, --nodes) (value: {args.n_beams})")
    if not (math.isfinite(args.spread_K) and args.spread_K >= 0):
        raise UsageError(f"--K must be >= 0 (value: {args.spread_K})")
    if not (math.isfinite(args.grid_mm) and 1.0 <= args.grid_mm <= 10.0):
        raise UsageError(f"--grid-mm must be in [1, 10] mm (value: {args.grid_mm})")
    try:
        smap = StructureMap.load(args.structures) if args.structures else StructureMap()
        curve = (CTCalibration.from_csv(args.ct_curve) if args.ct_curve
                 else CTCalibration.default())
    except (StructureMapError, CalibrationError) as exc:
        raise UsageError(str(exc)) from None
    opts = ImportOptions(rx_gy=args.rx, structures=smap, calibration=curve, n_nodes=args.nodes,
                         node_phase=args.node_phase, n_beams=args.n_beams,
                         spread_K=args.spread_K, name=name, grid_mm=args.grid_mm)
    files = {"structures": str(args.structures.resolve()) if args.structures else None,
             "ct_curve": str(args.ct_curve.resolve()) if args.ct_curve else None}
    return opts, files


def _positive_seconds(flag: str, v: float | None) -> None:
    if v is not None and not (math.isfinite(v) and v > 0):
        raise UsageError(f"{flag} must be a finite number of seconds > 0 (value: {v})")


def check_compare_args(args: argparse.Namespace) -> None:
    for flag, v in (("--time-limit", args.time_limit), ("--exact-time-limit", args.exact_time_limit),
                    ("--wall-cap", args.wall_cap)):
        _positive_seconds(flag, v)
    if not 0 <= args.seed < 2**31:
        raise UsageError(f"--seed must be an integer in [0, 2^31) (value: {args.seed})")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1 (value: {args.workers})")
    if args.fmo_workers is not None and args.fmo_workers < 1:
        raise UsageError(f"--fmo-workers must be >= 1 (value: {args.fmo_workers})")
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
    if args.config is not None and args.dicom:
        raise UsageError("--config names its own instances; drop --dicom (or list the imported "
                         "instance file in the sweep)")
    if args.config is not None and (args.solvers or args.time_limit or args.paper):
        raise UsageError("--config names its own solvers and stops; drop --solvers, --time-limit "
                         "and --paper")


def _wall_clock_only() -> list[str]:
    return sorted(set(solver_names()) - set(default_solver_names()))


def solver_specs(args: argparse.Namespace) -> list[SolverSpec]:
    names = ([s.strip() for s in args.solvers.split(",") if s.strip()] if args.solvers
             else default_solver_names())
    names = list(dict.fromkeys(names))  # a name given twice runs once
    check_solver_names(names)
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
        specs.append(SolverSpec(n, stops=(stop,) if stop is not None else ()))
    return specs


def _compare_plan(args: argparse.Namespace) -> Callable[..., Reproduction]:
    """The run the command line asks for: its sweep through :func:`run_sweep` (which finds the
    sweep's files before any work), or its instances and solvers through :func:`reproduce`."""
    if args.config is not None:
        try:
            sweep = load_sweep(args.config)
        except SweepError as exc:
            raise UsageError(str(exc)) from None
        return partial(run_sweep, sweep)
    dicom = []
    if args.dicom:
        opts, files = import_options(args)
        dicom = [DicomPatient(d, opts, files) for d in args.dicom]
    if args.instances:
        paths = instance_files(args.instances)
    elif args.patients or not dicom:
        paths = patient_files(args.patients or "all")
    else:
        paths = []
    return partial(reproduce, paths, solver_specs(args), seeds=(args.seed,), dicom=dicom)


def compare(argv: list[str], prog: str = "ckboo compare") -> int:
    args = compare_parser(prog).parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must reach the runner as KeyboardInterrupt, also where the shell started this
        # process with SIGINT ignored (a background job of a script)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        check_compare_args(args)
        if args.check_against is not None:
            check_reference(args.check_against)
        plan = _compare_plan(args)
    except (UsageError, SelectionError, ReferenceFolderError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    command = " ".join(["python compare.py" if prog == "compare.py" else prog, *argv])
    try:
        res = plan(out=args.out, fmo=not args.no_fmo, workers=args.workers,
                   fmo_workers=args.fmo_workers, scheduler=args.scheduler,
                   threads=args.threads, wall_cap_s=args.wall_cap, fresh=args.fresh,
                   progress=not args.no_progress, command=command)
    except (OutputDirError, OSError, SelectionError) as exc:  # an unusable --out, an unreachable
        # scheduler, a sweep naming a file that is not there
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    except Interrupted as exc:
        r = exc.result
        print(f"\n{prog}: interrupted: {r.finished} of {len({j.key for j in r.jobs})} jobs finished "
              f"and are kept in {Path(args.out) / 'jobs'}; run the same command again to resume "
              "(--fresh to start over)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:  # after the solving (plan quality, report): every job is stored
        print(f"\n{prog}: interrupted; the finished jobs are kept in {Path(args.out) / 'jobs'}; "
              "run the same command again to finish", file=sys.stderr)
        return EXIT_INTERRUPTED
    _print_reproduction(res, prog)
    if args.check_against is None:
        return res.exit_code
    return max(res.exit_code, _check_against(res.out, args.check_against, prog))


def _check_against(out: Path, reference: Path, prog: str) -> int:
    agreement = compare_results(out, reference)
    path = write_csv(agreement.rows, out / "check_against.csv")
    print(f"\ncheck against {reference}:\n{agreement.summary()}\n(every value: {path})")
    bad = agreement.differing
    if agreement.agrees:
        print(f"agrees with {reference}: every row identical or within tolerance")
        return 0
    print(f"{prog}: {len(bad)} value(s) differ from {reference}:", file=sys.stderr)
    for r in bad.head(40).itertuples():
        print(f"  {r.table} {r.instance} / {r.method}: {r.item}: ours {r.ours}, reference "
              f"{r.reference} ({r.verdict}; tolerance {r.tolerance})", file=sys.stderr)
    if len(bad) > 40:
        print(f"  ... and {len(bad) - 40} more in {path}", file=sys.stderr)
    return 1


def _print_reproduction(res: Reproduction, prog: str) -> None:
    for e in [*res.load_errors, *res.plan_errors.values()]:
        print(f"{prog}: error: {e}", file=sys.stderr)
    print(format_table1(res.table1))
    if res.table2 is not None and res.checks is not None and len(res.table2):
        checks = res.checks
        print("\n" + format_table2(res.table2))
        failed = checks[~checks["passed"]]
        print(f"\nclinical check: {len(checks) - len(failed)}/{len(checks)} constraints met"
              + "".join(f"\n  FAIL {r.instance} / {r.method}: {r.constraint} ({r.value:.2f})"
                        for r in failed.itertuples()))
    n_fig = len(res.info["files"]) - len(res.written)
    tables = [p.name for p in res.written if p.suffix == ".csv"]
    print(f"\nwrote {len(res.info['files'])} files to {res.out}: report.md, run.json, "
          + ", ".join(tables) + f" and {n_fig} figures"
          + f" ({res.info['wall_s']['total']:.0f} s; {res.computed} jobs solved, {res.reused} read "
            f"back from {res.out / 'jobs'})")
    for w in res.warnings:
        print(f"{prog}: warning: {w}", file=sys.stderr)
    n_failed = int((res.table1["status"] == "failed").sum())
    if res.exit_code:
        print(f"{prog}: {n_failed} job(s) failed, {len(res.plan_errors)} plan-quality error(s)",
              file=sys.stderr)


# ----- import-dicom -------------------------------------------------------------------------------
def import_dicom(argv: list[str], prog: str = "ckboo import-dicom") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Import a patient from a DICOM folder (one "
                                "CT series and its RTSTRUCT): build its dose matrix (cached per "
                                "user) and write its instance file. What the importer assumes: "
                                "ckboo/planning/dicom_import.py.")
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the instance file to write")
    p.add_argument("--name", default=None, help="the patient's name (default: the folder's)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_import_options(p)
    a = p.parse_args(argv)
    try:
        opts, files = import_options(a, a.name)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    try:
        imp = import_patient(a.folder, opts, paths=files, progress=not a.no_progress)
    except DicomImportError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    for w in imp.image.warnings:
        print(f"{prog}: warning: {w}", file=sys.stderr)
    img = imp.image
    path = save_instance(imp.instance, a.out)
    roles = ", ".join(f"{r} <- {' + '.join(n)}" for r, n in img.rois.items())
    print(f"{img.name}: CT {img.ct_shape[0]} x {img.ct_shape[1]} x {img.ct_shape[2]} -> grid "
          f"{' x '.join(map(str, img.phantom.shape))} (3 mm); Rx {img.prescription_gy:g} Gy; "
          f"protocol {img.protocol}; {imp.instance.n_nodes - 1} beam nodes\n  structures: {roles}"
          + (f"\n  left out: {', '.join(img.ignored)}" if img.ignored else "")
          + f"\nwrote {path}")
    return 0


# ----- export-dicom, generate, patients, train ----------------------------------------------------
def export_dicom(argv: list[str], prog: str = "ckboo export-dicom") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Export one method's plan as DICOM-RT (CT "
                                "series, RTSTRUCT, RTPLAN, RTDOSE): on a phantom patient, or on "
                                "an imported one (its instance file RESULTS/patients/NAME.json "
                                "says where its DICOM folder is; the plan keeps its frame of "
                                "reference).")
    p.add_argument("patient", help=f"a phantom ({', '.join(sorted(PATIENTS))}) or an imported "
                                   "patient's name")
    p.add_argument("--method", required=True, help="a method of RESULTS/table1.csv, e.g. ils")
    p.add_argument("--out", type=Path, required=True, help="folder for the DICOM files")
    p.add_argument("--results", type=Path, default=Path("results"),
                   help="the results folder whose table1.csv holds the plan (default: results)")
    a = p.parse_args(argv)
    try:
        seq = sequence_from_results(a.results, a.patient, a.method)
        if a.patient in PATIENTS:
            source = phantom_source(a.patient)
        else:
            inst_file = a.results / "patients" / f"{safe_component(a.patient)}.json"
            if not inst_file.is_file():
                raise ValueError(f"{a.patient} is no phantom patient and {inst_file} does not "
                                 "exist; an imported patient's plans are exported from the "
                                 "results folder its import wrote")
            source = source_for(a.patient, dict(load_instance(inst_file).extra))
        patient = source.data()
    except (OSError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_USAGE
    plan = FluenceOptimizer(patient, constraints=source.constraints).solve(seq)
    paths = export_plan(patient, plan, a.method, a.out)
    print(f"wrote {len(paths)} DICOM files to {a.out} ({len(seq)} beams, "
          f"{plan.total_mu:.0f} MU per fraction)")
    return 0


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is outside [{lo}, {hi}]")
        return v
    return parse


def generate(argv: list[str], prog: str = "ckboo generate") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Write a fixed instance set: validation or "
                                "test (the paper's distribution, seeded), or the held-out "
                                "generalization families. The shipped sets regenerate bit for bit.")
    p.add_argument("--set", choices=["validation", "test", "generalization", "nco-held-out"],
                   required=True, help="nco-held-out: the nco solver's held-out families "
                   "(instances/generalization) and the scale sets (instances/scale)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (generalization: default {GENERALIZATION_DIR})")
    p.add_argument("--size", type=_int_in(1, 100_000), default=None,
                   help=f"instances in the set, 1-100000 (default {SET_SIZE}; generalization: "
                        f"{FAMILY_SIZE} per family)")
    p.add_argument("--mode", choices=list(MODES), default="sphere",
                   help="validation/test: node layout (default sphere)")
    p.add_argument("--nodes", type=_int_in(2, MAX_NODES - 1), default=100,
                   help=f"validation/test: beam nodes per instance, 2-{MAX_NODES - 1} (default 100)")
    p.add_argument("--n-beams", type=_int_in(1, MAX_NODES - 2), default=25,
                   help="validation/test: beams to select, 1 to nodes - 1 (default 25)")
    a = p.parse_args(argv)
    if a.set == "nco-held-out":
        from ckboo.data.nco_family import NCO_HELD_OUT_DIR, SCALE_DIR, write_nco_sets

        held, scale = (a.out / "generalization", a.out / "scale") if a.out else (NCO_HELD_OUT_DIR, SCALE_DIR)
        paths = write_nco_sets(held, scale)
        print(f"wrote {len(paths)} instances to {held} and {scale}")
        return 0
    if a.set == "generalization":
        out = a.out or GENERALIZATION_DIR
        paths = write_generalization_suite(out, a.size or FAMILY_SIZE)
    else:
        if a.out is None:
            p.error("--out is required for --set validation/test")
        if a.n_beams >= a.nodes:
            p.error(f"--n-beams must be below --nodes ({a.n_beams} >= {a.nodes})")
        out = a.out
        cfg = GeneratorConfig(n_beam_nodes=a.nodes, n_beams=a.n_beams, mode=a.mode)
        paths = write_set(a.set, out, cfg, a.size or SET_SIZE)
    print(f"wrote {len(paths)} instances to {out}")
    return 0


def patients(argv: list[str], prog: str = "ckboo patients") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Build the phantom patients' dose matrices "
                                "(cached per user) and instance files (bit-identical to the shipped).")
    p.add_argument("--patients", default="all", help=f"all or NAME,... of {', '.join(PATIENTS)}")
    p.add_argument("--write", action="store_true", help="write the instance files to --out")
    p.add_argument("--out", type=Path, default=PATIENTS_DIR, help=f"default {PATIENTS_DIR}")
    p.add_argument("--no-cache", action="store_true", help="recompute the dose matrices")
    a = p.parse_args(argv)
    names = list(PATIENTS) if a.patients == "all" else [n.strip() for n in a.patients.split(",")]
    unknown = [n for n in names if n not in PATIENTS]
    if unknown:
        p.error(f"unknown patient(s) {unknown}; available: {', '.join(PATIENTS)}")
    for name in names:
        pat = load_patient(name, use_cache=not a.no_cache)
        inst = patient_instance(pat)
        nnz = pat.dose.primary.nnz + pat.dose.scatter.nnz
        print(f"{name}: {inst.n_nodes - 1} beams, {pat.dose.primary.shape[1]} beamlets, "
              f"{pat.voxel_index.size} voxels, {nnz / 1e6:.1f} M nonzeros, "
              f"dose {pat.build_seconds:.1f} s")
        if a.write:
            print(f"  wrote {save_instance(inst, a.out / f'{name}.json')}")
    return 0


def _train_dqn(argv: list[str], prog: str) -> int:
    from ckboo.training import train_dqn  # torch: loaded only when training, not for every command

    return train_dqn.main(argv, prog=prog)


def convert_checkpoint(argv: list[str], prog: str = "ckboo convert-checkpoint") -> int:
    from ckboo.core.checkpoint_file import CheckpointError, convert_legacy

    p = argparse.ArgumentParser(prog=prog, description=(
        "Rewrite an old pickled checkpoint (format ckboo-dqn/2) as tensors and JSON only. "
        "Reading the old file runs its pickle, which can execute any code: convert only a file "
        "whose origin you trust."))
    p.add_argument("src", type=Path, help="the old checkpoint")
    p.add_argument("dst", type=Path, help="the new checkpoint to write")
    p.add_argument("--trust-pickle", action="store_true",
                   help="required: you trust the file enough to let it run code once")
    args = p.parse_args(argv)
    if not args.trust_pickle:
        print(f"{prog}: error: reading {args.src} runs its pickle; pass --trust-pickle if you "
              "trust where it came from", file=sys.stderr)
        return EXIT_BAD_USAGE
    try:
        out = convert_legacy(args.src, args.dst)
    except CheckpointError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


def _train_nco(argv: list[str], prog: str) -> int:
    from ckboo.training import train_nco

    return train_nco.main(argv, prog=prog)


TRAINERS = {"dqn": _train_dqn, "nco": _train_nco}  # the learned solvers' training programs


def train(argv: list[str], prog: str = "ckboo train") -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in TRAINERS:
        known = ", ".join(TRAINERS)
        print(f"usage: {prog} SOLVER [options]   (SOLVER: {known}; {prog} SOLVER --help for its "
              "options)", file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"{prog}: error: no trainer for {argv[0]!r}; trainers: {known}", file=sys.stderr)
            return EXIT_BAD_USAGE
        return 0
    return TRAINERS[argv[0]](argv[1:], prog=f"{prog} {argv[0]}")


# name -> (what it does, the function that parses the rest of the command line and runs it)
COMMANDS: dict[str, tuple[str, Callable[..., int]]] = {
    "compare": ("run the solvers, fluence optimization, tables and report (= python compare.py)",
                compare),
    "import-dicom": ("import a patient from a DICOM CT + RTSTRUCT folder", import_dicom),
    "export-dicom": ("export a plan on a phantom patient as DICOM-RT", export_dicom),
    "train": ("train a learned solver (dqn, nco)", train),
    "convert-checkpoint": ("rewrite a trusted old pickled checkpoint as tensors and JSON only",
                           convert_checkpoint),
    "generate": ("write the validation, test or generalization instance sets", generate),
    "patients": ("build the phantom patients' dose matrices and instance files", patients),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        width = max(map(len, COMMANDS))
        lines = [f"  {name:<{width}}  {what}" for name, (what, _) in COMMANDS.items()]
        text = ("usage: ckboo COMMAND [options]   (ckboo COMMAND --help for its options)\n\n"
                "CyberKnife beam-orientation and trajectory optimization, compared reproducibly.\n\n"
                "commands:\n" + "\n".join(lines))
        bad = bool(argv) and argv[0] not in ("-h", "--help")
        print(text, file=sys.stderr if bad else sys.stdout)
        if bad:
            print(f"ckboo: error: unknown command {argv[0]!r}", file=sys.stderr)
            return EXIT_BAD_USAGE
        return 0 if argv else EXIT_BAD_USAGE
    return COMMANDS[argv[0]][1](argv[1:], prog=f"ckboo {argv[0]}")


def compare_main(argv: list[str] | None = None) -> int:
    """``python compare.py``: the compare subcommand under the design card's name."""
    return compare(sys.argv[1:] if argv is None else list(argv), prog="compare.py")
