"""Benchmark CSVs that a rerun of some of their groups updates in place.

A patient's plans are minutes each (Clarabel) to rerun; when one patient changes, rerunning the
others only to rewrite the same file would cost the most and tell nothing new. So a benchmark
run on some patients replaces exactly those patients' rows and keeps every other row as it was
written, with the machine that measured it (a ``cpu`` column, where a row holds timings).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ckboo.atomic import write_text_atomic


def merge_groups(path: Path, new: pd.DataFrame, key: str, float_format: str,
                 keep_others: bool = True) -> pd.DataFrame:
    """Write ``new`` to ``path`` in place of the rows whose ``key`` it holds; the file's other
    rows stay, in their order, before the new groups that were not there. With
    ``keep_others=False`` (a run over every group) ``new`` is the whole file. Returns what was
    written."""
    path = Path(path)
    if key not in new.columns:
        raise ValueError(f"{path}: new rows have no column {key!r}")
    if keep_others and path.exists():
        old = pd.read_csv(path)  # empty cells are NaN, so numeric columns stay numeric
        if key not in old.columns:
            raise ValueError(f"{path}: no column {key!r} to merge on; columns: {list(old.columns)}")
        missing = [c for c in new.columns if c not in old.columns]
        for c in missing:  # a column the old rows did not record (e.g. cpu): empty there
            old[c] = float("nan")
        groups = list(dict.fromkeys(old[key].tolist() + new[key].tolist()))
        parts = [new[new[key] == g] if g in set(new[key]) else old[old[key] == g] for g in groups]
        out = pd.concat([p for p in parts if len(p)], ignore_index=True)[
            list(dict.fromkeys([*old.columns, *new.columns]))]
    else:
        out = new.reset_index(drop=True)
    write_text_atomic(path, out.to_csv(index=False, float_format=float_format))
    return out


def chosen_groups(arg: str | None, known: list[str], flag: str) -> list[str] | None:
    """The groups a ``--sets`` / ``--instances`` argument names (None: all of them), or a
    ValueError naming the flag, the unknown names and the known ones."""
    if arg is None:
        return None
    names = [x for x in arg.split(",") if x]
    unknown = sorted(set(names) - set(known))
    if unknown or not names:
        raise ValueError(f"{flag}: unknown {unknown or 'empty list'}; known: {', '.join(known)}")
    return names
