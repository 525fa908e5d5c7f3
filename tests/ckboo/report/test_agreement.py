"""--check-against: a rerun agrees with the folder it reproduces; a changed number is caught."""

import shutil
import subprocess
import sys

import pandas as pd

from ckboo.report.agreement import compare_results

MINI_ARGS = ["--nodes", "8", "--node-phase", "0.3", "--n-beams", "3", "--grid-mm", "6"]


def _tables(folder, objective=2.5, dmax=30.0, passed=True):
    folder.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"instance": ["p"], "method": ["ils"], "sequence": ["3 1 2"],
                  "objective": [objective], "distance_term": [1.0], "dose_term": [1.0],
                  "spread_term": [0.5], "status": ["feasible"], "treatment_time_min": [20.0],
                  "mu_per_fraction": [1000.0]}).to_csv(folder / "table1.csv", index=False)
    pd.DataFrame({"instance": ["p", "p"], "method": ["ils", "ils"],
                  "structure": ["Heart", "Right Lung"], "metric": ["Dmax", "V20Gy"],
                  "value": [dmax, 5.0], "unit": ["Gy", "%"]}).to_csv(folder / "table2.csv",
                                                                      index=False)
    pd.DataFrame({"instance": ["p"], "method": ["ils"], "constraint": ["Heart Dmax <= 38 Gy"],
                  "limit": [38.0], "value": [dmax], "passed": [passed], "source": ["TG-101"]}
                 ).to_csv(folder / "clinical_check.csv", index=False)
    return folder


def test_identical_within_tolerance_and_differing(tmp_path):
    ref = _tables(tmp_path / "ref")
    assert compare_results(_tables(tmp_path / "same"), ref).agrees
    near = compare_results(_tables(tmp_path / "near", dmax=30.6), ref)
    assert near.agrees and "within tolerance" in set(near.rows["verdict"])
    far = compare_results(_tables(tmp_path / "far", dmax=31.5, passed=False), ref)
    assert not far.agrees
    assert set(far.differing["item"]) == {"Heart Dmax", "Heart Dmax <= 38 Gy"}
    obj = compare_results(_tables(tmp_path / "obj", objective=2.5000000001), ref)
    assert list(obj.differing["item"]) == ["objective"]  # objectives exactly


def test_cli_rerun_agrees_and_a_tampered_reference_does_not(mini_dicom, tmp_path, monkeypatch):
    monkeypatch.setenv("CKBOO_CACHE_DIR", str(tmp_path / "cache"))
    base = [sys.executable, "compare.py", "--dicom", str(mini_dicom), "--solvers",
            "heuristic,clinical", "--no-progress", *MINI_ARGS]
    first = subprocess.run([*base, "--out", str(tmp_path / "a")], capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr
    again = subprocess.run([*base, "--out", str(tmp_path / "b"), "--check-against",
                            str(tmp_path / "a")], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "agrees with" in again.stdout and "0 differs" in again.stdout
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    t2 = pd.read_csv(tmp_path / "c" / "table2.csv")
    t2.loc[t2["metric"] == "Dmax", "value"] += 2.0
    t2.to_csv(tmp_path / "c" / "table2.csv", index=False)
    bad = subprocess.run([*base, "--out", str(tmp_path / "b"), "--check-against",
                          str(tmp_path / "c")], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1
    assert "value(s) differ" in bad.stderr and "Dmax" in bad.stderr
