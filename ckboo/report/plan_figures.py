"""The plan-quality figures: cumulative DVHs (paper Figure 3) and axial dose washes (paper
Figure A3), each 25-beam plan beside the full plan (the method that uses every node)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ckboo.paths import output_file  # noqa: E402
from ckboo.planning.dvh import dvh_curve  # noqa: E402
from ckboo.planning.plan_quality import DVH_STRUCTURES, PatientPlans  # noqa: E402
from ckboo.report.figures import method_color, save_figure  # noqa: E402


def plot_dvh(pp: PatientPlans, out_dir: Path) -> Path:
    ph_rows = pp.optimizer.rows_full
    rx = pp.optimizer.rx
    bins = np.linspace(0, 1.5 * rx, 301)
    n = len(DVH_STRUCTURES)
    cols = 4
    fig, axes = plt.subplots(int(np.ceil(n / cols)), cols, figsize=(16, 7), sharex=True)
    full = pp.full_plan()
    for ax, s in zip(axes.ravel(), DVH_STRUCTURES, strict=False):
        for method, plan in pp.plans.items():
            label = f"Full plan ({method})" if method == full else method
            ax.plot(bins, dvh_curve(plan.dose_gy[ph_rows[s]], bins), label=label,
                    color=method_color(method), lw=1.3,
                    ls="--" if method == full else "-")
        ax.set(title=s, xlabel="dose (Gy)", ylabel="volume (%)", ylim=(0, 102))
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(f"{pp.instance}: cumulative DVH, 25-beam plans vs the full plan")
    fig.tight_layout()
    return save_figure(fig, output_file(out_dir, "dvh", pp.instance, suffix=".png"))


def plot_dose_wash(pp: PatientPlans, method: str, out_dir: Path) -> Path:
    """Axial dose wash through the isocenter: ``method``'s plan beside the full plan."""
    patient = pp.optimizer.patient
    ph = patient.phantom
    k = np.round((patient.isocenter - ph.origin) / ph.spacing).astype(int)
    o, s = ph.origin, ph.spacing
    ext = (o[0] - s / 2, o[0] + s * (ph.shape[0] - 0.5), o[2] - s / 2, o[2] + s * (ph.shape[2] - 0.5))
    full = pp.full_plan()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, m in zip(axes, [method, full], strict=True):
        vol = np.zeros(ph.density.size)
        vol[patient.voxel_index] = pp.plans[m].dose_gy
        sl = vol.reshape(ph.shape)[:, k[1], :].T
        ax.imshow(ph.density[:, k[1], :].T, cmap="gray", origin="lower", extent=ext, vmin=0, vmax=1.7)
        im = ax.imshow(np.ma.masked_less(sl, 0.1 * pp.optimizer.rx), cmap="jet", origin="lower",
                       extent=ext, alpha=0.5, vmin=0, vmax=1.3 * pp.optimizer.rx)
        ax.contour(ph.masks["Target"][:, k[1], :].T.astype(float), levels=[0.5], colors="white",
                   extent=ext, origin="lower")
        title = "Full plan (all nodes)" if m == full else f"{m} ({len(pp.plans[m].beams)} beams)"
        ax.set(title=title, xlabel="x (mm)", ylabel="z (mm)")
        fig.colorbar(im, ax=ax, label="dose (Gy)")
    fig.suptitle(f"{pp.instance}: axial dose through the isocenter (>= 10 % of Rx shown)")
    fig.tight_layout()
    return save_figure(fig, output_file(out_dir, "dose_wash", pp.instance, method, suffix=".png"))
