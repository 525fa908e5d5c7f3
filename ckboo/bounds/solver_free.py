"""Certified lower bounds on an instance's optimal objective, for every row's proven gap.

The objective is travel + dose + spread: sum of the legs, sum_b f_b over the chosen beams, and
sum_{a<b} s_ab over chosen pairs. Two bounds, both exact arithmetic on the instance's own
matrices, no solver:

- ``combinatorial``: each chosen beam pays its dose, half its two cheapest legs and half its
  N - 1 smallest spread penalties; the N cheapest such beams plus home's half legs. Weak on
  the spread term (it charges each beam its *farthest* partners).
- ``qcr`` (quadratic convex reformulation, Billionnet & Elloumi 2007, Math. Program. 109): for
  0/1 y, sum_{a<b} s_ab y_a y_b = 1/2 y'(S + mu I) y - 1/2 mu sum_b y_b for any mu. With mu
  the smallest shift that makes S + mu I positive semidefinite, the right-hand side is convex,
  and its minimum over the continuous set {0 <= y <= 1, sum y = N}, with the dose and the
  per-beam half legs as a linear term, is a lower bound. The spread kernel K / (1 - cos a) is
  nearly positive definite on a lattice of nodes (lambda_min(S) is -0.14 against lambda_max
  0.83 on patient1), so little is lost there; where nearly coincident nodes make it far from
  PSD, the penalties are capped first (see :func:`qcr_bound`). Measured on the patients:
  10.135 / 11.763 / 11.356 against CP-SAT's own bound of 9.282 / 10.905 / 10.004 at its
  default budget; on val-000..009 6.98-7.88 against CP-SAT's 7.34-8.70 after 600 s; 0.1 s
  per 100-node instance, idle.

The convex problem is solved by accelerated projected gradient (FISTA) in numpy; the bound
reported is not the solver's objective but the Frank-Wolfe dual value at its last iterate,
g(y) + min_{z in P} grad g(y)'(z - y) <= min_P g, which holds for *any* y and needs only a sort:
the bound is valid however far the iteration got, and improves with it. It is rounded down to
1e-6 (and a margin for float rounding) so that it is the same number on any machine.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ckboo.core.instance import Instance

# a work budget, so the bound is a function of the instance alone (converged to 1e-6 on the
# patients within 1,000 iterations; it stops earlier once its dual gap is closed)
QCR_ITERATIONS = 1000
CAP_QUANTILES = (0.9, 0.97, 0.99, 0.997, 1.0)  # spread caps tried, as percentiles of S
CAP_TRIAL_ITERATIONS = 300
DIGITS = 10**6  # bounds are rounded down to 1e-6


@dataclass(frozen=True)
class Bound:
    """A certified lower bound on the optimal objective and what produced it."""

    value: float
    method: str
    detail: dict[str, Any] = field(default_factory=dict)


def floor_bound(v: float, scale_of_terms: float) -> float:
    """Round down to 1e-6 after a margin of 1e-12 x the terms' magnitude for float rounding."""
    margin = 1e-12 * max(1.0, scale_of_terms)
    return math.floor((v - margin) * DIGITS) / DIGITS


@dataclass(frozen=True)
class _Parts:
    beams: np.ndarray  # node index of each beam column
    f: np.ndarray  # dose score per beam
    legs: np.ndarray  # per-beam lower bound on its share of the travel
    offset: float  # home's share of the travel (and, for open paths, the end correction)
    usable: np.ndarray  # False: the beam cannot be in any sequence (too few allowed edges)
    S: np.ndarray  # spread penalties among beams


