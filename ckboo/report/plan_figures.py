"""The plan-quality figures: cumulative DVHs (paper Figure 3) and axial dose washes (paper
Figure A3), each 25-beam plan beside the full plan (the method that uses every node)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ckboo.core.paths import output_file  # noqa: E402
from ckboo.planning.dvh import dvh_curve  # noqa: E402
from ckboo.planning.plan_quality import DVH_STRUCTURES, PatientPlans  # noqa: E402
from ckboo.report.figures import method_color, save_figure  # noqa: E402


def plot_dvh(pp: PatientPlans, out_dir: Path) -> Path:
    """One panel per structure, each on its own dose axis (0 to the highest dose any plan gives
    it): on the target's 0-75 Gy the organ curves, where the methods differ, crowd below 10 Gy."""
    ph_rows = pp.optimizer.rows_full
    structures = [s for s in DVH_STRUCTURES if s in ph_rows and ph_rows[s].size]
    n = len(structures)
    cols = 4
    fig, axes = plt.subplots(int(np.ceil(n / cols)), cols, figsize=(16, 7), squeeze=False)
    full = pp.full_plan()
    for ax, s in zip(axes.ravel(), structures, strict=False):
        top = max(float(p.dose_gy[ph_rows[s].rows].max()) for p in pp.plans.values())
        bins = np.linspace(0, max(top, 1e-3) * 1.02, 301)
        for method, plan in pp.plans.items():
            label = f"Full plan ({method})" if method == full else method
            ax.plot(bins, dvh_curve(plan.dose_gy[ph_rows[s].rows], bins, ph_rows[s].volume), label=label,
                    color=method_color(method), lw=1.3,
                    ls="--" if method == full else "-")
        ax.set(title=s, xlabel="dose (Gy)", ylabel="volume (%)", ylim=(0, 102), xlim=(0, bins[-1]))
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(f"{pp.instance}: cumulative DVH, 25-beam plans vs the full plan "
                 "(each panel on its structure's own dose range)")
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
        sl = np.nan_to_num(patient.dose_volume(pp.plans[m].dose_gy)[:, k[1], :].T)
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


ANATOMY_COLORS = {"Target": "red", "Ribs": "wheat", "Heart": "magenta", "Esophagus": "lime",
                  "Spinal Cord": "yellow", "Trachea": "cyan", "Right Lung": "deepskyblue",
                  "Left Lung": "dodgerblue"}


def plot_anatomy_beams(pp: PatientPlans, method: str, out_dir: Path) -> Path:
    """The patient's anatomy (axial and coronal slices through the isocenter) with ``method``'s
    beams: each beam's central axis from its node to the isocenter, projected on the slice."""
    patient = pp.optimizer.patient
    ph = patient.phantom
    iso = patient.isocenter
    k = np.round((iso - ph.origin) / ph.spacing).astype(int)
    o, s, shp = ph.origin, ph.spacing, ph.shape
    ext = [(o[a] - s / 2, o[a] + s * (shp[a] - 0.5)) for a in range(3)]
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.5))
    views = [("axial (x, z)", (0, 2), (slice(None), k[1], slice(None))),
             ("coronal (x, y)", (0, 1), (slice(None), slice(None), k[2]))]
    beams = pp.plans[method].beams
    for ax, (title, (a, b), sl) in zip(axes, views, strict=True):
        extent = (*ext[a], *ext[b])
        ax.imshow(ph.density[sl].T, cmap="gray", origin="lower", extent=extent, vmin=0, vmax=1.7)
        for name, color in ANATOMY_COLORS.items():
            if name not in ph.masks:
                continue
            m = ph.masks[name][sl]
            if m.any():
                ax.contour(m.T.astype(float), levels=[0.5], colors=[color], linewidths=1.0,
                           extent=extent, origin="lower")
        for node in beams:
            src = patient.nodes.coords[node]
            ax.plot([src[a], iso[a]], [src[b], iso[b]], color="orange", lw=0.7, alpha=0.8)
        ax.plot(iso[a], iso[b], "r*", ms=8)
        ax.set(xlim=ext[a], ylim=ext[b], title=f"{title} through the isocenter",
               xlabel=f"{'xyz'[a]} (mm)", ylabel=f"{'xyz'[b]} (mm)")
    handles = [plt.Line2D([], [], color=c, label=n) for n, c in ANATOMY_COLORS.items()]
    handles.append(plt.Line2D([], [], color="orange", label=f"{method} beams ({len(beams)})"))
    axes[1].legend(handles=handles, fontsize=7, loc="upper right")
    fig.suptitle(f"{pp.instance}: anatomy and the {method} plan's beams (central axes, projected)")
    fig.tight_layout()
    return save_figure(fig, output_file(out_dir, "anatomy", pp.instance, method, suffix=".png"))
