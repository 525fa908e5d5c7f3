"""DICOM in, measured: each phantom patient exported and imported again, a 512 x 512 x 150 CT, and
two polygon fillers.

Targets (2 cores):
- round trip, each patient: node set identical, per-beam dose scores within 2 %, the ILS
  objective within 1 % of the phantom's, Table 2 of the phantom's ILS plan within 1 Gy / 1
  percentage point;
- a 512 x 512 x 150 CT + RTSTRUCT (patient1 resampled to 0.98 mm pixels) read in <= 30 s and
  <= 4 GB peak memory (the import alone, in its own process: the dose matrix is not built).

    python scripts/bench_dicom_import.py                 # results/bench/dicom_import.csv
    python scripts/bench_dicom_import.py --patients patient1 --skip-large

The polygon fillers: matplotlib's ``Path.contains_points`` (the importer's) and, where
scikit-image is installed, its ``polygon2mask``, each on patient1's RTSTRUCT at the 3 mm voxel
centres, against the phantom's own masks (voxels that differ) and timed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pydicom
from tqdm import tqdm

import solvers  # noqa: F401  (registers every solver)
from ckboo.core.registry import make_solver, solver_class
from ckboo.planning.dicom_export import export_plan, sequence_from_results
from ckboo.planning.dicom_import import ImportOptions, import_patient, read_dicom
from ckboo.planning.fmo import FluenceOptimizer
from ckboo.planning.patients import PATIENTS, load_patient, patient_instance
from ckboo.report.provenance import cpu_model
from ckboo.runner.bench import merge_groups

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO_ROOT / "results"
OUT = RESULTS_DIR / "bench" / "dicom_import.csv"
TOL_GY, TOL_POINTS = 1.0, 1.0


def _metric_gap(a: dict, b: dict) -> tuple[float, float, str]:
    """Largest |difference| of the Gy metrics and of the % metrics, and where the Gy one is."""
    gy, pts, where = 0.0, 0.0, ""
    for k, v in a.items():
        if k not in b or k[1] in ("R100", "R50", "Rx_isodose"):
            continue
        d = abs(float(b[k]) - float(v))
        if k[1].startswith("V"):
            pts = max(pts, d)
        elif d > gy:
            gy, where = d, f"{k[0]} {k[1]}"
    return gy, pts, where


def round_trip(name: str, work: Path) -> dict:
    case = PATIENTS[name]
    phantom = load_patient(name, progress=False)
    seq = sequence_from_results(RESULTS_DIR, name, "ils")
    opt = FluenceOptimizer(phantom)
    plan = opt.solve(seq)
    folder = work / name
    t0 = time.perf_counter()
    export_plan(phantom, plan, "ils", folder)
    t_export = time.perf_counter() - t0
    t0 = time.perf_counter()
    imp = import_patient(folder, ImportOptions(n_nodes=case.n_beams_nodes,
                                               node_phase=case.node_phase), progress=False)
    t_import = time.perf_counter() - t0
    a, b = patient_instance(phantom), imp.instance
    score_gap = max(float(np.max(np.abs(np.asarray(b.dose[k])[1:] / np.asarray(v)[1:] - 1)))
                    for k, v in a.dose.items())
    ils = solver_class("ils")
    obj_a = make_solver("ils").solve(a, ils.default_stop, 0).objective
    obj_b = make_solver("ils").solve(b, ils.default_stop, 0).objective
    opt_b = FluenceOptimizer(imp.patient, constraints=imp.constraints)
    plan_b = opt_b.solve(seq)
    gy, pts, where = _metric_gap(opt.metrics(plan.dose_gy), opt_b.metrics(plan_b.dose_gy))
    return {"case": f"round trip {name}", "nodes_identical": bool(np.array_equal(a.coords, b.coords)),
            "dose_score_max_rel_diff": score_gap,
            "ils_objective_phantom": obj_a, "ils_objective_imported": obj_b,
            "ils_objective_rel_diff": abs(obj_b / obj_a - 1),
            "table2_max_gy_diff": gy, "table2_max_gy_diff_at": where,
            "table2_max_points_diff": pts,
            "met": bool(np.array_equal(a.coords, b.coords) and score_gap <= 0.02
                        and abs(obj_b / obj_a - 1) <= 0.01 and gy <= TOL_GY and pts <= TOL_POINTS),
            "export_s": t_export, "import_and_dose_s": t_import,
            "ct_slices": imp.image.ct_files}


def make_large_ct(src: Path, dst: Path, pixels: int = 512, fov_mm: float = 500.0,
                  n_slices: int = 150) -> Path:
    """A clinical-size CT of the same patient: ``pixels`` x ``pixels`` over ``fov_mm``, the
    middle ``n_slices`` slices of the exported one (3 mm apart), HU interpolated; the RTSTRUCT
    and RTPLAN copied (same frame of reference)."""
    from scipy.ndimage import map_coordinates

    dst.mkdir(parents=True, exist_ok=True)
    cts = sorted(src.glob("CT.*.dcm"), key=lambda p: float(pydicom.dcmread(
        p, stop_before_pixels=True).ImagePositionPatient[2]))
    mid = len(cts) // 2
    chosen = cts[mid - n_slices // 2: mid - n_slices // 2 + n_slices]
    step = fov_mm / pixels
    for k, p in enumerate(tqdm(chosen, desc="large CT", unit="slice", leave=False)):
        ds = pydicom.dcmread(p)
        img = ds.pixel_array.astype(np.float64)
        x0, y0 = float(ds.ImagePositionPatient[0]), float(ds.ImagePositionPatient[1])
        sp = float(ds.PixelSpacing[0])
        cx = x0 + sp * (img.shape[1] - 1) / 2
        cy = y0 + sp * (img.shape[0] - 1) / 2
        new = -fov_mm / 2 + step / 2 + step * np.arange(pixels)
        yy, xx = np.meshgrid(cy + new, cx + new, indexing="ij")
        out = map_coordinates(img, [(yy - y0) / sp, (xx - x0) / sp], order=1, mode="constant",
                              cval=-1024.0)
        ds.Rows = ds.Columns = pixels
        ds.PixelSpacing = [step, step]
        ds.ImagePositionPatient = [cx - fov_mm / 2 + step / 2, cy - fov_mm / 2 + step / 2,
                                   float(ds.ImagePositionPatient[2])]
        ds.PixelData = np.round(out).astype(np.int16).tobytes()
        ds.save_as(dst / f"CT.{k + 1:04d}.dcm")
    for name in ("RTSTRUCT.dcm", "RTPLAN.dcm"):
        shutil.copy(src / name, dst / name)
    return dst


# the peak from /proc (VmHWM): ru_maxrss survives execve and would report this parent's
_CHILD = """
import json, sys, time
t0 = time.perf_counter()
from ckboo.planning.dicom_import import read_dicom
img = read_dicom(sys.argv[1])
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0].split()[1]
print(json.dumps({"seconds": time.perf_counter() - t0, "shape": list(img.phantom.shape),
                  "peak_rss_mb": int(hwm) / 1024}))
