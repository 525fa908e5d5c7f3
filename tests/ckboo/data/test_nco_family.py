"""The nco solver's training family, its held-out families and the scale sets."""

import numpy as np
import pytest

from ckboo.core.instance import load_instance
from ckboo.data.nco_family import (
    FILE_FORBIDDEN_MAX_NODES,
    NCO_FAMILY,
    NCO_HELD_OUT,
    NCO_HELD_OUT_DIR,
    SCALE_DIR,
    SCALE_SETS,
    NcoDraw,
    nco_family_instance,
    nco_held_out_instances,
    scale_instances,
)
from tests.ckboo.data.test_family import _same_up_to_the_last_bit


def test_family_spans_its_documented_ranges():
    draws = [NCO_FAMILY.sample(np.random.default_rng([s, 0])) for s in range(1500)]
    m = np.array([d.n_beam_nodes for d in draws])
    n = np.array([d.n_beams for d in draws])
    assert 20 <= m.min() < 25 and 900 < m.max() <= 1000 and (m > 500).mean() > 0.1
    assert np.median(m) < 200  # small sizes more often
    assert n.min() == 5 and n.max() == 50 and (n <= m // 2).all()
    c = np.array([d.dose_scale for d in draws])
    assert 0.01 <= c.min() < 0.015 and 70 < c.max() <= 100
    w = np.concatenate([d.oar_weights for d in draws])
    assert 0.1 <= w.min() < 0.12 and 8 < w.max() <= 10
    assert {len(d.oars) for d in draws} == set(range(1, 9))
    assert {d.source for d in draws} == {"patients", "lognormal"}
    assert {d.home for d in draws} == {"feet", "head", "left", "right"}
    assert -20 <= min(d.min_elevation_deg for d in draws) < -19
    k = np.array([d.spread_K for d in draws])
    assert (k == 0).mean() > 0.05 and 0.04 < k.max() <= 0.05
    f = np.array([d.forbidden_fraction for d in draws])
    assert (f == 0).mean() > 0.4 and 0.45 < f.max() <= 0.5
    assert {d.return_home for d in draws} == {True, False}


def test_family_draws_are_deterministic_valid_and_feasible():
    for s in range(20):
        a = nco_family_instance(s)
        assert a.content_hash == nco_family_instance(s).content_hash
        assert a.infeasibility is None


@pytest.mark.parametrize("fam", NCO_HELD_OUT, ids=lambda f: f.name)
def test_each_held_out_family_differs_in_its_named_way(fam):
    insts = nco_held_out_instances(fam.name, 4)
    draws = [NcoDraw(**{k: tuple(v) if isinstance(v, list) else v
                        for k, v in i.extra["generator"]["draw"].items()}) for i in insts]
    if fam.name == "M-2000":
        assert all(1500 <= i.n_nodes - 1 <= 2000 for i in insts)
    if fam.name == "N-70":
        assert all(60 <= i.n_beams <= 80 and i.n_nodes - 1 >= 2 * i.n_beams for i in insts)
    if fam.name == "rings":
        assert all(d.rings >= 4 for d in draws)
        for i in insts:  # few distinct elevations
            assert np.unique(np.round(i.directions[1:, 2], 9)).size <= 8
    if fam.name == "dose-cones":
        assert all(d.dose_cones for d in draws)
    if fam.name == "K-0.15":
        assert all(0.07 <= i.spread_K <= 0.15 for i in insts)
    if fam.name == "no-crossing":
        for i in insts:
            assert i.forbidden and i.n_nodes - 1 <= FILE_FORBIDDEN_MAX_NODES
    for i in insts:
        assert i.infeasibility is None
        if i.n_nodes - 1 > FILE_FORBIDDEN_MAX_NODES and fam.name != "no-crossing":
            assert not i.forbidden


@pytest.mark.parametrize("fam", NCO_HELD_OUT, ids=lambda f: f.name)
def test_committed_held_out_family_is_what_the_generator_writes(fam):
    files = sorted((NCO_HELD_OUT_DIR / fam.name).glob("*.json"))
    assert len(files) == fam.size
    for inst in nco_held_out_instances(fam.name, 2):
        _same_up_to_the_last_bit(inst.to_dict(), load_instance(NCO_HELD_OUT_DIR / fam.name /
                                                                f"{inst.name}.json").to_dict())


@pytest.mark.parametrize("which", sorted(SCALE_SETS))
def test_committed_scale_sets_are_what_the_generator_writes(which):
    files = sorted((SCALE_DIR / which).glob("*.json"))
    assert len(files) == 20
    inst = scale_instances(which)[0]
    assert inst.n_nodes == 1001 and inst.n_beams == 50
    _same_up_to_the_last_bit(inst.to_dict(), load_instance(SCALE_DIR / which / f"{inst.name}.json").to_dict())
