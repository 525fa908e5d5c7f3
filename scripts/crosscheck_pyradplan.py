"""Cross-check the pencil-beam engine against an independent one: pyRadPlan 0.5's photon pencil
beam (generic 6 MV machine), on central-axis depth doses, lateral profiles and a lung slab.

pyRadPlan is never a dependency of this project (it needs pydantic < 2.12); it runs in its own
environment and writes a reference CSV, which is committed. Two commands:

    python3 -m venv ../pyradplan-venv && ../pyradplan-venv/bin/pip install pyRadPlan==0.5.0 \\
        "pydantic<2.12" && ../pyradplan-venv/bin/python scripts/crosscheck_pyradplan.py reference
    python scripts/crosscheck_pyradplan.py compare      # the project's venv: ours vs reference

``reference`` writes results/bench/pyradplan_reference.csv; ``compare`` computes the same cases
with ckboo's engine and writes results/bench/dose_crosscheck.csv (one row per compared quantity
with its target) and results/bench/dose_crosscheck.png. Geometry: SAD 1000 mm, SSD 970 mm (the
isocenter 30 mm deep), square fields of 30, 50 and 75 mm at the isocenter; profiles 100 mm deep;
the lung slab: 30 mm water, 100 mm lung (HU -750, density 0.25), then water, 50 mm field.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "results" / "bench" / "pyradplan_reference.csv"
OUT_CSV = ROOT / "results" / "bench" / "dose_crosscheck.csv"
OUT_PNG = ROOT / "results" / "bench" / "dose_crosscheck.png"
SAD, ISO_DEPTH = 1000.0, 30.0
FIELDS = (30.0, 50.0, 75.0)
PROFILE_DEPTH = 100.0
LUNG = (30.0, 130.0)  # depth range of the lung layer, mm
LUNG_FIELD = 50.0
DEPTHS = np.arange(2.0, 251.0, 2.0)
LATERAL = np.arange(-70.0, 70.01, 0.5)


# ---------------------------------------------------------------- pyRadPlan (its own venv)
def pyradplan_case(field_mm: float, lung: bool, res: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth dose on DEPTHS, lateral profile on LATERAL), each normalized to its maximum."""
    import SimpleITK as sitk  # pyRadPlan's venv only
    from pyRadPlan import PhotonPlan, StructureSet, calc_dose_forward, generate_stf
    from pyRadPlan.cst import create_voi
    from pyRadPlan.ct import create_ct

    # numpy axes are the image's (z, y, x); a gantry-0 beam runs along +y
    n_lat, n_beam = int(round(160 / res)), int(round(320 / res))
    box = np.full([n_lat, n_beam, n_lat], -1000.0)
    origin = (-n_lat * res / 2 + res / 2, -60.0 + res / 2, -n_lat * res / 2 + res / 2)
    y = origin[1] + res * np.arange(n_beam)
    depth = y + ISO_DEPTH
    box[:, depth >= 0, :] = 0.0
    if lung:
        box[:, (depth >= LUNG[0]) & (depth < LUNG[1]), :] = -750.0
    ct = create_ct({"cube_hu": box, "origin": origin, "direction": (1, 0, 0, 0, 1, 0, 0, 0, 1),
                    "resolution": {"x": res, "y": res, "z": res}})
    mask = np.ones_like(box, dtype=np.uint8)
    cst = StructureSet(vois=[create_voi(voi_type="TARGET", name="t", ct_image=ct, mask=mask),
                             create_voi(voi_type="OAR", name="b", ct_image=ct, mask=mask)],
                       ct_image=ct)
    pln = PhotonPlan(machine="Generic")
    n = int(round(160 / 1.0))
    shape = np.zeros((n, n))
    lo = int(round(n / 2 - field_mm / 2))
    shape[lo:lo + int(round(field_mm)), lo:lo + int(round(field_mm))] = 1.0
    pln.prop_stf = {"gantry_angles": np.zeros(1), "couch_angles": np.zeros(1),
                    "generator": "photonSingleBixel", "field_based": True, "field_shape": shape,
                    "resolution": 1.0}
    stf = generate_stf(ct, cst, pln)
    stf.beams[0].rays[0].beamlets[0].weight = 1.0
    stf.beams[0].iso_center = np.array([0.0, 0.0, 0.0])
    stf.beams[0].sad = SAD
    arr = sitk.GetArrayFromImage(calc_dose_forward(ct, cst, stf, pln)["physical_dose"])
    mid = n_lat // 2
    lat_axis = origin[0] + res * np.arange(n_lat)
    line = arr[mid, :, mid] if n_lat % 2 else 0.5 * (arr[mid, :, mid] + arr[mid - 1, :, mid - 1])
    pdd = np.interp(DEPTHS, depth, line)
    k = int(np.argmin(abs(depth - PROFILE_DEPTH)))
    prof = 0.5 * (arr[mid, k, :] + arr[mid - 1, k, :])  # the two rows either side of the axis
    profile = np.interp(LATERAL, lat_axis, prof)
    return pdd / pdd.max(), profile / profile.max()


