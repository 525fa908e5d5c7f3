"""Generalization benchmark of the learned solvers: held-out families, K, budgets, augmentation, threads.

    python scripts/bench_generalization.py [--workers 1] [--checkpoint solvers/checkpoints/dqn.pt]
        [--parts families,ksweep,budget,kicks,augment,threads]

``families``: every method at its default work budget on each held-out family of
``instances/generalization/`` (50 instances each, 20 in M-2000), on validation, test and each
patient; ``nco`` at its default decoding and ``nco (greedy)``, its own rollout alone. The
``nco_range`` column says whether a set is inside nco's training family (in-range) or one of the
sets it never saw the like of (held-out: its six families, heavy-tails and foreign-planner); per set
the mean objective, the mean gap to the best known, the share of instances where the method beats
the heuristic and how many rows carry a training-domain warning. Best known per instance = the
best of the folder's ``best_known.csv`` (``scripts/best_known.py``: ILS with stall 1,000, plus
CP-SAT where the exact benchmark found better) and every row of this benchmark.
-> ``results/bench/generalization.csv`` and ``generalization.png``.

``ksweep``: the validation node sets with K in {0, 0.001, 0.002, 0.005, 0.01, 0.02}: dqn vs the
heuristic. -> ``results/bench/k_sweep.csv``.

``budget``: dqn-search against heuristic-ls, both at a 0.2 s total wall-clock budget
(``--budget-s``; a timing study, so the one place a wall clock decides), on validation and every
family, serially, the two taking turns going first; dqn-search's rollout count k (1, 2, 4 or 8) is
chosen on validation.
-> ``results/bench/budget_0.2s.csv`` (``budget_<S>s.csv``).

``kicks``: the same comparison at equal search work instead of equal wall time: dqn-search
(its default k = 1, the greedy start alone, and k = 8 rollouts) against heuristic-ls, each
polishing its start with 0 (the first descent only), 10, 30 and 100 ILS kicks (``max_iterations``,
a work budget: the same answers on any machine). The rollouts are not kicks: the time columns
say what the learned start costs. Nothing is chosen here. -> ``results/bench/budget_kicks.csv``.

``augment``: greedy dqn over k views of each instance (``dqn`` with ``augment=k``, POMO's
instance augmentation) against the plain rollout and the heuristic. k is chosen on
validation among 1, 4, 8, 16, 32: the smallest whose mean gap to the best known is within 5 %
(the learned solver's target), else the best; every other set then runs at that k only (held out).
-> ``results/bench/dqn_augment.csv``.

``threads``: greedy inference time per 100-node validation instance (20 of them), idle and with
one busy-loop process beside it: the network's greedy rollout at the solver's one thread and at
torch's default, and the whole ``dqn`` solve a user calls (rollout, backtracking where needed and
the reorder, at the solver's own thread setting). Five interleaved blocks per configuration and
load (a drifting host then moves all alike), with the spread between blocks and the CPU steal
share (``/proc/stat``, Linux) during them. -> ``results/bench/dqn_threads.csv``.

Jobs go through the one runner with a job store under ``results/bench/generalization/jobs``
(not in git), so a rerun computes only what changed. ``--sets a,b`` reruns the families and
augment parts on those sets only and replaces their rows in the CSVs, keeping every other set's
(``ckboo.runner.bench``; augment still runs validation, where k is chosen): what a changed patient
needs, without hours of unchanged sets.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

import solvers  # noqa: F401
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.stop import Stop
from ckboo.core.threads import torch_threads
from ckboo.data.fingerprint import (
    current_best_known,
    fingerprint,
    instance_files,
    relative,
    table1_best_known,
)
from ckboo.data.nco_family import NCO_HELD_OUT_FAMILIES
from ckboo.report.figures import method_color, plt, save_figure
from ckboo.runner.bench import busy_loop, chosen_groups, merge_groups
from ckboo.runner.run import LoadedInstance, SolverSpec, load_all, make_jobs, run_jobs
from solvers.dqn import DEFAULT_CHECKPOINT, INFERENCE_THREADS, DqnGreedy

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

# nco's own greedy rollout (one start, no reorder) is a row of its own: its default decoding
# (one start and the reorder, solvers/nco.py) is the ``nco`` row
NCO_GREEDY = "nco (greedy)"
METHODS = ("dqn", "dqn-search", "nco", NCO_GREEDY, "nco-search", "heuristic", "heuristic-ls", "ils",
           "random")
# The sets outside nco's training family (ckboo.data.nco_family): its six held-out families, and
# two of dqn's that lie outside it in one parameter, heavy-tails (log-dose sigma 2.0) and
# foreign-planner (1.3; the family's is 0.2-1.2). Every other set is inside its ranges: the
# patients are in its dose pool, and dqn's M-300, N-40, K-0.05, forbidden-40 and dose-x30
# became in-range when the family grew to cover what the suite supports.
NCO_HELD_OUT_SETS = frozenset(NCO_HELD_OUT_FAMILIES) | {"heavy-tails", "foreign-planner"}
# the plain rollout of the same dqn rows (the paper's decoding), read from their extras: no
# extra solving, so the table shows the shipped decoding and the paper's side by side
ROLLOUT = "dqn (rollout)"
K_VALUES = (0.0, 0.001, 0.002, 0.005, 0.01, 0.02)
AUGMENT_K = (1, 4, 8, 16, 32)
AUGMENT_TARGET_GAP = 0.05
KICKS = (0, 10, 30, 100)
BENCH = RESULTS_DIR / "bench"


def sets() -> dict[str, Path]:
    """Each set's name and where its instance files are (a folder, or one patient's file)."""
    out = {"validation": INSTANCES_DIR / "validation", "test": INSTANCES_DIR / "test"}
    out.update({p.stem: p for p in sorted((INSTANCES_DIR / "patients").glob("*.json"))})
    for d in sorted(p for p in (INSTANCES_DIR / "generalization").iterdir() if p.is_dir()):
        out[d.name] = d
    return out


def search_sets() -> dict[str, Path]:
    """The sets the budget and kicks parts compare the searches on: validation (where k is
    chosen) and the held-out families."""
    return {n: w for n, w in sets().items() if not (n.startswith("patient") or n == "test")}


def best_known_file(files: list[Path]) -> dict[str, float]:
    """The set's best_known.csv, the rows that are current for its files only."""
    return current_best_known(files[0].parent / "best_known.csv")


