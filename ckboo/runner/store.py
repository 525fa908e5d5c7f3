"""The job store: each finished job as one JSON file under ``<out>/jobs/``, written atomically
the moment it finishes, so kill -9 at any point loses only the jobs in flight.

Re-running the same command reads finished jobs back instead of recomputing them (``--fresh``
recomputes). A lock (``<out>/.ckboo.lock``, an flock that the kernel releases when the process
dies, so a crashed run never leaves a stale lock; the file is removed at the end of a run)
stops two runs from writing one folder.
Failed jobs are not stored: a resumed run tries them again.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from pathlib import Path
from typing import IO, Any

from ckboo.core.atomic import write_text_atomic
from ckboo.runner.jobs import Job, JobOutcome, outcome_to_record, record_to_outcome

LOCK_NAME = ".ckboo.lock"


class OutputDirError(RuntimeError):
    """The output folder cannot be used (not a folder, not writable, locked by another run)."""


def prepare_out_dir(out: Path) -> Path:
    """Create ``out`` if needed and check that files can be written there, before any work."""
    out = Path(out)
    if str(out) == "":
        raise OutputDirError("--out: empty path")
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".ckboo-write-test-{os.getpid()}"
        probe.write_text("ok", encoding="utf-8")
        probe.unlink()
    except OSError as exc:
        raise OutputDirError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    return out


class RunLock:
    """An exclusive lock on an output folder for the lifetime of one run."""

    def __init__(self, out: Path):
        self.path = Path(out) / LOCK_NAME
        self._fh: IO[str] | None = None

    def acquire(self) -> RunLock:
        while True:
            fh = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115  (held until release)
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                holder = fh.read().strip() or "another process"
                fh.close()
                raise OutputDirError(
                    f"--out {self.path.parent}: another run is writing there ({holder}); wait for "
                    "it to finish or choose another --out") from None
            try:  # the holder before us may have removed the file between our open and lock
                same = os.stat(self.path).st_ino == os.fstat(fh.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            fh.close()
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is not None:
            self.path.unlink(missing_ok=True)
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


class JobStore:
    def __init__(self, out: Path):
        self.dir = Path(out) / "jobs"

    def path(self, job: Job) -> Path:
        return self.dir / f"{job.key}.json"

    def load(self, job: Job) -> JobOutcome | None:
        """The stored outcome of ``job``, or None (absent, unreadable or for another job)."""
        p = self.path(job)
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != job.key:
            return None
        try:
            return record_to_outcome(job, rec)
        except (KeyError, TypeError, ValueError):
            return None  # a record this code cannot read back is recomputed, not trusted

    def save(self, job: Job, outcome: JobOutcome) -> Path | None:
        if outcome.failed:
            return None
        rec = outcome_to_record(job, outcome)
        return write_text_atomic(self.path(job), json.dumps(rec, sort_keys=True) + "\n")

    def remove_partial_writes(self) -> int:
        """Remove the temporary files of writes that a killed run left half done (kill -9 between
        the write and the rename: never a partial ``.json``, but its ``.tmp`` stays); returns how
        many. Only under the folder's :class:`RunLock`, when no other run can be writing."""
        n = 0
        if self.dir.is_dir():
            for p in self.dir.glob(".*.json.*.tmp"):
                p.unlink(missing_ok=True)
                n += 1
        return n

    def clear(self) -> int:
        """Remove every stored job (``--fresh``); returns how many."""
        n = 0
        if self.dir.is_dir():
            for p in self.dir.glob("*.json"):
                p.unlink()
                n += 1
        return n
