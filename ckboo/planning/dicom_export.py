"""DICOM-RT export of one method's plan on a phantom patient: CT, RTSTRUCT, RTDOSE and RTPLAN.

    ckboo export-dicom patient1 --method ils --out DIR [--results results]

The beams are the method's sequence in ``RESULTS/table1.csv``; the fluence is optimized again
(:class:`ckboo.planning.fmo.FluenceOptimizer`, deterministic, so the dose is Table 2's). The files
open in 3D Slicer (SlicerRT) and dicompyler, and a test reads them back with pydicom and computes
the DVH from RTDOSE + RTSTRUCT with dicompyler-core.

- Axes: ours are x patient-left, y superior, z anterior; DICOM's patient axes (LPS) are x left,
  y posterior, z superior, so (x, y, z) -> (x, -z, y); the patient is head first supine.
- CT: one axial slice per 3 mm over the whole body length the dose engine sees, HU through the
  CT calibration curve (:mod:`ckboo.planning.ct_calibration`), so that the importer
  (:mod:`ckboo.planning.dicom_import`) reads the same densities back, up to HU rounding.
- RTSTRUCT: closed planar contours of every structure over the scored length (the masks' 0.5
  iso-lines through the voxel centres, so a voxel centre lies inside a contour exactly when the
  voxel is in the mask; holes, as in the rib shell, are contours inside contours).
- RTDOSE: the course dose (Gy) on the CT grid; a coarse dose-matrix row's dose fills all the
  voxels it stands for (:mod:`ckboo.planning.scoring`).
- RTPLAN: one static 6 MV beam per node in delivery order, SAD 800 mm, MU per fraction; the
  node's source position is in each beam's description, and gantry/couch angles are given for
  display (:func:`iec_angles`; a robot has no gantry, so they are a convention, not a setting).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path

import contourpy
import numpy as np
import pandas as pd
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian, generate_uid

from ckboo.core.atomic import write_atomic
from ckboo.core.paths import safe_component
from ckboo.planning.ct_calibration import CTCalibration
from ckboo.planning.fmo import N_FRACTIONS, Plan
from ckboo.planning.patients import PatientData

CT_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RTSTRUCT_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
RTDOSE_STORAGE = "1.2.840.10008.5.1.4.1.1.481.2"
RTPLAN_STORAGE = "1.2.840.10008.5.1.4.1.1.481.5"
EXPORTED = ("Target", "GTV", "Right Lung", "Left Lung", "Ribs", "Heart", "Esophagus",
            "Spinal Cord", "Trachea", "Body")
ROI_TYPE = {"Target": "PTV", "GTV": "GTV", "Body": "EXTERNAL"}
COLORS = {"Target": (255, 0, 0), "GTV": (255, 128, 0), "Right Lung": (0, 160, 255),
          "Left Lung": (0, 100, 255), "Ribs": (230, 230, 230), "Heart": (200, 0, 120),
          "Esophagus": (120, 200, 0), "Spinal Cord": (255, 255, 0), "Trachea": (0, 220, 220),
          "Body": (140, 140, 140)}


def to_dicom(points: np.ndarray) -> np.ndarray:
    """Our patient axes (x left, y superior, z anterior) -> DICOM LPS (x left, y posterior, z sup)."""
    p = np.asarray(points, dtype=float)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def iec_angles(direction_lps: np.ndarray) -> tuple[float, float]:
    """(gantry, couch) angles in degrees whose source direction, for a head-first supine patient,
    is ``direction_lps`` (from the isocenter towards the source): with couch angle c and gantry
    angle g, the direction is (sin g cos c, -cos g, sin g sin c)."""
    d = np.asarray(direction_lps, dtype=float)
    d = d / np.linalg.norm(d)
    g = math.degrees(math.acos(float(np.clip(-d[1], -1.0, 1.0))))
    if g < 1e-9:
        return 0.0, 0.0
    c = math.degrees(math.atan2(d[2], d[0]))
    return g, c % 360.0


def iec_direction(gantry_deg: float, couch_deg: float) -> np.ndarray:
    g, c = math.radians(gantry_deg), math.radians(couch_deg)
    return np.array([math.sin(g) * math.cos(c), -math.cos(g), math.sin(g) * math.sin(c)])


@dataclass(frozen=True)
class Series:
    """The CT grid in DICOM terms: slice indices (our y) and pixel geometry."""

    slices: np.ndarray  # our y indices, inferior to superior
    spacing: float
    origin: np.ndarray  # our coordinates of voxel (0, 0, 0)
    shape: tuple[int, int, int]  # our (nx, ny, nz)

    def z_of(self, j: int) -> float:
        return float(self.origin[1] + self.spacing * j)

    def image_position(self, j: int) -> list[float]:
        """DICOM position of pixel (row 0, column 0): our most anterior row, x = x0."""
        nz = self.shape[2]
        top = self.origin + np.array([0.0, self.spacing * j, self.spacing * (nz - 1)])
        return [float(v) for v in to_dicom(top)]

    def to_pixels(self, volume: np.ndarray, j: int) -> np.ndarray:
        """Our (x, z) slice at y index j as a DICOM image: rows run posterior, columns left."""
        return volume[:, j, :].T[::-1, :]


def _uid(*parts: object) -> str:
    return generate_uid(entropy_srcs=["ckboo", *map(str, parts)])


def _base(sop_class: str, sop_uid: str, modality: str, info: dict) -> FileDataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
    ds.is_little_endian, ds.is_implicit_VR = True, False
    ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = sop_class, sop_uid, modality
    ds.PatientName, ds.PatientID = info["patient"], info["patient"]
    ds.PatientBirthDate, ds.PatientSex = "", "O"
    ds.StudyInstanceUID, ds.StudyID = info["study"], "1"
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = info["date"]
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = "000000"
    ds.AccessionNumber, ds.ReferringPhysicianName = "", ""
    ds.Manufacturer = "ckboo"
    ds.SeriesInstanceUID = _uid(info["patient"], info["method"], modality, "series")
    ds.SeriesNumber = {"CT": 1, "RTSTRUCT": 2, "RTPLAN": 3, "RTDOSE": 4}[modality]
    ds.FrameOfReferenceUID = info["frame"]
    ds.PositionReferenceIndicator = ""
    return ds


def _save(ds: FileDataset, path: Path) -> Path:
    write_atomic(path, lambda fh: ds.save_as(fh, write_like_original=False), binary=True)
    return path


def ct_slices(patient: PatientData, series: Series, info: dict, out: Path,
              calibration: CTCalibration | None = None) -> list[Dataset]:
    ph = patient.phantom
    curve = calibration or CTCalibration.default()
    hu = np.round(curve.to_hu(ph.density)).astype(np.int16)
    written = []
    for n, j in enumerate(series.slices):
        uid = _uid(info["patient"], "ct", int(j))
        ds = _base(CT_STORAGE, uid, "CT", info)
        ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
        ds.PatientPosition = patient.phantom.patient_position
        ds.InstanceNumber = n + 1
        ds.ImagePositionPatient = series.image_position(int(j))
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.SliceLocation = series.z_of(int(j))
        ds.SliceThickness = series.spacing
        ds.PixelSpacing = [series.spacing, series.spacing]
        pix = np.ascontiguousarray(series.to_pixels(hu, int(j)))
        ds.Rows, ds.Columns = pix.shape
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleIntercept, ds.RescaleSlope, ds.RescaleType = 0, 1, "HU"
        ds.KVP = ""
        ds.PixelData = pix.tobytes()
        _save(ds, out / f"CT.{n + 1:04d}.dcm")
        written.append(ds)
    return written


def slice_contours(mask2d: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> list[np.ndarray]:
    """Closed 0.5 iso-lines of a boolean image (rows along ``ys``, columns along ``xs``)."""
    if not mask2d.any():
        return []
    pad = np.pad(mask2d.astype(float), 1)
    step_x, step_y = xs[1] - xs[0], ys[1] - ys[0]
    gx = np.r_[xs[0] - step_x, xs, xs[-1] + step_x]
    gy = np.r_[ys[0] - step_y, ys, ys[-1] + step_y]
    gen = contourpy.contour_generator(x=gx, y=gy, z=pad, line_type="Separate")
    return [line[:-1] if np.allclose(line[0], line[-1]) else line
            for line in gen.lines(0.5) if len(line) >= 4]


def rtstruct(patient: PatientData, series: Series, cts: list[Dataset], info: dict, out: Path,
             scored: np.ndarray) -> Dataset:
    ds = _base(RTSTRUCT_STORAGE, _uid(info["patient"], "rtstruct"), "RTSTRUCT", info)
    ds.StructureSetLabel, ds.StructureSetName = "ckboo", f"{info['patient']} phantom"
    ds.StructureSetDate, ds.StructureSetTime = info["date"], "000000"
    contour_images = Sequence()
    for ct in cts:
        item = Dataset()
        item.ReferencedSOPClassUID, item.ReferencedSOPInstanceUID = CT_STORAGE, ct.SOPInstanceUID
        contour_images.append(item)
    series_ref = Dataset()
    series_ref.SeriesInstanceUID = cts[0].SeriesInstanceUID
    series_ref.ContourImageSequence = contour_images
    study_ref = Dataset()
    study_ref.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"
    study_ref.ReferencedSOPInstanceUID = info["study"]
    study_ref.RTReferencedSeriesSequence = Sequence([series_ref])
    frame = Dataset()
    frame.FrameOfReferenceUID = info["frame"]
    frame.RTReferencedStudySequence = Sequence([study_ref])
    ds.ReferencedFrameOfReferenceSequence = Sequence([frame])
    ph = patient.phantom
    nx, _, nz = ph.shape
    xs = ph.origin[0] + ph.spacing * np.arange(nx)
    # image rows run posterior: DICOM y of row r is -(our z of index nz - 1 - r)
    ys = -(ph.origin[2] + ph.spacing * np.arange(nz)[::-1])
    rois, contours, observations = Sequence(), Sequence(), Sequence()
    for number, name in enumerate(EXPORTED, start=1):
        if name not in ph.masks:  # an imported patient without this organ contoured
            continue
        roi = Dataset()
        roi.ROINumber, roi.ReferencedFrameOfReferenceUID = number, info["frame"]
        roi.ROIName, roi.ROIGenerationAlgorithm = name, "AUTOMATIC"
        rois.append(roi)
        rc = Dataset()
        rc.ReferencedROINumber, rc.ROIDisplayColor = number, list(COLORS[name])
        seq = Sequence()
        mask = ph.masks[name]
        for ct, j in zip(cts, series.slices, strict=True):
            if not scored[int(j)]:
                continue
            img = series.to_pixels(mask, int(j))
            for line in slice_contours(img, xs, ys):
                c = Dataset()
                ref = Dataset()
                ref.ReferencedSOPClassUID = CT_STORAGE
                ref.ReferencedSOPInstanceUID = ct.SOPInstanceUID
                c.ContourImageSequence = Sequence([ref])
                c.ContourGeometricType = "CLOSED_PLANAR"
                c.NumberOfContourPoints = len(line)
                z = series.z_of(int(j))
                c.ContourData = [round(float(v), 4) for p in line for v in (p[0], p[1], z)]
                seq.append(c)
        rc.ContourSequence = seq
        contours.append(rc)
        obs = Dataset()
        obs.ObservationNumber, obs.ReferencedROINumber = number, number
        obs.RTROIInterpretedType, obs.ROIInterpreter = ROI_TYPE.get(name, "ORGAN"), ""
        observations.append(obs)
    ds.StructureSetROISequence = rois
    ds.ROIContourSequence = contours
    ds.RTROIObservationsSequence = observations
    _save(ds, out / "RTSTRUCT.dcm")
    return ds


def rtplan(patient: PatientData, plan: Plan, struct: Dataset, info: dict, out: Path) -> Dataset:
    ds = _base(RTPLAN_STORAGE, _uid(info["patient"], info["method"], "rtplan"), "RTPLAN", info)
    ds.RTPlanLabel = safe_component(f"{info['method']}")[:16]
    ds.RTPlanName = f"{info['patient']} {info['method']} ({len(plan.beams)} nodes)"
    ds.RTPlanDate, ds.RTPlanTime, ds.RTPlanGeometry = info["date"], "000000", "PATIENT"
    ref_struct = Dataset()
    ref_struct.ReferencedSOPClassUID = RTSTRUCT_STORAGE
    ref_struct.ReferencedSOPInstanceUID = struct.SOPInstanceUID
    ds.ReferencedStructureSetSequence = Sequence([ref_struct])
    rx = Dataset()
    rx.DoseReferenceNumber, rx.DoseReferenceStructureType = 1, "VOLUME"
    rx.DoseReferenceType, rx.DeliveryMaximumDose = "TARGET", float(plan.dose_gy.max())
    rx.TargetPrescriptionDose = patient.prescription_gy
    rx.ReferencedROINumber = EXPORTED.index("Target") + 1
    ds.DoseReferenceSequence = Sequence([rx])
    iso = to_dicom(patient.isocenter)
    mu_by_node = dict(zip(sorted(set(plan.beams)), plan.mu_per_beam, strict=True))
    beams, refs = Sequence(), Sequence()
    for k, node in enumerate(plan.beams, start=1):
        src = to_dicom(patient.nodes.coords[node])
        gantry, couch = iec_angles(src - iso)
        b = Dataset()
        b.BeamNumber, b.BeamName = k, f"node {node}"
        b.BeamDescription = (f"CyberKnife node {node}, delivery position {k}; source at "
                             f"({src[0]:.1f}, {src[1]:.1f}, {src[2]:.1f}) mm (DICOM patient)")
        b.TreatmentMachineName, b.PrimaryDosimeterUnit = "CyberKnife", "MU"
        b.SourceAxisDistance = float(np.linalg.norm(src - iso))
        b.BeamType, b.RadiationType, b.TreatmentDeliveryType = "STATIC", "PHOTON", "TREATMENT"
        b.NumberOfWedges = b.NumberOfCompensators = b.NumberOfBoli = b.NumberOfBlocks = 0
        b.FinalCumulativeMetersetWeight, b.NumberOfControlPoints = 1.0, 2
        cps = Sequence()
        for index, weight in ((0, 0.0), (1, 1.0)):
            cp = Dataset()
            cp.ControlPointIndex, cp.CumulativeMetersetWeight = index, weight
            if index == 0:
                cp.NominalBeamEnergy, cp.GantryAngle = 6.0, round(gantry, 4)
                cp.GantryRotationDirection, cp.BeamLimitingDeviceAngle = "NONE", 0.0
                cp.BeamLimitingDeviceRotationDirection = "NONE"
                cp.PatientSupportAngle, cp.PatientSupportRotationDirection = round(couch, 4), "NONE"
                cp.IsocenterPosition = [round(float(v), 4) for v in iso]
            cps.append(cp)
        b.ControlPointSequence = cps
        beams.append(b)
        r = Dataset()
        r.ReferencedBeamNumber, r.BeamMeterset = k, round(float(mu_by_node[node]), 4)
        refs.append(r)
    fg = Dataset()
    fg.FractionGroupNumber, fg.NumberOfFractionsPlanned = 1, N_FRACTIONS
    fg.NumberOfBeams, fg.NumberOfBrachyApplicationSetups = len(plan.beams), 0
    fg.ReferencedBeamSequence = refs
    ds.FractionGroupSequence = Sequence([fg])
    ds.BeamSequence = beams
    _save(ds, out / "RTPLAN.dcm")
    return ds


def rtdose(patient: PatientData, plan: Plan, series: Series, rtp: Dataset, info: dict, out: Path
           ) -> Dataset:
    ds = _base(RTDOSE_STORAGE, _uid(info["patient"], info["method"], "rtdose"), "RTDOSE", info)
    vol = np.nan_to_num(patient.dose_volume(plan.dose_gy))
    frames = np.stack([series.to_pixels(vol, int(j)) for j in series.slices])
    scale = max(float(frames.max()), 1e-6) / 4.0e9
    pix = np.round(frames / scale).astype(np.uint32)
    ds.DoseUnits, ds.DoseType, ds.DoseSummationType = "GY", "PHYSICAL", "PLAN"
    ds.DoseGridScaling = f"{scale:.10g}"
    ds.ImagePositionPatient = series.image_position(int(series.slices[0]))
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.PixelSpacing = [series.spacing, series.spacing]
    ds.SliceThickness = series.spacing
    ds.GridFrameOffsetVector = [float(series.spacing * n) for n in range(len(series.slices))]
    ds.NumberOfFrames = len(series.slices)
    ds.FrameIncrementPointer = (0x3004, 0x000C)
    ds.Rows, ds.Columns = int(frames.shape[1]), int(frames.shape[2])
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 32, 32, 31, 0
    ref = Dataset()
    ref.ReferencedSOPClassUID, ref.ReferencedSOPInstanceUID = RTPLAN_STORAGE, rtp.SOPInstanceUID
    ds.ReferencedRTPlanSequence = Sequence([ref])
    ds.PixelData = np.ascontiguousarray(pix).tobytes()
    _save(ds, out / "RTDOSE.dcm")
    return ds


def export_plan(patient: PatientData, plan: Plan, method: str, out: Path) -> list[Path]:
    """Write CT slices, RTSTRUCT, RTPLAN and RTDOSE for ``plan`` under ``out``; their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ph = patient.phantom
    scored = ph.in_scan()[0, :, 0]
    series = Series(np.arange(ph.shape[1]), ph.spacing, ph.origin, ph.shape)
    dose_series = Series(np.flatnonzero(scored), ph.spacing, ph.origin, ph.shape)
    info = {"patient": patient.name, "method": method, "date": dt.date(2026, 1, 1).strftime("%Y%m%d"),
            "study": _uid(patient.name, "study"),
            "frame": ph.frame_uid or _uid(patient.name, "frame")}
    cts = ct_slices(patient, series, info, out)
    struct = rtstruct(patient, series, cts, info, out, scored)
    rtp = rtplan(patient, plan, struct, info, out)
    rtdose(patient, plan, dose_series, rtp, info, out)
    return sorted(out.glob("*.dcm"))


def sequence_from_results(results: Path, patient: str, method: str) -> list[int]:
    path = Path(results) / "table1.csv"
    if not path.is_file():
        raise ValueError(f"{path} not found; run `ckboo compare` first")
    df = pd.read_csv(path, keep_default_na=False)
    row = df[(df["instance"] == patient) & (df["method"] == method)]
    if not len(row) or not row["sequence"].iloc[0]:
        known = sorted(set(df[df["instance"] == patient]["method"]))
        raise ValueError(f"{path} has no plan for {patient} / {method}; "
                         f"methods there: {', '.join(known) or 'none'}")
    return [int(v) for v in str(row["sequence"].iloc[0]).split()]
