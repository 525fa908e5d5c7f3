"""Treatment-time model: minutes = fixed part + travel / robot speed + nodes x per-node overhead.

Calibrated on the paper's Table 1 (15 rows: method, nodes visited, arm distance in mm,
treatment time in minutes for three CHUM lung patients). A least-squares fit with one fixed
part per patient and a shared speed and per-node overhead gives 20.0 mm/s, 5.85 s per node and
fixed parts of 28.2, 29.7 and 23.6 min (RMS residual 1.3 min; :func:`fit_paper_table1`
reproduces it and a test checks it). The fixed part is set-up plus beam-on time.

Two times per plan, both in Table 1:

- ``treatment_time_min``, the headline: the paper-fit model unchanged (its fixed part, with the
  paper's own beam-on inside it). It is like-for-like with the paper's Table 1, so its reductions
  against the clinical path compare with the paper's 33-40 % on equal terms.
- ``treatment_time_mu_min``: the fixed part's assumed beam-on share (``default_beam_on_min``) is
  replaced by this plan's MU / dose rate (1000 MU/min on CyberKnife). It depends on the FMO and
  on that assumed share, so it is shown beside the headline, not instead of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ckboo.report import paper

# Paper Table 1 as published (ckboo.report.paper): (patient, method, nodes visited, arm distance mm,
# minutes). Nodes: 25 beams for every optimizer; the clinical path visits all nodes (100, 91,
# 104; the paper's section 4.1 gives 91 for patient 2).
PAPER_TABLE1: tuple[tuple[str, str, int, float, float], ...] = tuple(
    (p, m, nodes, mm, minutes) for p, m, _obj, _exec, nodes, mm, minutes in paper.TABLE1)


@dataclass(frozen=True)
class Table1Fit:
    speed_mm_s: float
    per_node_s: float
    fixed_min: dict[str, float]
    rms_residual_min: float


def fit_paper_table1() -> Table1Fit:
    """Least squares: minutes = fixed[patient] + mm / (60 v) + nodes * c / 60."""
    patients = sorted({r[0] for r in PAPER_TABLE1})
    A = np.zeros((len(PAPER_TABLE1), len(patients) + 2))
    b = np.zeros(len(PAPER_TABLE1))
    for k, (p, _m, nodes, mm, minutes) in enumerate(PAPER_TABLE1):
        A[k, patients.index(p)] = 1.0
        A[k, -2] = mm
        A[k, -1] = nodes
        b[k] = minutes
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    rms = float(np.sqrt(np.mean((b - A @ x) ** 2)))
    return Table1Fit(speed_mm_s=float(1.0 / (60.0 * x[-2])), per_node_s=float(60.0 * x[-1]),
                     fixed_min={p: float(x[i]) for i, p in enumerate(patients)},
                     rms_residual_min=rms)


@dataclass(frozen=True)
class TreatmentTimeModel:
    """Defaults: the Table 1 fit, rounded; fixed part = mean of the three patients' fits.

    ``default_beam_on_min`` is the beam-on share assumed inside ``fixed_min`` when no plan
    exists yet: 12 min (12,000 MU at 1000 MU/min, typical of a single-fraction CyberKnife lung
    plan); it is an assumption, used only to split the fitted fixed part.
    """

    fixed_min: float = 27.2
    speed_mm_s: float = 20.0
    per_node_s: float = 5.85
    dose_rate_mu_per_min: float = 1000.0
    default_beam_on_min: float = 12.0

    @property
    def setup_min(self) -> float:
        return self.fixed_min - self.default_beam_on_min

    def minutes(self, arm_distance_mm: float, n_nodes: int,
                monitor_units: float | None = None) -> float:
        beam_on = (self.default_beam_on_min if monitor_units is None
                   else monitor_units / self.dose_rate_mu_per_min)
        return (self.setup_min + beam_on + arm_distance_mm / self.speed_mm_s / 60.0
                + n_nodes * self.per_node_s / 60.0)


DEFAULT_TIME_MODEL = TreatmentTimeModel()
