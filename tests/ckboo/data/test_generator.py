import numpy as np
import pytest

from ckboo.core.instance import load_instance
from ckboo.data.generator import (
    MIN_ELEVATION_DEG,
    SAD_MM,
    GeneratorConfig,
    augment,
    instance_set,
    random_instance,
    write_set,
)


def test_same_seed_same_instance_and_different_seed_differs():
    a, b, c = random_instance(3), random_instance(3), random_instance(4)
    assert a.to_dict() == b.to_dict()
    assert not np.array_equal(a.coords, c.coords)


def test_sphere_mode_geometry():
    inst = random_instance(11)
    beams = inst.beam_nodes
    r = np.linalg.norm(inst.coords[beams] - inst.isocenter, axis=1)
    assert np.allclose(r, SAD_MM)
    elev = np.degrees(np.arcsin(inst.directions[beams, 2]))
    assert elev.min() >= MIN_ELEVATION_DEG - 1e-9  # nothing from the couch side
    assert abs(np.linalg.norm(inst.coords[inst.home] - inst.isocenter) - SAD_MM) > 100
    assert inst.n_beams == 25 and beams.size == 100


def test_unit_mode_is_the_papers_cube():
    inst = random_instance(5, GeneratorConfig(mode="unit", n_beam_nodes=40, n_beams=10))
    assert inst.coords.min() > 0 and inst.coords.max() < 1
    assert inst.n_nodes == 41 and inst.n_beams == 10


def test_doses_positive_finite_and_augmentation_cv():
    rng = np.random.default_rng(0)
    clean = np.full(200_000, 2.0)
    noisy = augment(rng, clean)
    assert noisy.min() >= 0.1 - 1e-12  # clipped at 5 % of the clean value
    # the quartiles are untouched by the clip (it hits ~2 % of draws): sd = 0.5 x value
    q1, q3 = np.quantile(noisy / clean, [0.25, 0.75])
    assert (q3 - q1) / (2 * 0.67449) == pytest.approx(0.5, rel=0.02)
    cv2 = noisy.var() / noisy.mean() ** 2
    assert 0.22 < cv2 <= 0.25  # clipping can only shrink the spread
    inst = random_instance(2)
    for arr in inst.dose.values():
        assert np.all(np.isfinite(arr)) and np.all(arr[inst.beam_nodes] > 0)


def test_sets_are_fixed_and_disjoint():
    val = [i.to_dict() for i in instance_set("validation", size=3)]
    val2 = [i.to_dict() for i in instance_set("validation", size=3)]
    test = [i.to_dict() for i in instance_set("test", size=3)]
    assert val == val2
    assert [v["name"] for v in val] == ["val-000", "val-001", "val-002"]
    assert all(v["coords_mm"] != t["coords_mm"] for v in val for t in test)


def test_write_set_round_trips(tmp_path):
    paths = write_set("test", tmp_path, size=2)
    mem = list(instance_set("test", size=2))
    assert [load_instance(p).to_dict() for p in paths] == [m.to_dict() for m in mem]


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="mode"):
        GeneratorConfig(mode="cube")
    with pytest.raises(ValueError, match="n_beams"):
        GeneratorConfig(n_beam_nodes=5, n_beams=6)
    with pytest.raises(ValueError, match="instance set"):
        next(instance_set("train"))


def test_committed_sets_regenerate_bit_identically():
    from ckboo.core.paths import INSTANCES_DIR

    for which, prefix in (("validation", "val"), ("test", "test")):
        files = sorted((INSTANCES_DIR / which).glob("*.json"))
        assert len(files) == 100
        for inst in instance_set(which, size=100):
            if inst.name in (f"{prefix}-000", f"{prefix}-057", f"{prefix}-099"):
                assert load_instance(INSTANCES_DIR / which / f"{inst.name}.json").to_dict() == \
                    inst.to_dict()


def test_patient_source_pools_the_three_patients():
    from ckboo.data.generator import ParametricDoseSource, PatientFeatureSource

    src = PatientFeatureSource.from_dir()
    assert next(iter(src.pool.values())).size == 100 + 91 + 104
    inst = random_instance(1)
    assert set(inst.structures) == set(src.pool)
    assert inst.extra["generator"]["source"] == "PatientFeatureSource"
    other = random_instance(1, source=ParametricDoseSource())
    assert other.extra["generator"]["source"] == "ParametricDoseSource"
    with pytest.raises(FileNotFoundError, match="no patient instance files"):
        PatientFeatureSource.from_dir("/nonexistent")
