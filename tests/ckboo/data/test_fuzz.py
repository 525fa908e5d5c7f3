"""Property-based test of the loader: a mutated instance file either loads into an instance
every solver answers, or is refused with an InstanceError, never another exception.

Hypothesis supplies the mutator's random choices (and shrinks a failure to a small edit). The
10,000-file run is ``scripts/fuzz_instances.py``; this test keeps CI to a few hundred files.
"""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solvers  # noqa: F401  (registers every solver)
from ckboo.core.instance import InstanceError, load_instance
from ckboo.core.objective import evaluate
from ckboo.core.registry import make_solver, solver_names
from ckboo.core.solution import STATUSES
from ckboo.data.fuzz import TINY, mutated_file

ALL = {n: make_solver(n) for n in solver_names() if n != "clinical"}
LOADER_ONLY = {"heuristic": ALL["heuristic"]}
VAL = json.loads(json.dumps(TINY))


def _check(raw: bytes, path, chosen) -> None:
    path.write_bytes(raw)
    try:
        inst = load_instance(path)
    except InstanceError as exc:
        assert str(path) in str(exc) and "field '" in str(exc)
        return
    for name, solver in chosen.items():
        sol = solver.solve(inst, solver.default_stop, seed=0)
        assert sol.status in STATUSES, name
        if sol.sequence is not None:
            assert sol.objective == evaluate(inst, sol.sequence).total, name
        else:
            assert sol.status in ("infeasible", "unknown") and sol.extras.get("reason"), name


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rng=st.randoms(use_true_random=False))
def test_mutated_files_load_or_raise_instance_error(rng, tmp_path):
    _check(mutated_file(VAL, rng), tmp_path / "m.json", LOADER_ONLY)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rng=st.randoms(use_true_random=False))
def test_every_solver_handles_what_the_loader_accepts(rng, tmp_path):
    _check(mutated_file(VAL, rng), tmp_path / "m.json", ALL)
