"""The DICOM round trip of the three phantom patients (slow: a dose matrix per patient)."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from tests.conftest import REPO

spec = importlib.util.spec_from_file_location("bench_dicom_import",
                                              REPO / "scripts" / "bench_dicom_import.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["bench_dicom_import"] = bench
spec.loader.exec_module(bench)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["patient1", "patient2", "patient3"])
def test_export_import_is_the_same_patient(name, tmp_path):
    row = bench.round_trip(name, tmp_path)
    assert row["nodes_identical"]
    assert row["dose_score_max_rel_diff"] <= 0.02
    assert row["ils_objective_rel_diff"] <= 0.01
    assert row["table2_max_gy_diff"] <= bench.TOL_GY
    assert row["table2_max_points_diff"] <= bench.TOL_POINTS


def test_large_ct_is_the_patient_resampled(mini_dicom, tmp_path):
    """The benchmark's clinical-size CT: 0.98 mm pixels, same slices and frame of reference."""
    import pydicom

    big = bench.make_large_ct(mini_dicom, tmp_path / "big", pixels=128, fov_mm=500.0, n_slices=10)
    cts = sorted(big.glob("CT.*.dcm"))
    ds = pydicom.dcmread(cts[0])
    assert len(cts) == 10 and ds.Rows == ds.Columns == 128
    assert float(ds.PixelSpacing[0]) == pytest.approx(500.0 / 128)
    assert (big / "RTSTRUCT.dcm").is_file()