def specs(ckpt: str, stop: Stop | None = None, methods=METHODS) -> list[SolverSpec]:
    """``ckpt`` is dqn's checkpoint (None: the shipped one); nco runs its shipped checkpoint."""
    stops = (stop,) if stop else ()
    out = []
    for m in methods:
        if m == NCO_GREEDY:
            out.append(SolverSpec("nco", {"starts": 1, "reorder": False}, stops, label=NCO_GREEDY))
        else:
            out.append(SolverSpec(m, {"checkpoint": ckpt} if m.startswith("dqn") else {}, stops))
    return out


def nco_range(name: str) -> str:
    """Whether a set lies inside nco's training family ("in-range") or not ("held-out")."""
    return "held-out" if name in NCO_HELD_OUT_SETS else "in-range"


def solve(items: list[LoadedInstance], sp: list[SolverSpec], workers: int, desc: str,
          alternate: bool = False) -> pd.DataFrame:
    """``alternate``: the solvers take turns going first, instance by instance. For a wall-clock
    comparison run serially: the first solve of an instance pays for its derived matrices
    (cached on the instance) and meets colder caches, and always the same solver paying it
    would bias the comparison."""
    if alternate:
        jobs = [j for k, it in enumerate(items)
                for j in make_jobs([it], sp if k % 2 == 0 else sp[::-1], [0], wall_cap_s=600.0)]
    else:
        jobs = make_jobs(items, sp, [0], wall_cap_s=600.0)
    res = run_jobs(jobs, BENCH / "generalization", workers=workers, desc=desc)
    rows = []
    for job, out in res.pairs():
        s = out.solution
        warned = bool(s is not None and s.extras.get("warnings"))
        rows.append({"instance": job.instance.name, "method": job.method,
                     "objective": s.objective if s is not None and s.objective is not None else np.nan,
                     "time_s": out.exec_time_s, "warned": warned})
        if job.method == "dqn" and s is not None and "rollout_objective" in s.extras:
            rows.append({**rows[-1], "method": ROLLOUT, "objective": float(s.extras["rollout_objective"]),
                         "time_s": np.nan})
    return pd.DataFrame(rows)


def table_methods(df: pd.DataFrame) -> tuple[str, ...]:
    """METHODS, and the dqn rows' plain rollout where they carry one."""
    return METHODS + ((ROLLOUT,) if (df["method"] == ROLLOUT).any() else ())


