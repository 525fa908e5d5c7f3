"""Fluence map optimization (FMO) for a set of beams, with cvxpy and Clarabel.

Variables: the beamlet weights x >= 0 of the chosen beams (MU over the whole course); dose
d = A x from the dose-influence matrix (cGy per MU -> Gy). Objective: a weighted sum of mean
squared one-sided penalties,

    target:  w_u mean((Rx - d)_+^2) + w_o mean((d - Rx / 0.60)_+^2)
    OAR s:   w_s mean((d - t_s)_+^2),  t_s = 80 % of the organ's clinical limit
    ring:    normal tissue 1-3 cm around the PTV above 50 % of Rx (conformity)
    + mu_weight * sum(x) / scale       (a small total-MU term)
    + smooth_weight * |differences of neighbouring beamlets along the leaves|^2 (modulation),

with optional hard limits (OAR maxima, target maximum), 0 <= x and a per-node MU limit
(``max_mu_per_node`` per fraction bounds every beamlet of the node). The means are over volume
(rows weighted by the voxels they stand for). There is no fixed hot-spot cap that would pin every
plan's maximum to the same value: the target may run hot up to the 60 % prescription isodose
(Dmax <= Rx / 0.60), the range CyberKnife planners use (prescription to the 60-85 % isodose), and
the ring penalty pushes towards steep fall-off; ``Rx_isodose`` in the metrics reports where each
plan lands. Voxels in more than one structure count once, for the structure of higher priority
(paper 4.4). For speed the objective sees every PTV voxel and a deterministic sample of about
``max_voxels_per_structure`` voxels of every other structure (those on a skewed lattice of the
whole grid: even through the structure, and the same voxels whenever the structure has the same
ones, so that an imported copy of a patient samples what the original does); every reported
metric uses the full voxel set.

After the solve the plan is scaled so that target D95 equals the prescription exactly (the
paper's tables all show D95 = Rx); the scale factor is reported. When a clinical constraint then
fails, the penalty weight of the failing structure is multiplied by ``weight_growth`` and its
threshold lowered by 10 %, and the problem is solved again, at most ``max_rounds`` times (the
paper's procedure).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize

from ckboo.core.threads import blas_threads, job_threads
from ckboo.planning.clinical_check import LUNG_SBRT_5FX, CheckRow, check_plan
from ckboo.planning.dvh import conformity, dose_at_volume, oar_metrics, target_metrics
from ckboo.planning.patients import PatientData, PatientLayout, RowSet

CLARABEL_GAP_REL = 1e-6  # Clarabel's relative duality gap at termination (against max(1, |obj|))
CLARABEL_GAP_ABS = 1e-10  # and its absolute one: it stops at whichever is met first
N_FRACTIONS = 5  # assumed fractionation of the paper's 60 Gy / 50 Gy lung plans


@dataclass(frozen=True)
class Penalty:
    structure: str
    kind: str  # "under" | "over"
    threshold_gy: float
    weight: float


@dataclass(frozen=True)
class Protocol:
    """Per-patient planning protocol: penalties, hard limits and the re-planning loop."""

    penalties: tuple[Penalty, ...]
    hard_max_gy: dict[str, float] = field(default_factory=dict)
    mu_weight: float = 1e-3
    smooth_weight: float = 1e-2
    max_voxels_per_structure: int = 1000
    max_rounds: int = 4
    weight_growth: float = 5.0
    backend: str = "lbfgs"  # "lbfgs" (scipy L-BFGS-B) or "clarabel" (cvxpy + Clarabel)
    max_iter: int = 500  # within 0.3 % of the converged objective on the 100-beam clinical plans
    max_mu_per_node: float = 500.0  # per fraction: a planner's per-node limit (an assumption)
    # Clarabel's working set (see _solve_working_set). Rows within 1 % of their level at the
    # predictor's plan join it up front; sparse rows (dose from at most 5 % of the beamlets: ribs,
    # cord, esophagus, body at the field edge) within 25 %: a sparse row's dose hangs on a few
    # beamlets that are still moving at the predictor, so it is the row the reduced problem
    # overshoots (patient2 after 200 iterations: two rib rows at 0.80 and 0.92 of their level left
    # 0.12 % of F to a second solve), and a dense row is where Clarabel's time goes, so those get
    # the tight margin. The answer is accepted once the omitted terms add at most
    # ``working_set_tol`` of F: it is then within that plus Clarabel's 1e-6 gap of the full
    # optimum, ten times tighter than the 0.1 % at which it certifies L-BFGS-B. Measured on the
    # nine 25-beam patient plans with a 300-iteration predictor: one Clarabel solve settles each,
    # the omitted terms at most 3.5e-5 of F (200 iterations: 1.6e-3 on patient1's ILS plan).
    working_set_margin: float = 0.01
    sparse_row_margin: float = 0.25
    sparse_row_share: float = 0.05
    working_set_tol: float = 1e-4
    predictor_iter: int = 300  # 0: the working set comes from the start plan itself

    def __post_init__(self) -> None:
        if self.backend not in ("lbfgs", "clarabel"):
            raise ValueError(f"fmo: backend must be 'lbfgs' or 'clarabel', got {self.backend!r}")


def default_protocol(prescription_gy: float) -> Protocol:
    """Serial-organ thresholds at 80 % of the clinical limits of :data:`LUNG_SBRT_5FX`; the
    target's hot-spot penalty at the 60 % prescription isodose."""
    rx = prescription_gy
    return Protocol(penalties=(
        Penalty("Target", "under", rx, 200.0),
        Penalty("Target", "over", rx / 0.75, 2.0),
        Penalty("Ring", "over", 0.5 * rx, 10.0),
        Penalty("Spinal Cord", "over", 0.8 * 30.0, 5.0),
        Penalty("Esophagus", "over", 0.8 * 35.0, 5.0),
        Penalty("Heart", "over", 0.8 * 38.0, 5.0),
        Penalty("Trachea", "over", 0.8 * 40.0, 5.0),
        Penalty("Ribs", "over", 0.8 * 43.0, 2.0),
        Penalty("Right Lung", "over", 0.2 * rx, 1.0),
        Penalty("Left Lung", "over", 0.2 * rx, 1.0),
        Penalty("Body", "over", 0.6 * rx, 1.0),
    ))


