"""The ``nco`` solver's decoding settings and architectures, on the validation set only.

    python scripts/bench_nco.py decoding [--checkpoint PATH]       # -> results/bench/nco_decoding.csv
    python scripts/bench_nco.py architecture A.pt B.pt [...]        # -> results/bench/nco_architecture.csv

``decoding``: each candidate setting (starts x reorder) on the 100 validation instances through
the runner (objectives: mean gap to the best known, share below the heuristic), and its solve
time on 20 of them, on one core idle and beside one busy-loop process (a timing study, labelled
so: medians over 3 interleaved blocks), plus the greedy decode at 1,000 nodes, N = 50 (the 20
scale-validation instances). The default of ``solvers/nco.py`` is the lowest mean gap among the
settings whose median is <= 0.1 s idle and <= 0.2 s beside the busy loop (the time targets);
the script prints which.

``architecture``: the same greedy measurements for several checkpoints (the heavy decoder and the
light one, trained on the same labels for the same updates), with their training logs' last row.
Nothing held out is read.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.registry import make_solver
from ckboo.runner.bench import busy_loop
from ckboo.runner.run import SolverSpec, instance_files, load_all, make_jobs, run_jobs

REPO_ROOT = Path(__file__).resolve().parents[1]
BENCH = REPO_ROOT / "results" / "bench"
SETTINGS = [(1, False), (1, True), (2, False), (2, True), (4, False), (4, True), (8, True)]
TIME_TARGET_IDLE_S, TIME_TARGET_BUSY_S = 0.1, 0.2


def best_known(folder: Path) -> dict[str, float]:
    t = pd.read_csv(folder / "best_known.csv")
    return dict(zip(t["instance"], t["objective"], strict=True))


def objectives(specs: list[SolverSpec], folder: Path, store: Path) -> pd.DataFrame:
    items = load_all(instance_files(str(folder)))
    res = run_jobs(make_jobs(items, specs, [0], wall_cap_s=600.0), store, workers=1, threads=1,
                   desc=f"{folder.name}")
    rows = [{"instance": j.instance.name, "method": j.method, "objective": o.solution.objective}
            for j, o in res.pairs() if o.solution is not None]
    return pd.DataFrame(rows)


def timings(solvers: dict[str, object], insts: list, repeats: int = 3) -> dict[tuple[str, str], float]:
    """Median solve seconds per (method, load), blocks interleaved across loads and methods."""
    times: dict[tuple[str, str], list[float]] = {}
    for _ in tqdm(range(repeats), desc="timing blocks"):
        for load in ("idle", "busy"):
            with busy_loop(load == "busy"):
                for name, solver in solvers.items():
                    solver.solve(insts[0], seed=0)  # warm-up
                    for inst in insts:
                        t0 = time.perf_counter()
                        solver.solve(inst, seed=0)
                        times.setdefault((name, load), []).append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def label(starts: int, reorder: bool) -> str:
    return f"nco starts={starts}" + (" reorder" if reorder else "")


def decoding(checkpoint: str | None) -> pd.DataFrame:
    val = INSTANCES_DIR / "validation"
    params = [{"starts": s, "reorder": r, **({"checkpoint": checkpoint} if checkpoint else {})}
              for s, r in SETTINGS]
    specs = [SolverSpec("nco", p, label=label(p["starts"], p["reorder"])) for p in params]
    specs.append(SolverSpec("heuristic", {}, label="heuristic"))
    obj = objectives(specs, val, BENCH / "nco")
    ref = best_known(val)
    obj["gap_pct"] = 100 * (obj["objective"] / obj["instance"].map(ref) - 1)
    heur = obj[obj.method == "heuristic"].set_index("instance")["objective"]
    insts = [load_instance(p) for p in instance_files(str(val))[:20]]
    solvers = {sp.label: make_solver("nco", **sp.params) for sp in specs[:-1]}
    t = timings(solvers, insts)
    scale = [load_instance(p) for p in instance_files(str(INSTANCES_DIR / "scale" / "scale-validation"))]
    greedy = make_solver("nco", starts=1, reorder=False,
                         **({"checkpoint": checkpoint} if checkpoint else {}))
    greedy.solve(scale[0], seed=0)
    t1000 = []
    for inst in tqdm(scale, desc="1,000 nodes"):
        t0 = time.perf_counter()
        greedy.solve(inst, seed=0)
        t1000.append(time.perf_counter() - t0)
    rows = []
    for sp in specs[:-1]:
        g = obj[obj.method == sp.label].set_index("instance")
        rows.append({"method": sp.label, "starts": sp.params["starts"], "reorder": sp.params["reorder"],
                     "val_gap_pct": g["gap_pct"].mean(),
                     "below_heuristic_pct": 100 * float((g["objective"] < heur[g.index]).mean()),
                     "median_s_idle": t[(sp.label, "idle")], "median_s_busy": t[(sp.label, "busy")],
                     "meets_time": t[(sp.label, "idle")] <= TIME_TARGET_IDLE_S
                     and t[(sp.label, "busy")] <= TIME_TARGET_BUSY_S})
    out = pd.DataFrame(rows)
    out["greedy_1000_median_s"] = float(np.median(t1000))
    write_text_atomic(BENCH / "nco_decoding.csv", out.to_csv(index=False, float_format="%.6g"))
    print(out.to_string(index=False))
    ok = out[out.meets_time]
    if len(ok):
        best = ok.sort_values(["val_gap_pct", "median_s_idle"]).iloc[0]
        print(f"default (lowest validation gap within the time targets): {best['method']}")
    return out


def architecture(checkpoints: list[str]) -> pd.DataFrame:
    from ckboo.nco.checkpoint import load_nco

    val = INSTANCES_DIR / "validation"
    ref = best_known(val)
    greedy = {"starts": 1, "reorder": False}
    specs = []
    for c in checkpoints:
        name = Path(c).parent.name
        specs += [SolverSpec("nco", {"checkpoint": c, **greedy}, label=f"{name} greedy"),
                  SolverSpec("nco", {"checkpoint": c}, label=f"{name} default")]
    obj = objectives(specs, val, BENCH / "nco")
    obj["gap_pct"] = 100 * (obj["objective"] / obj["instance"].map(ref) - 1)
    gap = obj.groupby("method")["gap_pct"].mean()
    greedy_specs = {sp.label: make_solver("nco", **sp.params) for sp in specs[::2]}
    insts = [load_instance(p) for p in instance_files(str(val))[:20]]
    t = timings(greedy_specs, insts, repeats=1)
    scale = [load_instance(p) for p in instance_files(str(INSTANCES_DIR / "scale" / "scale-validation"))[:5]]
    t1000 = timings(greedy_specs, scale, repeats=1)
    rows = []
    for c in checkpoints:
        name = Path(c).parent.name
        net, meta = load_nco(c)
        last = (meta.get("log") or [{}])[-1]
        rows.append({"run": name, "decoder": net.cfg.decoder,
                     "greedy_val_gap_pct": gap[f"{name} greedy"],
                     "default_val_gap_pct": gap[f"{name} default"],
                     "greedy_median_s_100": t[(f"{name} greedy", "idle")],
                     "greedy_median_s_1000": t1000[(f"{name} greedy", "idle")],
                     "best_updates": meta.get("updates"), "log_updates": last.get("updates"),
                     "train_s": last.get("time_s"),
                     "family_val_gap_pct": meta.get("family_val_gap_pct")})
    out = pd.DataFrame(rows)
    write_text_atomic(BENCH / "nco_architecture.csv", out.to_csv(index=False, float_format="%.6g"))
    print(out.to_string(index=False))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="part", required=True)
    d = sub.add_parser("decoding")
    d.add_argument("--checkpoint", default=None)
    a = sub.add_parser("architecture")
    a.add_argument("checkpoints", nargs="+")
    args = p.parse_args()
    if args.part == "decoding":
        decoding(args.checkpoint)
    else:
        architecture(args.checkpoints)


if __name__ == "__main__":
    main()
