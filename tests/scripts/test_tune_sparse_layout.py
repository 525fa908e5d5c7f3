"""tune_sparse_layout: its draws are the large-M setting on seeds no held-out instance uses, and
one tuning job gives certified rows (LP at most SDP here, both below the incumbent)."""

from __future__ import annotations

import importlib.util
import json
import sys

from ckboo.core.paths import INSTANCES_DIR
from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("tune_sparse_layout",
                                              REPO / "scripts" / "tune_sparse_layout.py")
tune = importlib.util.module_from_spec(spec)
sys.modules["tune_sparse_layout"] = tune
spec.loader.exec_module(tune)


def test_draws_are_apart_from_every_held_out_instance():
    draws = tune.tuning_draws(2, nodes=40)
    held = {json.loads(p.read_text())["generator"]["seed"]
            for p in (INSTANCES_DIR / "generalization").glob("*/*.json")}
    mine = {d.name: d for d in draws}
    assert len(mine) == 2 and all(len(d.beam_nodes) == 40 for d in draws)
    seeds = {int(d.to_dict()["generator"]["seed"]) for d in draws}
    assert not seeds & held
    again = tune.tuning_draws(2, nodes=40)
    assert [d.content_hash for d in again] == [d.content_hash for d in draws]


def test_one_job_gives_both_bounds_below_the_incumbent():
    inst = tune.tuning_draws(1, nodes=30)[0]
    rows = tune._one(inst, 5)
    best = tune._incumbent(inst)
    lp, sdp = (r["value"] for r in rows)
    assert [r["method"] for r in rows] == ["pair-lp-sparse", "pair-sdp-scs-sparse"]
    assert lp <= sdp + 1e-6 and sdp <= best