def write_reference(path: Path) -> None:
    rows = []
    cases = [(f, False, 1.0) for f in FIELDS] + [(LUNG_FIELD, True, 1.0)]
    for field_mm, lung, res in cases:
        pdd, prof = pyradplan_case(field_mm, lung, res)
        case = f"{'lung' if lung else 'water'}-{field_mm:g}mm"
        rows += [(case, "depth_dose", d, v) for d, v in zip(DEPTHS, pdd, strict=True)]
        if not lung:
            rows += [(case, "profile_100mm", x, v) for x, v in zip(LATERAL, prof, strict=True)]
        print(f"{case}: PDD(100 mm) {100 * np.interp(100.0, DEPTHS, pdd):.1f} %", file=sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["case", "curve", "position_mm", "relative_dose"])
        w.writerows((c, q, f"{p:g}", f"{v:.6g}") for c, q, p, v in rows)


# ---------------------------------------------------------------- ckboo (the project's venv)
def ckboo_case(field_mm: float, lung: bool) -> tuple[np.ndarray, np.ndarray]:
    # this step runs in the project's venv; the reference step in pyRadPlan's, without ckboo
    from ckboo.planning.dose_engine import (
        BeamGeometry,
        DensityGrid,
        beam_dose,
        local_density,
        square_beamlets,
    )

    spacing = 1.0
    n_lat, n_depth = 160, 300
    # z down is depth: the surface at z = 0, the beam from +z
    origin = np.array([-n_lat / 2 + 0.5, -n_lat / 2 + 0.5, -n_depth + 0.5]) * spacing
    z = origin[2] + spacing * np.arange(n_depth)
    rho = np.where(-z >= 0, 1.0, 0.0)
    if lung:
        rho = np.where((-z >= LUNG[0]) & (-z < LUNG[1]), 0.25, rho)
    grid = DensityGrid(np.broadcast_to(rho, (n_lat, n_lat, n_depth)).copy(), origin, spacing)
    iso = np.array([0.0, 0.0, -ISO_DEPTH])
    src = iso + np.array([0.0, 0.0, SAD])
    geom = BeamGeometry(src, iso, square_beamlets(field_mm, 2.5))

    # the density the lateral spread sees, as the patients' dose matrices have it
    local_grid = DensityGrid(local_density(grid), grid.origin, grid.spacing)

    def dose(pts: np.ndarray) -> np.ndarray:
        prim, rows, vals = beam_dose(grid, pts, np.maximum(local_grid.sample(pts), 1e-3), geom)
        out = np.asarray(prim.sum(axis=1)).ravel()
        out[rows] += vals
        return out

    axis = np.stack([np.zeros_like(DEPTHS), np.zeros_like(DEPTHS), -DEPTHS], axis=1)
    pdd = dose(axis)
    lat = np.stack([LATERAL, np.zeros_like(LATERAL), np.full_like(LATERAL, -PROFILE_DEPTH)], axis=1)
    prof = dose(lat)
    return pdd / pdd.max(), prof / prof.max()


