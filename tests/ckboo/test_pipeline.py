
import pandas as pd
import pytest

from ckboo.cli import compare
from ckboo.data.generator import GeneratorConfig, write_set
from ckboo.runner.run import SelectionError, patient_files
from tests.conftest import assert_table1_recomputable, tiny_dict, write_json


@pytest.fixture
def inst_dir(tmp_path):
    d = tmp_path / "inst"
    write_set("validation", d, GeneratorConfig(n_beam_nodes=30, n_beams=8), size=3)
    return d


def _run(args, capsys):
    code = compare([*args, "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_writes_recomputable_table1(inst_dir, tmp_path, capsys):
    out = tmp_path / "res"
    code, stdout, _ = _run(["--instances", str(inst_dir), "--out", str(out),
                            "--solvers", "random,heuristic,clinical"], capsys)
    assert code == 0
    assert "Obj." in stdout and "val-002" in stdout and "Mean over 3 instances" in stdout
    df = pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""])
    for col in ("instance", "method", "objective", "distance_term", "dose_term", "spread_term",
                "exec_time_s", "arm_distance_mm", "treatment_time_min", "n_beams", "sequence",
                "status", "seed", "bound", "gap"):
        assert col in df.columns
    assert len(df) == 3 * 3 and set(df["method"]) == {"random", "heuristic", "clinical"}
    assert_table1_recomputable(df)


def test_same_seed_same_numbers_and_clean_rerun(inst_dir, tmp_path, capsys):
    out = tmp_path / "res"
    args = ["--instances", str(inst_dir), "--out", str(out), "--solvers", "random,heuristic"]
    assert _run(args, capsys)[0] == 0
    first = pd.read_csv(out / "table1.csv")
    assert _run(args, capsys)[0] == 0
    second = pd.read_csv(out / "table1.csv")
    cols = ["instance", "method", "objective", "arm_distance_mm", "sequence"]
    pd.testing.assert_frame_equal(first[cols], second[cols])
    # no temp files left
    import plotly

    assert sorted(p.name for p in out.iterdir()) == [
        "jobs", f"plotly-{plotly.__version__}.min.js", "report.html", "report.md", "run.json",
        "table1.csv"]


def test_unknown_names_are_clear_errors(inst_dir, tmp_path, capsys):
    code, _, err = _run(["--instances", str(inst_dir), "--solvers", "heuristic,gurobi",
                         "--out", str(tmp_path)], capsys)
    assert code == 2 and "unknown solver(s) ['gurobi']" in err and "registered:" in err
    code, _, err = _run(["--instances", str(tmp_path / "nope")], capsys)
    assert code == 2 and "no such file" in err
    pdir = tmp_path / "patients"
    with pytest.raises(SelectionError, match="no phantom patient"):
        patient_files("all", pdir)
    pdir.mkdir()
    write_json(pdir / "patient1.json", tiny_dict())
    assert patient_files("all", pdir) == [pdir / "patient1.json"]
    with pytest.raises(SelectionError, match=r"unknown patient\(s\) \['patient9'\]"):
        patient_files("patient1,patient9", pdir)


def test_bad_instance_and_failing_solver_are_rows_and_exit_nonzero(
        inst_dir, tmp_path, capsys, boom_solver):
    bad = tiny_dict()
    bad["n_beams"] = 99
    write_json(inst_dir / "zz-bad.json", bad)

    out = tmp_path / "res"
    code, stdout, err = _run(["--instances", str(inst_dir), "--solvers", "heuristic,boom",
                              "--out", str(out)], capsys)
    assert code == 1
    assert "zz-bad.json: field 'n_beams'" in err
    df = pd.read_csv(out / "table1.csv", keep_default_na=False)
    assert len(df) == 4 * 2
    ok = df[(df["method"] == "heuristic") & (df["instance"] != "zz-bad")]
    assert (ok["status"] == "feasible").all() and len(ok) == 3
    boom = df[df["method"] == "boom"]
    assert (boom["status"] == "failed").all()
    assert boom["error"].str.contains("RuntimeError: solver exploded|n_beams").all()
    assert (df[df["instance"] == "zz-bad"]["status"] == "failed").all()


def test_infeasible_instance_is_reported(tmp_path, capsys):
    d = tiny_dict()
    d["forbidden"] = [[1, 2], [1, 3], [2, 3]]
    f = write_json(tmp_path / "inf.json", d)
    code, stdout, _ = _run(["--instances", str(f), "--out", str(tmp_path / "r")], capsys)
    assert code == 0  # a proven-infeasible instance is a result, not a failure
    df = pd.read_csv(tmp_path / "r" / "table1.csv", keep_default_na=False)
    assert set(df[df["method"] != "clinical"]["status"]) == {"infeasible"}
    assert "infeasible" in stdout
