"""The bound every table reports for an instance, whatever method made its row: the best of
the solver-free bounds, the pair LP and its Shor SDP (solved by SCS), each a certificate
recomputable from the instance file, cached per instance and user.

Why the SDP belongs here: the pair LP alone leaves 9.1 / 3.6 / 7.0 % between itself and the
best known plans on the patients, so every row's proven gap undersold its plan; the SDP at its
default work budget proves 1.1 / 0.1 / 0.3 %. It takes 30-60 s per 100-node instance (one core),
once: the value is cached, keyed by the instance's content, this code and the solvers' versions.
Above 160 beams the dense pair LP is not built; the sparse layout (pairs among each beam's 80
neighbours, the far ones counted per beam) takes M-300 from the solver-free 46 % to under 2 %.
"""

from __future__ import annotations

import hashlib
import json
from importlib.metadata import version
from pathlib import Path

from ckboo.bounds.pair_lp import (
    MAX_BEAMS,
    REPORTING_LP_ITERATIONS,
    SPARSE_NEIGHBOURS,
    pair_lp_bound,
)
from ckboo.bounds.scs_sdp import scs_sdp_bound
from ckboo.bounds.solver_free import Bound, instance_bound
from ckboo.core.atomic import write_text_atomic
from ckboo.core.cache import user_cache_dir
from ckboo.core.code_version import cached_code_version
from ckboo.core.instance import Instance

CACHE_DIR = user_cache_dir("bounds")  # a bound is recomputed from the instance on a miss


def reporting_bound(inst: Instance, cache_dir: Path | None = CACHE_DIR) -> Bound:
    """The best certified bound a table reports for an instance without running an exact
    solver: the solver-free bounds of :mod:`ckboo.bounds.solver_free`, the pair LP, or its Shor
    SDP (:mod:`ckboo.bounds.scs_sdp`), whichever is highest (the LP and the SDP are built up to
    ``MAX_BEAMS`` beams and answer -inf above it). Above ``MAX_BEAMS`` the same two over the
    sparse layout on ``SPARSE_NEIGHBOURS`` neighbours (the LP up to ``MAX_SPARSE_BEAMS`` beams,
    the SDP up to ``MAX_SPARSE_SDP_BEAMS``: M-300 about 3 minutes, once).

    Each has a work budget, so the value is a function of the instance: the LP
    ``REPORTING_LP_ITERATIONS`` dual simplex iterations (stopped there it still certifies a
    value), the SDP its default SCS iterations. ``cache_dir=None``: no cache."""
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{_cache_key(inst)}.json"
        try:
            d = json.loads(path.read_text())
            return Bound(float(d["value"]), str(d["method"]), dict(d.get("detail", {})))
        except (OSError, ValueError, KeyError, TypeError):
            pass  # absent or unreadable: recompute (the write below is atomic)
    found = [instance_bound(inst), pair_lp_bound(inst, iteration_limit=REPORTING_LP_ITERATIONS),
             scs_sdp_bound(inst)]
    if len(inst.beam_nodes) > MAX_BEAMS:  # too many pairs for the dense layout: the sparse one
        found += [pair_lp_bound(inst, iteration_limit=REPORTING_LP_ITERATIONS,
                                neighbours=SPARSE_NEIGHBOURS),
                  scs_sdp_bound(inst, neighbours=SPARSE_NEIGHBOURS)]
    best = max(found, key=lambda b: b.value)  # the first of equals: the cheapest method
    if path is not None:
        write_text_atomic(path, json.dumps({"value": best.value, "method": best.method,
                                            "detail": best.detail}))
    return best


def _cache_key(inst: Instance) -> str:
    h = hashlib.sha256(inst.content_hash.encode())
    h.update(cached_code_version(__name__).encode())  # the bounds' code, wherever it lives
    for package in ("highspy", "scs"):
        h.update(version(package).encode())
    return h.hexdigest()
