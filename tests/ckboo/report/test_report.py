"""The reproduction report: paper values, the one-command run, recomputable numbers, clean reruns."""

import json
import math

import pandas as pd
import pytest

from ckboo.cli import compare
from ckboo.core.paths import DATA_ROOT, PATIENTS_DIR
from ckboo.data.fingerprint import fingerprint
from ckboo.report import paper, provenance, report
from tests.conftest import assert_table1_recomputable


def test_paper_values_as_published():
    assert paper.table1("patient1", "DQN")["objective"] == 3.53
    assert paper.table1("patient2", "Gurobi")["exec_time_s"] == 3600.0
    assert paper.table1("patient3", "ILS") is None
    assert paper.time_reduction_pct("patient1", "DQN") == pytest.approx(100 * (1 - 35 / 54))
    assert paper.objective_vs_exact_pct("patient2", "DQN") == pytest.approx(100 * (4.18 / 3.18 - 1))
    assert math.isnan(paper.objective_vs_exact_pct("patient1", "Clinical"))
    assert paper.table2_value("patient3", "Clinical", "Target", "Dmax") == 99.1
    assert paper.table2_value("patient2", "DQN", "Esophagus", "Dmax") == 1.88
    assert paper.table2_value("patient1", "Heuristic", "Heart", "Dmean") == 0.5
    assert math.isnan(paper.table2_value("patient1", "DQN", "Esophagus", "Dmax"))
    assert math.isnan(paper.table2_value("patient1", "ILS", "Target", "D95"))
    # the paper's stated reductions are its Table 1 minutes, rounded
    for p, pct in paper.STATED_TIME_REDUCTION_PCT.items():
        assert abs(paper.time_reduction_pct(p, "DQN") - pct) < 2.5


def _run(args, capsys):
    code = compare([*args, "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_reduced_main_command_writes_report_run_json_and_figures(tmp_path, capsys):
    out = tmp_path / "res"
    args = ["--patients", "patient1", "--no-fmo", "--solvers", "dqn,heuristic,random,clinical",
            "--time-limit", "2", "--out", str(out)]
    code, stdout, _ = _run(args, capsys)
    assert code == 0 and "patient1" in stdout
    info = json.loads((out / "run.json").read_text())
    for f in info["files"]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert {"table1.csv", "report.md", "run.json", "training.png", "trajectory_patient1.png"} <= set(
        info["files"])
    assert info["seeds"] == [0] and info["fmo"] is False and info["format"] == provenance.RUN_MARKER
    assert info["budgets"]["dqn"]["time_limit_s"] == 2.0 and info["budgets"]["dqn"]["kind"] == "time"
    assert set(info["file_hashes"]) == set(info["files"]) - {"run.json"}
    assert info["versions"]["torch"].startswith("2.13.0") and info["cpu"]["logical_cores"] >= 1
    assert info["cpu"]["family_model_stepping"].count("/") == 2 and info["cpu"]["simd"]
    assert info["wall_s"]["total"] > 0 and info["exit_code"] == 0
    df = pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""])
    assert_table1_recomputable(df)
    md = (out / "report.md").read_text()
    for f in ("training.png", "trajectory_patient1.png"):
        assert f"({f})" in md
    dqn = df[df["method"] == "dqn"].iloc[0]
    assert f"{dqn['objective']:.3f}" in md and "| 3.53 |" in md  # ours beside the paper's
    red = report.time_reduction_pct(df, "patient1", "dqn")
    assert f"{red:.0f} % reduction (paper: 35 %)" in md
    assert "Not computed in this run (`--no-fmo`)" in md

    # same seed: identical numbers (timings aside); a rerun without dqn removes its figures only
    (out / "my_notes.txt").write_text("not ours")
    code, _, _ = _run([*args[:4], "heuristic,random,clinical", *args[5:]], capsys)
    assert code == 0
    df2 = pd.read_csv(out / "table1.csv", keep_default_na=False, na_values=[""])
    cols = ["instance", "method", "objective", "arm_distance_mm", "treatment_time_min", "sequence"]
    pd.testing.assert_frame_equal(df[df["method"] != "dqn"][cols].reset_index(drop=True),
                                  df2[cols].reset_index(drop=True))
    assert not (out / "training.png").exists() and not (out / "trajectory_patient1.png").exists()
    assert (out / "my_notes.txt").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