def families_part(ckpt: str, workers: int, methods=METHODS, only: list[str] | None = None
                  ) -> pd.DataFrame | None:
    out = []
    for name, where in sets().items():
        if only is not None and name not in only:
            continue
        files = instance_files(where)
        df = solve(load_all(files), specs(ckpt, methods=methods), workers, name)
        if tuple(methods) != METHODS:  # a partial run fills the job store only
            continue
        best = best_known_file(files)
        ref = df.groupby("instance")["objective"].min()
        ref = pd.Series({k: min(v, best.get(k, np.inf)) for k, v in ref.items()})
        heur = df[df["method"] == "heuristic"].set_index("instance")["objective"]
        for m in table_methods(df):
            part = df[df["method"] == m].set_index("instance")
            gap = part["objective"] / ref[part.index] - 1.0
            out.append({"set": name, "nco_range": nco_range(name), "method": m,
                        "n_instances": len(part),
                        "mean_objective": part["objective"].mean(), "mean_gap": gap.mean(),
                        "max_gap": gap.max(),
                        "beats_heuristic": float((part["objective"] < heur[part.index] - 1e-9).mean()),
                        "warned": int(part["warned"].sum()), "mean_time_s": part["time_s"].mean(),
                        "best_known_mean": ref[part.index].mean(),
                        "best_known_source": "best_known.csv + this table" if best else "this table",
                        "instances": relative(where), "instances_sha256": fingerprint(where)})
        row = {r["method"]: r for r in out if r["set"] == name}
        print(f"{name:<16} " + "  ".join(
            f"{m} {row[m]['mean_objective']:.3f} ({100 * row[m]['mean_gap']:+.1f}%)" for m in row))
    g = pd.DataFrame(out)
    g = merge_groups(BENCH / "generalization.csv", g, "set", "%.6g", keep_others=only is not None)
    plot(g, BENCH / "generalization.png")
    return g


def plot(g: pd.DataFrame, path: Path) -> None:
    names = list(dict.fromkeys(g["set"]))
    fig, ax = plt.subplots(figsize=(13, 4.8))
    methods = table_methods(g)
    w = 0.8 / len(methods)
    for k, m in enumerate(methods):
        part = g[g["method"] == m].set_index("set").reindex(names)
        rollout = m == ROLLOUT  # dqn's colour, hatched: the same rows, the paper's decoding
        ax.bar(np.arange(len(names)) + (k - len(methods) / 2 + 0.5) * w, 100 * part["mean_gap"], w,
               label=m, color=method_color("dqn" if rollout else m), hatch="//" if rollout else None,
               alpha=0.6 if rollout else 1.0)
    ax.axhline(5.0, color="k", lw=0.8, ls=":", label="5 % target (dqn)")
    ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right")
    ax.set_ylabel("mean gap to best known (%)")
    ax.set_yscale("symlog", linthresh=10)
    ax.legend(ncol=4, fontsize=8)
    ax.set_title("Held-out families, validation, test and patients (default work budgets)")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def ksweep_part(ckpt: str, workers: int) -> pd.DataFrame:
    base = load_all(instance_files(sets()["validation"]))
    rows = []
    for K in K_VALUES:
        items = [LoadedInstance(it.path, it.instance.with_changes(spread_K=K,
                                                                  name=f"{it.instance.name}-K{K}"))
                 for it in base]
        df = solve(items, specs(ckpt, methods=("dqn", "heuristic")), workers, f"K = {K}")
        piv = df.pivot(index="instance", columns="method", values="objective")
        rows.append({"K": K, "dqn": piv["dqn"].mean(), "heuristic": piv["heuristic"].mean(),
                     "dqn_rollout": piv[ROLLOUT].mean() if ROLLOUT in piv else np.nan,
                     "dqn_wins": int((piv["dqn"] < piv["heuristic"] - 1e-9).sum()), "n": len(piv),
                     "dqn_warned": int(df[df["method"] == "dqn"]["warned"].sum())})
        print(f"K = {K:<6} dqn {rows[-1]['dqn']:.4f}  heuristic {rows[-1]['heuristic']:.4f}  "
              f"dqn wins {rows[-1]['dqn_wins']}/{len(piv)}")
    k = pd.DataFrame(rows)
    write_text_atomic(BENCH / "k_sweep.csv", k.to_csv(index=False, float_format="%.6g"))
    return k


