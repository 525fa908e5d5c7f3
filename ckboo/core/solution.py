"""What a solver returns: a sequence plus the shared evaluator's breakdown of it."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ckboo.core.instance import Instance
from ckboo.core.objective import Breakdown, evaluate

# optimal/feasible: a solution is present; infeasible: proven that none exists; unknown: none
# found within the limits; reference: a fixed, non-optimized path (the clinical plan).
STATUSES = ("optimal", "feasible", "infeasible", "unknown", "reference")


class InfeasibleSolutionError(RuntimeError):
    """A solver produced a path over a forbidden edge: a bug in that solver, never a result."""


@dataclass(frozen=True)
class Solution:
    solver: str
    instance: str
    sequence: tuple[int, ...] | None
    breakdown: Breakdown | None
    status: str
    wall_time_s: float
    seed: int
    extras: Mapping[str, Any] = field(default_factory=dict)

    @property
    def objective(self) -> float:
        return self.breakdown.total if self.breakdown is not None else math.nan

    @property
    def has_path(self) -> bool:
        return self.sequence is not None


def make_solution(instance: Instance, solver: str, sequence: Sequence[int] | None, *,
                  status: str, wall_time_s: float, seed: int,
                  extras: Mapping[str, Any] | None = None, full_length: bool = True) -> Solution:
    """Evaluate ``sequence`` with the one evaluator and package it; refuse infeasible paths."""
    if status not in STATUSES:
        raise ValueError(f"unknown status {status!r}; expected one of {STATUSES}")
    breakdown = None
    seq: tuple[int, ...] | None = None
    if sequence is not None:
        seq = tuple(int(v) for v in sequence)
        breakdown = evaluate(instance, seq, full_length=full_length)
        if not breakdown.feasible:
            raise InfeasibleSolutionError(
                f"solver {solver!r} returned a path over a forbidden edge on {instance.name}")
        if not math.isfinite(breakdown.total):  # the load-time ranges make this a bug
            raise ArithmeticError(f"solver {solver!r}: objective {breakdown.total} is not finite on "
                                  f"{instance.name}; the instance's ranges should prevent this")
    elif status in ("optimal", "feasible", "reference"):
        raise ValueError(f"status {status!r} needs a sequence")
    return Solution(solver=solver, instance=instance.name, sequence=seq, breakdown=breakdown,
                    status=status, wall_time_s=float(wall_time_s), seed=int(seed),
                    extras=dict(extras or {}))
