"""Pictures that show the phantoms are sane: slices with structures and the node sphere per
patient, and a dose wash of one beam.

    python scripts/plot_patients.py            # writes results/patients/*.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ckboo.planning.patients import PATIENTS, load_patient  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout these scripts belong to
RESULTS_DIR = REPO_ROOT / "results"

COLORS = {"Target": "red", "Right Lung": "tab:cyan", "Left Lung": "tab:blue", "Ribs": "goldenrod",
          "Heart": "tab:pink", "Esophagus": "tab:orange", "Spinal Cord": "yellow",
          "Trachea": "tab:green"}


def _contours(ax, masks, sl, extent, transpose=True):
    for name, color in COLORS.items():
        m = masks[name][sl].astype(float)
        if m.any():
            ax.contour(m.T if transpose else m, levels=[0.5], colors=[color], linewidths=1.0,
                       extent=extent, origin="lower")
    handles = [plt.Line2D([], [], color=c, label=n) for n, c in COLORS.items()]
    return handles


def plot_patient(name: str, out: Path) -> list[Path]:
    pat = load_patient(name)
    ph = pat.phantom
    iso = pat.isocenter
    k = np.round((iso - ph.origin) / ph.spacing).astype(int)
    o, s, shp = ph.origin, ph.spacing, ph.shape
    ext_x = (o[0] - s / 2, o[0] + s * (shp[0] - 0.5))
    ext_y = (o[1] - s / 2, o[1] + s * (shp[1] - 0.5))
    ext_z = (o[2] - s / 2, o[2] + s * (shp[2] - 0.5))
    fig = plt.figure(figsize=(15, 5))
    ax1 = fig.add_subplot(1, 3, 1)
    ax1.imshow(ph.density[:, k[1], :].T, cmap="gray", origin="lower", extent=(*ext_x, *ext_z),
               vmin=0, vmax=1.7)
    handles = _contours(ax1, ph.masks, (slice(None), k[1], slice(None)), (*ext_x, *ext_z))
    ax1.set(title=f"{name}: axial slice through the isocenter", xlabel="x (mm, patient left +)",
            ylabel="z (mm, anterior +)")
    ax2 = fig.add_subplot(1, 3, 2)
    ax2.imshow(ph.density[:, :, k[2]].T, cmap="gray", origin="lower", extent=(*ext_x, *ext_y),
               vmin=0, vmax=1.7)
    _contours(ax2, ph.masks, (slice(None), slice(None), k[2]), (*ext_x, *ext_y))
    ax2.set(title="coronal slice through the isocenter", xlabel="x (mm)",
            ylabel="y (mm, superior +)")
    ax2.legend(handles=handles, fontsize=7, loc="lower right")
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    c = pat.nodes.coords
    beams = [i for i in range(c.shape[0]) if i != pat.nodes.home]
    ax3.scatter(c[beams, 0], c[beams, 1], c[beams, 2], s=8, c="tab:blue", label="beam nodes")
    h = pat.nodes.home
    ax3.scatter(*c[h], s=60, c="black", marker="s", label="home (perch)")
    ax3.scatter(*iso, s=60, c="red", marker="*", label="isocenter")
    order = [h, *pat.nodes.clinical_order]
    ax3.plot(c[order, 0], c[order, 1], c[order, 2], lw=0.6, c="tab:gray", label="clinical order")
    ax3.set(title=f"{len(beams)} nodes on the 800 mm sphere", xlabel="x (mm)", ylabel="y (mm)",
            zlabel="z (mm)")
    ax3.legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    p1 = out / f"{name}.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)

    # dose wash of one beam (the first beam node) on the axial slice
    dm = pat.dose
    cols = dm.columns_of([0])
    dose = np.nan_to_num(pat.dose_volume(dm.dose(np.ones(cols.size), cols)))
    # the axial slice nearest the beam's central axis plane: show the slice through iso
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.imshow(ph.density[:, k[1], :].T, cmap="gray", origin="lower", extent=(*ext_x, *ext_z),
              vmin=0, vmax=1.7)
    sl = dose[:, k[1], :].T
    im = ax.imshow(np.ma.masked_less(sl, 0.01 * sl.max()), cmap="jet", origin="lower",
                   extent=(*ext_x, *ext_z), alpha=0.55)
    _contours(ax, ph.masks, (slice(None), k[1], slice(None)), (*ext_x, *ext_z))
    fig.colorbar(im, ax=ax, label="dose (cGy per MU per beamlet)")
    src = pat.nodes.coords[beams[0]]
    ax.set(title=f"{name}: dose of beam node {beams[0]} (source at {np.round(src).astype(int)} mm)",
           xlabel="x (mm)", ylabel="z (mm)")
    fig.tight_layout()
    p2 = out / f"{name}_dose_wash_beam{beams[0]}.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "patients")
    p.add_argument("--patients", default=",".join(PATIENTS))
    a = p.parse_args()
    for name in a.patients.split(","):
        for f in plot_patient(name, a.out):
            print(f"wrote {f}")


if __name__ == "__main__":
    main()
