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
(paper 4.4). For speed the objective sees every PTV voxel and a deterministic, evenly strided
sample of at most ``max_voxels_per_structure`` voxels of every other structure; every reported
metric uses the full voxel set.

After the solve the plan is scaled so that target D95 equals the prescription exactly (the
paper's tables all show D95 = Rx); the scale factor is reported. When a clinical constraint then
fails, the penalty weight of the failing structure is multiplied by ``weight_growth`` and its
threshold lowered by 10 %, and the problem is solved again, at most ``max_rounds`` times (the
paper's procedure).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize

from ckboo.planning.clinical_check import LUNG_SBRT_5FX, CheckRow, check_plan
from ckboo.planning.dvh import conformity, dose_at_volume, oar_metrics, target_metrics
from ckboo.planning.patients import OARS, PatientData, RowSet

CLARABEL_GAP_REL = 1e-6  # Clarabel's relative duality gap at termination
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


def ring_rows(patient: PatientData, inner_mm: float = 10.0, outer_mm: float = 30.0) -> RowSet:
    """Rows of normal tissue (no target, no organ) between 1 and 3 cm from the PTV."""
    from scipy.ndimage import distance_transform_edt

    ph = patient.phantom
    dist = distance_transform_edt(~ph.masks["Target"], sampling=ph.spacing)
    ring = (dist > inner_mm) & (dist <= outer_mm) & ph.masks["Body"]
    for name in ("Target", *OARS):
        ring &= ~ph.masks[name]
    return patient.rows_in(ring)


def _sample(rows: np.ndarray, k: int) -> np.ndarray:
    if rows.size <= k:
        return rows
    return rows[np.linspace(0, rows.size - 1, k).astype(np.int64)]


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


def solve_penalized(P: sp.csr_matrix, S: sp.csr_matrix, B: sp.csr_matrix,
                    terms: list[tuple[Penalty, np.ndarray, np.ndarray]], rx: float,
                    proto: Protocol, Dm: sp.csr_matrix, hard: list[tuple[np.ndarray, float]] = (),
                    upper: np.ndarray | None = None, x0: np.ndarray | None = None
                    ) -> tuple[np.ndarray, str, float]:
    """min  sum_p w_p / rx^2 sum_i v_pi (one-sided gap_i)_+^2 + mu sum(x)/n + sw |Dm x|^2 / m
    over 0 <= x <= upper, dose d = P x + S t with t = B x (one value per beam: the factored
    scatter keeps both solvers' systems sparse). ``terms`` are (penalty, rows, weights summing
    to 1). ``x0`` warm-starts L-BFGS-B (a re-planning round starts from the last plan).
    Returns (x, status, objective value)."""
    n = P.shape[1]
    mu = proto.mu_weight / n
    sw = proto.smooth_weight / max(Dm.shape[0], 1)
    if proto.backend == "clarabel":
        # The dose of the penalized rows is a variable of its own (in units of Rx), defined once
        # by d = (P x + S t) / rx: the target's under- and over-dose penalties share it instead of
        # each carrying P's rows, which halves the constraint matrix (1.7 M nonzeros instead of
        # 2.7 M on a 25-beam plan) and the fill of the KKT factorization, and keeps its entries
        # of order one. What is left is intrinsic to an interior-point method on this engine: the
        # beamlet block of the KKT system is dense (every target voxel sees ~30 beamlets of each
        # beam), so each iteration factors a dense n x n block.
        x = cp.Variable(n, nonneg=True)
        t = cp.Variable(B.shape[0])
        d = cp.Variable(P.shape[0])
        cons = [d == (P / rx) @ x + (S / rx) @ t, t == B @ x]
        obj = []
        for p, idx, w in terms:
            thr = p.threshold_gy / rx
            r = cp.Variable(idx.size, nonneg=True)  # the positive part, as a linear epigraph
            cons.append(r >= (thr - d[idx]) if p.kind == "under" else r >= (d[idx] - thr))
            obj.append(p.weight * cp.sum_squares(cp.multiply(np.sqrt(w), r)))
        obj.append(mu * cp.sum(x))
        if Dm.shape[0]:
            obj.append(sw * cp.sum_squares(Dm @ x))
        cons += [d[idx] <= lim / rx for idx, lim in hard]
        if upper is not None:
            cons.append(x <= upper)
        prob = cp.Problem(cp.Minimize(cp.sum(obj)), cons)
        # a relative gap of 1e-6 is 1,000 times tighter than the 0.1 % certification needs and
        # saves the last iterations of Clarabel's default 1e-8
        prob.solve(solver=cp.CLARABEL, tol_gap_rel=CLARABEL_GAP_REL, tol_gap_abs=1e-10,
                   tol_feas=1e-7)
        if x.value is None:
            return np.zeros(n), str(prob.status), float("inf")
        return np.clip(np.asarray(x.value), 0, upper), str(prob.status), float(prob.value)
    if hard:
        raise ValueError("fmo: hard limits need backend='clarabel'")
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

    if x0 is None:
        x0 = np.ones(n)
    x0 = np.clip(x0, 0.0, upper)
    bounds = [(0, None)] * n if upper is None else list(zip(np.zeros(n), upper, strict=True))
    res = minimize(fg, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": proto.max_iter, "ftol": 1e-11, "gtol": 1e-8, "maxcor": 30})
    return res.x, "optimal" if res.success else f"inaccurate ({res.message})", float(res.fun)


class FluenceOptimizer:
    """FMO for one patient: the structure rows and samples are prepared once per patient."""

    def __init__(self, patient: PatientData, protocol: Protocol | None = None,
                 constraints=LUNG_SBRT_5FX):
        self.patient = patient
        self.rx = float(patient.case.spec.prescription_gy)
        self.protocol = protocol or default_protocol(self.rx)
        self.constraints = constraints
        self.rows_excl = patient.structure_rows()
        self.rows_excl["Ring"] = ring_rows(patient)
        self.rows_full = self._full_rows()

    def _full_rows(self) -> dict[str, RowSet]:
        """Rows of each structure with overlaps kept (how clinical DVHs are computed)."""
        masks = self.patient.phantom.masks
        out = {name: self.patient.rows_in(m) for name, m in masks.items()}
        out["Lungs-GTV"] = self.patient.rows_in(masks["Right Lung"] | masks["Left Lung"])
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
        return self.patient.dose.columns_of(ids), ids

    def _system(self, cols: np.ndarray, rows: np.ndarray
                ) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
        """(P, S, B) with dose in Gy = P x + S (B x): primary, per-beam scatter, beam sums.

        The scatter is rank one per beam; materialized it would make A dense in every voxel a
        beam's scatter reaches, so the optimizer keeps it factored through B x (one auxiliary
        value per beam)."""
        dm = self.patient.dose
        beams = np.unique(dm.beamlet_beam[cols])
        P = sp.csr_matrix(dm.primary[:, cols][rows]) / 100.0  # cGy per MU -> Gy per MU
        S = sp.csr_matrix(dm.scatter[:, beams][rows]) / 100.0
        B = dm.beam_sum_operator(cols)[beams]
        return P, S, sp.csr_matrix(B)

    def solve(self, beams: list[int]) -> Plan:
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
            rows_used[p.structure] = r.subset(_sample(np.arange(r.size), k))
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
        x, status, obj = solve_penalized(P, S, B, terms, self.rx, proto,
                                         self._smoothing_operator(cols), hard, upper, x0)
        self.last_objective = obj
        return np.clip(x, 0, None) * scale, status

    def _smoothing_operator(self, cols: np.ndarray) -> sp.csr_matrix:
        """Differences of neighbouring beamlets along the leaf travel, within each leaf row."""
        dm = self.patient.dose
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
        dm = self.patient.dose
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

    def metrics(self, dose: np.ndarray) -> dict[tuple[str, str], float]:
        rows = self.rows_full
        out: dict[tuple[str, str], float] = {}
        tr = rows["Target"]
        for k, v in target_metrics(dose[tr.rows], tr.volume).items():
            out["Target", k] = v
        # the prescription isodose: Rx as % of the maximum (CyberKnife plans: 60-85 %)
        out["Target", "Rx_isodose"] = 100.0 * self.rx / out["Target", "Dmax"]
        for s in (*OARS, "Lungs-GTV"):
            for k, v in oar_metrics(dose[rows[s].rows], rows[s].volume).items():
                out[s, k] = v
        body = rows["Body"]
        conf = conformity(dose[body.rows], float(tr.volume.sum()), self.rx, body.volume)
        for k, v in conf.items():
            out["Target", k] = v
        return out