def test_exact_time_limit_and_paper_budget(tmp_path, capsys):
    from ckboo.cli import compare_parser, solver_specs
    from ckboo.core.stop import Stop

    def stops(argv):
        return {s.name: s.stops for s in solver_specs(compare_parser().parse_args(argv))}

    # default: each solver's own work budget; --paper: the exact solver gets 3600 s of wall clock
    assert stops(["--solvers", "cpsat,dqn"]) == {"cpsat": (), "dqn": ()}
    assert stops(["--paper", "--solvers", "cpsat,dqn"]) == {"cpsat": (Stop(time_limit_s=3600.0),),
                                                             "dqn": ()}
    assert stops(["--time-limit", "3", "--exact-time-limit", "7", "--solvers", "cpsat,ils"]) == {
        "cpsat": (Stop(time_limit_s=7.0),), "ils": (Stop(time_limit_s=3.0),)}
    code, _, err = _run(["--patients", "patient1", "--exact-time-limit", "0"], capsys)
    assert code == 2 and "--exact-time-limit must be a finite number of seconds > 0 (value: 0.0)" in err


def test_failed_solver_is_in_the_report_and_exit_nonzero(tmp_path, capsys, boom_solver):
    out = tmp_path / "res"
    code, _, _ = _run(["--patients", "patient2", "--no-fmo", "--solvers", "heuristic,boom,clinical",
                       "--out", str(out)], capsys)
    assert code == 1
    md = (out / "report.md").read_text()
    assert "Failed: boom (RuntimeError: solver exploded)" in md
    assert json.loads((out / "run.json").read_text())["exit_code"] == 1


@pytest.mark.slow
def test_main_command_with_plan_quality_one_patient(tmp_path, capsys):
    """The full pipeline on one patient (builds its dose matrix when not cached: ~1 min)."""
    out = tmp_path / "res"
    code, stdout, _ = _run(["--patients", "patient3", "--solvers", "dqn,heuristic,clinical",
                            "--time-limit", "2", "--out", str(out)], capsys)
    assert code == 0 and "clinical check" in stdout
    info = json.loads((out / "run.json").read_text())
    assert {"table2.csv", "clinical_check.csv", "dvh_patient3.png", "dose_wash_patient3_dqn.png",
            "trajectory_patient3.png"} <= set(info["files"])
    md = (out / "report.md").read_text()
    t2 = pd.read_csv(out / "table2.csv")
    d98 = t2[(t2["method"] == "dqn") & (t2["structure"] == "Target") & (t2["metric"] == "D98")]
    assert f"| {float(d98['value'].iloc[0]):.2f} | 43.00 |" in md  # ours beside Table A2's
    assert "clinical constraint" in md
    assert (PATIENTS_DIR / "patient3.json").is_file()




