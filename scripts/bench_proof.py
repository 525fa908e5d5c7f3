"""The paper's hour: branch and bound over the selection (:mod:`ckboo.bounds.beam_branch`) on
the three patients, from each one's best known plan in the committed main table; and the same
on validation instances, from their best_known.csv plans.

A timing study: ``--deadline-s`` (3,600 s, the paper's) is a wall-clock limit; the node budget
(``--max-nodes``) is the work limit that decides a result when it binds first. One JSON per
instance in ``results/bench/proof/`` (keyed by the instance's content, the incumbent, the
settings and the bounds' code: an interrupted run resumes at the next instance), then, per set,

- ``results/bench/proof_<set>.csv``: per instance the incumbent, the certified bound, the
  proven gap, status (``optimal``: within 0.01 %), nodes, leaves, depth, fixed beams, seconds,
  and how many regions of each kind the tree left (its JSON lists them: beams in, beams out,
  bound, kind);
- ``results/bench/proof_<set>_profile.csv``: the tree's bound and incumbent after each branching;
- ``results/bench/proof_<set>.png``: the proven gap against time.

    python scripts/bench_proof.py --workers 2
    python scripts/bench_proof.py --set validation --count 10 --deadline-s 600 --workers 2

``--instances a,b`` runs those only, and the tables hold those: the committed study ran one
process per instance list, two at once on 2 cores (``--instances patient2 --workers 1``, ...),
then read them back from the store into the tables (the same command over the lists at once).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ckboo.bounds.beam_branch import MAX_NODES, NODE_ITERATIONS, branch_and_bound  # noqa: E402
from ckboo.bounds.scs_sdp import SDP_ITERATIONS  # noqa: E402
from ckboo.core.atomic import write_text_atomic  # noqa: E402
from ckboo.core.code_version import cached_code_version  # noqa: E402
from ckboo.core.instance import load_instance  # noqa: E402
from ckboo.core.objective import evaluate  # noqa: E402
from ckboo.core.paths import INSTANCES_DIR  # noqa: E402
from ckboo.report.figures import save_figure  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO_ROOT / "results"
OUT = RESULTS_DIR / "bench"


def best_known_plans(table: Path = RESULTS_DIR / "table1.csv") -> dict[str, list[int]]:
    """Each instance's best sequence in the main table, or in a set's best_known.csv (least
    objective; ties: first row)."""
    t = pd.read_csv(table)
    t = t[t["objective"].notna() & t["sequence"].notna()]
    rows = t.loc[t.groupby("instance")["objective"].idxmin()]
    return {r.instance: [int(b) for b in str(r.sequence).split()] for r in rows.itertuples()}


def prove(path: Path, sequence: list[int], settings: dict, store: Path) -> dict:
    """One instance's search, or its stored result when the key matches."""
    inst = load_instance(path)
    key = hashlib.sha256(json.dumps([inst.content_hash, sequence, settings,
                                     cached_code_version("ckboo.bounds.beam_branch")]).encode()).hexdigest()
    f = store / f"{path.stem}.json"
    if f.exists():
        d = json.loads(f.read_text())
        if d.get("key") == key:
            return d
    deadline = time.perf_counter() + settings["deadline_s"]
    r = branch_and_bound(inst, sequence, root_iterations=settings["root_iterations"],
                         node_iterations=settings["node_iterations"], max_nodes=settings["max_nodes"],
                         deadline=deadline, workers=settings["workers"], progress=True)
    assert math.isclose(evaluate(inst, r.sequence).total, r.incumbent)
    d = {"key": key, "instance": path.stem, "incumbent": r.incumbent, "bound": r.bound,
         "gap_pct": 100 * r.gap, "status": r.status, "nodes": r.nodes, "open": r.open_nodes,
         "leaves": r.leaves, "max_depth": r.max_depth, "fixed_in": r.fixed_in,
         "fixed_out": r.fixed_out, "seconds": r.seconds,
         "sequence": " ".join(map(str, r.sequence)), "profile": r.profile,
         "regions": dict(sorted(Counter(why for *_, why in r.regions).items())),
         "tree": [[list(b_in), list(b_out), bound, why] for b_in, b_out, bound, why in r.regions]}
    write_text_atomic(f, json.dumps(d))
    return d


def plot(profile: pd.DataFrame, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, g in profile.groupby("instance"):
        ax.plot(g["t_s"], g["gap_pct"].clip(lower=1e-3), marker=".", ms=4, label=name)
    ax.axhline(0.01, color="k", lw=0.8, ls="--", label="0.01 % (proof)")
    ax.set(xlabel="seconds (2 cores)", ylabel="proven gap of the incumbent, % (1e-3: below)", yscale="log",
           title="Branch and bound over the selection")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", choices=("patients", "validation"), default="patients")
    ap.add_argument("--instances", default="", help="names (comma-separated); default: the set's")
    ap.add_argument("--count", type=int, default=10, help="validation: the first this many")
    ap.add_argument("--deadline-s", type=float, default=3600.0)
    ap.add_argument("--max-nodes", type=int, default=MAX_NODES)
    ap.add_argument("--root-iterations", type=int, default=SDP_ITERATIONS)
    ap.add_argument("--node-iterations", type=int, default=NODE_ITERATIONS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    settings = {"deadline_s": a.deadline_s, "max_nodes": a.max_nodes, "root_iterations": a.root_iterations,
                "node_iterations": a.node_iterations, "workers": a.workers}
    folder = INSTANCES_DIR / a.set
    if a.set == "patients":
        plans, names = best_known_plans(), ["patient1", "patient2", "patient3"]
    else:
        plans = best_known_plans(folder / "best_known.csv")
        names = [p.stem for p in sorted(folder.glob("val-*.json"))[:a.count]]
    names = a.instances.split(",") if a.instances else names
    store = a.out / "proof"
    store.mkdir(parents=True, exist_ok=True)
    rows, points = [], []
    for name in names:
        d = prove(folder / f"{name}.json", plans[name], settings, store)
        rows.append({**{k: v for k, v in d.items() if k not in ("key", "profile", "regions", "tree")},
                     **{f"regions_{w.replace(' ', '_')}": c for w, c in d["regions"].items()}})
        for t, nodes, bound, inc in d["profile"]:
            points.append({"instance": name, "t_s": t, "nodes": nodes, "bound": bound,
                           "incumbent": inc, "gap_pct": 100 * (inc - bound) / abs(inc)})
        print(f"{name}: {d['status']}, bound {d['bound']:.6f} of {d['incumbent']:.6f} "
              f"({d['gap_pct']:.4f} %), {d['nodes']} nodes, {d['seconds']:.0f} s", flush=True)
    write_text_atomic(a.out / f"proof_{a.set}.csv", pd.DataFrame(rows).to_csv(index=False))
    profile = pd.DataFrame(points)
    write_text_atomic(a.out / f"proof_{a.set}_profile.csv", profile.to_csv(index=False))
    if len(profile):
        plot(profile, a.out / f"proof_{a.set}.png")


if __name__ == "__main__":
    main()
