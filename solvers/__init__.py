"""Solvers, registered by name. Importing this package registers every solver below."""

from solvers import clinical, heuristic, random_sampling  # noqa: F401  (registration)
