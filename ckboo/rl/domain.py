"""The training domain of a checkpoint, and the check that an instance lies inside it.

A learned solver answers on any instance, but on one unlike its training data its answer may be
poor with nothing to show for it. The trainer records, over every instance it trained on, the
range of each :func:`descriptor` entry (sizes, K, the bounded context after normalization, the
tails of the normalized dose features, the lowest node elevation, the forbidden-edge share);
:func:`outside` lists what an instance has outside those ranges, and the DQN solvers put that
list in the row's ``extras['warnings']`` (the report shows it).
"""

from __future__ import annotations

import numpy as np

from ckboo.core.instance import Instance
from ckboo.rl.env import context_features, instance_scales

DESCRIPTOR_KEYS = (
    "nodes", "n_beams", "spread_K", "log_dose_over_sigma", "log_leg_over_sigma",
    "log_spread_over_sigma", "score_upper_tail", "score_lower_tail", "min_elevation_deg",
    "forbidden_share",
)
# what a value may exceed the recorded range by before it counts as outside (relative to the
# range's width, so that an instance just past the last training draw does not warn)
TOLERANCE = 0.05


def descriptor(inst: Instance) -> dict[str, float]:
    sc = instance_scales(inst)
    ctx = context_features(inst, sc)
    b = inst.beam_nodes
    score = inst.beam_score[b]
    med = float(np.median(score))
    with np.errstate(divide="ignore"):
        upper = float(np.log(score.max() / med)) if med > 0 else 0.0
        lower = float(np.log(med / max(score.min(), 1e-300))) if med > 0 else 0.0
    m = b.size
    return {
        "nodes": float(m), "n_beams": float(inst.n_beams), "spread_K": float(inst.spread_K),
        "log_dose_over_sigma": float(ctx[0] * 4.0), "log_leg_over_sigma": float(ctx[1] * 4.0),
        "log_spread_over_sigma": float(ctx[2] * 4.0),
        "score_upper_tail": upper, "score_lower_tail": lower,
        "min_elevation_deg": float(np.degrees(np.arcsin(np.clip(inst.directions[b, 2], -1, 1))).min()),
        "forbidden_share": len(inst.forbidden) / max(1, m * (m - 1) // 2),
    }


class DomainRecorder:
    """Running min/max of every descriptor entry over the training instances."""

    def __init__(self) -> None:
        self.lo = {k: np.inf for k in DESCRIPTOR_KEYS}
        self.hi = {k: -np.inf for k in DESCRIPTOR_KEYS}
        self.count = 0

    def add(self, inst: Instance) -> None:
        for k, v in descriptor(inst).items():
            self.lo[k] = min(self.lo[k], v)
            self.hi[k] = max(self.hi[k], v)
        self.count += 1

    def ranges(self) -> dict[str, list[float]]:
        return {k: [float(self.lo[k]), float(self.hi[k])] for k in DESCRIPTOR_KEYS if self.count}


def outside(inst: Instance, ranges: dict[str, list[float]]) -> list[str]:
    """One line per descriptor entry of ``inst`` outside ``ranges`` (empty: inside)."""
    out = []
    for k, v in descriptor(inst).items():
        if k not in ranges:
            continue
        lo, hi = ranges[k]
        slack = TOLERANCE * max(hi - lo, 1e-9)
        if v < lo - slack or v > hi + slack:
            out.append(f"{k} = {v:.4g} outside the training range [{lo:.4g}, {hi:.4g}]")
    return out