@dataclass
class Plan:
    patient: str
    beams: list[int]  # beam node indices
    weights: np.ndarray  # MU per beamlet over the course, after normalization
    dose_gy: np.ndarray  # per dose-matrix row (body voxels)
    mu_per_beam: np.ndarray  # per fraction
    total_mu: float  # per fraction
    beam_on_min: float
    normalization: float  # factor applied so that D95 = Rx
    status: str
    objective: float  # the FMO objective of the last round (before normalization)
    solve_seconds: float
    rounds: int
    checks: list[CheckRow]
    protocol: Protocol

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)


def ring_rows(patient: PatientLayout, inner_mm: float = 10.0, outer_mm: float = 30.0) -> RowSet:
    """Rows of normal tissue (no target, no organ) between 1 and 3 cm from the PTV."""
    from scipy.ndimage import distance_transform_edt

    ph = patient.phantom
    dist = distance_transform_edt(~ph.masks["Target"], sampling=ph.spacing)
    ring = (dist > inner_mm) & (dist <= outer_mm) & ph.masks["Body"]
    for name in ("Target", *patient.oars):
        ring &= ~ph.masks[name]
    return patient.rows_in(ring)


def _lattice_step(n: int, k: int, shape: tuple[int, int, int]) -> int:
    """The step m of the flat-index lattice: about n / k, odd and sharing no factor with the
    grid's row and plane lengths, so that the lattice is a skewed one through space (no columns
    or planes) and takes fine rows and the coarse rows' representatives alike."""
    _, ny, nz = shape
    m = max(1, n // k) | 1
    while math.gcd(m, nz) != 1 or math.gcd(m, ny * nz) != 1:
        m += 2
    return m


def _sample(voxels: np.ndarray, k: int, shape: tuple[int, int, int]) -> np.ndarray:
    """Positions (ascending) of the structure's rows whose voxel lies on a lattice of the whole
    grid: flat index = 0 mod m, m about n / k (so about k of them). The sample lies evenly
    through the structure and depends on which voxels it has, not on their order: one voxel
    more or less changes at most one sampled voxel (unless the count crosses a multiple of k,
    which changes m), where the evenly strided sample it replaced shifted every one of them
    (and moved the organs' Dmax by up to 3 Gy)."""
    if voxels.size <= k:
        return np.arange(voxels.size)
    m = _lattice_step(voxels.size, k, shape)
    return np.flatnonzero(voxels.astype(np.int64) % m == 0)


def mu_per_beam(weights: np.ndarray, rects: np.ndarray, beam_of: np.ndarray, n_beams: int
                ) -> np.ndarray:
    """Sliding-window MU of each beam: per leaf row, the sum of the fluence's rises along the
    leaf travel; the beam's MU is its largest row (all rows are delivered at once)."""
    out = np.zeros(n_beams)
    for b in np.unique(beam_of):
        sel = np.flatnonzero(beam_of == b)
        best = 0.0
        for v0 in np.unique(rects[sel, 2]):
            row = sel[rects[sel, 2] == v0]
            row = row[np.argsort(rects[row, 0])]
            f = np.concatenate([[0.0], weights[row]])
            best = max(best, float(np.clip(np.diff(f), 0, None).sum()))
        out[b] = best
    return out


def penalty_objective(P: sp.csr_matrix, S: sp.csr_matrix, B: sp.csr_matrix,
                      terms: list[tuple[Penalty, np.ndarray, np.ndarray]], rx: float,
                      proto: Protocol, Dm: sp.csr_matrix):
    """The FMO objective F(x) and its gradient over every row of ``terms``: one function that
    L-BFGS-B minimizes and that the Clarabel path uses to check its working set, so that both
    backends report the same quantity."""
    n = P.shape[1]
    mu = proto.mu_weight / n
    sw = proto.smooth_weight / max(Dm.shape[0], 1)
    # one dtype throughout: a float32 matrix times a float64 vector converts the matrix per call
    P, S, B, Dm = (m.astype(np.float64) for m in (P, S, B, Dm))
    PT, ST, BT, DmT = P.T.tocsr(), S.T.tocsr(), B.T.tocsr(), Dm.T.tocsr()
    coef = [(p.kind == "under", p.threshold_gy, p.weight / rx**2 * w, idx) for p, idx, w in terms]

    def fg(x: np.ndarray) -> tuple[float, np.ndarray]:
        d = P @ x + S @ (B @ x)
        g = np.zeros_like(d)
        f = 0.0
        for under, thr, c, idx in coef:
            r = np.maximum((thr - d[idx]) if under else (d[idx] - thr), 0.0)
            cr = c * r
            f += float(cr @ r)
            g[idx] += (-2.0 if under else 2.0) * cr  # idx has no repeats
        Dx = Dm @ x
        grad = PT @ g + BT @ (ST @ g) + mu + 2.0 * sw * (DmT @ Dx)
        return f + mu * float(x.sum()) + sw * float(Dx @ Dx), grad

    def dose(x: np.ndarray) -> np.ndarray:
        return P @ x + S @ (B @ x)

    return fg, dose


def solve_penalized(P: sp.csr_matrix, S: sp.csr_matrix, B: sp.csr_matrix,
                    terms: list[tuple[Penalty, np.ndarray, np.ndarray]], rx: float,
                    proto: Protocol, Dm: sp.csr_matrix, hard: list[tuple[np.ndarray, float]] = (),
                    upper: np.ndarray | None = None, x0: np.ndarray | None = None,
                    stats: dict | None = None) -> tuple[np.ndarray, str, float]:
    """min  sum_p w_p / rx^2 sum_i v_pi (one-sided gap_i)_+^2 + mu sum(x)/n + sw |Dm x|^2 / m
    over 0 <= x <= upper, dose d = P x + S t with t = B x (one value per beam: the factored
    scatter keeps both solvers' systems sparse). ``terms`` are (penalty, rows, weights summing
    to 1). ``x0`` warm-starts either backend (a re-planning round starts from the last plan).
    ``stats``, when given, receives the solve's seconds and the Clarabel path's working-set
    rounds and sizes.
    Returns (x, status, objective F(x) over every row)."""
    if hard and proto.backend != "clarabel":
        raise ValueError("fmo: hard limits need backend='clarabel'")
    stats = {} if stats is None else stats
    t0 = time.perf_counter()
    fg, dose = penalty_objective(P, S, B, terms, rx, proto, Dm)
    if proto.backend == "clarabel":
        out = _solve_working_set(P, S, B, terms, rx, proto, Dm, hard, upper, x0, fg, dose, stats)
    else:
        out = _solve_lbfgs(fg, P.shape[1], upper, x0, proto.max_iter)
    stats["solve_s"] = time.perf_counter() - t0
    return out


def _solve_lbfgs(fg, n: int, upper: np.ndarray | None, x0: np.ndarray | None, max_iter: int
                 ) -> tuple[np.ndarray, str, float]:
    x0 = np.ones(n) if x0 is None else x0
    x0 = np.clip(x0, 0.0, upper)
    bounds = [(0, None)] * n if upper is None else list(zip(np.zeros(n), upper, strict=True))
    res = minimize(fg, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": max_iter, "ftol": 1e-11, "gtol": 1e-8, "maxcor": 30})
    return res.x, "optimal" if res.success else f"inaccurate ({res.message})", float(res.fun)


def _active(d: np.ndarray, kind: str, level: float, margin: float = 0.0) -> np.ndarray:
    """Rows whose one-sided term is positive at dose ``d`` (``margin`` > 0: or within that
    fraction of its level)."""
    if kind == "under":
        return d < level * (1.0 + margin)
    return d > level * (1.0 - margin)


def _term_value(d: np.ndarray, p: Penalty, w: np.ndarray, rx: float) -> float:
    """One penalty's share of F at dose ``d`` of its rows (weights ``w``)."""
    r = np.maximum((p.threshold_gy - d) if p.kind == "under" else (d - p.threshold_gy), 0.0)
    return p.weight / rx**2 * float(w @ (r * r))


def _solve_working_set(P, S, B, terms, rx, proto, Dm, hard, upper, x0, fg, dose, stats
                       ) -> tuple[np.ndarray, str, float]:
    """The exact optimum of the full problem from Clarabel solves over a working set of rows.

    Why it is exact: every omitted term is nonnegative, so the reduced objective F_W is a lower
    bound of F everywhere (and the reduced feasible set, without the omitted hard limits, holds
    the full one). When the reduced optimum x_W has every omitted term at zero and every omitted
    hard limit met, F(x_W) = F_W(x_W) = min F_W <= min F: x_W is optimal for the full problem,
    and Clarabel's duality gap on the reduced problem is a gap on the full one. In general
    F(x_W) - min F <= [F(x_W) - F_W(x_W)] + [F_W(x_W) - min F_W]: the omitted terms' value plus
    Clarabel's gap, so x_W is accepted once the omitted terms add at most ``working_set_tol`` of
    F. ``stats["lower_bound"]`` is Clarabel's bound on min F_W <= min F (its primal objective less
    its gap at termination) and ``stats["certified_gap"]`` = (F(x_W) - that bound) / F(x_W): how far
    x_W can be from the full optimum, omitted terms included. Otherwise the omitted rows that
    x_W violates join the working set and Clarabel solves again; the set only grows, so the
    loop ends.

    Why it is fast: at the optimum only ~10 % of the penalized rows are active (patient1: 140 of
    the 2,488 target terms and ~310 of the 7,180 others). A target row couples ~750 beamlets, and
    Clarabel's time grows about with the cube of the number of such rows (patient2: 1,104 terms
    5.4 s, 1,457 terms 11 s, 3,842 terms 160 s; the full problem took 60-130 s), so the margins
    are tight where rows are dense. The first working set comes from a predictor
    (``predictor_iter`` L-BFGS-B iterations from the caller's ``x0``, a re-planning round's last
    plan; with 0 iterations ``x0`` itself): it only decides which rows
    Clarabel sees first, never the answer, which the check above certifies on its own."""
    n = P.shape[1]
    x0 = np.clip(np.ones(n) if x0 is None else x0, 0.0, upper)
    if proto.predictor_iter > 0:  # its F comes with it (L-BFGS-B keeps x0 within the bounds)
        x0, _, f = _solve_lbfgs(fg, n, upper, x0, proto.predictor_iter)
    else:
        f = fg(x0)[0]
    f = float(f)  # >= min F: Clarabel's objective is scaled by it
    d = dose(x0)
    sparse_row = P.getnnz(axis=1) <= proto.sparse_row_share * n

    def near(d_rows: np.ndarray, idx: np.ndarray, kind: str, level: float) -> np.ndarray:
        return (_active(d_rows, kind, level, proto.working_set_margin)
                | (sparse_row[idx] & _active(d_rows, kind, level, proto.sparse_row_margin)))

    in_w = [near(d[idx], idx, p.kind, p.threshold_gy) for p, idx, _ in terms]
    in_h = [near(d[idx], idx, "over", lim) for idx, lim in hard]
    rounds, terms_seen, shares, bound = 0, [], [], -np.inf
    while True:
        rounds += 1
        rows = np.unique(np.concatenate([idx[m] for (_, idx, _), m in zip(terms, in_w, strict=True)]
                                        + [idx[m] for (idx, _), m in zip(hard, in_h, strict=True)]
                                        + [np.zeros(0, np.int64)]))
        terms_seen.append(int(sum(int(m.sum()) for m in in_w)))
        sub_terms = [(p, np.searchsorted(rows, idx[m]), w[m])
                     for (p, idx, w), m in zip(terms, in_w, strict=True)]
        sub_hard = [(np.searchsorted(rows, idx[m]), lim) for (idx, lim), m in zip(hard, in_h, strict=True)]
        x, status, bound = _solve_clarabel(P[rows], S[rows], B, sub_terms, rx, proto, Dm, sub_hard,
                                           upper, n, 1.0 / max(f, 1e-12))
        if x is None:
            break
        d = dose(x)
        f = fg(x)[0]
        omitted = sum(_term_value(d[idx][~m], p, w[~m], rx)
                      for (p, idx, w), m in zip(terms, in_w, strict=True))
        shares.append(omitted / f if f > 0 else 0.0)
        hard_missed = [_active(d[idx], "over", lim) & ~m for (idx, lim), m in zip(hard, in_h, strict=True)]
        if omitted <= proto.working_set_tol * f and not any(h.any() for h in hard_missed):
            break
        for k, (p, idx, _) in enumerate(terms):
            missed = _active(d[idx], p.kind, p.threshold_gy) & ~in_w[k]
            if missed.any():
                in_w[k] |= missed | near(d[idx], idx, p.kind, p.threshold_gy)
        for k, (idx, lim) in enumerate(hard):
            if hard_missed[k].any():
                in_h[k] |= hard_missed[k] | near(d[idx], idx, "over", lim)
    stats.update(rounds=rounds, working_terms=terms_seen, omitted_share=shares,
                 lower_bound=float(bound),
                 certified_gap=float((f - bound) / f) if x is not None and f > 0 else float("inf"),
                 total_terms=int(sum(idx.size for _, idx, _ in terms)))
    if x is None:
        return np.zeros(n), status, float("inf")
    return x, status, float(f)  # F of the accepted x, computed for the check above


def _solve_clarabel(P, S, B, terms, rx, proto, Dm, hard, upper, n, obj_scale: float
                    ) -> tuple[np.ndarray | None, str, float]:
    """One cvxpy + Clarabel solve of the penalized problem over the given rows.

    The dose of the penalized rows is a variable of its own (in units of Rx), defined once by
    d = (P x + S t) / rx: the target's under- and over-dose penalties share it instead of each
    carrying P's rows, and its entries stay of order one. The beamlet block of the KKT system is
    dense (every target voxel sees ~30 beamlets of each beam), so Clarabel runs faer's
    supernodal factorization (dense kernels: 0.34 s per iteration against QDLDL's 2.8 s on a
    2,000-variable dense block), on the job's threads.

    The objective is multiplied by ``obj_scale`` (1 / an F known to be at least the optimum), so
    that it is of order one: Clarabel's relative gap is taken against max(1, |objective|), so on
    F ~ 0.01 its 1e-6 would be 1e-4 of F. Returns (x, status, a lower bound of the reduced
    problem's optimum, hence of the full one's): the primal objective less Clarabel's gap at
    termination."""
    mu = proto.mu_weight / n  # the full problem's n: the working set drops rows, not columns
    sw = proto.smooth_weight / max(Dm.shape[0], 1)
    x = cp.Variable(n, nonneg=True)
    t = cp.Variable(B.shape[0])
    d = cp.Variable(P.shape[0])
    cons = [d == (P / rx) @ x + (S / rx) @ t, t == B @ x]
    obj = [mu * cp.sum(x)]
    live = [(p, idx, w) for p, idx, w in terms if idx.size]
    if live:
        # every term's positive part in one vector r >= 0, as a linear epigraph; the weights
        # and the smoothing enter as quadratic forms Clarabel takes as they are (sum_squares
        # of an expression would add one auxiliary variable per row: 3,400 on patient2)
        r = cp.Variable(sum(idx.size for _, idx, _ in live), nonneg=True)
        start = 0
        for p, idx, _ in live:
            thr, part = p.threshold_gy / rx, r[start:start + idx.size]
            cons.append(part >= (thr - d[idx]) if p.kind == "under" else part >= (d[idx] - thr))
            start += idx.size
        weights = np.concatenate([p.weight * w for p, _, w in live])
        obj.append(cp.quad_form(r, cp.psd_wrap(sp.diags(weights, format="csc"))))
    if Dm.shape[0]:
        obj.append(cp.quad_form(x, cp.psd_wrap(sp.csc_matrix(sw * (Dm.T @ Dm)))))
    cons += [d[idx] <= lim / rx for idx, lim in hard if idx.size]
    if upper is not None:
        cons.append(x <= upper)
    prob = cp.Problem(cp.Minimize(obj_scale * cp.sum(obj)), cons)
    # a relative gap of 1e-6 is 1,000 times tighter than the 0.1 % certification needs and
    # saves the last iterations of Clarabel's default 1e-8
    prob.solve(solver=cp.CLARABEL, tol_gap_rel=CLARABEL_GAP_REL, tol_gap_abs=CLARABEL_GAP_ABS,
               tol_feas=1e-7, direct_solve_method="faer", max_threads=job_threads())
    if x.value is None:
        return None, str(prob.status), -np.inf
    p = float(prob.value)
    bound = (p - max(CLARABEL_GAP_ABS, CLARABEL_GAP_REL * max(1.0, abs(p)))) / obj_scale
    return np.clip(np.asarray(x.value), 0, upper), str(prob.status), bound


def _has_lungs(patient: PatientLayout) -> bool:
    return any(side in patient.oars for side in ("Right Lung", "Left Lung"))


class FluenceOptimizer:
    """FMO for one patient: the structure rows and samples are prepared once per patient."""

    def __init__(self, patient: PatientLayout, protocol: Protocol | None = None,
                 constraints=LUNG_SBRT_5FX):
        # a layout without its dose matrix can score stored plans (metrics, checks); solving
        # needs the matrix: :meth:`with_dose` gives it
        self.patient = patient
        self.rx = patient.prescription_gy
        self.protocol = protocol or default_protocol(self.rx)
        # a limit on an organ the patient has not contoured cannot be checked (an imported CT)
        have = {"Target", *patient.oars, *(("Lungs-GTV",) if _has_lungs(patient) else ())}
        self.constraints = tuple(c for c in constraints if c.structure in have)
        self.unchecked = tuple(c for c in constraints if c.structure not in have)
        self.rows_excl = patient.structure_rows()
        self.rows_excl["Ring"] = ring_rows(patient)
        self.rows_full = self._full_rows()

    def with_dose(self, patient: PatientData) -> None:
        """Give the optimizer its patient's dose matrix (the layout must be the same patient)."""
        if patient.name != self.patient.name or patient.voxel_index.size != self.patient.voxel_index.size:
            raise ValueError(f"{patient.name}: the dose matrix is not {self.patient.name}'s")
        self.patient = patient

    @property
    def has_dose(self) -> bool:
        return getattr(self.patient, "dose", None) is not None

    def _dose(self):
        dm = getattr(self.patient, "dose", None)
        if dm is None:
            raise ValueError(f"{self.patient.name}: solving a plan needs the dose matrix; "
                             "give it with with_dose()")
        return dm

    def _full_rows(self) -> dict[str, RowSet]:
        """Rows of each structure with overlaps kept (how clinical DVHs are computed)."""
        masks = self.patient.phantom.masks
        out = {name: self.patient.rows_in(m) for name, m in masks.items()}
        if _has_lungs(self.patient):
            lungs = np.zeros(self.patient.phantom.shape, dtype=bool)
            for side in ("Right Lung", "Left Lung"):
                if side in masks:
                    lungs |= masks[side]
            out["Lungs-GTV"] = self.patient.rows_in(lungs)
        return out

    def beam_columns(self, beams: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Dose-matrix columns (beamlets) of the given beam nodes, and the beams' 0-based ids."""
        nodes = self.patient.nodes
        beam_nodes = [i for i in range(nodes.coords.shape[0]) if i != nodes.home]
        index = {n: k for k, n in enumerate(beam_nodes)}
        unknown = [b for b in beams if b not in index]
        if unknown:
            raise ValueError(f"{self.patient.name}: nodes {unknown} are not beam nodes")
        ids = np.array([index[b] for b in beams])
        return self._dose().columns_of(ids), ids

    def _system(self, cols: np.ndarray, rows: np.ndarray
                ) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
        """(P, S, B) with dose in Gy = P x + S (B x): primary, per-beam scatter, beam sums.

        The scatter is rank one per beam; materialized it would make A dense in every voxel a
        beam's scatter reaches, so the optimizer keeps it factored through B x (one auxiliary
        value per beam)."""
        dm = self._dose()
        beams = np.unique(dm.beamlet_beam[cols])
        P = sp.csr_matrix(dm.primary[:, cols][rows]) / 100.0  # cGy per MU -> Gy per MU
        S = sp.csr_matrix(dm.scatter[:, beams][rows]) / 100.0
        B = dm.beam_sum_operator(cols)[beams]
        return P, S, sp.csr_matrix(B)

    def solve(self, beams: list[int]) -> Plan:
        with blas_threads(1):  # a threaded dot product sums by thread: one, on any machine
            return self._solve(beams)

    def _solve(self, beams: list[int]) -> Plan:
        t0 = time.perf_counter()
        cols, _ = self.beam_columns(list(beams))
        proto = self.protocol
        rounds = 0
        x: np.ndarray | None = None  # a later round starts from the last round's plan
        while True:
            rounds += 1
            x, status = self._solve_once(cols, proto, x)
            plan = self._finish(list(beams), cols, x, status, proto, rounds, t0)
            failing = {c.structure for c in plan.checks if not c.passed}
            if not failing or rounds >= proto.max_rounds:
                return plan
            proto = self._escalate(proto, failing)

    def _escalate(self, proto: Protocol, failing: set[str]) -> Protocol:
        alias = {"Lungs-GTV": ("Right Lung", "Left Lung")}
        targets = set()
        for s in failing:
            targets.update(alias.get(s, (s,)))
        new = []
        for p in proto.penalties:
            if p.structure in targets and p.kind == "over":
                p = replace(p, weight=p.weight * proto.weight_growth, threshold_gy=0.9 * p.threshold_gy)
            new.append(p)
        return replace(proto, penalties=tuple(new))

    def _solve_once(self, cols: np.ndarray, proto: Protocol, start: np.ndarray | None = None
                    ) -> tuple[np.ndarray, str]:
        rows_used: dict[str, RowSet] = {}
        for p in proto.penalties:
            r = self.rows_excl.get(p.structure)
            if r is None or r.size == 0:
                continue
            k = r.size if p.structure == "Target" else proto.max_voxels_per_structure
            rows_used[p.structure] = r.subset(_sample(self.patient.voxel_index[r.rows], k,
                                                      self.patient.phantom.shape))
        all_rows = np.unique(np.concatenate([r.rows for r in rows_used.values()]))
        P, S, B = self._system(cols, all_rows)
        where = {s: np.searchsorted(all_rows, r.rows) for s, r in rows_used.items()}
        # scale variables so that a plan of ~Rx at the target has x of order 1
        ones = np.ones(cols.size)
        typical = float((P @ ones + S @ (B @ ones))[where["Target"]].mean())
        scale = self.rx / max(typical, 1e-12)
        terms = [(p, where[p.structure],
                  rows_used[p.structure].volume / rows_used[p.structure].volume.sum())
                 for p in proto.penalties if p.structure in where]
        P, S = P * scale, S * scale
        hard = [(where[s], lim) for s, lim in proto.hard_max_gy.items() if s in where]
        # the per-node MU limit, per beamlet: no beamlet opens for more MU than its beam may give
        upper = np.full(cols.size, proto.max_mu_per_node * N_FRACTIONS / scale)
        x0 = None if start is None else start / scale
        stats: dict = {}
        x, status, obj = solve_penalized(P, S, B, terms, self.rx, proto,
                                         self._smoothing_operator(cols), hard, upper, x0, stats)
        self.last_objective = obj
        self.last_stats = stats  # the solve's seconds; the Clarabel path's working-set rounds and sizes
        return np.clip(x, 0, None) * scale, status

    def _smoothing_operator(self, cols: np.ndarray) -> sp.csr_matrix:
        """Differences of neighbouring beamlets along the leaf travel, within each leaf row."""
        dm = self._dose()
        rects, beam = dm.beamlets[cols], dm.beamlet_beam[cols]
        order = np.lexsort((rects[:, 0], rects[:, 2], beam))
        a, b = order[:-1], order[1:]
        same = ((beam[a] == beam[b]) & (rects[a, 2] == rects[b, 2])
                & np.isclose(rects[a, 1], rects[b, 0]))
        a, b = a[same], b[same]
        k = np.arange(a.size)
        return sp.csr_matrix((np.r_[np.ones(a.size), -np.ones(a.size)], (np.r_[k, k], np.r_[a, b])),
                             shape=(a.size, cols.size))

    def _finish(self, beams, cols, x, status, proto, rounds, t0) -> Plan:
        dm = self._dose()
        dose = dm.dose(x, cols) / 100.0
        tr = self.rows_full["Target"]
        d95 = dose_at_volume(dose[tr.rows], 95, tr.volume)
        factor = self.rx / d95 if d95 > 0 else 0.0
        x = x * factor
        dose = dose * factor
        rects = dm.beamlets[cols]
        beam_of = np.searchsorted(np.unique(dm.beamlet_beam[cols]), dm.beamlet_beam[cols])
        mu = mu_per_beam(x, rects, beam_of, len(beams)) / N_FRACTIONS
        metrics = self.metrics(dose)
        checks = check_plan(metrics, self.rx, self.constraints)
        return Plan(patient=self.patient.name, beams=list(beams), weights=x, dose_gy=dose,
                    mu_per_beam=mu, total_mu=float(mu.sum()), beam_on_min=float(mu.sum()) / 1000.0,
                    normalization=float(factor), status=status,
                    objective=float(getattr(self, "last_objective", float("nan"))),
                    solve_seconds=time.perf_counter() - t0, rounds=rounds, checks=checks,
                    protocol=proto)

    def plan_record(self, plan: Plan) -> dict:
        """A plan as arrays and plain values, for the plan store (:meth:`plan_from_record`)."""
        return {"arrays": {"weights": plan.weights, "dose_gy": plan.dose_gy,
                           "mu_per_beam": plan.mu_per_beam},
                "meta": {"beams": [int(b) for b in plan.beams], "total_mu": plan.total_mu,
                         "beam_on_min": plan.beam_on_min, "normalization": plan.normalization,
                         "status": plan.status, "objective": plan.objective,
                         "solve_seconds": plan.solve_seconds, "rounds": plan.rounds,
                         "penalties": [[p.structure, p.kind, p.threshold_gy, p.weight]
                                       for p in plan.protocol.penalties]}}

    def plan_from_record(self, record: dict, beams: list[int]) -> Plan | None:
        """The stored plan, its metrics and checks recomputed from its dose; None when the
        record does not fit this patient (then the plan is optimized again)."""
        try:
            arr, meta = record["arrays"], record["meta"]
            dose = np.asarray(arr["dose_gy"], dtype=np.float64)
            if dose.shape != (self.patient.voxel_index.size,) or sorted(set(meta["beams"])) != \
                    sorted(set(beams)):
                return None
            proto = replace(self.protocol, penalties=tuple(
                Penalty(str(a), str(b), float(c), float(d)) for a, b, c, d in meta["penalties"]))
            checks = check_plan(self.metrics(dose), self.rx, self.constraints)
            return Plan(patient=self.patient.name, beams=list(meta["beams"]),
                        weights=np.asarray(arr["weights"]), dose_gy=dose,
                        mu_per_beam=np.asarray(arr["mu_per_beam"]),
                        total_mu=float(meta["total_mu"]), beam_on_min=float(meta["beam_on_min"]),
                        normalization=float(meta["normalization"]), status=str(meta["status"]),
                        objective=float(meta["objective"]),
                        solve_seconds=float(meta["solve_seconds"]), rounds=int(meta["rounds"]),
                        checks=checks, protocol=proto)
        except (KeyError, TypeError, ValueError):
            return None

    def metrics(self, dose: np.ndarray) -> dict[tuple[str, str], float]:
        rows = self.rows_full
        out: dict[tuple[str, str], float] = {}
        tr = rows["Target"]
        for k, v in target_metrics(dose[tr.rows], tr.volume).items():
            out["Target", k] = v
        # the prescription isodose: Rx as % of the maximum (CyberKnife plans: 60-85 %)
        out["Target", "Rx_isodose"] = 100.0 * self.rx / out["Target", "Dmax"]
        for s in (*self.patient.oars, *(("Lungs-GTV",) if "Lungs-GTV" in rows else ())):
            for k, v in oar_metrics(dose[rows[s].rows], rows[s].volume).items():
                out[s, k] = v
        body = rows["Body"]
        conf = conformity(dose[body.rows], float(tr.volume.sum()), self.rx, body.volume)
        for k, v in conf.items():
            out["Target", k] = v
        return out
