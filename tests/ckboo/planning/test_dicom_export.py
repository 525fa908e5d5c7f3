"""DICOM-RT export: read back with pydicom, DVH from RTDOSE + RTSTRUCT with dicompyler-core."""

import numpy as np
import pydicom
import pytest
from dicompylercore import dvhcalc

from ckboo.planning.dicom_export import EXPORTED, export_plan, iec_angles, iec_direction, to_dicom
from ckboo.planning.fmo import FluenceOptimizer


@pytest.fixture(scope="module")
def exported(mini_patient, tmp_path_factory):
    opt = FluenceOptimizer(mini_patient)
    plan = opt.solve([5, 1, 3])
    out = tmp_path_factory.mktemp("dicom")
    return opt, plan, export_plan(mini_patient, plan, "test", out), out


def test_files_read_back(exported, mini_patient):
    _opt, plan, paths, out = exported
    ds = {p.name: pydicom.dcmread(p) for p in paths}
    cts = sorted((d for n, d in ds.items() if n.startswith("CT.")), key=lambda d: d.SliceLocation)
    ph = mini_patient.phantom
    # the CT covers the whole length the dose engine sees; RTSTRUCT and RTDOSE the scored one
    assert len(cts) == ph.shape[1]
    n_scored = int(ph.in_scan()[0, :, 0].sum())
    assert {d.Modality for d in ds.values()} == {"CT", "RTSTRUCT", "RTPLAN", "RTDOSE"}
    assert len({d.FrameOfReferenceUID for d in ds.values()}) == 1
    # CT: HU through the calibration curve: soft tissue 0, lung -750, outside the body -1024
    hu = np.stack([c.pixel_array for c in cts]).astype(float) * float(cts[0].RescaleSlope)
    assert hu.min() == -1024 and {0, -750} <= set(np.unique(hu).tolist())
    # RTPLAN: the beams in delivery order with their MU per fraction
    rtp = ds["RTPLAN.dcm"]
    assert [b.BeamName for b in rtp.BeamSequence] == ["node 5", "node 1", "node 3"]
    mu = [r.BeamMeterset for r in rtp.FractionGroupSequence[0].ReferencedBeamSequence]
    assert sum(mu) == pytest.approx(plan.total_mu, rel=1e-4)
    iso = to_dicom(mini_patient.isocenter)
    for b, node in zip(rtp.BeamSequence, [5, 1, 3], strict=True):
        cp = b.ControlPointSequence[0]
        d = iec_direction(float(cp.GantryAngle), float(cp.PatientSupportAngle))
        src = to_dicom(mini_patient.nodes.coords[node])
        assert np.allclose(d, (src - iso) / np.linalg.norm(src - iso), atol=1e-4)
        assert np.allclose(cp.IsocenterPosition, iso, atol=1e-3)
    # RTDOSE: the course dose, same grid as the CT
    rtd = ds["RTDOSE.dcm"]
    dose = rtd.pixel_array * float(rtd.DoseGridScaling)
    assert dose.shape == (n_scored, cts[0].Rows, cts[0].Columns)
    assert dose.max() == pytest.approx(plan.dose_gy.max(), rel=1e-6)
    assert [r.ROIName for r in ds["RTSTRUCT.dcm"].StructureSetROISequence] == list(EXPORTED)


@pytest.mark.parametrize("structure", ["Target", "Right Lung", "Ribs", "Body"])
def test_dicompyler_dvh_matches_table2(exported, structure):
    """D95, Dmean within 1 % and Dmax within 2 % of the plan's own metrics (Table 2)."""
    opt, plan, _paths, out = exported
    roi = list(EXPORTED).index(structure) + 1
    dvh = dvhcalc.get_dvh(str(out / "RTSTRUCT.dcm"), str(out / "RTDOSE.dcm"), roi)
    ours = opt.metrics(plan.dose_gy)
    key = structure
    if structure == "Body":
        body = opt.rows_full["Body"]
        mean = float((plan.dose_gy[body.rows] * body.volume).sum() / body.volume.sum())
        dmax = float(plan.dose_gy[body.rows].max())
    else:
        mean, dmax = ours[key, "Dmean"], ours[key, "Dmax"]
    assert dvh.mean == pytest.approx(mean, rel=0.01)
    assert dvh.max == pytest.approx(dmax, rel=0.02)
    if structure == "Target":
        assert dvh.statistic("D95").value == pytest.approx(ours["Target", "D95"], rel=0.01)


def test_iec_angles_round_trip():
    rng = np.random.default_rng(0)
    for d in rng.normal(size=(50, 3)):
        d /= np.linalg.norm(d)
        g, c = iec_angles(d)
        assert np.allclose(iec_direction(g, c), d, atol=1e-9)
    assert iec_angles(np.array([0.0, -1.0, 0.0])) == (0.0, 0.0)  # anterior: gantry 0
