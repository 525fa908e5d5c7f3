"""Hostile input and careless use: each class of bad input is a clear error or a right answer.

One parametrized case per class of hostile input: unreadable files, magnitudes, degenerate sizes,
wrong-node messages, cheap infeasibility proofs, duplicate names, command-line values, output
folders, the stale-file cleanup, path escapes, the supported size range and solver parameters.
"""

from __future__ import annotations

import copy
import itertools
import json
import os

import numpy as np
import pandas as pd
import pytest

from ckboo.cli import compare
from ckboo.core.feasibility import infeasibility_reason
from ckboo.core.instance import Instance, InstanceError, load_instance, save_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import UnsafeOutputPath, output_file, safe_component
from ckboo.core.registry import SolverParameterError, make_solver, solver_names
from ckboo.core.validation import MAX_NODES
from ckboo.data.generator import GeneratorConfig, random_instance
from tests.conftest import brute_force_feasible, tiny_dict, write_json

SOLVERS = [n for n in solver_names() if n != "clinical"]


def _cli(args, capsys):
    code = compare([*args, "--no-progress", "--no-fmo"])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def base30() -> dict:
    return random_instance(3, GeneratorConfig(n_beam_nodes=30, n_beams=8)).to_dict()


# ----- files the loader cannot read as JSON --------------------------------------------------
def _latin1(d):
    d = copy.deepcopy(d)
    d["name"] = "café"
    return json.dumps(d, ensure_ascii=False).encode("latin-1")


