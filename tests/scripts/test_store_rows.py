"""store_rows: a job store read back as rows whose objectives and gaps recompute, the same as
the table the run itself wrote."""

from __future__ import annotations

import importlib.util
import sys

import pandas as pd

from ckboo.cli import compare
from ckboo.data.generator import GeneratorConfig, write_set
from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("store_rows", REPO / "scripts" / "store_rows.py")
store_rows = importlib.util.module_from_spec(spec)
sys.modules["store_rows"] = store_rows
spec.loader.exec_module(store_rows)


def test_rows_match_the_runs_own_table(tmp_path, capsys):
    d = tmp_path / "inst"
    write_set("validation", d, GeneratorConfig(n_beam_nodes=14, n_beams=5), size=2)
    out = tmp_path / "o"
    assert compare(["--instances", str(d), "--solvers", "heuristic,ils", "--out", str(out),
                    "--no-progress", "--no-fmo"]) == 0
    capsys.readouterr()
    table = pd.read_csv(out / "table1.csv").set_index(["instance", "method"])
    rows = store_rows.store_rows(out / "jobs").set_index(["instance", "method"])
    assert len(rows) == 4
    for key, r in rows.iterrows():
        t = table.loc[key]
        assert r["objective"] == t["objective"] and r["sequence"] == t["sequence"]
        assert r["bound"] == t["bound"] and abs(r["gap"] - t["gap"]) < 1e-12