"""


def large_ct(work: Path) -> dict:
    src = work / "patient1"
    if not (src / "RTSTRUCT.dcm").is_file():
        raise SystemExit("the large CT is made from patient1's round trip: run it first")
    big = make_large_ct(src, work / "large")
    done = subprocess.run([sys.executable, "-c", _CHILD, str(big)], capture_output=True,
                          text=True, check=True)
    got = json.loads(done.stdout.strip().splitlines()[-1])
    return {"case": "large CT 512 x 512 x 150", "import_s": got["seconds"],
            "peak_rss_mb": got["peak_rss_mb"], "grid": " x ".join(map(str, got["shape"])),
            "met": bool(got["seconds"] <= 30 and got["peak_rss_mb"] <= 4096)}


def fillers(work: Path) -> list[dict]:
    """matplotlib against scikit-image on patient1's RTSTRUCT, at the phantom's voxel centres."""
    from matplotlib.path import Path as PolygonPath

    folder = work / "patient1"
    phantom = load_patient("patient1", progress=False).phantom
    img = read_dicom(folder)
    struct = pydicom.dcmread(folder / "RTSTRUCT.dcm")
    xs = phantom.origin[0] + phantom.spacing * np.arange(phantom.shape[0])
    zs = phantom.origin[2] + phantom.spacing * np.arange(phantom.shape[2])
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    pts = np.column_stack([gx.ravel(), -gz.ravel()])
    polys = [np.asarray(c.ContourData, float).reshape(-1, 3)[:, :2]
             for rc in struct.ROIContourSequence for c in rc.ContourSequence]
    rows = []
    t0 = time.perf_counter()
    for p in polys:
        PolygonPath(p).contains_points(pts)
    mpl_s = time.perf_counter() - t0
    diff = sum(int((img.phantom.masks[k] ^ (m & phantom.in_scan())).sum())
               for k, m in phantom.masks.items())
    rows.append({"case": "filler matplotlib Path.contains_points", "contours": len(polys),
                 "fill_s": mpl_s, "voxels_differing": diff, "met": diff == 0})
    try:
        from skimage.draw import polygon2mask
    except ImportError:
        rows.append({"case": "filler scikit-image polygon2mask", "note": "not installed"})
        return rows
    shape = (xs.size, zs.size)
    t0 = time.perf_counter()
    wrong = 0
    for p in polys:
        # polygon2mask fills pixels (row, col) = ((x - x0) / s, (z - z0) / s)
        rc = np.column_stack([(p[:, 0] - xs[0]) / phantom.spacing, (-p[:, 1] - zs[0]) / phantom.spacing])
        a = polygon2mask(shape, rc)
        b = PolygonPath(p).contains_points(pts).reshape(shape)
        wrong += int((a ^ b).sum())
    sk_s = time.perf_counter() - t0 - mpl_s  # the loop also ran matplotlib once more
    rows.append({"case": "filler scikit-image polygon2mask", "contours": len(polys),
                 "fill_s": max(sk_s, 0.0), "voxels_differing": wrong, "met": wrong == 0})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patients", default=",".join(PATIENTS))
    ap.add_argument("--skip-large", action="store_true")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="ckboo-dicom-") as tmp:
        work = Path(tmp)
        for name in tqdm([n.strip() for n in a.patients.split(",")], desc="round trips"):
            rows.append(round_trip(name, work))
            print(rows[-1], flush=True)
        if "patient1" in a.patients:
            if not a.skip_large:
                rows.append(large_ct(work))
                print(rows[-1], flush=True)
            rows += fillers(work)
            print(rows[-2:], flush=True)
    df = pd.DataFrame(rows)
    df["machine"] = cpu_model()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    df = merge_groups(OUT, df, "case", "%.6g")  # a run on some patients keeps the others' rows
    print(df.to_string())
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