UNREADABLE = {
    "binary": (lambda d: bytes(range(256)) * 8, "not UTF-8 text (byte 0x80"),
    "latin-1": (_latin1, "not UTF-8 text (byte 0xe9"),
    "deep nesting": (lambda d: b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    "duplicate key": (lambda d: json.dumps(d).replace('"n_beams"', '"n_beams": 1, "n_beams"', 1)
                      .encode(), "field 'n_beams': key given twice"),
    "huge integer": (lambda d: json.dumps(d).replace('"spread_K": 0.5', '"spread_K": 1' + "0" * 400)
                     .encode(), "field 'spread_K': must be finite"),
}


@pytest.mark.parametrize("case", sorted(UNREADABLE))
def test_unreadable_file_is_an_error_row_and_good_files_keep_theirs(case, tmp_path, capsys):
    make, msg = UNREADABLE[case]
    d = tmp_path / "inst"
    d.mkdir()
    write_json(d / "good.json", tiny_dict())
    (d / "bad.json").write_bytes(make(tiny_dict()))
    with pytest.raises(InstanceError, match=msg.replace("(", r"\(")):
        load_instance(d / "bad.json")
    code, _, err = _cli(["--instances", str(d), "--solvers", "heuristic", "--out", str(tmp_path / "o")],
                        capsys)
    assert code == 1 and "bad.json" in err and "Traceback" not in err
    df = pd.read_csv(tmp_path / "o" / "table1.csv", keep_default_na=False)
    assert df.set_index("instance").loc["tiny", "status"] == "feasible"
    assert df.set_index("instance").loc["bad", "status"] == "failed"


def test_oversized_or_special_file_is_refused_before_reading(tmp_path):
    f = tmp_path / "big.json"
    with open(f, "wb") as fh:
        fh.truncate(65 * 2**20)  # sparse: no 65 MB written
    with pytest.raises(InstanceError, match="larger than the supported 64 MiB"):
        load_instance(f)
    pipe = tmp_path / "pipe.json"
    os.mkfifo(pipe)  # reading it would block forever
    with pytest.raises(InstanceError, match="not a regular file"):
        load_instance(pipe)
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(InstanceError, match="not a regular file"):
        load_instance(tmp_path / "dir.json")


# ----- magnitudes -----------------------------------------------------------------------------
def _set_target(v):
    def f(d):
        d["dose"]["Target"] = [0.0] + [v] * 3
    return f


def _huge_oar(d):
    d["dose"]["A"] = [1e308] * 4
    d["structures"]["A"]["weight"] = 1e10


def _tiny_target_big_weight(d):
    d["structures"]["B"]["weight"] = 1e6
    d["dose"]["B"] = [0.0, 1e6, 1e6, 1e6]


MAGNITUDES = {
    "denormal target dose": (_set_target(5e-324), "dose.Target[1]", ">= 1e-12"),
    "dose 1e308, weight 1e10": (_huge_oar, "structures.A.weight", "[0, 1e+06]"),
    "beam score overflow": (_tiny_target_big_weight, "dose.Target[3]", "beam score"),
    "spread_K 1e308": (lambda d: d.update(spread_K=1e308), "spread_K", "[0, 10]"),
    "coordinate 1e200 names its node": (lambda d: d["coords_mm"].__setitem__(2, [1e200, 0, 0]),
                                        "coords_mm[2][0]", "[-1e+06, 1e+06]"),
    "node at the isocenter names it": (lambda d: d["coords_mm"].__setitem__(3, [0.0, 0.0, 1e-9]),
                                       "coords_mm[3]", "isocenter"),
    "control characters in name": (lambda d: d.update(name="a\nb"), "name", "control"),
}


@pytest.mark.parametrize("case", sorted(MAGNITUDES))
def test_magnitudes_outside_the_supported_range_are_refused(case, tmp_path):
    mod, field, msg = MAGNITUDES[case]
    d = tiny_dict()
    mod(d)
    with pytest.raises(InstanceError) as err:
        load_instance(write_json(tmp_path / "m.json", d))
    assert err.value.field == field and msg in str(err.value) and "m.json" in str(err.value)


def test_large_supported_magnitudes_solve_to_finite_objectives():
    """Near the edges of the ranges the solvers still give finite, recomputable objectives."""
    d = tiny_dict()
    d.update(spread_K=10.0)
    d["structures"]["A"]["weight"] = 1e5
    d["dose"]["Target"] = [0.0, 1.0, 1.0, 1.0]
    d["dose"]["A"] = [0.0, 1.0, 0.5, 0.25]
    inst = Instance.from_dict(d)
    for name in SOLVERS:
        s = make_solver(name)
        sol = s.solve(inst, s.default_stop)
        assert sol.status in ("feasible", "optimal"), name
        assert np.isfinite(sol.objective) and sol.objective == evaluate(inst, sol.sequence).total


# ----- degenerate sizes -----------------------------------------------------------------------
def test_two_nodes_one_beam_every_solver_answers():
    d = tiny_dict()
    d.update(coords_mm=d["coords_mm"][:2], n_beams=1, dose={k: v[:2] for k, v in d["dose"].items()})
    inst = Instance.from_dict(d)
    for name in SOLVERS:
        s = make_solver(name)
        sol = s.solve(inst, s.default_stop)
        assert sol.sequence == (1,) and sol.status in ("feasible", "optimal"), name


def test_every_beam_with_a_forbidden_edge_sampled_dead_ends_are_dropped():
    """N = all beams and one forbidden edge: most random orders walk into a dead end. Found by
    the fuzz run: dqn-search's Boltzmann samples then crashed inside torch.multinomial."""
    from ckboo.data.fuzz import TINY

    inst = Instance.from_dict({**TINY, "n_beams": 4, "forbidden": [[1, 3]], "spread_K": 10.0})
    for name in SOLVERS:
        s = make_solver(name)
        sol = s.solve(inst, s.default_stop)
        assert sol.status in ("feasible", "optimal") and evaluate(inst, sol.sequence).feasible, name


# ----- cheap infeasibility proofs -------------------------------------------------------------
def _bipartite(base: dict, n_beams: int) -> Instance:
    """Nodes split by index parity; only edges between the halves are allowed."""
    n = len(base["coords_mm"])
    forbidden = [[i, j] for i, j in itertools.combinations(range(n), 2) if (i - j) % 2 == 0]
    return Instance.from_dict({**base, "forbidden": forbidden, "n_beams": n_beams})


def test_bipartite_graph_with_an_odd_tour_is_infeasible_for_every_solver(base30):
    inst = _bipartite(base30, n_beams=8)  # a tour of 9 nodes: odd
    assert "bipartite" in inst.infeasibility
    for name in SOLVERS:
        s = make_solver(name)
        sol = s.solve(inst, s.default_stop)
        assert sol.status == "infeasible" and "bipartite" in sol.extras["reason"], name
    even = _bipartite(base30, n_beams=7)  # 8 nodes: an even cycle exists
    assert even.infeasibility is None
    assert make_solver("heuristic").solve(even).status == "feasible"


def test_infeasibility_proofs_are_sound_against_brute_force():
    """Over many random forbidden-edge graphs on 7 nodes: a reason is given only when brute force
    finds no sequence (soundness), and each check fires at least once."""
    rng = np.random.default_rng(0)
    fired: set[str] = set()
    for k in range(300):
        d = tiny_dict()
        n = 7
        ang = np.linspace(0, 2 * np.pi, n - 1, endpoint=False)
        d["coords_mm"] = [[0.0, 0.0, 2.0]] + [[float(np.cos(t)), float(np.sin(t)), 0.1 * i]
                                              for i, t in enumerate(ang)]
        d["dose"] = {s: [0.0] + [1.0 + i for i in range(n - 1)] for s in d["dose"]}
        pairs = list(itertools.combinations(range(n), 2))
        keep = rng.random(len(pairs)) < rng.uniform(0.2, 0.8)
        d["forbidden"] = [list(p) for p, f in zip(pairs, keep, strict=True) if f]
        d["n_beams"] = int(rng.integers(1, n))
        d["return_home"] = bool(k % 3)
        inst = Instance.from_dict(d)
        reason = infeasibility_reason(inst.allowed, inst.home, inst.n_beams, inst.return_home)
        if reason:
            assert not brute_force_feasible(inst), (reason, d["forbidden"], d["n_beams"])
            fired |= {w for w in ("reachable", "fewer than two", "two or more", "bipartite")
                      if w in reason}
    assert len(fired) >= 3, fired


# ----- duplicate names ------------------------------------------------------------------------
def test_two_files_with_one_name_second_is_refused(tmp_path, capsys):
    d = tmp_path / "inst"
    d.mkdir()
    write_json(d / "a.json", tiny_dict())
    write_json(d / "b.json", {**tiny_dict(), "n_beams": 3})
    code, _, err = _cli(["--instances", str(d), "--solvers", "heuristic", "--out", str(tmp_path / "o")],
                        capsys)
    assert code == 1 and "b.json: field 'name': already used by" in err
    df = pd.read_csv(tmp_path / "o" / "table1.csv", keep_default_na=False)
    assert dict(zip(df["instance"], df["status"], strict=True)) == {"tiny": "feasible", "b": "failed"}


# ----- command-line values --------------------------------------------------------------------
BAD_ARGS = {
    "negative seed": (["--seed", "-1"], "--seed"),
    "huge seed": (["--seed", "99999999999999999999"], "--seed"),
    "infinite time limit": (["--time-limit", "inf"], "--time-limit"),
    "nan wall cap": (["--wall-cap", "nan"], "--wall-cap"),
    "empty instances": (["--instances", ""], "--instances: empty"),
    "empty patients": (["--patients", " , "], "--patients: empty"),
    "empty out": (["--out", ""], "--out: empty"),
    "zero workers": (["--workers", "0"], "--workers"),
    "zero threads": (["--threads", "0"], "--threads"),
    "unknown solver": (["--solvers", "heuristic,gurobi"], "gurobi"),
}


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_command_line_exits_2_before_any_work(case, tmp_path, capsys):
    extra, msg = BAD_ARGS[case]
    f = write_json(tmp_path / "t.json", tiny_dict())
    args = [] if extra[0] in ("--instances", "--patients") else ["--instances", str(f)]
    if extra[0] != "--out":
        args += ["--out", str(tmp_path / "o")]
    code, _, err = _cli([*args, *extra], capsys)
    assert code == 2 and msg in err and "Traceback" not in err
    assert not (tmp_path / "o" / "jobs").exists()  # nothing was solved


def test_spaced_and_repeated_names_run_once(tmp_path, capsys):
    f = write_json(tmp_path / "t.json", tiny_dict())
    code, _, _ = _cli(["--instances", f"{f}, {f}", "--solvers", "heuristic, random,heuristic",
                       "--out", str(tmp_path / "o")], capsys)
    assert code == 0
    df = pd.read_csv(tmp_path / "o" / "table1.csv")
    assert sorted(df["method"]) == ["heuristic", "random"]


# ----- output folders -------------------------------------------------------------------------
OUT_CASES = {
    "a file": (lambda t: t / "afile", "exists and is not a directory"),
    "under a file": (lambda t: t / "afile" / "sub", "cannot write there"),
    "unwritable (procfs)": (lambda t: "/proc/self/ckboo-out", "cannot write there"),
}


@pytest.mark.parametrize("case", sorted(OUT_CASES))
def test_unusable_out_exits_2_before_solving(case, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    f = write_json(tmp_path / "t.json", tiny_dict())
    where, msg = OUT_CASES[case]
    code, _, err = _cli(["--instances", str(f), "--solvers", "heuristic", "--out", str(where(tmp_path))],
                        capsys)
    assert code == 2 and msg in err and "Traceback" not in err


# ----- the stale-file cleanup deletes only what this suite wrote ------------------------------
def test_cleanup_leaves_files_that_are_not_ours(tmp_path, capsys):
    f = write_json(tmp_path / "t.json", tiny_dict())
    out = tmp_path / "o"
    out.mkdir()
    (out / "important.txt").write_text("keep me")
    (out / "run.json").write_text(json.dumps({"files": ["important.txt"]}))
    args = ["--instances", str(f), "--solvers", "heuristic,dqn", "--out", str(out)]
    code, _, err = _cli(args, capsys)
    assert code == 0 and (out / "important.txt").read_text() == "keep me"
    assert "not written by this suite" in err
    # our own run.json listing a file we wrote, edited since: left alone with a warning
    fig = next(out.glob("trajectory_*.png"))
    fig.write_bytes(b"edited by the user")
    code, _, err = _cli(["--instances", str(f), "--solvers", "heuristic", "--out", str(out)], capsys)
    assert code == 0 and fig.read_bytes() == b"edited by the user" and "left alone" in err
    # unedited: removed, since this run no longer writes it
    code, _, _ = _cli(args, capsys)
    fig = next(out.glob("trajectory_*.png"))
    code, _, err = _cli(["--instances", str(f), "--solvers", "heuristic", "--out", str(out)], capsys)
    assert code == 0 and not fig.exists()


# ----- instance names cannot place files outside --out ----------------------------------------
@pytest.mark.parametrize("name", ["../../../x", "/etc/passwd", "a/../../b", "..", "con:\\x\0"])
def test_names_are_sanitized_and_stay_inside_out(name, tmp_path):
    comp = safe_component(name)
    assert "/" not in comp and "\\" not in comp and not comp.startswith(".")
    p = output_file(tmp_path / "out", "trajectory", name, suffix=".png")
    assert p.parent == tmp_path / "out"
    assert safe_component("patient1") == "patient1"  # clean names are unchanged
    assert safe_component("a/b") != safe_component("a_b")  # and distinct names stay distinct
    # a link planted in the output folder cannot redirect a write outside it
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "dvh_p.png").symlink_to(tmp_path / "elsewhere.png")
    with pytest.raises(UnsafeOutputPath):
        output_file(tmp_path / "out", "dvh", "p", suffix=".png")


def test_escaping_name_writes_its_figure_inside_out(tmp_path, capsys):
    f = write_json(tmp_path / "t.json", {**tiny_dict(), "name": "../../escaped"})
    out = tmp_path / "a" / "b" / "o"
    code, _, _ = _cli(["--instances", str(f), "--solvers", "dqn", "--out", str(out)], capsys)
    assert code == 0
    pngs = [p for p in tmp_path.rglob("*.png")]
    assert pngs and all(p.parent == out for p in pngs)


# ----- the supported size range ---------------------------------------------------------------
def test_more_nodes_than_supported_is_refused_by_name(tmp_path):
    d = tiny_dict()
    n = MAX_NODES + 1
    d["coords_mm"] = [[float(i), 1.0, 2.0] for i in range(n)]
    with pytest.raises(InstanceError, match=f"{n} nodes; the supported maximum is {MAX_NODES}"):
        load_instance(write_json(tmp_path / "big.json", d))


def test_exact_model_above_its_size_limit_returns_the_warm_start_with_a_warning(tmp_path):
    from solvers.cpsat import MAX_EXACT_BEAM_NODES

    inst = random_instance(1, GeneratorConfig(n_beam_nodes=MAX_EXACT_BEAM_NODES + 1, n_beams=10))
    sol = make_solver("cpsat").solve(inst)
    assert sol.status == "feasible" and "bound" not in sol.extras
    assert "exact model not built" in sol.extras["warnings"][0]
    save_instance(inst, tmp_path / "i.json")  # and the file round-trips at that size
    assert load_instance(tmp_path / "i.json").n_nodes == MAX_EXACT_BEAM_NODES + 2


# ----- solver parameters ----------------------------------------------------------------------
BAD_PARAMS = {
    "float where an int belongs": ("heuristic", {"n_nearest": 2.5}, "n_nearest must be an integer"),
    "string count": ("random", {"n_samples": "50"}, "n_samples must be an integer"),
    "bool count": ("dqn-search", {"k": True}, "k must be an integer"),
    "nan temperature": ("dqn-search", {"tau": float("nan")}, "tau must be a finite number"),
    "zero scale": ("cpsat", {"scale": 0}, "scale must be in [1, 1e+12]"),
    "string flag": ("cpsat", {"hint": "no"}, "hint must be true or false"),
    "integer flag": ("dqn", {"reorder": 1}, "reorder must be true or false, got 1"),
    "word flag": ("nco", {"reorder": "yes"}, "reorder must be true or false, got 'yes'"),
    "zero workers": ("cpsat", {"workers": 0}, "workers must be in [1, 256]"),
}


@pytest.mark.parametrize("case", sorted(BAD_PARAMS))
def test_bad_solver_parameters_name_solver_parameter_and_value(case):
    name, params, msg = BAD_PARAMS[case]
    with pytest.raises(SolverParameterError) as err:
        make_solver(name, **params)
    assert msg in str(err.value) and repr(name) in str(err.value)


def test_exact_model_rescales_coefficients_that_would_overflow():
    """K = 10 and two beams 1.45e-6 rad apart: a spread term of 9.5e12, times 10^6 per unit, is
    past int64; without a warm start to cap it the model lowers its scale and stays exact."""
    from solvers.cpsat import MAX_OBJECTIVE_UNITS, safe_scale

    d = tiny_dict()
    d.update(spread_K=10.0, n_beams=2)
    d["coords_mm"][3] = [1.0, 1.449e-6, 0.0]  # next to beam 1 at [1, 0, 0]
    inst = Instance.from_dict(d)
    assert safe_scale(inst, None) < 1e6
    sol = make_solver("cpsat", hint=False).solve(inst)
    assert sol.status == "optimal" and sol.extras["bound"] <= sol.objective
    assert sol.objective == min(evaluate(inst, list(p)).total
                                for p in itertools.permutations([1, 2, 3], 2))
    assert MAX_OBJECTIVE_UNITS == 2.0**53


def test_sweep_with_a_bad_parameter_value_exits_2_before_any_work(tmp_path, capsys):
    f = write_json(tmp_path / "t.json", tiny_dict())
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(f'instances = ["{f}"]\n[[solvers]]\nname = "heuristic"\nparams = {{ n_nearest = 2.5 }}\n')
    code = compare(["--config", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "n_nearest must be an integer, got 2.5" in err and "solvers[0]" in err
    assert not (tmp_path / "o").exists()
