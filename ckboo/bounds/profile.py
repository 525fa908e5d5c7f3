"""Every certified bound of an instance at its work budget, with the anytime profile of those
that run in rounds: what ``scripts/bench_bounds.py --methods`` tabulates and draws.

The methods, cheapest first: the solver-free bound (QCR or combinatorial, whichever is higher),
the pair LP, the pair LP with triangle rounds, and the Shor SDP solved by SCS; above 160
beams, where those are not built, the pair LP and the SDP over the sparse layout. Each point is
(method, seconds since that method started, work done, certified value); the seconds are a
timing study, the work (rounds, SCS iterations) decides the value.
"""

from __future__ import annotations

import time

from ckboo.bounds.pair_lp import MAX_BEAMS, REPORTING_LP_ITERATIONS, SPARSE_NEIGHBOURS, pair_lp_bound
from ckboo.bounds.scs_sdp import SDP_ITERATIONS, scs_sdp_bound
from ckboo.bounds.solver_free import instance_bound
from ckboo.core.instance import Instance

TRIANGLE_ROUNDS = 10  # of 1,500 cuts each: the profile flattens after 5-8 on the patients


def bound_profile(inst: Instance, sdp_iterations: int = SDP_ITERATIONS,
                  triangle_rounds: int = TRIANGLE_ROUNDS) -> list[dict]:
    """One row per point: method, t_s, work, value (a certified bound; -inf where the method
    does not build its model, with the reason in ``note``)."""
    rows: list[dict] = []

    def add(method: str, t: float, work: int, value: float, note: str = "") -> None:
        rows.append({"method": method, "t_s": round(t, 3), "work": work, "value": value,
                     "note": note})

    t0 = time.perf_counter()
    b = instance_bound(inst)
    add("solver-free", time.perf_counter() - t0, 0, b.value, b.method)
    t0 = time.perf_counter()
    b = pair_lp_bound(inst, iteration_limit=REPORTING_LP_ITERATIONS)
    add("pair-lp", time.perf_counter() - t0, 0, b.value, str(b.detail.get("skipped", "")))
    t0 = time.perf_counter()
    b = pair_lp_bound(inst, triangle_rounds=triangle_rounds)
    points = b.detail.get("profile") or [(time.perf_counter() - t0, b.value)]
    for k, (t, v) in enumerate(points):
        add("pair-lp+triangles", t, k, v, str(b.detail.get("skipped", "")))
    t0 = time.perf_counter()
    b = scs_sdp_bound(inst, iterations=sdp_iterations)
    points = b.detail.get("profile") or [(time.perf_counter() - t0, 0, b.value)]
    for t, it, v in points:
        add("pair-sdp-scs", t, it, v, str(b.detail.get("skipped", "")))
    if len(inst.beam_nodes) > MAX_BEAMS:  # the dense models are not built: the sparse layout's
        t0 = time.perf_counter()
        b = pair_lp_bound(inst, iteration_limit=REPORTING_LP_ITERATIONS, neighbours=SPARSE_NEIGHBOURS)
        add("pair-lp-sparse", time.perf_counter() - t0, 0, b.value, str(b.detail.get("skipped", "")))
        t0 = time.perf_counter()
        b = scs_sdp_bound(inst, iterations=sdp_iterations, neighbours=SPARSE_NEIGHBOURS)
        points = b.detail.get("profile") or [(time.perf_counter() - t0, 0, b.value)]
        for t, it, v in points:
            add("pair-sdp-scs-sparse", t, it, v, str(b.detail.get("skipped", "")))
    return rows
