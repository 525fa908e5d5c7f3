"""What every benchmark script shares beside the runner's :func:`~ckboo.runner.run.run_jobs`
(its jobs into a job store of its own, so a rerun computes only what changed): a fresh process
per job, and its CSV written atomically, whole or by groups.

A patient's plans are minutes each (Clarabel) to rerun; when one patient changes, rerunning the
others only to rewrite the same file would cost the most and tell nothing new. So a benchmark
run on some groups replaces exactly those groups' rows (:func:`merge_groups`) and keeps every
other row as it was written, with the machine that measured it (a ``cpu`` column, where a row
holds timings).
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd

from ckboo.core.atomic import write_text_atomic
from ckboo.runner.executors import DEFAULT_SAFETY_CAP_S, ProcessExecutor


def fresh_process_executor(workers: int = 1, threads: int | None = 1,
                           safety_cap_s: float = DEFAULT_SAFETY_CAP_S) -> ProcessExecutor:
    """Each job in a process of its own: its time starts cold and its peak memory is its own."""
    return ProcessExecutor(workers, threads=threads, safety_cap_s=safety_cap_s,
                           fresh_process_per_job=True)


@contextmanager
def busy_loop(active: bool = True, settle_s: float = 0.5) -> Iterator[None]:
    """The loaded machine of a timing study: one busy-loop process beside the block, given
    ``settle_s`` to be scheduled before the block starts, killed (and reaped) after it even when
    the block raises. ``active=False`` is the idle block, so a loop over loads stays one loop."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if active else None
    try:
        if hog is not None:
            time.sleep(settle_s)
        yield
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()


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


def median_time_by_size(rows: pd.DataFrame) -> tuple[pd.Series, pd.Series]:
    """One solver's rows of a scaling table -> (median ``wall_s`` per ``n_nodes``, whether every
    row of that size was answered without building the model). The second is the exact solver
    above the size it supports (``stopped_by`` "size"): it returns its warm start, so its time
    is the warm start's, not the exact search's."""
    g = rows.groupby("n_nodes")
    stopped = rows["stopped_by"] if "stopped_by" in rows else pd.Series("", index=rows.index)
    return g["wall_s"].median(), stopped.eq("size").groupby(rows["n_nodes"]).all()


def time_exponent(rows: pd.DataFrame) -> float:
    """k of median time ~ M^k (least squares in log-log) over one solver's rows, the sizes it
    answered without building its model left out (:func:`median_time_by_size`); NaN with fewer
    than two sizes left."""
    t, unbuilt = median_time_by_size(rows)
    ok = t[np.isfinite(t) & (t > 0) & ~unbuilt]
    if len(ok) < 2:
        return float("nan")
    return float(np.polyfit(np.log(ok.index.to_numpy(float)), np.log(ok.to_numpy(float)), 1)[0])
