"""Fingerprints of instance files, and a row-level check, so that a committed table can tell
whether it was computed on the files that are on disk now. The fixed sets are regenerated when
the generator's dose pool changes; a benchmark table made before that would otherwise go on
being shown as current."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from ckboo.core.instance import Instance, load_instance
from ckboo.core.objective import SequenceError, evaluate
from ckboo.core.paths import DATA_ROOT


def instance_files(path: Path) -> list[Path]:
    """The instance files a set names: a folder's ``*.json`` (sorted), or the one file."""
    return sorted(path.glob("*.json")) if path.is_dir() else [path]


def fingerprint(path: Path) -> str:
    """sha256 over the names and bytes of a set's instance files (a folder or one file); empty
    when there are none."""
    files = [f for f in instance_files(path) if f.is_file()]
    if not files:
        return ""
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode("utf-8"))
        h.update(b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def relative(path: Path) -> str:
    """The path as written into a table: relative to the folder holding ``instances/`` (the
    repository, or site-packages), with forward slashes."""
    try:
        return path.resolve().relative_to(DATA_ROOT.resolve()).as_posix()
    except ValueError:
        return path.as_posix()


def reevaluates(instance: Instance, sequence: str, objective: float) -> bool:
    """Whether a table row's sequence (space-separated nodes) still gives its objective on
    ``instance``: a row made on another version of the instance file almost never does."""
    try:
        here = evaluate(instance, [int(v) for v in str(sequence).split()]).total
    except (SequenceError, ValueError):
        return False
    return abs(here - float(objective)) <= 1e-9 * max(1.0, abs(float(objective)))


def current_rows(csv: Path, instances: Mapping[str, Instance] | None = None) -> list[dict]:
    """The rows of a ``best_known.csv`` (``scripts/best_known.py``) whose sequence still gives
    their objective on today's instance: ``instances[name]``, else the file beside the csv. Rows
    made on an earlier version of a file are left out, so nothing is ever measured against
    them or reused from them."""
    if not csv.is_file():
        return []
    out = []
    for r in pd.read_csv(csv, keep_default_na=False).to_dict("records"):
        name = str(r["instance"])
        inst = instances.get(name) if instances is not None else None
        if inst is None and instances is None and (csv.parent / f"{name}.json").is_file():
            inst = load_instance(csv.parent / f"{name}.json")
        if inst is not None and reevaluates(inst, r["sequence"], r["objective"]):
            out.append(r)
    return out


def current_best_known(csv: Path) -> dict[str, float]:
    """:func:`current_rows` of a ``best_known.csv``: instance name -> objective."""
    return {str(r["instance"]): float(r["objective"]) for r in current_rows(csv)}


def table1_best_known(table1: Path, files: list[Path]) -> dict[str, float]:
    """The best row of a compare.py ``table1.csv`` per instance file, among the rows that still
    give their objective on the file (the reference where an instance has no best_known.csv, as
    the patients do). The clinical reference plans every node, another problem: it is left out."""
    if not table1.is_file():
        return {}
    df = pd.read_csv(table1, keep_default_na=False)
    df = df[(df["method"] != "clinical") & (df["sequence"] != "")]
    out = {}
    for f in files:
        inst = load_instance(f)
        ok = [float(r.objective) for r in df[df["instance"] == inst.name].itertuples()
              if reevaluates(inst, r.sequence, r.objective)]
        if ok:
            out[inst.name] = min(ok)
    return out