def _parts(inst: Instance) -> _Parts:
    """Split the travel into per-node shares: the path's length is half the sum over its nodes
    of their incident legs; a node's legs cost at least its cheapest allowed ones."""
    B, h = inst.beam_nodes, inst.home
    D = np.where(inst.allowed, inst.dist, np.inf)
    nbr = np.sort(D[np.ix_(B, np.r_[h, B])], axis=1)  # column of itself is inf (diagonal)
    d1 = nbr[:, 0]
    d2 = nbr[:, 1] if nbr.shape[1] > 1 else np.full(len(B), np.inf)
    home_legs = np.sort(D[h, B])
    if inst.return_home:
        usable = np.isfinite(d2)
        legs = np.where(usable, (d1 + np.where(usable, d2, 0.0)) / 2, 0.0)
        offset = float(home_legs[:2].sum() / 2) if np.isfinite(home_legs[:2]).all() else 0.0
    else:
        # the last beam has one leg: charge every beam two, then take back the largest second
        # leg any beam is charged (at least the last beam's); a beam with one allowed edge
        # can only be last and is charged 0 for its second
        usable = np.isfinite(d1)
        second = np.where(np.isfinite(d2), d2, 0.0)
        legs = np.where(usable, (np.where(usable, d1, 0.0) + second) / 2, 0.0)
        give_back = float(np.max(second[usable])) / 2 if usable.any() else 0.0
        offset = (float(home_legs[0]) / 2 if np.isfinite(home_legs[0]) else 0.0) - give_back
    return _Parts(beams=B, f=inst.beam_score[B], legs=legs, offset=offset, usable=usable,
                  S=inst.spread[np.ix_(B, B)])


def single_beam_bound(inst: Instance) -> Bound:
    """N = 1: the optimum itself (one beam, one or two legs to home)."""
    B, h = inst.beam_nodes, inst.home
    ok = inst.allowed[h, B]
    legs = inst.dist[h, B] * (2 if inst.return_home else 1)
    cost = np.where(ok, inst.beam_score[B] + legs, np.inf)
    v = float(cost.min())
    return Bound(floor_bound(v, v), "enumeration") if math.isfinite(v) else Bound(math.inf, "infeasible")


def combinatorial_bound(inst: Instance) -> Bound:
    if inst.infeasibility:
        return Bound(math.inf, "infeasible", {"reason": inst.infeasibility})
    if inst.n_beams == 1:
        return single_beam_bound(inst)
    p, N = _parts(inst), inst.n_beams
    S = np.where(np.eye(len(p.beams), dtype=bool), np.inf, p.S)
    spread_share = np.sort(S, axis=1)[:, :N - 1].sum(axis=1) / 2
    c = np.where(p.usable, p.f + p.legs + spread_share, np.inf)
    v = float(np.sort(c)[:N].sum() + p.offset)
    return Bound(floor_bound(v, v), "combinatorial")


def _project(v: np.ndarray, upper: np.ndarray, total: float) -> np.ndarray:
    """Euclidean projection onto {0 <= y <= upper, sum y = total}: y = clip(v - tau, 0, upper)
    with the shift tau where phi(tau) = sum clip(v - tau, 0, upper) crosses ``total``. phi is
    piecewise linear and decreasing, with slope -1 added at each v_i - upper_i and removed at
    each v_i: sorting those 2n knots gives phi at all of them by a cumulative sum, O(n log n)."""
    free = upper > 0
    vv, uu = v[free], upper[free]
    knots = np.concatenate([vv - uu, vv])
    change = np.concatenate([-np.ones(vv.size), np.ones(vv.size)])
    order = np.argsort(knots, kind="stable")
    t, slope = knots[order], np.cumsum(change[order])  # slope of phi right of each knot
    phi = float(uu.sum()) + np.concatenate([[0.0], np.cumsum(slope[:-1] * np.diff(t))])
    k = int(np.searchsorted(-phi, -total))  # first knot with phi <= total
    if k == 0:
        tau = float(t[0])
    elif k >= t.size:
        tau = float(t[-1])
    else:
        t0, t1, s0, s1 = t[k - 1], t[k], phi[k - 1], phi[k]
        tau = float(t0 + (s0 - total) * (t1 - t0) / (s0 - s1)) if s0 != s1 else float(t1)
    out = np.zeros_like(v)
    out[free] = np.clip(vv - tau, 0.0, uu)
    return out


