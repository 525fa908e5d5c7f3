from ckboo.fingerprint import fingerprint, instance_files, relative
from ckboo.paths import REPO_ROOT


def test_fingerprint_follows_names_and_bytes_of_the_set(tmp_path):
    (tmp_path / "a.json").write_text('{"x": 1}')
    (tmp_path / "b.json").write_text('{"x": 2}')
    (tmp_path / "best_known.csv").write_text("not an instance")
    first = fingerprint(tmp_path)
    assert len(first) == 64 and [f.name for f in instance_files(tmp_path)] == ["a.json", "b.json"]
    (tmp_path / "best_known.csv").write_text("changed, still not an instance")
    assert fingerprint(tmp_path) == first
    (tmp_path / "b.json").write_text('{"x": 3}')
    assert fingerprint(tmp_path) != first
    (tmp_path / "b.json").write_text('{"x": 2}')
    assert fingerprint(tmp_path) == first
    (tmp_path / "b.json").rename(tmp_path / "c.json")
    assert fingerprint(tmp_path) != first
    assert fingerprint(tmp_path / "a.json") != fingerprint(tmp_path)
    assert fingerprint(tmp_path / "missing.json") == ""


def test_relative_paths_are_repository_relative():
    assert relative(REPO_ROOT / "instances" / "validation") == "instances/validation"
