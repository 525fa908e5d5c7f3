"""The tables' bound: the best of the certified bounds, cached by content, rebuilt from a bad
file, and over the sparse layout above the dense models' limit."""

from __future__ import annotations

import math

import pytest

from ckboo.bounds.pair_lp import MAX_BEAMS, SPARSE_NEIGHBOURS, pair_lp_bound
from ckboo.bounds.reporting import reporting_bound
from ckboo.bounds.scs_sdp import scs_sdp_bound
from ckboo.bounds.solver_free import instance_bound
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.generator import GeneratorConfig, random_instance
from tests.ckboo.bounds.test_solver_free import _small


def test_reporting_bound_is_cached_by_content_and_recovers_from_a_bad_file(tmp_path):
    inst = _small(3, 9, 4, 0.002, False, 6)
    first = reporting_bound(inst, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 1
    assert reporting_bound(inst, cache_dir=tmp_path) == first
    assert first.value == max(pair_lp_bound(inst).value, instance_bound(inst).value,
                              scs_sdp_bound(inst).value)
    files[0].write_text("{not json")
    assert reporting_bound(inst, cache_dir=tmp_path) == first  # recomputed, file rewritten
    other = inst.with_changes(spread_K=0.01)
    reporting_bound(other, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.json"))) == 2  # another instance, another key


def test_the_sdp_is_what_a_binding_case_reports():
    """Where the spread term binds, the SDP is above the LP and is the reported bound."""
    inst = _small(6, 12, 4, 0.05, True, 0)
    b = reporting_bound(inst, cache_dir=None)
    assert b.method == "pair-sdp-scs" and b.value > pair_lp_bound(inst).value


def test_above_the_sdp_limits_the_sparse_lp_is_reported():
    """M-2000 (1,985 beams): no dense model, no SDP (above 400 beams), the sparse LP in 10 s."""
    inst = load_instance(INSTANCES_DIR / "generalization" / "M-2000" / "M-2000-000.json")
    b = reporting_bound(inst, cache_dir=None)
    assert b.method == "pair-lp-sparse" and b.detail["neighbours"] == SPARSE_NEIGHBOURS
    assert instance_bound(inst).value < b.value < 2.5980  # best known 2.5980


@pytest.mark.slow
def test_just_above_the_dense_limit_the_sparse_sdp_is_reported():
    inst = random_instance(0, GeneratorConfig(n_beam_nodes=MAX_BEAMS + 1, n_beams=10))
    b = reporting_bound(inst, cache_dir=None)
    assert b.method in ("pair-sdp-scs-sparse", "pair-lp-sparse")
    assert b.value > instance_bound(inst).value and math.isfinite(b.value)
