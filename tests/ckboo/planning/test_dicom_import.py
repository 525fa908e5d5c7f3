"""DICOM in: a phantom exported and imported again is the same patient; bad folders get a clear
error naming the file and the problem."""

import shutil

import numpy as np
import pydicom
import pytest

from ckboo.core.objective import evaluate
from ckboo.planning import dicom_import
from ckboo.planning.ct_calibration import CalibrationError, CTCalibration
from ckboo.planning.dicom_import import DicomImportError, ImportOptions, import_patient, read_dicom
from ckboo.planning.patients import patient_instance
from ckboo.planning.structure_map import StructureMap, StructureMapError, role_of

MINI = {"n_nodes": 8, "node_phase": 0.3, "n_beams": 3, "grid_mm": 6.0}


@pytest.fixture(scope="module")
def imported(mini_dicom, tmp_path_factory):
    return import_patient(mini_dicom, ImportOptions(**MINI), progress=False,
                          cache_dir=tmp_path_factory.mktemp("dose_imported"))


def test_round_trip_masks_density_and_geometry(imported, mini_patient):
    ph, back = mini_patient.phantom, imported.image.phantom
    assert back.shape == ph.shape and np.array_equal(back.origin, ph.origin)
    # up to HU rounding: bone 1.6 g/cc is HU 1072.97, read back as 1073 (1.600015)
    assert np.abs(back.density - ph.density).max() <= 2e-5
    scan = ph.in_scan()
    for name, mask in ph.masks.items():
        assert np.array_equal(back.masks[name], mask & scan), name
    assert back.body_center_xz == (0.0, 0.0)
    assert back.spec.body_semi_axes_xz == ph.spec.body_semi_axes_xz
    assert np.array_equal(back.in_scan(), scan)
    assert imported.image.prescription_gy == ph.spec.prescription_gy  # from the RTPLAN
    assert imported.image.protocol == "lung-sbrt-5fx"


def test_round_trip_instance(imported, mini_patient):
    a, b = patient_instance(mini_patient), imported.instance
    assert np.array_equal(a.coords, b.coords)  # the same node set
    for k, v in a.dose.items():
        assert np.allclose(b.dose[k][1:], v[1:], rtol=0.02, atol=0), k
    seq = [5, 1, 3]
    assert evaluate(b, seq).total == pytest.approx(evaluate(a, seq).total, rel=0.01)
    assert b.extra["patient"]["source"]["kind"] == "dicom"


def test_hu_curve_round_trip_and_csv(tmp_path):
    c = CTCalibration.default()
    rho = np.array([0.0, 0.0012, 0.25, 1.0, 1.6])
    assert np.allclose(c.to_density(np.round(c.to_hu(rho))), rho, atol=2e-5)
    f = tmp_path / "curve.csv"
    f.write_text("hu,density\n-1000,0\n0,1\n1000,2\n")
    assert CTCalibration.from_csv(f).to_density([500])[0] == pytest.approx(1.5)
    f.write_text("hu,density\n0,1\n-10,0.9\n")
    with pytest.raises(CalibrationError, match="row 3"):
        CTCalibration.from_csv(f)


@pytest.mark.parametrize(("name", "role"), [
    ("PTV_60", "Target"), ("ptv", "Target"), ("GTV", "GTV"), ("ITV_1", "GTV"),
    ("Lung_L", "Left Lung"), ("LUNG_RT", "Right Lung"), ("Lungs", "Lungs"),
    ("SpinalCord", "Spinal Cord"), ("Cord", "Spinal Cord"), ("Esophagus", "Esophagus"),
    ("Heart", "Heart"), ("ChestWall", "Ribs"), ("Rib", "Ribs"), ("Bronchus_Prox", "Trachea"),
    ("Trachea", "Trachea"), ("External", "Body"), ("Duodenum", None), ("PTV_ring", None)])
def test_structure_names(name, role):
    assert role_of(name) == role


def test_structure_map_file(tmp_path):
    f = tmp_path / "map.toml"
    f.write_text('protocol = "none"\n[structures]\n"Blob" = "Target"\n'
                 '"Cord PRV" = { role = "Spinal Cord", weight = 2.0 }\n'
                 '[[limits]]\nstructure = "Spinal Cord"\nmetric = "Dmax"\nmax = 25.0\n')
    m = StructureMap.load(f)
    assert m.role("Blob") == "Target" and m.weights == {"Spinal Cord": 2.0}
    assert m.protocol == "none" and m.limits[0].limit == 25.0
    f.write_text('[structures]\n"Blob" = "Tumour"\n')
    with pytest.raises(StructureMapError, match="role 'Tumour'"):
        StructureMap.load(f)