def test_report_lists_solver_warnings_and_the_generalization_table(tmp_path):
    df = pd.DataFrame([
        {"instance": "p1", "method": "dqn", "extras": json.dumps({"warnings": ["spread_K = 0.2 outside"]})},
        {"instance": "p1", "method": "heuristic", "extras": "{}"},
    ])
    assert report.warnings_md(df) == ["- p1 / `dqn`: spread_K = 0.2 outside"]
    assert report.warnings_md(df.iloc[1:])[0].startswith("No solver warned")
    csv = tmp_path / "generalization.csv"
    pd.DataFrame([{"set": "M-300", "method": "dqn", "n_instances": 50, "mean_objective": 10.5,
                   "mean_gap": 0.04}]).to_csv(csv, index=False)
    md = report.generalization_md(csv)
    assert "| M-300 | 50 | 10.500 (+4.0 %) |" in md
    assert report.generalization_md(tmp_path / "none.csv")[0].startswith("Not run")
    # a table without the instance files' fingerprint is stale: it cannot say what it ran on
    assert any("Stale rows: M-300" in line for line in md)
    # a single-instance set whose objective differs from this run's Table 1 is flagged stale
    where = "instances/patients/patient1.json"
    row = {"set": "patient1", "method": "ils", "n_instances": 1, "mean_objective": 11.5,
           "mean_gap": 0.0, "instances": where, "instances_sha256": fingerprint(DATA_ROOT / where)}
    pd.DataFrame([row]).to_csv(csv, index=False)
    t1 = pd.DataFrame([{"instance": "patient1", "method": "ils", "objective": 10.7}])
    assert any("Stale rows: patient1" in line for line in report.generalization_md(csv, t1))
    t1["objective"] = 11.5
    assert not any("Stale" in line for line in report.generalization_md(csv, t1))
    # the table says which sets nco's training family covers
    pd.DataFrame([{**row, "nco_range": "in-range"},
                  {**row, "set": "M-2000", "nco_range": "held-out", "mean_objective": 30.0}]
                 ).to_csv(csv, index=False)
    md = report.generalization_md(csv, t1)
    assert "| Set | n | for nco | ils |" in md
    assert "| patient1 | 1 | in-range | 11.500 (+0.0 %) |" in md
    assert "| M-2000 | 1 | held-out | 30.000 (+0.0 %) |" in md
    # and so is one whose files changed since (another fingerprint recorded)
    pd.DataFrame([{**row, "instances_sha256": "0" * 64}]).to_csv(csv, index=False)
    assert any("Stale rows: patient1" in line for line in report.generalization_md(csv, t1))


def test_bound_origin_names_the_relaxation_or_the_search():
    def df(bound, relax):
        extras = json.dumps({"bound": bound, "relaxations": relax})
        return pd.DataFrame([{"instance": "p", "method": "cpsat", "extras": extras},
                             {"instance": "p", "method": "ils", "extras": "{}"}])

    sdp = {"qcr": 9.1, "pair-lp": 9.74, "pair-sdp": 10.52}
    assert report.bound_origin(df(10.52, sdp), "p", "cpsat") == \
        "cpsat (its `pair-sdp`, computed before the search)"
    assert report.bound_origin(df(10.6, sdp), "p", "cpsat").startswith("cpsat (its own search")
    assert report.bound_origin(df(10.6, {}), "p", "cpsat") == "cpsat"
    assert report.bound_origin(df(10.6, sdp), "p", "pair-lp") == "pair-lp"


def test_differences_name_the_closest_limit_the_largest_spread_and_the_baseline():
    df = pd.DataFrame({"instance": "p", "method": ["ils", "heuristic", "random", "clinical"],
                       "objective": [10.0, 11.0, 18.0, math.nan]})
    dmax = {"ils": {"Ribs": 60.0, "Heart": 1.0}, "heuristic": {"Ribs": 66.0, "Heart": 2.0},
            "random": {"Ribs": 70.0, "Heart": 1.5}, "clinical": {"Ribs": 99.0, "Heart": 99.0}}
    t2 = pd.DataFrame([{"instance": "p", "method": m, "structure": s, "metric": "Dmax", "value": v}
                       for m, d in dmax.items() for s, v in d.items()])
    checks = pd.DataFrame(
        [{"instance": "p", "method": "ils", "constraint": c, "limit": lim, "value": v}
         for c, lim, v in [("Ribs Dmax <= 43 Gy", 43.0, 60.0), ("Heart Dmax <= 38 Gy", 38.0, 1.0),
                           ("Target D95 >= 100% Rx", 60.0, 90.0),
                           ("Target Dmax <= 167% Rx", 100.0, 99.0)]])
    text = report.differences_md(df, t2, checks, "p")
    # the best plan is ils (lowest objective); target constraints are not an organ's limit
    assert text.startswith("The best plan (ils, objective 10.000) comes closest to Ribs Dmax <= 43 Gy")
    assert "1.40 of the limit" in text
    # clinical (a reference) and random (a baseline) are not among the optimized methods
    assert "Ribs Dmax ranges from 60.00 Gy (ils) to 66.00 Gy (heuristic), 6.00 Gy apart" in text
    assert "random's OAR Dmax lies above every optimized plan's in 1 of 2 organs (Ribs 70.0 Gy)" in text
    assert report.differences_md(df, t2.iloc[:0], checks, "p") == ""

