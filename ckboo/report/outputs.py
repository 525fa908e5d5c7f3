"""The output folder between runs: which files a run wrote (with their hashes, in ``run.json``),
and removing what an earlier run wrote that this one did not write again, never a user's file."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from ckboo.report.provenance import RUN_MARKER


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def file_hashes(out_dir: Path, names: Sequence[str]) -> dict[str, str]:
    """Content hash of each file a run wrote (run.json records them for the next cleanup)."""
    return {n: _sha256(Path(out_dir) / n) for n in sorted(names) if (Path(out_dir) / n).is_file()}


def remove_stale(out_dir: Path, keep: Sequence[str]) -> list[str]:
    """Delete the files the previous run in ``out_dir`` wrote that this run did not write again
    (e.g. a dose wash of a method no longer run); returns warnings for what it left alone.

    Only a run.json that this suite wrote (its ``format`` marker) is trusted, and only files
    whose content still has the hash it recorded are deleted: a user's file, or one edited
    since, stays."""
    prev = out_dir / "run.json"
    try:
        info = json.loads(prev.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(info, dict) or info.get("format") != RUN_MARKER:
        return [f"{prev}: not written by this suite (no {RUN_MARKER!r} marker); no file removed"]
    listed = info.get("files", [])
    hashes = info.get("file_hashes", {})
    if not isinstance(listed, list) or not isinstance(hashes, dict):
        return [f"{prev}: unreadable file list; no file removed"]
    root = out_dir.resolve()
    warnings = []
    for name in sorted(set(map(str, listed)) - set(keep)):
        p = (out_dir / name).resolve()
        if root not in p.parents or not p.is_file():
            continue
        if hashes.get(name) != _sha256(p):
            warnings.append(f"{p}: left alone, its content is not what the earlier run wrote")
            continue
        p.unlink()
    return warnings
