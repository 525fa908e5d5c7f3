"""Solvers, registered by name. Importing this package registers every solver below."""

from solvers import clinical, cpsat, dqn, heuristic, ils, random_sampling  # noqa: F401  (registration)
