"""What a typical step costs on an instance, term by term: the unit in which the learned solvers
see every cost, so that their inputs have one size on every instance whatever its dose scale."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ckboo.core.instance import Instance


@dataclass(frozen=True)
class Scales:
    """What a typical step costs on an instance, term by term (objective units)."""

    leg: float  # median distance from a beam node to its nearest neighbour
    dose: float  # median beam score
    spread: float  # median spread penalty against the nearest neighbour

    @property
    def step(self) -> float:
        """sigma: the unit of every cost the network sees."""
        return self.leg + self.dose + self.spread


def instance_scales(inst: Instance) -> Scales:
    b = inst.beam_nodes
    d = inst.dist[np.ix_(b, b)].copy()
    np.fill_diagonal(d, np.inf)
    score = inst.beam_score[b]
    return Scales(leg=float(np.median(d.min(axis=1))), dose=float(np.median(score)),
                  spread=float(np.median(inst.spread[np.ix_(b, b)].max(axis=1))))
