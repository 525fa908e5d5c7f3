"""Stopping criteria: what ends a solve, as data (after PyVRP's ``stop`` module).

A result decided by a wall clock depends on how fast and how busy the machine is; a result
decided by counted work does not. So a :class:`Stop` carries both kinds of limit:

- **work limits**, deterministic: ``max_iterations`` (the solver's main-loop iterations: ILS
  kicks, polish kicks), ``max_stall`` (iterations without improvement of the best) and
  ``deterministic_time`` (CP-SAT's operation count, in its "deterministic seconds");
- **a wall-clock limit**, ``time_limit_s``, that counts everything the solver does (model
  building, warm starts, packaging).

A stop with any work limit is a *work* budget: the same command gives the same objectives and
sequences on any machine. Its wall limit, if set, is a safety cap that should never fire; when
it does, the row's ``extras["stopped_by"]`` says ``time`` and the result is no longer
reproducible. A stop with only a wall limit is a *time* budget, for timing studies.

Each solve gets its own :class:`Tracker` (``stop.start()``), which counts iterations and
stall and knows the deadline; solvers call it once per iteration of their main loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

WORK_FIELDS = ("max_iterations", "max_stall", "deterministic_time")
IMPROVEMENT_EPS = 1e-9


class StopError(ValueError):
    """A stopping criterion that cannot be met or read (named field and value)."""


@dataclass(frozen=True)
class Stop:
    time_limit_s: float | None = None
    max_iterations: int | None = None
    max_stall: int | None = None
    deterministic_time: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            integral = f.name in ("max_iterations", "max_stall")
            ok = (isinstance(v, int) and not isinstance(v, bool) and v >= 0) if integral else (
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0)
            if not ok:
                need = "an integer >= 0" if integral else "a finite number > 0"
                raise StopError(f"stop: field {f.name!r} must be {need} (value: {v!r})")

    @property
    def kind(self) -> str:
        """'work' (deterministic), 'time' (wall clock decides) or 'none' (no limit at all)."""
        if any(getattr(self, k) is not None for k in WORK_FIELDS):
            return "work"
        return "time" if self.time_limit_s is not None else "none"

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "stop") -> Stop:
        if not isinstance(data, Mapping):
            raise StopError(f"{where}: expected a table of limits (value: {data!r})")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise StopError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
        try:
            return cls(**dict(data))
        except StopError as exc:
            raise StopError(f"{where}: {str(exc).removeprefix('stop: ')}") from None

    def with_wall_cap(self, seconds: float | None) -> Stop:
        """This stop with a wall limit of at most ``seconds`` (a safety cap for work budgets)."""
        if seconds is None:
            return self
        cap = seconds if self.time_limit_s is None else min(self.time_limit_s, seconds)
        return replace(self, time_limit_s=cap)

    def label(self) -> str:
        """Short human text: 'stall 300, iterations 3000' or '10 s'."""
        parts = []
        if self.max_stall is not None:
            parts.append(f"stall {self.max_stall}")
        if self.max_iterations is not None:
            parts.append(f"iterations {self.max_iterations}")
        if self.deterministic_time is not None:
            parts.append(f"dtime {self.deterministic_time:g}")
        if self.time_limit_s is not None:
            parts.append(f"{self.time_limit_s:g} s" + (" cap" if self.kind == "work" else ""))
        return ", ".join(parts) or "unlimited"

    def start(self, t0: float | None = None) -> Tracker:
        """A fresh tracker for one solve; ``t0`` (perf_counter) when the solve began."""
        return Tracker(self, t0)


class Tracker:
    """The running state of one solve's stop: elapsed time, iterations, stall."""

    def __init__(self, stop: Stop, t0: float | None = None):
        self.stop = stop
        self.t0 = time.perf_counter() if t0 is None else t0
        self.iterations = 0
        self.stall = 0
        self.best = math.inf
        self.stopped_by: str | None = None

    @property
    def deadline(self) -> float | None:
        limit = self.stop.time_limit_s
        return None if limit is None else self.t0 + limit

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def remaining(self) -> float:
        """Wall seconds left (inf without a wall limit)."""
        d = self.deadline
        return math.inf if d is None else max(0.0, d - time.perf_counter())

    def out_of_time(self) -> bool:
        d = self.deadline
        if d is not None and time.perf_counter() >= d:
            self.stopped_by = self.stopped_by or "time"
            return True
        return False

    def __call__(self, best_cost: float) -> bool:
        """Record one finished iteration with the best cost so far; True when the solve stops."""
        self.iterations += 1
        if best_cost < self.best - IMPROVEMENT_EPS:
            self.best, self.stall = best_cost, 0
        else:
            self.stall += 1
        return self.done()

    def done(self) -> bool:
        """True when any limit is reached (without counting an iteration)."""
        s = self.stop
        if s.max_stall is not None and self.stall >= s.max_stall:
            self.stopped_by = self.stopped_by or "stall"
        elif s.max_iterations is not None and self.iterations >= s.max_iterations:
            self.stopped_by = self.stopped_by or "iterations"
        else:
            self.out_of_time()
        return self.stopped_by is not None

    def child(self, stop: Stop) -> Tracker:
        """A tracker for a sub-search (a warm start, a polish) with its own work limits and at
        most this solve's remaining wall time: the parent's deadline is never exceeded."""
        left = self.remaining()
        return Tracker(stop.with_wall_cap(None if math.isinf(left) else left))



NO_LIMIT = Stop()
