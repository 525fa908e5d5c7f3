"""The plan half of the job store: each optimized plan under ``<out>/jobs/plans/``.

A plan is one ``.npz`` (its beamlet weights, per-row dose and MU per beam, plus its plain values
as JSON inside it), written atomically, named by the key
:func:`ckboo.planning.plan_quality.plan_key` gives it: the dose matrix's content hash, the beam
set, the protocol, the clinical check and the fluence code. A rerun reads plans back instead
of optimizing them again; ``--fresh`` clears them with the jobs.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ckboo.core.atomic import write_atomic


class PlanStore:
    def __init__(self, out: Path):
        self.dir = Path(out) / "jobs" / "plans"

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.npz"

    def load(self, key: str) -> dict | None:
        try:
            with np.load(self.path(key), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != "meta"}
                meta = json.loads(bytes(z["meta"]).decode("utf-8"))
        except (OSError, ValueError, KeyError):
            return None  # absent or unreadable: optimized again
        if meta.get("key") != key:
            return None
        return {"arrays": arrays, "meta": meta}

    def save(self, key: str, record: dict) -> Path:
        meta = json.dumps({**record["meta"], "key": key}, sort_keys=True).encode("utf-8")
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(meta, dtype=np.uint8),
                 **{k: np.asarray(v) for k, v in record["arrays"].items()})
        return write_atomic(self.path(key), lambda fh: fh.write(buf.getvalue()), binary=True)

    def clear(self) -> int:
        n = 0
        if self.dir.is_dir():
            for p in self.dir.glob("*.npz"):
                p.unlink()
                n += 1
        return n
