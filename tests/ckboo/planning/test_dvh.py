import numpy as np
import pytest

from ckboo.planning.clinical_check import LUNG_SBRT_5FX, check_plan
from ckboo.planning.dvh import conformity, dose_at_volume, dvh_curve, oar_metrics, target_metrics


def test_dose_at_volume_on_a_known_distribution():
    dose = np.arange(1, 101, dtype=float)  # 1..100 Gy, one voxel each
    assert dose_at_volume(dose, 95) == 6.0  # 95 voxels receive >= 6 Gy
    assert dose_at_volume(dose, 98) == 3.0
    assert dose_at_volume(dose, 100) == 1.0
    rng = np.random.default_rng(0)
    uniform = rng.permutation(np.linspace(50, 70, 10_001))
    assert dose_at_volume(uniform, 95) == pytest.approx(51.0, abs=0.01)


def test_v20_counts_and_dmax_dmean():
    dose = np.array([0.0, 10.0, 19.99, 20.0, 35.0])
    m = oar_metrics(dose)
    assert m["V20Gy"] == pytest.approx(40.0)
    assert m["Dmax"] == 35.0 and m["Dmean"] == pytest.approx(dose.mean())
    t = target_metrics(np.array([60.0, 61.0, 70.0]))
    assert t["Dmax"] == 70.0 and t["D95"] == 60.0


def test_conformity_and_curve():
    body = np.array([60.0, 61.0, 40.0, 31.0, 10.0, 29.0])
    c = conformity(body, target_volume=2, prescription=60.0)
    assert c["R100"] == 1.0 and c["R50"] == 2.0
    curve = dvh_curve(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 2.0, 4.5]))
    assert curve.tolist() == [100.0, 75.0, 0.0]


def test_a_row_of_volume_k_counts_as_k_voxels():
    rng = np.random.default_rng(3)
    dose = rng.uniform(0, 70, 200)
    vol = rng.integers(1, 9, 200).astype(float)
    copies = np.repeat(dose, vol.astype(int))
    for p in (2, 50, 95, 98):
        assert dose_at_volume(dose, p, vol) == dose_at_volume(copies, p)
    assert oar_metrics(dose, vol) == pytest.approx(oar_metrics(copies))
    assert target_metrics(dose, vol) == pytest.approx(target_metrics(copies))
    bins = np.linspace(0, 70, 15)
    assert np.allclose(dvh_curve(dose, bins, vol), dvh_curve(copies, bins))
    assert conformity(dose, 10.0, 60.0, vol) == pytest.approx(conformity(copies, 10.0, 60.0))
    with pytest.raises(ValueError, match="volumes"):
        oar_metrics(dose, vol[:-1])


def _metrics(over=None):
    m = {("Target", "D95"): 60.0, ("Target", "Dmax"): 80.0, ("Spinal Cord", "Dmax"): 10.0,
         ("Esophagus", "Dmax"): 10.0, ("Heart", "Dmax"): 10.0, ("Trachea", "Dmax"): 10.0,
         ("Ribs", "Dmax"): 10.0, ("Lungs-GTV", "V20Gy"): 5.0}
    m.update(over or {})
    return m


def test_clinical_check_passes_a_good_plan_and_flags_a_planted_violation():
    rows = check_plan(_metrics(), 60.0)
    assert all(r.passed for r in rows) and len(rows) == len(LUNG_SBRT_5FX)
    assert all(r.source for r in rows)
    bad = check_plan(_metrics({("Spinal Cord", "Dmax"): 31.0, ("Lungs-GTV", "V20Gy"): 12.0,
                               ("Target", "D95"): 59.0}), 60.0)
    failed = {r.constraint for r in bad if not r.passed}
    assert failed == {"Spinal Cord Dmax <= 30 Gy", "Lungs-GTV V20Gy <= 10%", "Target D95 >= 100% Rx"}
