import os

import pytest

from ckboo.core.atomic import write_atomic, write_text_atomic


def test_atomic_write_replaces_keeps_mode_and_leaves_no_temp_on_failure(tmp_path):
    p = tmp_path / "sub" / "table.csv"
    write_text_atomic(p, "a\n")
    write_text_atomic(p, "b\n")
    assert p.read_text() == "b\n"
    mask = os.umask(0)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask

    def boom(fh):
        fh.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(p, boom)
    assert p.read_text() == "b\n"  # the old file survives a failed write
    assert [q.name for q in p.parent.iterdir()] == ["table.csv"]
