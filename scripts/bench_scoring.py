"""What the two-resolution dose scoring changes in the plan metrics (ckboo/planning/scoring.py).

For each patient's ILS plan in results/table1.csv: optimize the fluence on the dose matrix as
shipped (3 mm within 40 mm of the PTV, 6 mm beyond), then recompute the same plan (same beamlet
weights) on every scanned 3 mm voxel, and compare the Table 2 metrics of the two.

    python scripts/bench_scoring.py          # results/bench/scoring.csv (about 2 min a patient)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ckboo.planning.dose_engine import BeamGeometry, BeamModel, DensityGrid, beam_dose, local_density
from ckboo.planning.dvh import oar_metrics, target_metrics
from ckboo.planning.fmo import FluenceOptimizer
from ckboo.planning.patients import OARS, PATIENTS, load_patient, shape_field
from ckboo.runner.bench import merge_groups

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

OUT = RESULTS_DIR / "bench" / "scoring.csv"


def full_resolution_dose(patient, plan, cols) -> tuple[np.ndarray, np.ndarray]:
    """The plan's dose (Gy) on every scanned 3 mm voxel, and those voxels' flat indices."""
    ph = patient.phantom
    voxels = np.flatnonzero((ph.masks["Body"] & ph.in_scan()).ravel())
    centers = ph.voxel_centers()
    points = centers[voxels]
    grid = DensityGrid(ph.density, ph.origin, ph.spacing)
    local = local_density(grid).ravel()[voxels]
    ptv = centers[ph.masks["Target"].ravel()]
    beam_nodes = [i for i in range(patient.nodes.coords.shape[0]) if i != patient.nodes.home]
    dm = patient.dose
    weights = dict(zip(cols, plan.weights, strict=True))
    dose = np.zeros(voxels.size)
    for b in tqdm(sorted(set(dm.beamlet_beam[cols])), desc=f"full grid {patient.name}",
                  unit="beam", leave=False):
        src = patient.nodes.coords[beam_nodes[b]]
        rects = shape_field(ptv, src, patient.isocenter, ph.spacing)
        prim, rows, vals = beam_dose(grid, points, local,
                                     BeamGeometry(src, patient.isocenter, rects), BeamModel())
        mine = np.flatnonzero(dm.beamlet_beam == b)
        w = np.array([weights[c] for c in mine])
        dose += prim @ w
        dose[rows] += vals * w.mean()
    return dose / 100.0, voxels


def metrics_full(patient, dose: np.ndarray, voxels: np.ndarray) -> dict[tuple[str, str], float]:
    ph = patient.phantom
    pos = np.full(ph.density.size, -1)
    pos[voxels] = np.arange(voxels.size)

    def of(mask):
        r = pos[np.flatnonzero(mask.ravel())]
        return dose[r[r >= 0]]

    out = {("Target", k): v for k, v in target_metrics(of(ph.masks["Target"])).items()}
    for s in OARS:
        out.update({(s, k): v for k, v in oar_metrics(of(ph.masks[s])).items()})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", default=",".join(PATIENTS))
    ap.add_argument("--method", default="ils")
    a = ap.parse_args(argv)
    t1 = pd.read_csv(RESULTS_DIR / "table1.csv", keep_default_na=False)
    rows = []
    for name in a.patients.split(","):
        seq = t1[(t1["instance"] == name) & (t1["method"] == a.method)]["sequence"].iloc[0]
        patient = load_patient(name, progress=False)
        opt = FluenceOptimizer(patient)
        plan = opt.solve([int(v) for v in seq.split()])
        cols, _ = opt.beam_columns(plan.beams)
        shipped = opt.metrics(plan.dose_gy)
        dose, voxels = full_resolution_dose(patient, plan, cols)
        full = metrics_full(patient, dose, voxels)
        for key, v in full.items():
            rows.append({"patient": name, "method": a.method, "structure": key[0],
                         "metric": key[1], "two_resolution": shipped[key], "full_3mm": v,
                         "difference": shipped[key] - v})
    df = merge_groups(OUT, pd.DataFrame(rows), "patient", "%.5g")  # others' rows kept
    df["abs"] = df["difference"].abs()
    print(df.sort_values("abs", ascending=False).head(15).to_string(index=False))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
