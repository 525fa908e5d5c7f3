"""Fuzz the instance loader: mutated instance files through ``load_instance`` and a solver.

Every file must either load into an instance the solver answers with a valid status, or be
refused with an :class:`~ckboo.core.instance.InstanceError`; anything else is a bug, printed with
the seed that reproduces it. Counts go to stdout and, with ``--out``, to a CSV.

    python scripts/fuzz_instances.py --count 10000               # loader + heuristic
    python scripts/fuzz_instances.py --count 300 --solvers all --bases tiny   # every solver
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import sys
import tempfile
import time
import traceback
from pathlib import Path

from tqdm import tqdm

import solvers  # noqa: F401  (registers every solver)
from ckboo.core.atomic import write_text_atomic
from ckboo.core.instance import InstanceError, load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.core.registry import make_solver, solver_names
from ckboo.core.solution import STATUSES
from ckboo.core.threads import set_job_threads
from ckboo.data.fuzz import TINY, mutated_file

VALIDATION_DIR = INSTANCES_DIR / "validation"


def check_one(raw: bytes, path: Path, solver_objs: dict) -> str:
    """'refused' or 'loaded:<statuses>'; raises on a bug (any other exception)."""
    path.write_bytes(raw)
    try:
        inst = load_instance(path)
    except InstanceError:
        return "refused"
    statuses = []
    for name, solver in solver_objs.items():
        sol = solver.solve(inst, solver.default_stop, seed=0)
        if sol.status not in STATUSES:
            raise AssertionError(f"{name}: status {sol.status!r}")
        statuses.append(sol.status)
    return "loaded:" + ",".join(sorted(set(statuses)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solvers", default="heuristic", help="comma-separated, or 'all'")
    ap.add_argument("--bases", default="tiny,val-000",
                    help="instances to mutate, in turn: 'tiny' (5 nodes, every optional field) and "
                         "validation instance names")
    ap.add_argument("--out", type=Path, help="write the counts as CSV here")
    a = ap.parse_args(argv)
    names = solver_names() if a.solvers == "all" else [s.strip() for s in a.solvers.split(",")]
    set_job_threads(1)
    solver_objs = {n: make_solver(n) for n in names if n != "clinical"}
    bases = [TINY if b == "tiny" else json.loads((VALIDATION_DIR / f"{b}.json").read_text())
             for b in (v.strip() for v in a.bases.split(","))]
    counts: collections.Counter[str] = collections.Counter()
    bugs: list[str] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mutated.json"
        for k in tqdm(range(a.count), desc="fuzz", unit="file"):
            rng = random.Random(a.seed * 1_000_003 + k)
            raw = mutated_file(bases[k % len(bases)], rng)
            try:
                counts[check_one(raw, path, solver_objs)] += 1
            except Exception as exc:  # a bug: record and go on
                counts["exception"] += 1
                bugs.append(f"file {k} (seed {a.seed}): {type(exc).__name__}: {exc}\n"
                            + traceback.format_exc(limit=-3))
    wall = time.perf_counter() - t0
    print(f"{a.count} mutated files through the loader + {', '.join(solver_objs)} in {wall:.0f} s")
    for key, v in sorted(counts.items()):
        print(f"  {key:40s} {v:6d}")
    for b in bugs[:10]:
        print(b, file=sys.stderr)
    if a.out:
        lines = ["outcome,count"] + [f"{k},{v}" for k, v in sorted(counts.items())]
        write_text_atomic(a.out, "\n".join(lines) + "\n")
    print(f"exceptions other than InstanceError: {counts['exception']}")
    return 1 if counts["exception"] else 0


if __name__ == "__main__":
    sys.exit(main())
