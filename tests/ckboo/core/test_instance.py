import json

import numpy as np
import pytest

from ckboo.core.instance import Instance, InstanceError, load_instance, save_instance
from tests.conftest import tiny_dict, write_json


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[k] if not k.isdigit() else d[int(k)]
    last = keys[-1]
    if value is _DELETE:
        del d[last]
    elif last.isdigit():
        d[int(last)] = value
    else:
        d[last] = value


_DELETE = object()

BAD = [
    ("format", "ck-boo-instance/0", "format", "must be"),
    ("n_beams", 0, "n_beams", "between 1"),
    ("n_beams", 4, "n_beams", "between 1"),
    ("n_beams", 2.5, "n_beams", "integer"),
    ("home", 4, "home", "out of range"),
    ("home", -1, "home", "out of range"),
    ("coords_mm.1", [1.0, 0.0], "coords_mm[1]", "3 entries"),
    ("coords_mm.1", [1.0, float("nan"), 0.0], "coords_mm[1][1]", "finite"),
    ("coords_mm.2", [1.0, 0.0, 0.0], "coords_mm", "duplicate nodes"),
    ("coords_mm.3", [0.0, 0.0, 0.0], "coords_mm[3]", "isocenter"),
    ("coords_mm.3", [2.0, 0.0, 0.0], "coords_mm", "one ray"),
    ("isocenter_mm", [0.0, 0.0], "isocenter_mm", "3 entries"),
    ("dose.A", [0.0, 1.0, 1.0], "dose.A", "4 entries"),
    ("dose.A", [0.0, 1.0, -1.0, 3.0], "dose.A[2]", ">= 0"),
    ("dose.A", [0.0, 1.0, float("inf"), 3.0], "dose.A[2]", "finite"),
    ("dose.Target", [0.0, 2.0, 0.0, 1.0], "dose.Target[2]", "target dose must be >= 1e-12"),
    ("dose.C", [1.0, 1.0, 1.0, 1.0], "dose", "unknown structure"),
    ("dose.B", _DELETE, "dose", "no dose for structure"),
    ("structures.A.role", "organ", "structures.A.role", "unknown role"),
    ("structures.A.role", "target", "structures", "exactly one target"),
    ("structures.Target.role", "oar", "structures", "exactly one target"),
    ("structures.B.weight", -1.0, "structures.B.weight", ">= 0"),
    ("spread_K", -0.1, "spread_K", ">= 0"),
    ("return_home", 1, "return_home", "true or false"),
    ("forbidden", [[1, 4]], "forbidden[0][1]", "out of range"),
    ("forbidden", [[1, 1]], "forbidden[0]", "two different nodes"),
    ("forbidden", [[1, 2, 3]], "forbidden[0]", "pair"),
    ("clinical_order", [1, 2], "clinical_order", "all 3 beam nodes"),
    ("clinical_order", [1, 2, 2], "clinical_order", "duplicate"),
    ("clinical_order", [0, 1, 2], "clinical_order", "home"),
    ("name", "", "name", "non-empty"),
    ("spread_K", _DELETE, "spread_K", "missing"),
]


@pytest.mark.parametrize("path, value, field, msg", BAD, ids=[f"{b[0]}={b[1]!r}" for b in BAD])
def test_validation_errors_name_file_field_value(tmp_path, path, value, field, msg):
    d = tiny_dict()
    _set(d, path, value)
    f = write_json(tmp_path / "bad.json", d) if "nan" not in repr(value) and "inf" not in repr(
        value) else None
    if f is not None:
        with pytest.raises(InstanceError) as exc:
            load_instance(f)
        text = str(exc.value)
        assert str(f) in text and f"'{field}'" in text and msg in text
        assert exc.value.field == field
    # the same through the in-memory path (NaN/inf are not valid JSON anyway)
    with pytest.raises(InstanceError, match=msg):
        Instance.from_dict(d)


def test_not_json_and_missing_file(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(InstanceError, match="not valid JSON"):
        load_instance(p)
    with pytest.raises(InstanceError, match="cannot read"):
        load_instance(tmp_path / "missing.json")


def test_round_trip_is_lossless(tmp_path, small_random):
    data = small_random.to_dict()
    data["forbidden"] = [[3, 1], [2, 5]]
    data["clinical_order"] = list(range(1, small_random.n_nodes))
    data["comment"] = {"free": "extra fields survive"}
    inst = Instance.from_dict(data)
    p = save_instance(inst, tmp_path / "i.json")
    back = load_instance(p)
    assert back.to_dict() == inst.to_dict()
    assert np.array_equal(back.coords, inst.coords)  # bit-exact floats
    for k in inst.dose:
        assert np.array_equal(back.dose[k], inst.dose[k])
    assert back.forbidden == ((1, 3), (2, 5))
    assert back.extra["comment"] == {"free": "extra fields survive"}
    # and a second save writes the very same bytes
    p2 = save_instance(back, tmp_path / "j.json")
    assert p.read_bytes() == p2.read_bytes()


def test_instance_is_immutable(tiny):
    with pytest.raises(AttributeError):
        tiny.n_beams = 3
    with pytest.raises(ValueError):
        tiny.coords[0, 0] = 5.0
    with pytest.raises(ValueError):
        tiny.dist[0, 1] = 5.0


def test_derived_matrices(tiny):
    assert tiny.beam_nodes.tolist() == [1, 2, 3]
    assert tiny.target == "Target" and tiny.oars == ("A", "B")
    assert tiny.beam_score.tolist() == [0.0, 1.0, 1.25, 3.0]
    assert tiny.spread[1, 2] == pytest.approx(0.5) and tiny.spread[1, 3] == pytest.approx(0.25)
    assert tiny.spread[0].sum() == 0 and np.all(np.diag(tiny.spread) == 0)
    assert np.allclose(tiny.dist, tiny.dist.T)


def test_with_changes_revalidates(tiny):
    assert tiny.with_changes(n_beams=3).n_beams == 3
    with pytest.raises(InstanceError, match="n_beams"):
        tiny.with_changes(n_beams=7)


def test_saved_file_is_json_with_format_tag(tmp_path, tiny):
    p = save_instance(tiny, tmp_path / "t.json")
    assert json.loads(p.read_text())["format"] == "ck-boo-instance/1"