def _qcr_value(p: _Parts, N: int, iterations: int, deadline: float | None
               ) -> tuple[float, float, float]:
    """(certified value, primal value, magnitude of the terms) of the QCR relaxation of ``p``
    with the smallest uniform shift mu that makes S + mu I PSD, plus a margin that keeps it so
    under rounding."""
    eig = np.linalg.eigvalsh(p.S)
    lam_min, lam_max = float(eig[0]), float(eig[-1])
    mu = max(0.0, -lam_min) + 1e-9 * max(1.0, abs(lam_max), abs(lam_min))
    upper = p.usable.astype(float)
    Q = p.S + mu * np.eye(len(p.beams))
    c = p.f + p.legs - 0.5 * mu
    L = max(lam_max + mu, 1e-12)  # the gradient's Lipschitz constant: FISTA's step is 1 / L

    def g(y: np.ndarray) -> float:
        return float(0.5 * y @ Q @ y + c @ y)

    def dual(y: np.ndarray) -> float:
        grad = Q @ y + c
        z_cost = np.sort(grad[p.usable])[:N].sum()  # min over the polytope of grad'z
        return g(y) + float(z_cost - grad @ y)

    y = _project(np.full(len(p.beams), N / max(1, int(p.usable.sum()))), upper, N)
    x = x_prev = y.copy()
    t, best = 1.0, -math.inf
    for k in range(iterations):
        x = _project(y - (Q @ y + c) / L, upper, N)
        t_next = 0.5 * (1 + math.sqrt(1 + 4 * t * t))
        y = x + ((t - 1) / t_next) * (x - x_prev)
        x_prev, t = x, t_next
        if k % 50 == 49 or k == iterations - 1:
            best = max(best, dual(x))
            if g(x) - best <= 1e-9 * max(1.0, abs(best)):  # converged: the gap is closed
                break
            if deadline is not None and time.perf_counter() >= deadline:
                break  # the dual value so far is still a bound
    return best, g(x), float(np.abs(Q).sum() + np.abs(c).sum())


def qcr_bound(inst: Instance, iterations: int = QCR_ITERATIONS, deadline: float | None = None
              ) -> Bound:
    """The QCR bound on a capped spread matrix min(S, cap), with the smallest uniform shift
    that makes it PSD (plus a margin that keeps it so under rounding). Lowering penalties only
    lowers the objective, so every cap gives a valid bound; a cap trades the spread it gives up
    against the shift it saves. Nearly coincident beams (the random validation instances:
    lambda_min -9.6 against lambda_max 9.6 on val-000) make the uncapped shift ruinous; capped at
    the 99th percentile of the penalties the bound there is 6.64 instead of below zero. The caps
    tried are fixed percentiles (a short run each), the best one then gets ``iterations``.
    At ``deadline`` (perf_counter) it stops and returns the best certified value so far."""
    if inst.infeasibility:
        return Bound(math.inf, "infeasible", {"reason": inst.infeasibility})
    if inst.n_beams == 1:
        return single_beam_bound(inst)
    p, N = _parts(inst), inst.n_beams
    positive = p.S[p.S > 0]
    caps = sorted({float(np.quantile(positive, q)) for q in CAP_QUANTILES}) if positive.size else [0.0]

    def run(cap: float, its: int) -> tuple[float, float, float]:
        return _qcr_value(replace(p, S=np.minimum(p.S, cap)), N, its, deadline)

    def out_of_time() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    best = (-math.inf, caps[0], 0.0, 0.0)  # value, cap, primal, magnitude
    for k, cap in enumerate(caps if len(caps) > 1 else []):  # short trials pick the cap
        if k > 0 and out_of_time():
            break
        v, primal, magnitude = run(cap, CAP_TRIAL_ITERATIONS)
        if v > best[0]:
            best = (v, cap, primal, magnitude)
    if not (math.isfinite(best[0]) and out_of_time()):  # the full run on the best cap
        v, primal, magnitude = run(best[1], iterations)
        if v > best[0]:
            best = (v, best[1], primal, magnitude)
    v, cap, primal, magnitude = best
    return Bound(floor_bound(v + p.offset, magnitude), "qcr",
                 {"cap": cap, "primal": primal + p.offset, "iterations": iterations})


def instance_bound(inst: Instance, deadline: float | None = None) -> Bound:
    """The better of the two (QCR on every instance measured: by 1.9-2.8 objective units on the
    patients, 1.7 on val-000; they coincide for K = 0)."""
    a, b = combinatorial_bound(inst), qcr_bound(inst, deadline=deadline)
    return a if a.value > b.value else b
