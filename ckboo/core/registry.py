"""The solver interface and the name -> solver registry the harness reads.

A solver is a class with a ``name``, keyword parameters in ``__init__`` and one method,
``solve(instance, stop, seed) -> Solution`` (``stop``: a :class:`ckboo.core.stop.Stop`). Decorate it
with :func:`register` and import its module from ``solvers/__init__.py``; the harness then runs
it by name. Each solver also says what it is (``role``, ``paper_name``, ``color``) and what
work budget it gets by default (``default_stop``), so the harness, the report and the figures
name no solver themselves.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from typing import Any, ClassVar

from ckboo.core.instance import Instance
from ckboo.core.solution import Solution
from ckboo.core.stop import Stop

ROLES = ("exact", "learned", "heuristic", "baseline", "reference")


class Solver(ABC):
    name: ClassVar[str]
    # False for references such as the clinical path: the tables show NA for objective and time.
    optimizes: ClassVar[bool] = True
    role: ClassVar[str] = "heuristic"
    paper_name: ClassVar[str | None] = None  # the paper's name for this method, where it has one
    color: ClassVar[str] = "tab:olive"  # one color per method in every figure
    headline: ClassVar[bool] = False  # the method the report's summaries lead with
    default_stop: ClassVar[Stop] = Stop()  # compare.py's default budget (work, not wall clock)

    def __init__(self, **params: Any) -> None:
        if params:
            raise TypeError(f"solver {self.name!r} takes no parameters, got {sorted(params)}")

    @abstractmethod
    def solve(self, instance: Instance, stop: Stop, seed: int) -> Solution:
        """Return a feasible solution (or status infeasible/unknown) within ``stop``'s limits."""

    def fingerprint(self) -> dict[str, Any]:
        """What besides the parameters decides this solver's result (e.g. a checkpoint's hash);
        part of the job store's key."""
        return {}


class UnknownSolverError(ValueError):
    pass


class SolverParameterError(ValueError):
    """A solver parameter that does not exist or has a bad value."""


def checked_int(solver: str, name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi], or a :class:`SolverParameterError` naming it (a bool, a
    float such as 2.5 or a string is refused, not truncated)."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise SolverParameterError(f"solver {solver!r}: {name} must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise SolverParameterError(f"solver {solver!r}: {name} must be in [{lo}, {hi}], got {value}")
    return int(value)


def checked_bool(solver: str, name: str, value: Any) -> bool:
    """``value`` if it is true or false, or a :class:`SolverParameterError` naming it (1, 0 and
    "yes" are refused: a sweep file's typo must not pass as a flag)."""
    if not isinstance(value, bool):
        raise SolverParameterError(f"solver {solver!r}: {name} must be true or false, got {value!r}")
    return value


def checked_float(solver: str, name: str, value: Any, lo: float, hi: float,
                  *, open_low: bool = False) -> float:
    """``value`` as a finite float in [lo, hi] ((lo, hi] with ``open_low``), or a
    :class:`SolverParameterError` naming it."""
    import math
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise SolverParameterError(f"solver {solver!r}: {name} must be a finite number, got {value!r}")
    v = float(value)
    if v < lo or v > hi or (open_low and v == lo):
        side = "(" if open_low else "["
        raise SolverParameterError(f"solver {solver!r}: {name} must be in {side}{lo:g}, {hi:g}], "
                                   f"got {value}")
    return v


_REGISTRY: dict[str, type[Solver]] = {}


def register(cls: type[Solver]) -> type[Solver]:
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{cls.__name__} needs a class attribute 'name'")
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"solver name {name!r} is registered twice")
    if cls.role not in ROLES:
        raise ValueError(f"solver {name!r}: role must be one of {ROLES}, got {cls.role!r}")
    _REGISTRY[name] = cls
    return cls


def solver_names() -> list[str]:
    """Registered names, optimizers first (in registration order), then the references."""
    return sorted(_REGISTRY, key=lambda n: not _REGISTRY[n].optimizes)


def solver_class(name: str) -> type[Solver]:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownSolverError(
            f"unknown solver {name!r}; registered: {', '.join(solver_names()) or 'none'}") from None


def solvers_with_role(role: str) -> list[str]:
    return [n for n in solver_names() if _REGISTRY[n].role == role]


def headline_solver() -> str | None:
    return next((n for n in solver_names() if _REGISTRY[n].headline), None)


def parameter_defaults(name: str) -> dict[str, Any]:
    """The keyword parameters of a solver's constructor with their defaults."""
    sig = inspect.signature(solver_class(name).__init__)
    return {p.name: p.default for p in list(sig.parameters.values())[1:]
            if p.kind is p.KEYWORD_ONLY or p.kind is p.POSITIONAL_OR_KEYWORD}


def resolved_parameters(name: str, params: dict[str, Any]) -> dict[str, Any]:
    """Every parameter of solver ``name``: the defaults updated by ``params`` (checked by name)."""
    defaults = parameter_defaults(name)
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise SolverParameterError(
            f"solver {name!r}: unknown parameter(s) {unknown}; "
            f"its parameters: {', '.join(sorted(defaults)) or 'none'}")
    return {**defaults, **params}


def make_solver(name: str, **params: Any) -> Solver:
    cls = solver_class(name)
    resolved_parameters(name, params)
    try:
        return cls(**params)
    except (TypeError, ValueError) as exc:
        if type(exc) not in (TypeError, ValueError):  # a specific error (a bad checkpoint file)
            raise
        raise SolverParameterError(f"solver {name!r}: {exc}") from None
