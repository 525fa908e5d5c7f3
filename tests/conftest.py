"""Shared fixtures: a hand-checkable 4-node instance and small random ones."""

from __future__ import annotations

import copy
import itertools
import json
from pathlib import Path

import pytest

from ckboo.core.instance import Instance
from ckboo.data.generator import GeneratorConfig, random_instance

REPO = Path(__file__).resolve().parents[1]  # the checkout the tests run in (compare.py, scripts/)


def tiny_dict() -> dict:
    """home (0,0,2); beams on the unit circle at +x, +y, -x; isocenter at the origin."""
    return {
        "format": "ck-boo-instance/1",
        "name": "tiny",
        "n_beams": 2,
        "home": 0,
        "isocenter_mm": [0.0, 0.0, 0.0],
        "coords_mm": [[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]],
        "structures": {
            "Target": {"role": "target", "weight": 1.0},
            "A": {"role": "oar", "weight": 1.0},
            "B": {"role": "oar", "weight": 2.0},
        },
        "dose": {
            "Target": [0.0, 2.0, 4.0, 1.0],
            "A": [0.0, 1.0, 1.0, 3.0],
            "B": [0.0, 0.5, 2.0, 0.0],
        },
        "spread_K": 0.5,
        "return_home": True,
    }


@pytest.fixture
def tiny() -> Instance:
    return Instance.from_dict(tiny_dict())


@pytest.fixture
def tiny_data() -> dict:
    return copy.deepcopy(tiny_dict())


@pytest.fixture
def small_random() -> Instance:
    return random_instance(7, GeneratorConfig(n_beam_nodes=30, n_beams=8))


def write_json(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def brute_force_feasible(inst: Instance) -> bool:
    """Whether any ordered choice of beams makes an allowed path (small instances only)."""
    a = inst.allowed
    for sel in itertools.permutations(inst.beam_nodes.tolist(), inst.n_beams):
        path = [inst.home, *sel] + ([inst.home] if inst.return_home else [])
        if all(a[i, j] for i, j in itertools.pairwise(path)):
            return True
    return False


def assert_table1_recomputable(df) -> None:
    """Every number of a table1.csv row equals the evaluator on its instance file + sequence."""
    import math

    from ckboo.core.instance import load_instance
    from ckboo.core.objective import evaluate
    from ckboo.report.treatment_time import DEFAULT_TIME_MODEL

    for _, r in df.iterrows():
        inst = load_instance(r["instance_file"])
        seq = [int(v) for v in r["sequence"].split()]
        full = r["method"] != "clinical"
        b = evaluate(inst, seq, full_length=full)
        assert r["arm_distance_mm"] == b.arm_distance_mm
        assert r["treatment_time_min"] == DEFAULT_TIME_MODEL.minutes(b.arm_distance_mm, len(seq))
        if full:
            assert (r["objective"], r["distance_term"], r["dose_term"], r["spread_term"]) == (
                b.total, b.distance, b.dose, b.spread)
            assert r["exec_time_s"] >= 0
        else:  # the paper's NA: objective and time are not defined for the clinical path
            assert math.isnan(r["objective"]) and math.isnan(r["exec_time_s"])
            assert len(seq) == inst.n_nodes - 1


@pytest.fixture
def boom_solver(monkeypatch) -> str:
    """Registers a solver named 'boom' that raises, for the failure-reporting tests."""
    from ckboo.core import registry

    class Boom(registry.Solver):
        name = "boom"

        def solve(self, instance, stop=None, seed=0):
            raise RuntimeError("solver exploded")

    monkeypatch.setitem(registry._REGISTRY, "boom", Boom)
    return "boom"


@pytest.fixture(scope="session")
def mini_patient(tmp_path_factory):
    """A coarse (6 mm) copy of patient 1 with eight beam nodes: seconds, not minutes."""
    from ckboo.planning.patients import PatientCase, load_patient
    from ckboo.planning.phantom import PhantomSpec

    spec = PhantomSpec(name="mini", tumor_center=(-88.0, 10.0, 20.0), tumor_radius_mm=15.0,
                       spacing_mm=6.0, prescription_gy=60.0)
    case = PatientCase(spec, n_beams_nodes=8, node_phase=0.3, n_beams=3)
    return load_patient("mini", case=case, cache_dir=tmp_path_factory.mktemp("dose"),
                        progress=False)


@pytest.fixture(scope="session")
def mini_dicom(mini_patient, tmp_path_factory):
    """The mini patient exported as DICOM (CT, RTSTRUCT, RTPLAN, RTDOSE) with one plan."""
    from ckboo.planning.dicom_export import export_plan
    from ckboo.planning.fmo import FluenceOptimizer

    plan = FluenceOptimizer(mini_patient).solve([5, 1, 3])
    out = tmp_path_factory.mktemp("mini_dicom") / "mini"
    export_plan(mini_patient, plan, "test", out)
    return out
