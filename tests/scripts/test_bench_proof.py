"""bench_proof: the incumbents are the main table's best plans, a proof is stored with its tree
and read back (not recomputed) when nothing changed, and recomputed when a setting did."""

from __future__ import annotations

import importlib.util
import json
import sys

import pandas as pd

from ckboo.core.instance import save_instance
from ckboo.core.objective import evaluate
from tests.ckboo.bounds.test_beam_branch import _first_feasible
from tests.ckboo.bounds.test_solver_free import _small
from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("bench_proof", REPO / "scripts" / "bench_proof.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["bench_proof"] = bench
spec.loader.exec_module(bench)

SETTINGS = {"deadline_s": 600.0, "max_nodes": 300, "root_iterations": 400, "node_iterations": 200,
            "workers": 1}


def test_best_known_plans_are_the_least_objective_rows(tmp_path):
    t = pd.DataFrame({"instance": ["a", "a", "b", "b"], "objective": [2.0, 1.0, None, 3.0],
                      "sequence": ["1 2", "3 4", "5 6", "7 8"]})
    t.to_csv(tmp_path / "t.csv", index=False)
    assert bench.best_known_plans(tmp_path / "t.csv") == {"a": [3, 4], "b": [7, 8]}


def test_a_proof_is_stored_with_its_tree_and_read_back(tmp_path):
    inst = _small(8, 10, 4, 0.2, True, 0)
    path = save_instance(inst, tmp_path / "small.json")
    start = _first_feasible(inst)
    store = tmp_path / "proof"
    store.mkdir()
    d = bench.prove(path, start, SETTINGS, store)
    assert d["status"] == "optimal" and d["bound"] <= d["incumbent"]
    assert d["incumbent"] == evaluate(inst, [int(b) for b in d["sequence"].split()]).total
    assert sum(d["regions"].values()) == len(d["tree"]) > 0
    stored = json.loads((store / "small.json").read_text())
    assert stored["key"] == d["key"]
    (store / "small.json").write_text(json.dumps({**stored, "bound": -1.0}))
    assert bench.prove(path, start, SETTINGS, store)["bound"] == -1.0  # read back, not rerun
    again = bench.prove(path, start, {**SETTINGS, "max_nodes": 1}, store)
    assert again["key"] != d["key"] and again["status"] == "budget" and again["nodes"] == 1

