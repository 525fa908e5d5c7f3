"""Anytime profile of the exact solver: incumbent and proven lower bound against time.

A timing study (wall-clock limits, as the issue asks): ``cpsat`` with ``profile=True`` on the
three patients and the first validation instances, through the one runner and a job store
(``results/bench/bounds/jobs``: an interrupted run resumes). Writes

- ``results/bench/bounds.csv``: one row per event (seconds since the solve started, the best
  incumbent and the best bound so far, both in objective units, and the proven gap);
- ``results/bench/bounds_summary.csv``: gap at 10 / 60 / 600 s per instance;
- ``results/bench/bounds.png``: the picture a Gurobi user expects, one panel per instance.

The first bound events are the certified bounds computed before the search (the QCR /
combinatorial bound of ``ckboo/bounds/solver_free.py``, the pair LP and, from 300 s limits on, its Shor SDP
in ``ckboo/bounds/pair_lp.py``); the best is CP-SAT's objective cut, and their reduced costs fix
variables against the warm start. Later events are CP-SAT's own, on that reduced model.

    python scripts/bench_bounds.py --patients-limit 600 --validation 10 --validation-limit 60 \
        --workers 2 --threads 1

``--instances patient1`` reruns those instances only and replaces their rows in both CSVs,
keeping the others' (``ckboo.runner.bench``).

``--methods`` is the other study: every method of certified bound at its work budget
(:func:`ckboo.bounds.profile.bound_profile`: solver-free, pair LP, its triangle rounds, the SCS
SDP round by round) on the patients, the first 10 validation instances and the first 5 of each
held-out family, against the best known objective; above 160 beams (M-300, M-2000) also the
pair LP and the SDP over the sparse layout. ``--sets M-300,M-2000`` reruns those sets only and
replaces their rows in bound_methods.csv. One JSON per instance in
``results/bench/bound_methods/`` (keyed by the instance's content and the bounds' code: an
interrupted run resumes), then

- ``results/bench/bound_methods.csv``: one row per point (set, instance, method, seconds, work,
  certified value, best known, proven gap of the best known);
- ``results/bench/bound_methods_summary.csv``: per set and method, the mean and worst gap at
  the work budget and the mean seconds it took;
- ``results/bench/bound_methods.png``: the gap against time, one panel per set group.

    python scripts/bench_bounds.py --methods --workers 2
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import pandas as pd  # noqa: E402

from ckboo.core.atomic import write_text_atomic  # noqa: E402
from ckboo.core.instance import load_instance  # noqa: E402
from ckboo.core.paths import INSTANCES_DIR  # noqa: E402
from ckboo.core.stop import Stop  # noqa: E402
from ckboo.report.figures import save_figure  # noqa: E402
from ckboo.runner.bench import chosen_groups, merge_groups  # noqa: E402
from ckboo.runner.run import (  # noqa: E402
    LoadedInstance,
    SolverSpec,
    make_jobs,
    run_jobs,  # noqa: E402
)

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench"
CHECKPOINTS_S = (10.0, 60.0, 600.0)


def profile_rows(name: str, limit: float, events: list) -> list[dict]:
    rows, inc, bnd = [], math.inf, -math.inf
    for t, what, v in events:
        if what == "incumbent":
            inc = min(inc, v)
        else:
            bnd = max(bnd, v)
        gap = (inc - bnd) / inc if math.isfinite(inc) and math.isfinite(bnd) else math.nan
        rows.append({"instance": name, "time_limit_s": limit, "t_s": t, "event": what,
                     "value": v, "incumbent": inc, "bound": bnd, "gap": max(0.0, gap)
                     if not math.isnan(gap) else gap})
    return rows


def plot(df: pd.DataFrame, summary: pd.DataFrame, path: Path) -> Path:
    """One panel per instance: best incumbent and best bound against time, each carried to
    the run's time limit (the last event is where the search stopped improving, not where it
    stopped)."""
    limits = dict(zip(summary["instance"], summary["time_limit_s"], strict=True))
    names = list(dict.fromkeys(df["instance"]))
    cols = min(4, len(names))
    n_rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(n_rows, cols, figsize=(4 * cols, 3 * n_rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        ev = df[df["instance"] == name]
        end = float(limits.get(name, ev["t_s"].max()))
        t = [*ev["t_s"], end]
        ax.step(t, [*ev["incumbent"], ev["incumbent"].iloc[-1]], where="post", label="incumbent")
        ax.step(t, [*ev["bound"], ev["bound"].iloc[-1]], where="post", label="proven bound")
        ax.set_xscale("log")
        ax.set_xlim(1.0, end)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_title(f"{name}: gap {100 * ev['gap'].iloc[-1]:.1f} % at {end:g} s", fontsize=9)
        ax.set_xlabel("seconds (log)")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


METHOD_FAMILY_SIZE = 5


def _patients_best_known() -> dict[str, float]:
    """The patients have no best_known.csv: the best objective of the committed main table."""
    t = pd.read_csv(RESULTS_DIR / "table1.csv")
    return t.groupby("instance")["objective"].min().to_dict()


def method_instances(validation: int) -> list[tuple[str, Path, float]]:
    """(set, instance file, best known objective) for the methods study."""
    out = []
    pb = _patients_best_known()
    for p in sorted((INSTANCES_DIR / "patients").glob("*.json")):
        out.append(("patients", p, float(pb[p.stem])))
    sets = [("validation", INSTANCES_DIR / "validation", validation)]
    sets += [(d.name, d, METHOD_FAMILY_SIZE)
             for d in sorted((INSTANCES_DIR / "generalization").iterdir()) if d.is_dir()]
    for name, folder, k in sets:
        best = pd.read_csv(folder / "best_known.csv").set_index("instance")["objective"]
        for p in sorted(p for p in folder.glob("*.json"))[:k]:
            out.append((name, p, float(best[p.stem])))
    return out


def _profile_one(path: Path, store: Path) -> list[dict]:
    """The profile of one instance, read from ``store`` while its key holds, else computed and
    written there atomically (so a killed run loses at most the instances in flight)."""
    import hashlib
    import json

    from ckboo.bounds.profile import bound_profile
    from ckboo.core.code_version import cached_code_version
    from ckboo.core.threads import blas_limit

    inst = load_instance(path)
    key = hashlib.sha256((inst.content_hash + cached_code_version("ckboo.bounds.profile")).encode())
    f = store / f"{path.stem}.json"
    try:
        d = json.loads(f.read_text())
        if d["key"] == key.hexdigest():
            return d["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    blas_limit(1)
    rows = bound_profile(inst)
    write_text_atomic(f, json.dumps({"key": key.hexdigest(), "rows": rows}))
    return rows


def methods_study(a: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    items = method_instances(a.validation)
    try:
        only = chosen_groups(a.sets, list(dict.fromkeys(s for s, _, _ in items)), "--sets")
    except ValueError as exc:
        raise SystemExit(f"bench_bounds.py: {exc}") from None
    if only is not None:
        items = [it for it in items if it[0] in only]
    store = a.out / "bound_methods"
    store.mkdir(parents=True, exist_ok=True)
    rows = []
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        futures = [(s, p, best, pool.submit(_profile_one, p, store)) for s, p, best in items]
        for s, p, best, fut in tqdm(futures, desc="bound methods", unit="instance"):
            for r in fut.result():
                gap = (best - r["value"]) / best if math.isfinite(r["value"]) else math.nan
                rows.append({"set": s, "instance": p.stem, **r, "best_known": best,
                             "gap": max(0.0, gap) if not math.isnan(gap) else gap})
    df = merge_groups(a.out / "bound_methods.csv", pd.DataFrame(rows), "set", "%.6g",
                      keep_others=only is not None)
    summarize_methods(df, a.out)
    return 0


def summarize_methods(df: pd.DataFrame, out: Path) -> pd.DataFrame:
    """bound_methods_summary.csv and the figure from the points (``--methods --plot-only``
    redoes this from bound_methods.csv): per set and method the mean and worst gap at the work
    budget over the instances where the method builds its model (``built`` of ``instances``),
    and the mean seconds it took there."""
    keys = ["set", "instance", "method"]
    last = df.groupby(keys, sort=False).tail(1)
    last = last.assign(t_s=df.groupby(keys, sort=False)["t_s"].max().values)
    built = last["gap"].notna()
    last = last.assign(t_s=last["t_s"].where(built))
    sm = (last.groupby(["set", "method"], sort=False)
          .agg(instances=("instance", "count"), built=("gap", "count"), mean_gap=("gap", "mean"),
               worst_gap=("gap", "max"), mean_s=("t_s", "mean")).reset_index())
    write_text_atomic(out / "bound_methods_summary.csv", sm.to_csv(index=False, float_format="%.6g"))
    plot_methods(df, out / "bound_methods.png")
    print(sm.to_string(index=False))
    return sm


def plot_methods(df: pd.DataFrame, path: Path) -> Path:
    """Proven gap of the best known against seconds, one thin line per instance and method,
    one panel per group of sets (patients, validation, the held-out families)."""
    groups = [("patients", df["set"] == "patients"), ("validation", df["set"] == "validation"),
              ("held-out families (5 each)", ~df["set"].isin(["patients", "validation"]))]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), squeeze=False)
    colors = dict(zip(df["method"].unique(), plt.rcParams["axes.prop_cycle"].by_key()["color"],
                      strict=False))
    for ax, (title, mask) in zip(axes.flat, groups, strict=True):
        sub = df[mask & df["gap"].notna()]
        for (_, method), ev in sub.groupby(["instance", "method"], sort=False):
            ax.plot(ev["t_s"].clip(lower=0.01), 100 * ev["gap"].clip(lower=1e-4), marker=".",
                    lw=0.8, ms=3, color=colors[method], alpha=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("seconds (log), one core")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    axes.flat[0].set_ylabel("proven gap of the best known, %")
    for m, c in colors.items():
        axes.flat[0].plot([], [], color=c, label=m)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--patients-limit", type=float, default=600.0)
    ap.add_argument("--validation", type=int, default=10, help="how many validation instances")
    ap.add_argument("--validation-limit", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--workers", type=int, default=1, help="jobs at once (local processes)")
    ap.add_argument("--threads", type=int, default=None, help="threads per job")
    ap.add_argument("--plot-only", action="store_true", help="redraw bounds.png from the CSVs")
    ap.add_argument("--instances", default=None,
                    help="only these (NAME,...); their rows replace those in the CSVs")
    ap.add_argument("--methods", action="store_true",
                    help="every method of bound at its work budget (see the docstring)")
    ap.add_argument("--sets", default=None,
                    help="--methods: only these sets (patients, validation, family names; "
                    "comma-separated); their rows replace those in bound_methods.csv")
    a = ap.parse_args(argv)
    if a.methods and a.plot_only:
        summarize_methods(pd.read_csv(a.out / "bound_methods.csv"), a.out)
        return 0
    if a.methods:
        return methods_study(a)
    if a.plot_only:
        plot(pd.read_csv(a.out / "bounds.csv"), pd.read_csv(a.out / "bounds_summary.csv"),
             a.out / "bounds.png")
        return 0
    groups = [(sorted((INSTANCES_DIR / "patients").glob("*.json")), a.patients_limit),
              (sorted((INSTANCES_DIR / "validation").glob("val-*.json"))[: a.validation],
               a.validation_limit)]
    try:
        only = chosen_groups(a.instances, [p.stem for paths, _ in groups for p in paths], "--instances")
    except ValueError as exc:
        ap.error(str(exc))
    if only is not None:
        groups = [([p for p in paths if p.stem in only], limit) for paths, limit in groups]
    rows, final = [], []
    for paths, limit in groups:
        if not paths:
            continue
        items = [LoadedInstance(p, load_instance(p)) for p in paths]
        spec = SolverSpec("cpsat", params={"profile": True}, stops=(Stop(time_limit_s=limit),))
        res = run_jobs(make_jobs(items, [spec], (0,)), a.out / "bounds", workers=a.workers,
                       threads=a.threads, desc=f"cpsat {limit:g} s")
        for job, out in res.pairs():
            sol = out.solution
            if sol is None:
                continue
            rows += profile_rows(job.instance.name, limit, sol.extras.get("profile", []))
            final.append({"instance": job.instance.name, "time_limit_s": limit,
                          "objective": sol.objective, "bound": sol.extras.get("bound", math.nan),
                          "gap": sol.extras.get("gap", math.nan), "status": sol.status})
    df = pd.DataFrame(rows)
    df = merge_groups(a.out / "bounds.csv", df, "instance", "%.6g", keep_others=only is not None)
    summary = []
    for r in final:
        ev = df[df["instance"] == r["instance"]]
        at = {f"gap_{int(c)}s": float(ev[ev["t_s"] <= c]["gap"].iloc[-1]) if (ev["t_s"] <= c).any()
              else math.nan for c in CHECKPOINTS_S if c <= r["time_limit_s"]}
        summary.append({**r, **at})
    sm = pd.DataFrame(summary)
    sm = merge_groups(a.out / "bounds_summary.csv", sm, "instance", "%.6g",
                      keep_others=only is not None)
    plot(df, sm, a.out / "bounds.png")
    print(sm.to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