def budget_part(ckpt: str, seconds: float = 0.2, ks=(1, 2, 4, 8)) -> pd.DataFrame:
    """Serial on purpose: a wall-clock budget is only meaningful on an otherwise idle machine.
    dqn-search's rollout count k is chosen on validation (the mean at this budget) among ``ks``,
    then used on every family."""
    stop = Stop(time_limit_s=seconds)
    tag = f"{seconds:g} s"
    val = load_all(instance_files(sets()["validation"]))
    by_k = {}
    for k in ks:
        df = solve(val, [SolverSpec("dqn-search", params={"checkpoint": ckpt, "k": k}, stops=(stop,))],
                   1, f"{tag}: validation, k = {k}")
        by_k[k] = df["objective"].mean()
        print(f"{tag} validation dqn-search k = {k}: {by_k[k]:.4f}")
    k_best = min(by_k, key=by_k.get)
    rows = []
    for name, where in search_sets().items():
        files = instance_files(where)
        sp = [SolverSpec("dqn-search", params={"checkpoint": ckpt, "k": k_best}, stops=(stop,)),
              SolverSpec("heuristic-ls", stops=(stop,))]
        df = solve(load_all(files), sp, 1, f"{tag}: {name}", alternate=True)
        piv = df.pivot(index="instance", columns="method", values="objective")
        rows.append({"set": name, "k": k_best, "dqn-search": piv["dqn-search"].mean(),
                     "heuristic-ls": piv["heuristic-ls"].mean(),
                     "dqn_search_wins": int((piv["dqn-search"] < piv["heuristic-ls"] - 1e-9).sum()),
                     "n": len(piv), "dqn_search_unsolved": int(piv["dqn-search"].isna().sum())})
        print(f"{tag} {name:<16} dqn-search (k = {k_best}) {rows[-1]['dqn-search']:.4f}  heuristic-ls "
              f"{rows[-1]['heuristic-ls']:.4f}  wins {rows[-1]['dqn_search_wins']}/{len(piv)}")
    b = pd.DataFrame(rows)
    write_text_atomic(BENCH / f"budget_{seconds:g}s.csv", b.to_csv(index=False, float_format="%.6g"))
    return b


def kicks_part(ckpt: str, workers: int, kicks=KICKS) -> pd.DataFrame:
    """dqn-search against heuristic-ls at equal polish work (ILS kicks), on validation and every
    family: where, in search work, the learned start stops paying."""
    rows = []
    for name, where in search_sets().items():
        items = load_all(instance_files(where))
        for n_kicks in kicks:
            stop = Stop(max_iterations=n_kicks)
            sp = [SolverSpec("dqn-search", params={"checkpoint": ckpt}, stops=(stop,)),
                  SolverSpec("dqn-search", params={"checkpoint": ckpt, "k": 8}, stops=(stop,),
                             label="dqn-search k=8"),
                  SolverSpec("heuristic-ls", stops=(stop,))]
            df = solve(items, sp, workers, f"kicks {n_kicks}: {name}")
            obj = df.pivot(index="instance", columns="method", values="objective")
            sec = df.pivot(index="instance", columns="method", values="time_s").median()
            hls = obj["heuristic-ls"]
            row = {"set": name, "kicks": n_kicks, "n": len(obj), "heuristic-ls": hls.mean()}
            for m, tag in (("dqn-search", "dqn_search"), ("dqn-search k=8", "dqn_search_k8")):
                row[m] = obj[m].mean()
                row[f"{tag}_wins"] = int((obj[m] < hls - 1e-9).sum())
                row[f"{tag}_below"] = bool(obj[m].mean() < hls.mean())
                row[f"{tag}_median_time_s"] = sec[m]
            row["heuristic_ls_median_time_s"] = sec["heuristic-ls"]
            rows.append(row)
            print(f"kicks {n_kicks:>3} {name:<16} heuristic-ls {row['heuristic-ls']:.4f}  dqn-search "
                  f"{row['dqn-search']:.4f} (wins {row['dqn_search_wins']}/{len(obj)})  k=8 "
                  f"{row['dqn-search k=8']:.4f} (wins {row['dqn_search_k8_wins']}/{len(obj)})")
    out = pd.DataFrame(rows)
    write_text_atomic(BENCH / "budget_kicks.csv", out.to_csv(index=False, float_format="%.6g"))
    return out


