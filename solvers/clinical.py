"""The clinical reference: every beam node, in the manufacturer-like fixed order.

Not an optimizer: it visits all beam nodes, so the tables show its arm distance and treatment
time but mark objective and execution time not applicable, as the paper's Table 1 does. The
order is the instance's ``clinical_order``; instances without one get a deterministic
serpentine sweep: rings of equal polar angle about the mean beam direction, each ring walked
by azimuth, alternating direction from ring to ring.
"""

from __future__ import annotations

import time

import numpy as np

from ckboo.core.instance import Instance
from ckboo.core.registry import Solver, register
from ckboo.core.solution import Solution, make_solution
from ckboo.core.stop import NO_LIMIT, Stop


def serpentine_order(instance: Instance) -> list[int]:
    beams = instance.beam_nodes
    d = instance.directions[beams]
    axis = d.mean(axis=0)
    norm = np.linalg.norm(axis)
    axis = axis / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    # an orthonormal frame (e1, e2, axis) for the azimuth
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    polar = np.arccos(np.clip(d @ axis, -1.0, 1.0))
    azimuth = np.arctan2(d @ e2, d @ e1)
    n_rings = max(1, int(round(np.sqrt(beams.size / 2))))
    edges = np.linspace(polar.min(), polar.max() + 1e-9, n_rings + 1)
    ring = np.clip(np.searchsorted(edges, polar, side="right") - 1, 0, n_rings - 1)
    order: list[int] = []
    for r in range(n_rings):
        members = np.flatnonzero(ring == r)
        az = azimuth[members]
        idx = members[np.lexsort((members, az))]
        order.extend(beams[idx[::-1] if r % 2 else idx].tolist())
    return order


@register
class ClinicalPath(Solver):
    name = "clinical"
    optimizes = False
    role = "reference"
    paper_name = "Clinical"
    color = "black"

    def solve(self, instance: Instance, stop: Stop = NO_LIMIT, seed: int = 0) -> Solution:
        t0 = time.perf_counter()
        given = instance.clinical_order is not None
        order = list(instance.clinical_order) if given else serpentine_order(instance)
        extras = {"order": "clinical_order" if given else "serpentine"}
        path = [instance.home, *order] + ([instance.home] if instance.return_home else [])
        if not all(instance.allowed[a, b] for a, b in zip(path[:-1], path[1:], strict=False)):
            extras["reason"] = "the clinical order uses a forbidden edge"
            return make_solution(instance, self.name, None, status="infeasible",
                                 wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras)
        return make_solution(instance, self.name, order, status="reference",
                             wall_time_s=time.perf_counter() - t0, seed=seed, extras=extras,
                             full_length=False)
