"""Second stage of the harness: each method's beams -> FMO -> DVH metrics and clinical check.

Runs for instances that are phantom patients (their dose matrices exist or are built and
cached). The ``clinical`` method's beams are all nodes: the paper's Full-Plan. Writes the rows
of ``table2.csv`` (instance, method, structure, metric, value, unit) and ``clinical_check.csv``
(instance, method, constraint, limit, value, passed), and gives each plan's MU per fraction so
that the treatment-time model can use the real beam-on time.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from tqdm import tqdm  # noqa: E402

from ckboo.dvh import dvh_curve  # noqa: E402
from ckboo.figures import method_color, save_figure  # noqa: E402
from ckboo.fmo import FluenceOptimizer, Plan  # noqa: E402
from ckboo.patients import OARS, PATIENTS, load_patient  # noqa: E402

TABLE2_COLUMNS = ["instance", "method", "structure", "metric", "value", "unit"]
CHECK_COLUMNS = ["instance", "method", "constraint", "limit", "value", "passed", "source"]
DVH_STRUCTURES = ("Target", *OARS)


@dataclass
class PatientPlans:
    instance: str
    plans: dict[str, Plan]
    optimizer: FluenceOptimizer


def is_patient(instance_name: str, extra: dict) -> bool:
    return instance_name in PATIENTS and "patient" in extra


def plan_patient(name: str, sequences: dict[str, list[int]], progress: bool = True
                 ) -> PatientPlans:
    patient = load_patient(name, progress=progress)
    opt = FluenceOptimizer(patient)
    plans: dict[str, Plan] = {}
    by_beams: dict[frozenset[int], Plan] = {}  # FMO depends on the beam set, not the order
    for method, seq in tqdm(sequences.items(), desc=f"FMO {name}", unit="plan",
                            disable=not progress, leave=False, file=sys.stderr):
        key = frozenset(seq)
        if key not in by_beams:
            by_beams[key] = opt.solve(seq)
        plans[method] = replace(by_beams[key], beams=list(seq))
    return PatientPlans(name, plans, opt)


def table2_rows(pp: PatientPlans) -> list[dict]:
    rows = []
    for method, plan in pp.plans.items():
        m = pp.optimizer.metrics(plan.dose_gy)
        for (structure, metric), value in m.items():
            if structure == "Lungs-GTV":
                continue
            if structure == "Target" and metric in ("R100", "R50"):
                unit = "ratio"
            else:
                unit = "%" if metric.startswith("V") else "Gy"
            rows.append({"instance": pp.instance, "method": method, "structure": structure,
                         "metric": metric, "value": value, "unit": unit})
        rows.append({"instance": pp.instance, "method": method, "structure": "Plan",
                     "metric": "MU_per_fraction", "value": plan.total_mu, "unit": "MU"})
        rows.append({"instance": pp.instance, "method": method, "structure": "Plan",
                     "metric": "normalization", "value": plan.normalization, "unit": "factor"})
    return rows


def check_rows(pp: PatientPlans) -> list[dict]:
    return [{"instance": pp.instance, "method": method, "constraint": c.constraint,
             "limit": c.limit, "value": c.value, "passed": c.passed, "source": c.source}
            for method, plan in pp.plans.items() for c in plan.checks]


def format_table2(t2: pd.DataFrame) -> str:
    """The paper's Table 2 layout: structure and metric down, methods across."""
    out = []
    for name, sub in t2.groupby("instance", sort=False):
        piv = sub[sub["structure"] != "Plan"].pivot_table(
            index=["structure", "metric"], columns="method", values="value", sort=False)
        out.append(f"\n{name}: dose-volume parameters (Gy; V20Gy in %)")
        out.append(piv.to_string(float_format=lambda v: f"{v:8.2f}"))
    return "\n".join(out).lstrip("\n")


def plot_dvh(pp: PatientPlans, out_dir: Path) -> Path:
    ph_rows = pp.optimizer.rows_full
    rx = pp.optimizer.rx
    bins = np.linspace(0, 1.5 * rx, 301)
    n = len(DVH_STRUCTURES)
    cols = 4
    fig, axes = plt.subplots(int(np.ceil(n / cols)), cols, figsize=(16, 7), sharex=True)
    for ax, s in zip(axes.ravel(), DVH_STRUCTURES, strict=False):
        for method, plan in pp.plans.items():
            label = "Full plan (clinical)" if method == "clinical" else method
            ax.plot(bins, dvh_curve(plan.dose_gy[ph_rows[s]], bins), label=label,
                    color=method_color(method), lw=1.3,
                    ls="--" if method == "clinical" else "-")
        ax.set(title=s, xlabel="dose (Gy)", ylabel="volume (%)", ylim=(0, 102))
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle(f"{pp.instance}: cumulative DVH, 25-beam plans vs the full plan")
    fig.tight_layout()
    return save_figure(fig, out_dir / f"dvh_{pp.instance}.png")


def plot_dose_wash(pp: PatientPlans, method: str, out_dir: Path) -> Path:
    """Axial dose wash through the isocenter: ``method``'s plan beside the full plan."""
    patient = pp.optimizer.patient
    ph = patient.phantom
    k = np.round((patient.isocenter - ph.origin) / ph.spacing).astype(int)
    o, s = ph.origin, ph.spacing
    ext = (o[0] - s / 2, o[0] + s * (ph.shape[0] - 0.5), o[2] - s / 2, o[2] + s * (ph.shape[2] - 0.5))
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, m in zip(axes, [method, "clinical"], strict=True):
        vol = np.zeros(ph.density.size)
        vol[patient.voxel_index] = pp.plans[m].dose_gy
        sl = vol.reshape(ph.shape)[:, k[1], :].T
        ax.imshow(ph.density[:, k[1], :].T, cmap="gray", origin="lower", extent=ext, vmin=0, vmax=1.7)
        im = ax.imshow(np.ma.masked_less(sl, 0.1 * pp.optimizer.rx), cmap="jet", origin="lower",
                       extent=ext, alpha=0.5, vmin=0, vmax=1.3 * pp.optimizer.rx)
        ax.contour(ph.masks["Target"][:, k[1], :].T.astype(float), levels=[0.5], colors="white",
                   extent=ext, origin="lower")
        title = "Full plan (all nodes)" if m == "clinical" else f"{m} ({len(pp.plans[m].beams)} beams)"
        ax.set(title=title, xlabel="x (mm)", ylabel="z (mm)")
        fig.colorbar(im, ax=ax, label="dose (Gy)")
    fig.suptitle(f"{pp.instance}: axial dose through the isocenter (>= 10 % of Rx shown)")
    fig.tight_layout()
    return save_figure(fig, out_dir / f"dose_wash_{pp.instance}_{method}.png")
