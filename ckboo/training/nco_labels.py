"""Expert labels for ``nco``: the ILS's sequence on each training-family draw, made through the
one runner and its job store, so label generation resumes where it stopped (a job stored is a
job done, kill -9 included) and runs on ``--workers`` processes or a Dask cluster.

The expert is ``ils`` stopped by a stall count (a work budget: the same labels on any machine).
Draws are made in chunks, so that a 1,000-node draw with half its edges forbidden (250,000
listed pairs) is held only while its chunk runs. ``labels.csv`` (seed, nodes, beams, objective,
sequence) is rewritten atomically after every chunk; the trainer regenerates each instance from
its seed (:func:`ckboo.data.nco_family.nco_family_instance`), so the file stays small.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ckboo.core.atomic import write_text_atomic
from ckboo.core.stop import Stop
from ckboo.data.nco_family import NCO_TRAIN_SEED, nco_family_instance
from ckboo.runner.executors import make_executor
from ckboo.runner.jobs import Job
from ckboo.runner.run import run
from ckboo.runner.store import JobStore

LABEL_FIELDS = ("seed", "nodes", "beams", "stall", "objective", "sequence")


@dataclass(frozen=True)
class Label:
    seed: int
    nodes: int
    beams: int
    stall: int  # the expert's stopping rule
    objective: float
    sequence: tuple[int, ...]


def label_job(seed: int, stall: int) -> Job:
    inst = nco_family_instance(seed)
    return Job(instance=inst, instance_file=f"nco-family:{seed}", solver="ils",
               stop=Stop(max_stall=stall).with_wall_cap(600.0), seed=0, label="expert")


def _chunks(count: int, size: int) -> Iterator[range]:
    for a in range(0, count, size):
        yield range(a, min(count, a + size))


def read_labels(path: Path) -> list[Label]:
    out = []
    with open(path, encoding="utf-8", newline="") as fh:
        for row in csv.DictReader(fh):
            out.append(Label(int(row["seed"]), int(row["nodes"]), int(row["beams"]), int(row["stall"]),
                             float(row["objective"]), tuple(int(v) for v in row["sequence"].split())))
    return out


def write_labels(path: Path, labels: list[Label]) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LABEL_FIELDS)
    for lb in sorted(labels, key=lambda x: x.seed):
        w.writerow([lb.seed, lb.nodes, lb.beams, lb.stall, repr(lb.objective),
                    " ".join(map(str, lb.sequence))])
    return write_text_atomic(path, buf.getvalue())


def generate_labels(out: Path, count: int, *, stall: int = 100, workers: int = 1,
                    scheduler: str | None = None, chunk: int = 64, progress: bool = True
                    ) -> list[Label]:
    """Labels for draws ``NCO_TRAIN_SEED + 0 .. count - 1`` under ``out`` (job store in
    ``out/jobs``, the table in ``out/labels.csv``). Draws already in ``labels.csv`` with the same
    stall are kept as they are, so a table copied to a fresh machine resumes without its store."""
    out = Path(out)
    store = JobStore(out)
    store.remove_partial_writes()
    labels: dict[int, Label] = {}
    if (out / "labels.csv").exists():
        labels = {lb.seed: lb for lb in read_labels(out / "labels.csv") if lb.stall == stall}
    executor = make_executor(workers, scheduler, threads=1)
    try:
        for part in _chunks(count, chunk):
            jobs = [label_job(NCO_TRAIN_SEED + i, stall) for i in part
                    if NCO_TRAIN_SEED + i not in labels]
            if not jobs:
                continue
            res = run(jobs, executor, store=store, progress=progress,
                      desc=f"expert labels {part.start}-{part.stop - 1} of {count}")
            for job, outcome in res.pairs():
                sol = outcome.solution
                if sol is None or sol.sequence is None or not math.isfinite(sol.objective):
                    continue
                seed = int(job.instance_file.split(":")[1])
                labels[seed] = Label(seed, job.instance.n_nodes, job.instance.n_beams, stall,
                                     float(sol.objective), tuple(int(v) for v in sol.sequence))
            write_labels(out / "labels.csv", list(labels.values()))
    finally:
        if hasattr(executor, "close"):
            executor.close()
    write_labels(out / "labels.csv", list(labels.values()))
    return sorted(labels.values(), key=lambda x: x.seed)
