"""The output folder between runs: only files this suite wrote, unedited, are removed."""

import json

from ckboo.report import outputs, provenance


def test_cleanup_deletes_only_files_this_suite_wrote(tmp_path):
    out = tmp_path / "res"
    out.mkdir()
    (out / "important.txt").write_text("a user's file")
    (out / "run.json").write_text(json.dumps({"files": ["important.txt"]}))  # foreign: no marker
    warnings = outputs.remove_stale(out, keep=[])
    assert (out / "important.txt").exists() and "no file removed" in warnings[0]
    (out / "old.png").write_text("ours")
    (out / "edited.png").write_text("ours")
    info = {"format": provenance.RUN_MARKER, "files": ["old.png", "edited.png", "../outside.txt"],
            "file_hashes": outputs.file_hashes(out, ["old.png", "edited.png"])}
    (out / "run.json").write_text(json.dumps(info))
    (out / "edited.png").write_text("changed by a user since")
    (tmp_path / "outside.txt").write_text("never ours")
    warnings = outputs.remove_stale(out, keep=[])
    assert not (out / "old.png").exists()
    assert (out / "edited.png").exists() and "left alone" in warnings[0]
    assert (tmp_path / "outside.txt").exists()
