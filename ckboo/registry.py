"""The solver interface and the name -> solver registry the harness reads.

A solver is a class with a ``name``, keyword parameters in ``__init__`` and one method,
``solve(instance, *, time_limit, seed) -> Solution``. Decorate it with :func:`register` and
import its module from ``solvers/__init__.py``; the harness then runs it by name.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

from ckboo.instance import Instance
from ckboo.solution import Solution


class Solver(ABC):
    name: ClassVar[str]
    # False for references such as the clinical path: the tables show NA for objective and time.
    optimizes: ClassVar[bool] = True

    def __init__(self, **params: Any) -> None:
        if params:
            raise TypeError(f"solver {self.name!r} takes no parameters, got {sorted(params)}")

    @abstractmethod
    def solve(self, instance: Instance, *, time_limit: float, seed: int) -> Solution:
        """Return a feasible solution (or status infeasible/unknown) within ``time_limit`` s."""


class UnknownSolverError(ValueError):
    pass


_REGISTRY: dict[str, type[Solver]] = {}


def register(cls: type[Solver]) -> type[Solver]:
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{cls.__name__} needs a class attribute 'name'")
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"solver name {name!r} is registered twice")
    _REGISTRY[name] = cls
    return cls


def solver_names() -> list[str]:
    """Registered names, optimizers first (in registration order), then the references."""
    return sorted(_REGISTRY, key=lambda n: not _REGISTRY[n].optimizes)


def make_solver(name: str, **params: Any) -> Solver:
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise UnknownSolverError(
            f"unknown solver {name!r}; registered: {', '.join(solver_names()) or 'none'}") from None
    return cls(**params)
