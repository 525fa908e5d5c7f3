"""The pair LP bound against the other certified bounds: proven gaps on the patients and the first
validation instances, the anytime profile of its triangle-cut loop, and the Shor SDP on top.

Targets: proven gap <= 5 % on each patient within 600 s on 2 cores; mean proven
gap <= 8 % on 10 validation instances at 600 s; the default (seconds) <= 12 % on the patients.

    python scripts/bench_pair_lp.py                       # results/bench/pair_lp.csv
    python scripts/bench_pair_lp.py --validation 3 --validation-triangle-rounds 40
    python scripts/bench_pair_lp.py --instances patient1   # its rows replaced, the others kept

Per instance: the best known objective (instances/validation/best_known.csv, the patients'
best row of results/table1.csv), the solver-free bound (QCR), CP-SAT's bound after 600 s where
results/bench/exact600 or results/bench/bounds_summary.csv has it, the plain pair LP (what every
table reports) and the LP after rounds of triangle cuts (the 600 s procedure), with times.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ckboo.bounds.pair_lp import pair_lp_bound, sdp_bound
from ckboo.bounds.solver_free import instance_bound
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.fingerprint import table1_best_known
from ckboo.runner.bench import chosen_groups, merge_groups

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench" / "pair_lp.csv"
PROFILE = RESULTS_DIR / "bench" / "pair_lp_profile.csv"
TIME_LIMIT_S = 600.0


def references() -> tuple[dict[str, float], dict[str, float]]:
    """(best known objective, CP-SAT 600 s bound) per instance name."""
    best, cpsat = {}, {}
    bk = pd.read_csv(INSTANCES_DIR / "validation" / "best_known.csv")
    best.update(zip(bk.instance, bk.objective, strict=True))
    patients = sorted((INSTANCES_DIR / "patients").glob("*.json"))
    for name, value in table1_best_known(RESULTS_DIR / "table1.csv", patients).items():
        best.setdefault(name, value)
    summary = RESULTS_DIR / "bench" / "bounds_summary.csv"
    if summary.exists():
        s = pd.read_csv(summary)
        cpsat.update(zip(s.instance, s.bound, strict=True))
    exact = RESULTS_DIR / "bench" / "exact600" / "table1.csv"
    if exact.exists():
        e = pd.read_csv(exact, keep_default_na=False, na_values=[""])
        e = e[e.method == "cpsat-600s"]
        for r in e.itertuples():
            b = json.loads(r.extras or "{}").get("bound")
            if b is not None:
                cpsat[r.instance] = float(b)
    return best, cpsat


def markdown(df: pd.DataFrame) -> str:
    """The README's table: proven gap of each bound against the best known objective."""
    def pct(v: float) -> str:
        return "" if pd.isna(v) else f"{100 * v:.1f} %"

    lines = ["| instance | best known | QCR | CP-SAT 600 s | pair LP (s) | + triangle cuts (s) "
             "| + Shor SDP (s) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in df.itertuples():
        tri = (f"{pct(r.gap_triangles)} ({r.triangles_s:.0f})"
               if "gap_triangles" in df.columns and pd.notna(r.gap_triangles) else "")
        sdp = (f"{pct(r.gap_sdp)} ({r.sdp_s:.0f})"
               if "gap_sdp" in df.columns and pd.notna(r.gap_sdp) else "")
        lines.append(f"| {r.instance} | {r.best_known:.4f} | {pct(r.gap_qcr)} | {pct(r.gap_cpsat_600s)} "
                     f"| {pct(r.gap_pair_lp)} ({r.pair_lp_s:.1f}) | {tri} | {sdp} |")
    return "\n".join(lines) + "\n"


def plot(df: pd.DataFrame, prof: pd.DataFrame) -> None:
    """Bound against time per patient, the best known objective above it: the anytime picture
    (``results/bench/pair_lp.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(prof["instance"].unique())
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        r = df[df.instance == name].iloc[0]
        tri = prof[(prof.instance == name) & (prof.procedure == "pair LP + triangles")]
        ax.step(tri.seconds, tri.bound, where="post", label="pair LP + triangle cuts")
        sdp = prof[(prof.instance == name) & (prof.procedure == "pair LP + Shor SDP")]
        ax.plot(sdp.seconds, sdp.bound, "s", label="pair LP + Shor SDP")
        ax.axhline(r.best_known, color="k", lw=1, label="best known objective")
        if pd.notna(r.cpsat_600s):
            ax.axhline(r.cpsat_600s, color="grey", ls=":", label="CP-SAT bound, 600 s")
        ax.axhline(r.qcr, color="grey", ls="--", lw=0.8, label="QCR bound")
        ax.set_title(name)
        ax.set_xlabel("seconds (one thread)")
        ax.set_xlim(0, max(TIME_LIMIT_S / 2, float(prof.seconds.max()) * 1.05))
    axes[0][0].set_ylabel("objective / certified bound")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(OUT.with_suffix(".png"), dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--validation", type=int, default=10, help="first K validation instances")
    ap.add_argument("--triangle-rounds", type=int, default=40, help="on the patients")
    ap.add_argument("--validation-triangle-rounds", type=int, default=0)
    ap.add_argument("--sdp", default="patient1,patient2,patient3",
                    help="instances that also get the Shor SDP bound (minutes each); '' for none")
    ap.add_argument("--instances", default=None,
                    help="only these (NAME,...); their rows replace those in the CSVs")
    a = ap.parse_args(argv)
    best, cpsat = references()
    items = [(f"patient{k}", INSTANCES_DIR / "patients" / f"patient{k}.json", a.triangle_rounds)
             for k in (1, 2, 3)]
    items += [(f"val-{k:03d}", INSTANCES_DIR / "validation" / f"val-{k:03d}.json",
               a.validation_triangle_rounds) for k in range(a.validation)]
    try:
        only = chosen_groups(a.instances, [name for name, _, _ in items], "--instances")
    except ValueError as exc:
        ap.error(str(exc))
    if only is not None:
        items = [it for it in items if it[0] in only]
    rows, profile = [], []
    for name, path, rounds in tqdm(items, desc="pair LP bounds", unit="instance"):
        inst = load_instance(path)
        ref = best[name]
        t0 = time.perf_counter()
        q = instance_bound(inst)
        tq = time.perf_counter() - t0
        t0 = time.perf_counter()
        lp = pair_lp_bound(inst)
        tl = time.perf_counter() - t0
        row = {"instance": name, "best_known": ref, "qcr": q.value, "qcr_s": tq,
               "cpsat_600s": cpsat.get(name, float("nan")), "pair_lp": lp.value, "pair_lp_s": tl}
        if rounds:
            t0 = time.perf_counter()
            tri = pair_lp_bound(inst, triangle_rounds=rounds, deadline=t0 + TIME_LIMIT_S)
            row.update(triangles=tri.value, triangles_s=time.perf_counter() - t0,
                       triangle_rounds=tri.detail.get("triangle_rounds"), cuts=tri.detail.get("cuts"))
            for k, (sec, v) in enumerate(tri.detail.get("profile", [])):
                profile.append({"instance": name, "procedure": "pair LP + triangles", "round": k,
                                "seconds": sec, "bound": v, "gap": (ref - v) / ref})
        if name in a.sdp.split(","):
            t0 = time.perf_counter()
            sdp = sdp_bound(inst)
            row.update(sdp=sdp.value, sdp_s=time.perf_counter() - t0, sdp_status=sdp.detail.get("status"))
            profile.append({"instance": name, "procedure": "pair LP + Shor SDP", "round": 0,
                            "seconds": row["sdp_s"], "bound": sdp.value, "gap": (ref - sdp.value) / ref})
        for col in ("qcr", "cpsat_600s", "pair_lp", "triangles", "sdp"):
            if col in row:
                row[f"gap_{col}"] = (ref - row[col]) / ref
        rows.append(row)
    df = pd.DataFrame(rows)
    df = merge_groups(OUT, df, "instance", "%.6g", keep_others=only is not None)
    if profile:
        prof = pd.DataFrame(profile)
        prof = merge_groups(PROFILE, prof, "instance", "%.6g", keep_others=only is not None)
        plot(df, prof)
    write_text_atomic(OUT.with_suffix(".md"), markdown(df))
    pd.set_option("display.width", 200)
    print(df.to_string(index=False))
    v = df[df.instance.str.startswith("val")]
    if len(v):
        print(f"validation: mean proven gap, pair LP {100 * v.gap_pair_lp.mean():.2f} % "
              f"(QCR {100 * v.gap_qcr.mean():.2f} %)")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
