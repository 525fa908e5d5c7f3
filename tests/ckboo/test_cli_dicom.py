"""DICOM patients on the command line: a bad folder fails alone, with its message, exit 1."""

import shutil
import subprocess
import sys

import pandas as pd

from ckboo.core.instance import load_instance

MINI_ARGS = ["--nodes", "8", "--node-phase", "0.3", "--n-beams", "3", "--grid-mm", "6"]


def test_import_dicom_writes_the_instance(mini_dicom, tmp_path, monkeypatch):
    monkeypatch.setenv("CKBOO_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "mini.json"
    done = subprocess.run([sys.executable, "-m", "ckboo", "import-dicom", str(mini_dicom), "--out",
                           str(out), "--no-progress", *MINI_ARGS], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "Target <- Target" in done.stdout and "protocol lung-sbrt-5fx" in done.stdout
    inst = load_instance(out)
    assert inst.n_nodes == 9 and inst.extra["patient"]["source"]["folder"] == str(mini_dicom)


def test_compare_bad_folder_beside_a_good_one(mini_dicom, tmp_path, monkeypatch):
    monkeypatch.setenv("CKBOO_CACHE_DIR", str(tmp_path / "cache"))
    bad = tmp_path / "bad"
    shutil.copytree(mini_dicom, bad)
    sorted(bad.glob("CT.*.dcm"))[30].unlink()
    res = tmp_path / "res"
    done = subprocess.run([sys.executable, "compare.py", "--dicom", str(bad), "--dicom",
                           str(mini_dicom), "--solvers", "heuristic", "--out", str(res),
                           "--no-progress", *MINI_ARGS], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 1
    assert "Traceback" not in done.stderr
    assert f"error: {bad}: 1 missing slice(s) between z = " in done.stderr
    t1 = pd.read_csv(res / "table1.csv")
    assert list(t1["instance"]) == ["mini"] and (res / "patients" / "mini.json").is_file()
    t2 = pd.read_csv(res / "table2.csv")
    assert set(t2["instance"]) == {"mini"}  # the imported patient's plan went through FMO


def test_export_an_imported_patients_plan(mini_dicom, tmp_path, monkeypatch):
    """The plan goes back out in the imported CT's frame of reference, and reads in again."""
    import pydicom

    from ckboo.planning.dicom_import import ImportOptions, read_dicom

    monkeypatch.setenv("CKBOO_CACHE_DIR", str(tmp_path / "cache"))
    res = tmp_path / "res"
    run = [sys.executable, "compare.py", "--dicom", str(mini_dicom), "--solvers", "heuristic",
           "--out", str(res), "--no-progress", "--no-fmo", *MINI_ARGS]
    assert subprocess.run(run, capture_output=True, timeout=600).returncode == 0
    back = tmp_path / "back"
    done = subprocess.run([sys.executable, "-m", "ckboo", "export-dicom", "mini", "--method",
                           "heuristic", "--results", str(res), "--out", str(back)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    frame = pydicom.dcmread(sorted(mini_dicom.glob("CT.*.dcm"))[0]).FrameOfReferenceUID
    assert pydicom.dcmread(back / "RTPLAN.dcm").FrameOfReferenceUID == frame
    again = read_dicom(back, ImportOptions(grid_mm=6.0))
    assert again.rois.keys() >= {"Target", "Body", "Right Lung"}
