import math
import os
import time

import pandas as pd
import pytest

from ckboo.runner.bench import (
    busy_loop,
    chosen_groups,
    median_time_by_size,
    merge_groups,
    time_exponent,
)


def test_merge_replaces_the_rerun_groups_and_keeps_the_others(tmp_path):
    path = tmp_path / "fmo.csv"
    old = pd.DataFrame({"patient": ["p1", "p1", "p2", "p3"], "method": ["a", "b", "a", "a"],
                        "seconds": [1.0, 2.0, 3.0, 4.0]})
    merge_groups(path, old, "patient", "%.6g")
    new = pd.DataFrame({"patient": ["p2", "p4"], "method": ["a", "a"], "seconds": [30.0, 5.0],
                        "cpu": ["AMD", "AMD"]})
    out = merge_groups(path, new, "patient", "%.6g")
    back = pd.read_csv(path)
    assert back["patient"].tolist() == ["p1", "p1", "p2", "p3", "p4"]  # p2 in place, p4 added
    assert back["seconds"].tolist() == [1.0, 2.0, 30.0, 4.0, 5.0]
    assert back["cpu"].fillna("").tolist() == ["", "", "AMD", "", "AMD"]  # old rows: no machine
    assert list(out.columns) == ["patient", "method", "seconds", "cpu"]


def test_merge_keeps_empty_numeric_cells_numeric(tmp_path):
    path = tmp_path / "b.csv"
    path.write_text("instance,gap,bound\na,0.1,\nb,0.2,3.0\n")
    out = merge_groups(path, pd.DataFrame({"instance": ["b"], "gap": [0.3], "bound": [4.0]}),
                       "instance", "%.6g")
    assert out["gap"].tolist() == [0.1, 0.3] and out["bound"].dtype.kind == "f"
    assert f"{out['gap'].iloc[-1]:.1f}" == "0.3"  # what a plot's title formats


def test_merge_names_the_file_when_the_key_is_missing(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("instance,value\na,1\n")
    with pytest.raises(ValueError, match=r"x\.csv: no column 'patient'"):
        merge_groups(path, pd.DataFrame({"patient": ["p"], "value": [2]}), "patient", "%g")


def test_chosen_groups_names_what_is_unknown():
    assert chosen_groups(None, ["a", "b"], "--sets") is None
    assert chosen_groups("b,a", ["a", "b"], "--sets") == ["b", "a"]
    with pytest.raises(ValueError, match=r"--instances: unknown \['x'\]; known: a, b"):
        chosen_groups("a,x", ["a", "b"], "--instances")
    with pytest.raises(ValueError, match="--sets: unknown empty list"):
        chosen_groups(",", ["a"], "--sets")


def test_a_run_over_every_group_rewrites_the_whole_file(tmp_path):
    path = tmp_path / "g.csv"
    merge_groups(path, pd.DataFrame({"set": ["a", "b"], "v": [1.0, 2.0]}), "set", "%g")
    out = merge_groups(path, pd.DataFrame({"set": ["b"], "v": [3.0]}), "set", "%g",
                       keep_others=False)
    assert pd.read_csv(path)["set"].tolist() == ["b"] and out["v"].tolist() == [3.0]


def test_time_exponent_leaves_out_the_sizes_answered_without_a_model():
    rows = pd.DataFrame({"n_nodes": [50, 50, 100, 200, 400, 1000],
                         "wall_s": [1.0, 3.0, 4.0, 8.0, 0.5, 0.7],  # time ~ 2 * M / 100 up to 200
                         "stopped_by": ["time", "time", "time", "time", "size", "size"]})
    t, unbuilt = median_time_by_size(rows)
    assert t[50] == 2.0 and list(unbuilt[unbuilt].index) == [400, 1000]
    assert time_exponent(rows) == pytest.approx(1.0)
    # without the column every size counts
    assert time_exponent(rows.drop(columns="stopped_by")) < 0
    assert math.isnan(time_exponent(rows[rows["n_nodes"] >= 400]))


def _cpu_seconds_of_children() -> float:
    t = os.times()
    return t.children_user + t.children_system


def test_the_busy_loop_runs_during_the_block_and_is_reaped_after_it_even_on_error():
    before = _cpu_seconds_of_children()
    with pytest.raises(RuntimeError), busy_loop(settle_s=0.0):
        time.sleep(0.6)
        raise RuntimeError("the block fails")
    burnt = _cpu_seconds_of_children() - before  # counted only once the child is reaped
    assert burnt > 0.05
    with busy_loop(active=False):
        pass
    assert _cpu_seconds_of_children() - before == pytest.approx(burnt)
