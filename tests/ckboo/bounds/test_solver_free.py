"""The certified bounds: never above the optimum (brute force on enumerable instances, with
forbidden edges and open paths, several K), never above an ILS objective on validation."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ckboo.bounds.reporting import reporting_bound
from ckboo.bounds.solver_free import combinatorial_bound, instance_bound, qcr_bound
from ckboo.core.instance import Instance, load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.generator import GeneratorConfig, random_instance


def brute_force_optimum(inst: Instance) -> float:
    best = math.inf
    for perm in itertools.permutations(inst.beam_nodes.tolist(), inst.n_beams):
        b = evaluate(inst, list(perm))
        best = min(best, b.total)
    return best


def _small(seed: int, n_beam_nodes: int, n_beams: int, K: float, return_home: bool,
           n_forbidden: int) -> Instance:
    inst = random_instance(seed, GeneratorConfig(n_beam_nodes=n_beam_nodes, n_beams=n_beams,
                                                 spread_K=K, return_home=return_home))
    rng = np.random.default_rng(seed)
    pairs = list(itertools.combinations(range(inst.n_nodes), 2))
    pick = rng.choice(len(pairs), size=min(n_forbidden, len(pairs)), replace=False)
    return inst.with_changes(forbidden=[list(pairs[k]) for k in pick])


CASES = [(seed, nb, N, K, rh, nf)
         for seed, (nb, N) in enumerate([(7, 3), (8, 4), (9, 3), (12, 2), (6, 5), (8, 1)])
         for K in (0.0, 0.002, 0.05) for rh in (True, False) for nf in (0, 6)]


@pytest.mark.parametrize("seed,nb,N,K,rh,nf", CASES)
def test_bounds_never_exceed_the_brute_force_optimum(seed, nb, N, K, rh, nf):
    inst = _small(seed, nb, N, K, rh, nf)
    opt = brute_force_optimum(inst)
    for b in (combinatorial_bound(inst), qcr_bound(inst), instance_bound(inst)):
        if math.isinf(opt):
            assert b.value == math.inf or b.value <= opt
        else:
            assert b.value <= opt + 1e-12, (b, opt)
            assert math.isfinite(b.value)
    if inst.infeasibility:
        assert math.isinf(opt)  # and then both bounds say so
        assert qcr_bound(inst).value == math.inf


def test_qcr_dominates_the_combinatorial_bound_with_a_spread_term():
    """On the patients' kind of instance the QCR bound is the stronger one by far."""
    inst = load_instance(INSTANCES_DIR / "patients" / "patient1.json")
    q, c = qcr_bound(inst), combinatorial_bound(inst)
    assert q.value > c.value + 1.0 and q.method == "qcr"
    assert instance_bound(inst).value == q.value


def test_bound_is_monotone_in_its_budget_and_deterministic():
    inst = load_instance(INSTANCES_DIR / "validation" / "val-003.json")
    values = [qcr_bound(inst, iterations=k).value for k in (50, 200, 1000)]
    assert values == sorted(values)
    assert qcr_bound(inst).value == qcr_bound(inst).value


def test_bound_never_above_the_best_known_objectives_on_validation():
    """The best-known values are ILS objectives (long runs): 10 validation instances."""
    import pandas as pd

    best = pd.read_csv(INSTANCES_DIR / "validation" / "best_known.csv")
    for r in best.head(10).itertuples():
        inst = load_instance(INSTANCES_DIR / "validation" / f"{r.instance}.json")
        b = instance_bound(inst).value
        assert b <= r.objective


def test_brute_force_cases_exercise_every_bound():
    methods = {qcr_bound(_small(*c)).method for c in CASES}
    assert {"qcr", "enumeration"} <= methods


def test_exact_solver_starts_from_the_certified_bound_and_stays_below_the_optimum():
    import solvers  # noqa: F401
    from ckboo.core.registry import make_solver
    from ckboo.core.stop import Stop

    for c in CASES[::7]:
        inst = _small(*c)
        if inst.infeasibility:
            continue
        sol = make_solver("cpsat").solve(inst, Stop(deterministic_time=1.0))
        opt = brute_force_optimum(inst)
        assert instance_bound(inst).value <= sol.extras["bound"] <= opt + 1e-9, c
        assert sol.objective == pytest.approx(opt, abs=1e-6) if sol.status == "optimal" else True


def test_every_row_carries_a_bound_that_recomputes_from_its_source(tmp_path, capsys):
    """table1.csv: each row with an objective has the instance's best bound and the gap to it;
    ``bound_source`` names what produced the bound, and the number recomputes from it."""
    import json

    import pandas as pd

    from ckboo.cli import compare
    from ckboo.data.generator import write_set

    d = tmp_path / "inst"
    write_set("validation", d, GeneratorConfig(n_beam_nodes=14, n_beams=5), size=2)
    assert compare(["--instances", str(d), "--solvers", "heuristic,random,cpsat,clinical",
                 "--out", str(tmp_path / "o"), "--no-progress", "--no-fmo"]) == 0
    capsys.readouterr()
    df = pd.read_csv(tmp_path / "o" / "table1.csv", keep_default_na=False, na_values=[""])
    for r in df.itertuples():
        if r.method == "clinical":
            assert pd.isna(r.bound) and pd.isna(r.gap)
            continue
        inst = load_instance(r.instance_file)
        if r.bound_source in ("qcr", "combinatorial", "enumeration", "pair-lp", "pair-sdp-scs"):
            assert r.bound == reporting_bound(inst).value
        else:  # a solver's own proven bound, from its row in this run
            own = df[(df.instance == r.instance) & (df.method == r.bound_source)].iloc[0]
            assert r.bound == json.loads(own.extras)["bound"]
        assert r.bound <= r.objective and r.gap == max(0.0, (r.objective - r.bound) / r.objective)
    # the exact solver proves these small instances optimal, and the SDP with subtour cuts is
    # tight on them too: whichever is higher is the bound, and the optimal rows' gap is ~0
    assert set(df[df.method == "cpsat"]["status"]) == {"optimal"}
    assert set(df[df.method != "clinical"]["bound_source"]) <= {"cpsat", "pair-sdp-scs"}
    exact = df[df.method == "cpsat"]
    # (CP-SAT's bound is on coefficients floored at 1e-6 units, the others are floored to 1e-6)
    assert (exact["gap"] <= 1e-5).all()
