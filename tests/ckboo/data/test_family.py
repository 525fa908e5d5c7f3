"""The training family and the committed generalization suite."""

import numpy as np
import pytest

from ckboo.core.instance import load_instance, save_instance
from ckboo.data.family import (
    FAMILIES,
    GENERALIZATION_DIR,
    TRAINING_FAMILY,
    Draw,
    family_instance,
    held_out_instances,
    training_round,
)


def test_family_draws_are_deterministic_and_valid_files(tmp_path):
    for s in range(12):
        a, b = family_instance(s), family_instance(s)
        assert a.content_hash == b.content_hash
        back = load_instance(save_instance(a, tmp_path / f"{s}.json"))
        assert back.content_hash == a.content_hash
    assert family_instance(1).content_hash != family_instance(2).content_hash


def test_family_spans_its_documented_ranges():
    draws = [TRAINING_FAMILY.sample(np.random.default_rng([s, 0])) for s in range(400)]
    m = np.array([d.n_beam_nodes for d in draws])
    n = np.array([d.n_beams for d in draws])
    assert 50 <= m.min() < 70 and 250 < m.max() <= 300 and n.min() >= 10 and n.max() <= 40
    assert (n <= m // 2).all()
    c = np.array([d.dose_scale for d in draws])
    assert 0.1 <= c.min() < 0.15 and 7 < c.max() <= 10
    assert {len(d.oars) for d in draws} == {1, 2, 3, 4, 5}
    assert {d.source for d in draws} == {"patients", "lognormal"}
    assert {d.home for d in draws} == {"feet", "head", "left", "right"}
    assert min(d.min_elevation_deg for d in draws) < -14 and any(not d.return_home for d in draws)
    assert 0.15 < max(d.forbidden_fraction for d in draws) <= 0.2
    assert max(d.spread_K for d in draws) <= 0.02


def test_a_training_round_shares_one_size():
    insts = training_round(123, 6)
    assert len({(i.n_nodes, i.n_beams) for i in insts}) == 1
    assert training_round(123, 6)[3].content_hash == insts[3].content_hash


def test_draw_rejects_bad_parameters():
    with pytest.raises(ValueError, match="n_beams"):
        Draw(n_beam_nodes=10, n_beams=11)
    with pytest.raises(ValueError, match="source"):
        Draw(source="tps")


def _same_up_to_the_last_bit(a, b, path="") -> None:
    """Equal, except that floats may differ in their last bits between machines (most likely
    exp and log, which numpy and the C library dispatch per CPU: SIMD, FMA). On heavy-tails and
    foreign-planner an AMD EPYC machine's dose values differed from the committed ones (made on
    another machine) by up to 6e-15 absolute, about 1 ulp. Everything else, integers and the
    structure, must match exactly."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same_up_to_the_last_bit(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_up_to_the_last_bit(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-300), path
    else:
        assert a == b, path


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_committed_suite_is_what_the_generator_writes(family):
    files = sorted((GENERALIZATION_DIR / family).glob("*.json"))
    assert len(files) == 50
    for inst in held_out_instances(family, 3):
        committed = load_instance(GENERALIZATION_DIR / family / f"{inst.name}.json")
        _same_up_to_the_last_bit(inst.to_dict(), committed.to_dict())