def penumbra(x: np.ndarray, prof: np.ndarray) -> float:
    """Mean 80-20 % width of the two edges of a profile normalized to 1 on the axis."""
    p = prof / np.interp(0.0, x, prof)
    widths = []
    for side in (x > 0, x < 0):
        xs, ps = np.abs(x[side]), p[side]
        order = np.argsort(xs)
        xs, ps = xs[order], ps[order]
        x80 = np.interp(0.8, ps[::-1], xs[::-1])
        x20 = np.interp(0.2, ps[::-1], xs[::-1])
        widths.append(x20 - x80)
    return float(np.mean(widths))


def compare(reference: Path) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    from ckboo.core.atomic import write_text_atomic  # the project's venv, as ckboo_case

    if not reference.is_file():
        raise SystemExit(f"{reference} not found: run the 'reference' step in pyRadPlan's venv")
    ref = pd.read_csv(reference)
    rows, curves = [], {}
    for field_mm, lung in [(f, False) for f in FIELDS] + [(LUNG_FIELD, True)]:
        case = f"{'lung' if lung else 'water'}-{field_mm:g}mm"
        ours_pdd, ours_prof = ckboo_case(field_mm, lung)
        sub = ref[ref["case"] == case]
        theirs = sub[sub["curve"] == "depth_dose"]["relative_dose"].to_numpy()
        curves[case] = (ours_pdd, theirs)
        ratio = ours_pdd / theirs
        upto = (DEPTHS >= 15.0) & (DEPTHS <= 150.0)
        rows.append({"case": case, "quantity": "depth dose, max |ckboo / pyRadPlan - 1|, 15-150 mm",
                     "pyradplan": np.nan, "ckboo": np.nan,
                     "difference": float(np.max(np.abs(ratio[upto] - 1.0))) * 100,
                     "unit": "%", "target": "<= 3 % (water)" if not lung else "explained"})
        for d in (50.0, 100.0, 150.0, 200.0):
            t, o = float(np.interp(d, DEPTHS, theirs)), float(np.interp(d, DEPTHS, ours_pdd))
            rows.append({"case": case, "quantity": f"depth dose at {d:g} mm", "pyradplan": 100 * t,
                         "ckboo": 100 * o, "difference": 100 * (o - t), "unit": "% of max",
                         "target": ""})
        if not lung:
            tp = sub[sub["curve"] == "profile_100mm"]["relative_dose"].to_numpy()
            curves[case + " profile"] = (ours_prof, tp)
            pt, po = penumbra(LATERAL, tp), penumbra(LATERAL, ours_prof)
            rows.append({"case": case, "quantity": "80-20 % penumbra at 100 mm", "pyradplan": pt,
                         "ckboo": po, "difference": po - pt, "unit": "mm",
                         "target": "within 1 mm"})
    df = pd.DataFrame(rows)
    write_text_atomic(OUT_CSV, df.to_csv(index=False, float_format="%.4g"))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    for case, (o, t) in curves.items():
        if case.endswith("profile"):
            axes[1].plot(LATERAL, t, "--", lw=1.2, label=f"{case} pyRadPlan")
            axes[1].plot(LATERAL, o, lw=1.2, label=f"{case} ckboo")
        else:
            ax = axes[2] if case.startswith("lung") else axes[0]
            ax.plot(DEPTHS, 100 * t, "--", lw=1.2, label=f"{case} pyRadPlan")
            ax.plot(DEPTHS, 100 * o, lw=1.2, label=f"{case} ckboo")
    axes[0].set(title="water: central-axis depth dose (SSD 970 mm)", xlabel="depth (mm)",
                ylabel="% of maximum")
    axes[1].set(title="water: lateral profiles 100 mm deep", xlabel="off-axis (mm)",
                ylabel="relative dose")
    axes[2].axvspan(*LUNG, color="tab:blue", alpha=0.08, label="lung (0.25 g/cc)")
    axes[2].set(title="lung slab: depth dose, 50 mm field", xlabel="depth (mm)",
                ylabel="% of maximum")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    OUT_PNG.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT_PNG, dpi=110)
    print(df.to_string(index=False))
    print(f"wrote {OUT_CSV} and {OUT_PNG}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=("reference", "compare"))
    ap.add_argument("--reference", type=Path, default=REFERENCE)
    a = ap.parse_args(argv)
    if a.step == "reference":
        write_reference(a.reference)
        return 0
    return compare(a.reference)


if __name__ == "__main__":
    raise SystemExit(main())
