"""Is a plan the same on another CPU or core count? The fluence optimization of one patient's
plans, each run in a fresh process under another BLAS setting, against the default.

OpenBLAS can be told to run another CPU's kernels (``OPENBLAS_CORETYPE``), so one machine can
stand in for others: Sandybridge (AVX), Haswell (AVX2, what ckboo pins on x86-64 with AVX2:
``ckboo/core/blas.py``) and the machine's own. Each row: the setting, which kernel and threads
threadpoolctl saw, and how far the plans' per-voxel doses and Table 2 values are from the
default run's.

Target: with the pin on (the default), the plans are bit-identical whatever OPENBLAS_NUM_THREADS
says; only turning the pin off and choosing another kernel changes them.

    python scripts/bench_reproducibility.py            # results/bench/reproducibility.csv
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from ckboo.runner.bench import merge_groups

REPO_ROOT = Path(__file__).resolve().parents[1]
OUT = REPO_ROOT / "results" / "bench" / "reproducibility.csv"

SETTINGS = {  # name -> environment
    "default (pinned, 1 FMO thread)": {},
    "OPENBLAS_NUM_THREADS=2": {"OPENBLAS_NUM_THREADS": "2"},
    "OPENBLAS_NUM_THREADS=1": {"OPENBLAS_NUM_THREADS": "1"},
    "pin off, native kernel": {"CKBOO_KERNELS": "native"},
    "pin off, Sandybridge kernel": {"CKBOO_KERNELS": "native",
                                    "OPENBLAS_CORETYPE": "Sandybridge"},
    "pin off, Sandybridge, FMO on 2 threads": {"CKBOO_KERNELS": "native",
                                               "OPENBLAS_CORETYPE": "Sandybridge",
                                               "BENCH_FMO_ANY_THREADS": "1"},
}

# BENCH_FMO_ANY_THREADS: the fluence optimization without its one-thread BLAS block (what it was)
_CHILD = """
import contextlib, json, os, sys
import numpy as np
from pathlib import Path
import ckboo
from ckboo.core.blas import blas_kernels
from ckboo.planning import fmo
from ckboo.planning.patients import load_patient
from ckboo.planning.dicom_export import sequence_from_results
if os.environ.get("BENCH_FMO_ANY_THREADS"):
    fmo.blas_threads = lambda n: contextlib.nullcontext()
name, methods, out = sys.argv[1], sys.argv[2].split(","), Path(sys.argv[3])
pat = load_patient(name, progress=False)
opt = fmo.FluenceOptimizer(pat)
metrics = {}
for m in methods:
    seq = sequence_from_results(Path(sys.argv[4]), name, m)
    plan = opt.solve(seq)
    np.save(out / f"{m}.npy", plan.dose_gy)
    metrics[m] = {f"{s} {k}": v for (s, k), v in opt.metrics(plan.dose_gy).items()}
print(json.dumps({"kernels": blas_kernels(), "metrics": metrics}))
"""


def run(env: dict[str, str], patient: str, methods: list[str], work: Path) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    pinned = ("OPENBLAS_", "CKBOO_KERNELS", "NPY_DISABLE")  # this process's pin, not the child's
    full = {k: v for k, v in os.environ.items() if not k.startswith(pinned)}
    full.update(env)
    done = subprocess.run([sys.executable, "-c", _CHILD, patient, ",".join(methods), str(work),
                           str(REPO_ROOT / "results")], capture_output=True, text=True,
                          env=full, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patient", default="patient1")
    ap.add_argument("--methods", default="ils,heuristic")
    a = ap.parse_args()
    methods = a.methods.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = None
        for k, (name, env) in enumerate(SETTINGS.items()):
            got = run(env, a.patient, methods, Path(tmp) / str(k))
            if base is None:
                base = (Path(tmp) / "0", got)
            kern = ", ".join(sorted({f"{b['kernel']} x{b['threads']}" for b in got["kernels"]}))
            for m in methods:
                d0 = np.load(base[0] / f"{m}.npy")
                d1 = np.load(Path(tmp) / str(k) / f"{m}.npy")
                m0, m1 = base[1]["metrics"][m], got["metrics"][m]
                gap = max(abs(m1[i] - m0[i]) for i in m0)
                rows.append({"setting": name, "blas": kern, "plan": f"{a.patient} {m}",
                             "bit_identical": bool(np.array_equal(d0, d1)),
                             "max_dose_diff_gy": float(np.abs(d1 - d0).max()),
                             "max_table2_diff": float(gap)})
                print(rows[-1], flush=True)
    df = pd.DataFrame(rows)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    df = merge_groups(OUT, df, "plan", "%.6g")  # a run on some patients keeps the others' rows
    print(df.to_string())
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