def augment_part(ckpt: str, workers: int, only: list[str] | None = None) -> pd.DataFrame:
    """k chosen on validation, then measured once on every held-out set."""
    def run_set(name: str, ks) -> pd.DataFrame:
        files = instance_files(sets()[name])
        sp = [SolverSpec("dqn", params={"checkpoint": ckpt, "augment": k}, label=f"dqn x{k}")
              for k in ks]
        df = solve(load_all(files), sp + [SolverSpec("heuristic")], workers, f"augment: {name}")
        df["k"] = [int(m[5:]) if m.startswith("dqn x") else 0 for m in df["method"]]
        best = best_known_file(files) or table1_best_known(RESULTS_DIR / "table1.csv", files)
        ref = df.groupby("instance")["objective"].min()
        df["ref"] = [min(ref[i], best.get(i, np.inf)) for i in df["instance"]]
        df["gap"] = df["objective"] / df["ref"] - 1.0
        return df

    val = run_set("validation", AUGMENT_K)
    gaps = {k: float(val[val["k"] == k]["gap"].mean()) for k in AUGMENT_K}
    within = [k for k in AUGMENT_K if gaps[k] <= AUGMENT_TARGET_GAP]
    k_best = within[0] if within else min(gaps, key=gaps.get)
    print("augment, validation gap by k: " + ", ".join(f"{k}: {100 * g:.2f} %" for k, g in gaps.items())
          + f" -> k = {k_best}")
    rows = []
    for name in sets():
        if only is not None and name not in only and name != "validation":
            continue
        df = val if name == "validation" else run_set(name, sorted({1, k_best}))
        heur = df[df["method"] == "heuristic"].set_index("instance")["objective"]
        for k in (AUGMENT_K if name == "validation" else sorted({1, k_best})):
            part = df[df["k"] == k].set_index("instance")
            rows.append({"set": name, "k": k, "chosen": k == k_best, "n": len(part),
                         "mean": part["objective"].mean(), "gap_pct": 100 * part["gap"].mean(),
                         "max_gap_pct": 100 * part["gap"].max(),
                         "heuristic_mean": heur.mean(),
                         "below_heuristic": bool(part["objective"].mean() < heur.mean()),
                         "wins_vs_heuristic": int((part["objective"] < heur[part.index] - 1e-9).sum()),
                         "median_time_s": part["time_s"].median()})
        print(f"augment {name:<16} " + "  ".join(
            f"k={r['k']}: {r['mean']:.4f} ({r['gap_pct']:.2f} %)" for r in rows if r["set"] == name)
            + f"  heuristic {heur.mean():.4f}")
    out = pd.DataFrame(rows)
    path = BENCH / "dqn_augment.csv"
    if only is not None and "validation" not in only:  # validation only chose k: its rows stay
        old = pd.read_csv(path) if path.exists() else pd.DataFrame(columns=["k", "chosen"])
        was = sorted(old.loc[old["chosen"].astype(str) == "True", "k"].unique())
        if was != [k_best]:
            raise SystemExit(f"{path}: validation now chooses k = {k_best}, the file's rows were "
                             f"measured at k = {was}; rerun every set (no --sets)")
        out = out[out["set"] != "validation"]
    return merge_groups(path, out, "set", "%.6g", keep_others=only is not None)


THREAD_REPEATS = 5  # blocks per (load, configuration), interleaved