def test_lungs_split_and_structure_map(mini_dicom, tmp_path):
    """A single 'Lungs' is split at the body's mid-line; a renamed target is found by the map."""
    d = _copy(mini_dicom, tmp_path)
    ds = pydicom.dcmread(d / "RTSTRUCT.dcm")
    for roi in ds.StructureSetROISequence:
        roi.ROIName = {"Target": "Tumour PTV-ish", "Right Lung": "Lungs"}.get(roi.ROIName,
                                                                          roi.ROIName)
    ds.save_as(d / "RTSTRUCT.dcm")
    f = tmp_path / "map.toml"
    f.write_text('[structures]\n"Tumour PTV-ish" = "Target"\n')
    img = read_dicom(d, ImportOptions(**MINI, structures=StructureMap.load(f)))
    assert img.rois["Target"] == ["Tumour PTV-ish"]
    assert img.rois["Lungs"] == ["Lungs"] and "Right Lung" in img.phantom.masks


# ----- bad folders ---------------------------------------------------------------------------
def _copy(src, tmp_path):
    dst = tmp_path / "case"
    shutil.copytree(src, dst)
    return dst


def _edit(path, fn):
    ds = pydicom.dcmread(path)
    fn(ds)
    ds.save_as(path)


def _cts(d):
    return sorted(d.glob("CT.*.dcm"))


def _missing_slice(d):
    _cts(d)[40].unlink()


def _duplicate_slice(d):
    shutil.copy(_cts(d)[40], d / "CT.extra.dcm")


def _two_series(d):
    for p in _cts(d)[:5]:
        q = d / f"second_{p.name}"
        shutil.copy(p, q)
        _edit(q, lambda ds: setattr(ds, "SeriesInstanceUID", "1.2.3.4.5"))


def _other_frame(d):
    def f(ds):
        for fr in ds.ReferencedFrameOfReferenceSequence:
            fr.FrameOfReferenceUID = "1.2.3.999"
        for roi in ds.StructureSetROISequence:
            roi.ReferencedFrameOfReferenceUID = "1.2.3.999"
    _edit(d / "RTSTRUCT.dcm", f)


def _no_target(d):
    def f(ds):
        for roi in ds.StructureSetROISequence:
            if roi.ROIName == "Target":
                roi.ROIName = "Blob"
    _edit(d / "RTSTRUCT.dcm", f)


def _mr_series(d):
    for p in _cts(d):
        _edit(p, lambda ds: setattr(ds, "Modality", "MR"))


def _truncated(d):
    p = _cts(d)[10]
    p.write_bytes(p.read_bytes()[:-3000])


def _truncated_header(d):
    p = _cts(d)[10]
    p.write_bytes(p.read_bytes()[:400])


def _not_dicom(d):
    (d / "notes.txt").write_text("exported by hand\n")


def _contour_outside(d):
    def f(ds):
        c = ds.ROIContourSequence[0].ContourSequence[0]
        pts = [float(v) for v in c.ContourData]
        c.ContourData = [v + 5000.0 if k % 3 == 0 else v for k, v in enumerate(pts)]
    _edit(d / "RTSTRUCT.dcm", f)


def _prone(d):
    for p in _cts(d):
        _edit(p, lambda ds: setattr(ds, "PatientPosition", "HFP"))


def _oblique(d):
    for p in _cts(d):
        _edit(p, lambda ds: setattr(ds, "ImageOrientationPatient", [0.8, 0.6, 0, -0.6, 0.8, 0]))


def _no_rtstruct(d):
    (d / "RTSTRUCT.dcm").unlink()


def _no_body(d):
    def f(ds):
        for roi in ds.StructureSetROISequence:
            if roi.ROIName == "Body":
                roi.ROIName = "Couch"
        for obs in ds.RTROIObservationsSequence:
            obs.RTROIInterpretedType = "ORGAN"
    _edit(d / "RTSTRUCT.dcm", f)


def _no_rx(d):
    (d / "RTPLAN.dcm").unlink()


def _empty(d):
    for p in d.iterdir():
        p.unlink()


BAD = {
    "missing slice": (_missing_slice, r"1 missing slice\(s\) between z = .* \(CT\.0040\.dcm\)"),
    "duplicated slice": (_duplicate_slice, r"two CT slices at the same position .*CT\.0041\.dcm"),
    "two CT series": (_two_series, r"2 CT series \(.*1\.2\.3\.4\.5: 5 slices"),
    "frame of reference": (_other_frame, r"RTSTRUCT\.dcm: the RTSTRUCT's frame of reference "
                                         r"\(1\.2\.3\.999\) is not the CT's"),
    "no target": (_no_target, r"no structure maps to the target .* found: 'Blob', 'GTV'"),
    "MR instead of CT": (_mr_series, r"an MR series instead of a CT"),
    "truncated pixel data": (_truncated, r"CT\.0011\.dcm: .*truncated or damaged"),
    "truncated header": (_truncated_header, r"CT\.0011\.dcm: .*truncated or damaged"),
    "not DICOM": (_not_dicom, r"notes\.txt: not a DICOM file"),
    "contour outside": (_contour_outside, r"ROI 'Target': a contour at z = .* lies outside the CT"),
    "prone": (_prone, r"patient position HFP \(prone\) is not supported"),
    "oblique": (_oblique, r"is not an axial slice along the patient's axes"),
    "no RTSTRUCT": (_no_rtstruct, r"no RTSTRUCT"),
    "no body": (_no_body, r"no body \(EXTERNAL\) contour; structures found: .*'Couch'"),
    "no prescription": (_no_rx, r"no prescription: give --rx"),
    "empty folder": (_empty, r"no files"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_folder(case, mini_dicom, tmp_path):
    make, message = BAD[case]
    d = _copy(mini_dicom, tmp_path)
    make(d)
    with pytest.raises(DicomImportError, match=message):
        read_dicom(d, ImportOptions(**MINI))


def test_ct_too_large(mini_dicom, monkeypatch):
    monkeypatch.setattr(dicom_import, "MAX_CT_VOXELS", 1000)
    with pytest.raises(DicomImportError, match=r"voxels, above the import's limit of 1,000"):
        read_dicom(mini_dicom, ImportOptions(**MINI))


def test_third_party_files(tmp_path):
    """pydicom's own test files (another writer's CT and RTSTRUCT, the RTSTRUCT without the
    Part 10 preamble): read, and refused for what they are, a single slice."""
    from pydicom.data import get_testdata_file

    for name in ("CT_small.dcm", "rtstruct.dcm", "rtplan.dcm"):
        shutil.copy(get_testdata_file(name), tmp_path / name)
    with pytest.raises(DicomImportError, match="the CT series has 1 slice; a volume needs at "
                                               "least two"):
        read_dicom(tmp_path)
    (tmp_path / "CT_small.dcm").unlink()
    with pytest.raises(DicomImportError, match=r"no CT \(1 RTPLAN, 1 RTSTRUCT\)"):
        read_dicom(tmp_path)


def test_feet_first_is_the_same_patient(mini_dicom, tmp_path):
    """FFS: columns run towards the patient's right (row direction -x); the same anatomy in
    patient coordinates must come back voxel for voxel."""
    d = _copy(mini_dicom, tmp_path)
    for p in _cts(d):
        ds = pydicom.dcmread(p)
        pix = ds.pixel_array[:, ::-1]
        x0 = float(ds.ImagePositionPatient[0]) + float(ds.PixelSpacing[1]) * (ds.Columns - 1)
        ds.ImagePositionPatient = [x0, *ds.ImagePositionPatient[1:]]
        ds.ImageOrientationPatient = [-1, 0, 0, 0, 1, 0]
        ds.PatientPosition = "FFS"
        ds.PixelData = np.ascontiguousarray(pix).tobytes()
        ds.save_as(p)
    ffs = read_dicom(d, ImportOptions(**MINI))
    hfs = read_dicom(mini_dicom, ImportOptions(**MINI))
    assert ffs.phantom.patient_position == "FFS"
    assert np.array_equal(ffs.phantom.origin, hfs.phantom.origin)
    assert np.array_equal(ffs.phantom.density, hfs.phantom.density)
    for name, mask in hfs.phantom.masks.items():
        assert np.array_equal(ffs.phantom.masks[name], mask), name