def cpu_steal_jiffies() -> tuple[int, int] | None:
    """(steal, total) CPU jiffies of the whole machine since boot, from Linux's /proc/stat;
    None elsewhere. Steal is time a virtual machine's CPUs were runnable but the hypervisor ran
    something else: the part of a slow timing that no setting inside the machine explains."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    values = [int(v) for v in fields[1:]]
    return values[7], sum(values[:8])


def threads_part(ckpt: str, repeats: int = THREAD_REPEATS) -> pd.DataFrame:
    """Each configuration (what x torch threads) x load is timed in ``repeats`` blocks of the
    same 20 instances, the blocks interleaved (load A's configurations, then load B's, then A's
    again, ...), so that a host whose speed drifts over minutes moves every configuration alike
    instead of whichever ran first or last. A row: the median over all its timings, the 10th
    and 90th percentiles, the lowest and highest block median (the drift between blocks) and
    the CPU steal share during its blocks."""
    import torch  # this part alone needs torch in this process

    from ckboo.rl.checkpoint import load_checkpoint
    from ckboo.rl.policy import greedy_decode

    net, _ = load_checkpoint(ckpt or DEFAULT_CHECKPOINT)
    solver = DqnGreedy(ckpt)
    insts = [load_instance(p) for p in instance_files(sets()["validation"])[:20]]
    default = torch.get_num_threads()

    def block(run, threads: int) -> tuple[list[float], tuple[int, int] | None]:
        before = cpu_steal_jiffies()
        with torch_threads(threads):
            run(insts[0])  # warm-up
            ts = []
            for inst in insts:
                t0 = time.perf_counter()
                run(inst)
                ts.append(time.perf_counter() - t0)
        after = cpu_steal_jiffies()
        steal = None if before is None or after is None else (after[0] - before[0], after[1] - before[1])
        return ts, steal

    counts = sorted({INFERENCE_THREADS, default})
    timed = [("greedy rollout", lambda inst: greedy_decode(net, [inst]), counts),
             # the solver sets its own thread count inside solve: the caller's setting is moot
             ("dqn solve", solver.solve, [INFERENCE_THREADS])]
    configs = [(what, fn, threads) for what, fn, counts in timed for threads in counts]
    loads = ("idle", "one busy-loop process")
    times: dict[tuple, list[list[float]]] = {}
    steal: dict[tuple, list[int]] = {}
    for _ in tqdm(range(repeats), desc="thread blocks"):
        for load in loads:
            with busy_loop(load != "idle"):
                for what, fn, threads in configs:
                    ts, st = block(fn, threads)
                    times.setdefault((load, what, threads), []).append(ts)
                    if st is not None:
                        acc = steal.setdefault((load, what, threads), [0, 0])
                        acc[0], acc[1] = acc[0] + st[0], acc[1] + st[1]
    rows = []
    for (load, what, threads), blocks in times.items():
        flat = np.concatenate(blocks)
        medians = [float(np.median(b)) for b in blocks]
        st = steal.get((load, what, threads))
        rows.append({"load": load, "what": what, "torch_threads": threads,
                     "median_s": float(np.median(flat)), "p10_s": float(np.percentile(flat, 10)),
                     "p90_s": float(np.percentile(flat, 90)), "timings": int(flat.size),
                     "block_median_min_s": min(medians), "block_median_max_s": max(medians),
                     "cpu_steal_pct": 100.0 * st[0] / st[1] if st and st[1] else float("nan")})
        r = rows[-1]
        print(f"{what}, {load}, {threads} thread(s): median {r['median_s']:.4f} s "
              f"(blocks {r['block_median_min_s']:.4f}-{r['block_median_max_s']:.4f}, "
              f"steal {r['cpu_steal_pct']:.1f} %)")
    t = pd.DataFrame(rows)
    write_text_atomic(BENCH / "dqn_threads.csv", t.to_csv(index=False, float_format="%.6g"))
    return t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, help=f"default: the shipped {DEFAULT_CHECKPOINT.name}")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--parts", default="families,ksweep,budget,kicks,augment,threads")
    p.add_argument("--budget-s", type=float, default=0.2,
                   help="budget part: the total wall-clock budget of both solvers (seconds)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="families part only: run a subset (fills the job store, writes no table)")
    p.add_argument("--sets", default=None,
                   help="families and augment parts: only these sets (NAME,...); their rows "
                        "replace those in the CSVs, the other sets' stay")
    a = p.parse_args()
    try:
        only = chosen_groups(a.sets, list(sets()), "--sets")
    except ValueError as exc:
        p.error(str(exc))
    parts = [x.strip() for x in a.parts.split(",") if x.strip()]
    unknown = set(parts) - {"families", "ksweep", "budget", "kicks", "augment", "threads"}
    if unknown:
        raise SystemExit(f"bench_generalization: unknown part(s) {sorted(unknown)}")
    try:
        Stop(time_limit_s=a.budget_s)
    except ValueError as exc:  # before any part runs
        p.error(f"--budget-s: {exc}")
    if "threads" in parts:
        threads_part(a.checkpoint)
    if "families" in parts:
        families_part(a.checkpoint, a.workers, tuple(m for m in a.methods.split(",") if m), only)
    if "ksweep" in parts:
        ksweep_part(a.checkpoint, a.workers)
    if "budget" in parts:
        budget_part(a.checkpoint, a.budget_s)
    if "kicks" in parts:
        kicks_part(a.checkpoint, a.workers)
    if "augment" in parts:
        augment_part(a.checkpoint, a.workers, only)


if __name__ == "__main__":
    main()
