"""DICOM in: a folder of one CT series and one RTSTRUCT -> a patient the suite can plan.

    ckboo import-dicom DIR --out patient.json [--rx 50] [--structures map.toml]
    python compare.py --dicom DIR [--dicom DIR2 ...]

- **CT.** Every file under the folder is read with pydicom; the CT slices are sorted along the
  slice normal and must be evenly spaced (a missing or doubled slice is an error). HU become
  density through :class:`ckboo.planning.ct_calibration.CTCalibration`. The image is resampled,
  slice by slice, onto the dose engine's grid (3 mm, axis-aligned in the patient's axes,
  starting at the CT's first voxel): a box average over the grid's 3 mm where the CT is finer,
  then linear interpolation. A CT already on a 3 mm grid (an exported phantom) is taken as is.
- **Orientation.** Axial slices of a supine patient, head or feet first (HFS, FFS). Prone and
  decubitus patients are refused: the node set assumes the couch under the patient's back.
- **RTSTRUCT.** Its frame of reference must be the CT's. Each closed planar contour is filled
  at the grid's voxel centres with matplotlib's point-in-polygon test (``Path.contains_points``,
  measured against scikit-image's ``polygon2mask`` in ``scripts/bench_dicom_import.py``);
  contours of one structure on one slice combine even-odd, so a contour inside another is a
  hole. A grid slice takes the contours of its nearest CT slice. Names map to roles by
  :mod:`ckboo.planning.structure_map`; the lungs exclude the GTV.
- **Geometry from the contours.** The isocentre is the PTV's centroid. The dose is scored over
  the slices where any structure other than the body is contoured (what a planner contoured is
  what the plan is judged on). The robot's workspace is an elliptic cylinder: an axis-aligned
  ellipse fitted by least squares to the body contour's points over the scored length, its
  centre and semi-axes rounded to 1 mm (the workspace keeps 50 mm of clearance, so a finer fit
  means nothing, and the rounding makes an exported phantom's body come back exactly).
- **Prescription.** ``--rx``, else the RTPLAN's target prescription dose when the folder has one.

Every problem with the input is a :class:`DicomImportError` whose message names the file (or
folder) and what is wrong with it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pydicom
from matplotlib.path import Path as PolygonPath
from pydicom.errors import InvalidDicomError
from scipy.ndimage import uniform_filter, uniform_filter1d

from ckboo.core.defaults import DEFAULT_K
from ckboo.core.instance import Instance
from ckboo.planning.clinical_check import LUNG_SBRT_5FX, Constraint
from ckboo.planning.ct_calibration import CTCalibration
from ckboo.planning.patients import (
    PatientCase,
    PatientData,
    PatientLayout,
    layout_of,
    load_patient,
    patient_instance,
)
from ckboo.planning.phantom import Phantom, PhantomSpec
from ckboo.planning.structure_map import ROLES, StructureMap

GRID_MM = 3.0
MAX_CT_VOXELS = 2**28  # 268 M: a 512 x 512 CT of 1,024 slices
MAX_GRID_VOXELS = 16_000_000  # the dose engine's grid: 750 x 750 x 1,000 mm at 3 mm
SUPPORTED_POSITIONS = ("HFS", "FFS")
CT_IMAGE_STORAGE = ("1.2.840.10008.5.1.4.1.1.2", "1.2.840.10008.5.1.4.1.1.2.1")


class DicomImportError(ValueError):
    pass


@dataclass(frozen=True)
class ImportOptions:
    """What the folder does not say: prescription, structure map, CT curve, node set, N, K."""

    rx_gy: float | None = None
    structures: StructureMap = field(default_factory=StructureMap)
    calibration: CTCalibration = field(default_factory=CTCalibration.default)
    n_nodes: int = 100
    node_phase: float = 0.0
    n_beams: int = 25
    spread_K: float = DEFAULT_K
    name: str | None = None
    grid_mm: float = GRID_MM  # the dose engine's voxel (tests use a coarse one)


@dataclass
class ImportedImage:
    """The CT and structures on the dose engine's grid, with what the import found."""

    name: str
    phantom: Phantom
    prescription_gy: float
    rois: dict[str, list[str]]  # role -> the ROI names joined into it
    ignored: list[str]  # ROI names mapped to no role
    warnings: list[str]
    protocol: str  # "lung-sbrt-5fx" or "none"
    ct_files: int
    ct_shape: tuple[int, int, int]  # rows, columns, slices as read


# ----- reading the folder ---------------------------------------------------------------------
@dataclass
class _Header:
    path: Path
    ds: pydicom.Dataset

    @property
    def modality(self) -> str:
        return str(getattr(self.ds, "Modality", "")).upper()


def _read_headers(folder: Path) -> list[_Header]:
    if not folder.is_dir():
        raise DicomImportError(f"{folder}: not a folder")
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")
                   and p.name.upper() != "DICOMDIR")
    if not files:
        raise DicomImportError(f"{folder}: no files")
    out = []
    for p in files:
        try:
            ds = _read_header(p)
        except InvalidDicomError:
            raise DicomImportError(f"{p}: not a DICOM file; a patient folder holds only the CT "
                                   "series and its RT files") from None
        except Exception as exc:  # pydicom raises many kinds on a damaged header
            raise DicomImportError(f"{p}: cannot be read as DICOM ({type(exc).__name__}: "
                                   f"{exc}); the file is truncated or damaged") from None
        if "Modality" not in ds or "SOPClassUID" not in ds:
            raise DicomImportError(f"{p}: a DICOM file without Modality or SOP class: the file "
                                   "is truncated or damaged")
        out.append(_Header(p, ds))
    return out


def _read_header(path: Path) -> pydicom.Dataset:
    """A Part 10 file, or a bare data set without the 128-byte preamble (older systems and some
    anonymizers write those): accepted only if it parses to a SOP class and a modality."""
    try:
        return pydicom.dcmread(path, stop_before_pixels=True)
    except InvalidDicomError:
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=True, force=True)
            ok = "SOPClassUID" in ds and "Modality" in ds
        except Exception:
            ok = False
        if not ok:
            raise
        return ds


def _one_ct_series(folder: Path, headers: list[_Header], warnings: list[str]) -> list[_Header]:
    by_modality: dict[str, list[_Header]] = defaultdict(list)
    for h in headers:
        by_modality[h.modality].append(h)
    cts = by_modality.get("CT", [])
    images = {m: v for m, v in by_modality.items() if m in ("MR", "PT", "NM", "US", "CR", "DX")}
    if not cts:
        found = ", ".join(f"{len(v)} {m}" for m, v in sorted(by_modality.items())) or "nothing"
        what = (f"an {'/'.join(sorted(images))} series instead of a CT" if images else "no CT")
        raise DicomImportError(f"{folder}: {what} ({found}); the dose engine needs the "
                               "densities of a CT series")
    for m, v in by_modality.items():
        if m not in ("CT", "RTSTRUCT", "RTPLAN", "RTDOSE"):
            warnings.append(f"{folder}: {len(v)} {m} file(s) left out (the plan uses the CT and "
                            "its RTSTRUCT)")
    series: dict[str, list[_Header]] = defaultdict(list)
    for h in cts:
        series[str(getattr(h.ds, "SeriesInstanceUID", ""))].append(h)
    if len(series) > 1:
        desc = "; ".join(f"{uid or '(no UID)'}: {len(v)} slices"
                         + (f" '{v[0].ds.SeriesDescription}'" if "SeriesDescription" in v[0].ds
                            else "") for uid, v in series.items())
        raise DicomImportError(f"{folder}: {len(series)} CT series ({desc}); put one CT series "
                               "and its RTSTRUCT in a folder")
    return cts


def _float_list(h: _Header, keyword: str, n: int) -> np.ndarray:
    v = getattr(h.ds, keyword, None)
    try:
        arr = np.asarray([float(x) for x in v], dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise DicomImportError(f"{h.path}: {keyword} missing or invalid ({v!r})")
    return arr


def _axis(v: np.ndarray) -> tuple[int, float] | None:
    """(axis, sign) of a unit vector along a patient axis, None if oblique."""
    k = int(np.argmax(np.abs(v)))
    if abs(abs(v[k]) - 1.0) > 1e-4 or np.sum(np.abs(v)) - abs(v[k]) > 1e-4:
        return None
    return k, float(np.sign(v[k]))


@dataclass(frozen=True)
class _SliceGeometry:
    rows: int
    cols: int
    row_axis: tuple[int, float]  # patient axis (LPS) and sign along which the column index runs
    col_axis: tuple[int, float]  # ... along which the row index runs
    spacing: tuple[float, float]  # (between rows, between columns), mm
    position: str


def _slice_geometry(cts: list[_Header], warnings: list[str]) -> tuple[_SliceGeometry, np.ndarray]:
    first = cts[0]
    pos = str(getattr(first.ds, "PatientPosition", "") or "")
    if not pos:
        warnings.append(f"{first.path}: no PatientPosition; taken as HFS (head first supine)")
        pos = "HFS"
    for h in cts:
        p = str(getattr(h.ds, "PatientPosition", "") or pos)
        if p != pos:
            raise DicomImportError(f"{h.path}: PatientPosition {p} where the series' first "
                                   f"slice has {pos}")
    if pos not in SUPPORTED_POSITIONS:
        kind = "prone" if pos.endswith("P") else "decubitus" if "D" in pos[2:] else "this"
        raise DicomImportError(f"{first.path}: patient position {pos} ({kind}) is not supported: "
                               f"only {' and '.join(SUPPORTED_POSITIONS)} (supine, head or feet "
                               "first), since the robot's node set assumes the couch under the "
                               "patient's back")
    iop = _float_list(first, "ImageOrientationPatient", 6)
    r_ax, c_ax = _axis(iop[:3]), _axis(iop[3:])
    if r_ax is None or c_ax is None or {r_ax[0], c_ax[0]} != {0, 1}:
        raise DicomImportError(f"{first.path}: ImageOrientationPatient {list(iop)} is not an "
                               "axial slice along the patient's axes (oblique or tilted CTs are "
                               "not supported)")
    spacing = _float_list(first, "PixelSpacing", 2)
    rows, cols = int(first.ds.Rows), int(first.ds.Columns)
    positions = []
    for h in cts:
        if not np.allclose(_float_list(h, "ImageOrientationPatient", 6), iop, atol=1e-4):
            raise DicomImportError(f"{h.path}: ImageOrientationPatient differs from the "
                                   f"series' first slice ({first.path.name})")
        if (int(h.ds.Rows), int(h.ds.Columns)) != (rows, cols) or not np.allclose(
                _float_list(h, "PixelSpacing", 2), spacing):
            raise DicomImportError(f"{h.path}: image size or pixel spacing differs from "
                                   f"{first.path.name}")
        positions.append(_float_list(h, "ImagePositionPatient", 3))
    if np.any(spacing <= 0):
        raise DicomImportError(f"{first.path}: PixelSpacing must be > 0 ({list(spacing)})")
    return _SliceGeometry(rows, cols, r_ax, c_ax, (float(spacing[0]), float(spacing[1])),
                          pos), np.asarray(positions)


def _sorted_slices(folder: Path, cts: list[_Header], positions: np.ndarray
                   ) -> tuple[list[_Header], np.ndarray, float]:
    """Slices ordered along the superior axis; their positions (mm) and spacing."""
    s = positions[:, 2]  # axial slices: the normal is the patient's S axis
    order = np.argsort(s, kind="stable")
    cts = [cts[k] for k in order]
    s = s[order]
    if len(cts) < 2:
        raise DicomImportError(f"{folder}: the CT series has {len(cts)} slice; a volume needs "
                               "at least two")
    d = np.diff(s)
    if np.any(d < 1e-3):
        k = int(np.flatnonzero(d < 1e-3)[0])
        raise DicomImportError(f"{folder}: two CT slices at the same position z = {s[k]:.2f} mm "
                               f"({cts[k].path.name} and {cts[k + 1].path.name}): a duplicated "
                               "slice")
    step = float(np.median(d))
    bad = np.flatnonzero(np.abs(d - step) > max(0.01, 0.01 * step))
    if bad.size:
        k = int(bad[0])
        what = (f"{int(round(d[k] / step)) - 1} missing slice(s)" if d[k] > 1.5 * step
                else "uneven slice spacing")
        raise DicomImportError(f"{folder}: {what} between z = {s[k]:.2f} mm ({cts[k].path.name}) "
                               f"and z = {s[k + 1]:.2f} mm ({cts[k + 1].path.name}): "
                               f"{d[k]:.2f} mm where the series steps {step:.2f} mm")
    return cts, s, step


# ----- the grid --------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    """The dose engine's grid in our axes (x left, y superior, z anterior) and how the CT's
    pixels map onto it."""

    origin: np.ndarray
    shape: tuple[int, int, int]
    geometry: _SliceGeometry
    ipp_xy: np.ndarray  # the first slice's (LPS x, LPS y) of pixel (0, 0)
    spacing: float = GRID_MM

    def axes(self) -> list[np.ndarray]:
        return [self.origin[k] + self.spacing * np.arange(self.shape[k]) for k in range(3)]

    def pixel_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, column) of every grid point (x, z) of a slice, shape (nx, nz)."""
        g = self.geometry
        xs, _, zs = self.axes()
        lps_x, lps_y = np.meshgrid(xs, -zs, indexing="ij")  # our z = -LPS y
        coord = {0: lps_x, 1: lps_y}
        col = (coord[g.row_axis[0]] - self.ipp_xy[g.row_axis[0]]) / (g.row_axis[1] * g.spacing[1])
        row = (coord[g.col_axis[0]] - self.ipp_xy[g.col_axis[0]]) / (g.col_axis[1] * g.spacing[0])
        return row, col


def _grid(geometry: _SliceGeometry, ipp: np.ndarray, s: np.ndarray, spacing: float) -> _Grid:
    g = geometry
    lo, hi = np.zeros(2), np.zeros(2)
    for axis, sign, n, step in ((g.row_axis[0], g.row_axis[1], g.cols, g.spacing[1]),
                                (g.col_axis[0], g.col_axis[1], g.rows, g.spacing[0])):
        ends = ipp[axis] + sign * step * np.array([0.0, n - 1.0])
        lo[axis], hi[axis] = ends.min(), ends.max()
    # ours: x = LPS x, y = LPS z, z = -LPS y
    lo3 = np.array([lo[0], s[0], -hi[1]])
    hi3 = np.array([hi[0], s[-1], -lo[1]])
    shape = tuple(int(math.floor((h - lo_) / spacing + 1e-6)) + 1 for lo_, h in zip(lo3, hi3,
                                                                                     strict=True))
    return _Grid(lo3, shape, geometry, ipp[:2].copy(), spacing)  # type: ignore[arg-type]


def _resample_ct(cts: list[_Header], s: np.ndarray, step: float, grid: _Grid,
                 calibration: CTCalibration) -> np.ndarray:
    """Density on the grid: each slice box-averaged and interpolated in plane, then along y."""
    from scipy.ndimage import map_coordinates

    g = grid.geometry
    row, col = grid.pixel_index()
    box = (max(1, int(round(grid.spacing / g.spacing[0]))), max(1, int(round(grid.spacing / g.spacing[1]))))
    planes = np.empty((len(cts), grid.shape[0], grid.shape[2]), dtype=np.float64)
    for k, h in enumerate(cts):
        try:
            ds = pydicom.dcmread(h.path, force=True)
            pix = ds.pixel_array
        except Exception as exc:
            raise DicomImportError(f"{h.path}: the pixel data cannot be read ({type(exc).__name__}"
                                   f": {exc}); the file is truncated or damaged") from None
        if pix.shape != (g.rows, g.cols):
            raise DicomImportError(f"{h.path}: pixel data of shape {pix.shape}, not "
                                   f"{g.rows} x {g.cols}")
        slope = float(getattr(ds, "RescaleSlope", 1) or 1)
        intercept = float(getattr(ds, "RescaleIntercept", 0) or 0)
        rho = calibration.to_density(pix.astype(np.float64) * slope + intercept)
        if box != (1, 1):
            rho = uniform_filter(rho, size=box, mode="nearest")
        planes[k] = map_coordinates(rho, [row, col], order=1, mode="nearest")
    along = max(1, int(round(grid.spacing / step)))
    if along > 1:
        planes = uniform_filter1d(planes, along, axis=0, mode="nearest")
    ys = grid.axes()[1]
    t = np.clip((ys - s[0]) / step, 0, len(s) - 1)
    k0 = np.minimum(np.floor(t).astype(int), len(s) - 2)
    w = (t - k0)[None, :, None]
    out = planes[k0].transpose(1, 0, 2) * (1 - w) + planes[k0 + 1].transpose(1, 0, 2) * w
    exact = np.isclose(t, np.round(t), atol=1e-9)  # a grid slice on a CT slice: no blending
    out[:, exact, :] = planes[np.round(t[exact]).astype(int)].transpose(1, 0, 2)
    return np.ascontiguousarray(np.clip(out, 0.0, None))


# ----- structures ------------------------------------------------------------------------------
def _one_rtstruct(folder: Path, headers: list[_Header], frame: str, warnings: list[str]
                  ) -> _Header:
    structs = [h for h in headers if h.modality == "RTSTRUCT"]
    if not structs:
        raise DicomImportError(f"{folder}: no RTSTRUCT; the plan needs the target and organs "
                               "contoured")

    def frames(h: _Header) -> set[str]:
        out = {str(f.FrameOfReferenceUID) for f in
               getattr(h.ds, "ReferencedFrameOfReferenceSequence", [])
               if "FrameOfReferenceUID" in f}
        out |= {str(r.ReferencedFrameOfReferenceUID) for r in
                getattr(h.ds, "StructureSetROISequence", [])
                if "ReferencedFrameOfReferenceUID" in r}
        return out

    matching = [h for h in structs if frame in frames(h)]
    if not matching:
        h = structs[0]
        raise DicomImportError(f"{h.path}: the RTSTRUCT's frame of reference "
                               f"({', '.join(sorted(frames(h))) or 'none given'}) is not the CT's "
                               f"({frame}): its contours belong to another image")
    if len(matching) > 1:
        raise DicomImportError(f"{folder}: {len(matching)} RTSTRUCTs on this CT "
                               f"({', '.join(h.path.name for h in matching)}); keep one")
    for h in structs:
        if h not in matching:
            warnings.append(f"{h.path}: an RTSTRUCT of another frame of reference, left out")
    return matching[0]


def _contours(struct: _Header) -> tuple[dict[str, list[np.ndarray]], dict[str, str]]:
    """ROI name -> its closed planar contours (N x 3, LPS mm); ROI name -> interpreted type."""
    ds = struct.ds
    names = {int(r.ROINumber): str(r.ROIName) for r in getattr(ds, "StructureSetROISequence", [])}
    types = {names.get(int(o.ReferencedROINumber), ""): str(getattr(o, "RTROIInterpretedType", ""))
             for o in getattr(ds, "RTROIObservationsSequence", []) if "ReferencedROINumber" in o}
    out: dict[str, list[np.ndarray]] = {n: [] for n in names.values()}
    for rc in getattr(ds, "ROIContourSequence", []):
        name = names.get(int(rc.ReferencedROINumber))
        if name is None:
            raise DicomImportError(f"{struct.path}: ROIContourSequence refers to ROI number "
                                   f"{int(rc.ReferencedROINumber)}, which the structure set "
                                   "does not define")
        for c in getattr(rc, "ContourSequence", []):
            if str(getattr(c, "ContourGeometricType", "")) != "CLOSED_PLANAR":
                continue
            try:
                pts = np.asarray([float(v) for v in c.ContourData], dtype=float).reshape(-1, 3)
            except (AttributeError, TypeError, ValueError):
                raise DicomImportError(f"{struct.path}: ROI {name!r}: a contour's ContourData "
                                       "is not a list of x, y, z triples") from None
            if len(pts) < 3 or not np.all(np.isfinite(pts)):
                continue
            out[name].append(pts)
    return out, types


def _rasterize(name: str, polys: list[np.ndarray], grid: _Grid, s: np.ndarray, step: float,
               struct: _Header) -> np.ndarray:
    """A boolean mask on the grid: each grid slice takes the contours of its nearest CT slice,
    combined even-odd (a contour inside another is a hole)."""
    xs, ys, zs = grid.axes()
    lo = np.array([xs[0], -zs[-1]]) - grid.spacing  # LPS x, y bounds of the CT (with a voxel to spare)
    hi = np.array([xs[-1], -zs[0]]) + grid.spacing
    by_slice: dict[int, list[np.ndarray]] = defaultdict(list)
    for p in polys:
        z = p[:, 2]
        if np.ptp(z) > 0.01 * step:
            raise DicomImportError(f"{struct.path}: ROI {name!r}: a contour is not planar "
                                   f"(z from {z.min():.2f} to {z.max():.2f} mm)")
        k = int(np.argmin(np.abs(s - z[0])))
        outside = (np.any(p[:, :2] < lo) or np.any(p[:, :2] > hi)
                   or abs(s[k] - z[0]) > 0.5 * step + 1e-6)
        if outside:
            raise DicomImportError(
                f"{struct.path}: ROI {name!r}: a contour at z = {z[0]:.2f} mm lies outside the CT "
                f"(x {xs[0]:.1f} to {xs[-1]:.1f}, y {-zs[-1]:.1f} to {-zs[0]:.1f}, z {s[0]:.1f} "
                f"to {s[-1]:.1f} mm)")
        by_slice[k].append(p[:, :2])
    mask = np.zeros(grid.shape, dtype=bool)
    if not by_slice:
        return mask
    nearest = np.clip(np.round((ys - s[0]) / step).astype(int), 0, len(s) - 1)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    points = np.column_stack([gx.ravel(), -gz.ravel()])  # LPS (x, y) of every grid point
    filled: dict[int, np.ndarray] = {}
    for j, k in enumerate(nearest):
        if k not in by_slice:
            continue
        if k not in filled:
            plane = np.zeros(points.shape[0], dtype=bool)
            for poly in by_slice[k]:
                box = ((points[:, 0] >= poly[:, 0].min()) & (points[:, 0] <= poly[:, 0].max())
                       & (points[:, 1] >= poly[:, 1].min()) & (points[:, 1] <= poly[:, 1].max()))
                idx = np.flatnonzero(box)
                if idx.size:
                    inside = PolygonPath(poly).contains_points(points[idx])
                    plane[idx[inside]] ^= True
            filled[k] = plane.reshape(gx.shape)
        mask[:, j, :] = filled[k]
    return mask


def _structures(struct: _Header, grid: _Grid, s: np.ndarray, step: float, smap: StructureMap,
                warnings: list[str]) -> tuple[dict[str, np.ndarray], dict[str, list[str]],
                                              list[str]]:
    contours, types = _contours(struct)
    rois: dict[str, list[str]] = defaultdict(list)
    ignored = []
    for name in contours:
        role = smap.role(name, types.get(name, ""))
        if role is None:
            ignored.append(name)
        else:
            rois[role].append(name)
    if "Target" not in rois:
        found = ", ".join(repr(n) for n in contours) or "none"
        raise DicomImportError(f"{struct.path}: no structure maps to the target (a PTV); "
                               f"structures found: {found}. Name the target in a --structures "
                               "file, e.g. \"PTV_5000\" = \"Target\"")
    if "Body" not in rois:
        found = ", ".join(repr(n) for n in contours) or "none"
        raise DicomImportError(f"{struct.path}: no body (EXTERNAL) contour; structures found: "
                               f"{found}. Map one with --structures, e.g. \"Outer\" = \"Body\"")
    masks: dict[str, np.ndarray] = {}
    for role, names in rois.items():
        m = np.zeros(grid.shape, dtype=bool)
        for n in names:
            m |= _rasterize(n, contours[n], grid, s, step, struct)
        if not m.any():
            warnings.append(f"{struct.path}: {role} ({', '.join(names)}) covers no voxel of the "
                            f"{grid.spacing:g} mm grid; left out")
            continue
        masks[role] = m
        if len(names) > 1:
            warnings.append(f"{role}: joined {', '.join(names)}")
    if "Target" not in masks:
        raise DicomImportError(f"{struct.path}: the target ({', '.join(rois['Target'])}) covers "
                               f"no voxel of the {grid.spacing:g} mm grid")
    return masks, dict(rois), ignored


def _split_lungs(masks: dict[str, np.ndarray], center_x: float, grid: _Grid,
                 warnings: list[str]) -> None:
    """A single 'Lungs' structure -> right (x below the body's mid-line) and left lung."""
    both = masks.pop("Lungs", None)
    if both is None:
        return
    x = grid.axes()[0][:, None, None]
    for side, part in (("Right Lung", both & (x < center_x)), ("Left Lung", both & (x >= center_x))):
        masks[side] = masks[side] | part if side in masks else part
    warnings.append(f"Lungs split at the body's mid-line x = {center_x:g} mm into right and left")


def fit_body(body: np.ndarray, grid: _Grid, scored: np.ndarray) -> tuple[tuple[float, float],
                                                                          tuple[float, float]]:
    """An axis-aligned ellipse (centre, semi-axes), least squares through the body's boundary
    points on the scored slices, rounded to 1 mm."""
    xs, _, zs = grid.axes()
    pts = []
    for j in np.flatnonzero(scored):
        sl = body[:, j, :]
        if not sl.any():
            continue
        # boundary: in the body with a neighbour outside it (x or z), at the face between them
        pad = np.pad(sl, 1)
        for dx, dz in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nb = pad[1 + dx:pad.shape[0] - 1 + dx, 1 + dz:pad.shape[1] - 1 + dz]
            i, k = np.nonzero(sl & ~nb)
            pts.append(np.column_stack([xs[i] + dx * grid.spacing / 2, zs[k] + dz * grid.spacing / 2]))
    if not pts:
        raise DicomImportError("the body contour is empty on the scored slices")
    p = np.vstack(pts)
    M = np.column_stack([p[:, 0] ** 2, p[:, 0], p[:, 1] ** 2, p[:, 1]])
    A, B, C, D = np.linalg.lstsq(M, np.ones(len(p)), rcond=None)[0]
    if A <= 0 or C <= 0:
        raise DicomImportError("the body contour's cross-section is not ellipse-like: no "
                               "workspace can be fitted to it")
    cx, cz = -B / (2 * A), -D / (2 * C)
    G = 1 + A * cx**2 + C * cz**2
    a, c = math.sqrt(G / A), math.sqrt(G / C)
    return (float(round(cx)), float(round(cz))), (float(round(a)), float(round(c)))


def _prescription(folder: Path, headers: list[_Header], options: ImportOptions) -> float:
    if options.rx_gy is not None:
        if not (math.isfinite(options.rx_gy) and options.rx_gy > 0):
            raise DicomImportError(f"--rx must be a dose in Gy > 0 (value: {options.rx_gy})")
        return float(options.rx_gy)
    for h in headers:
        if h.modality != "RTPLAN":
            continue
        for ref in getattr(h.ds, "DoseReferenceSequence", []):
            v = getattr(ref, "TargetPrescriptionDose", None)
            if v is not None and float(v) > 0:
                return float(v)
    raise DicomImportError(f"{folder}: no prescription: give --rx GY (the folder has no RTPLAN "
                           "with a target prescription dose)")


def _check_size(folder: Path, geometry: _SliceGeometry, n_slices: int) -> None:
    n = geometry.rows * geometry.cols * n_slices
    if n > MAX_CT_VOXELS:
        raise DicomImportError(
            f"{folder}: the CT has {geometry.rows} x {geometry.cols} x {n_slices} = {n:,} voxels, "
            f"above the import's limit of {MAX_CT_VOXELS:,} (a 512 x 512 CT of 1,024 slices); "
            "crop it to the treated region")


def read_dicom(folder: str | Path, options: ImportOptions | None = None) -> ImportedImage:
    """The folder's CT and structures on the dose engine's grid (no dose yet)."""
    folder = Path(folder)
    options = options or ImportOptions()
    warnings: list[str] = []
    headers = _read_headers(folder)
    cts = _one_ct_series(folder, headers, warnings)
    frame = str(getattr(cts[0].ds, "FrameOfReferenceUID", ""))
    if not frame:
        raise DicomImportError(f"{cts[0].path}: the CT has no FrameOfReferenceUID")
    geometry, positions = _slice_geometry(cts, warnings)
    _check_size(folder, geometry, len(cts))
    cts, s, step = _sorted_slices(folder, cts, positions)
    grid = _grid(geometry, positions[0], s, options.grid_mm)  # in-plane: any slice's position
    n_grid = int(np.prod(grid.shape))
    if n_grid > MAX_GRID_VOXELS:
        raise DicomImportError(f"{folder}: the CT spans {grid.shape[0]} x {grid.shape[1]} x "
                               f"{grid.shape[2]} voxels of {grid.spacing:g} mm = {n_grid:,}, above the "
                               f"dose engine's limit of {MAX_GRID_VOXELS:,}; crop it")
    struct = _one_rtstruct(folder, headers, frame, warnings)
    rx = _prescription(folder, headers, options)
    masks, rois, ignored = _structures(struct, grid, s, step, options.structures, warnings)
    density = _resample_ct(cts, s, step, grid, options.calibration)
    ys = grid.axes()[1]
    organs = np.zeros(grid.shape[1], dtype=bool)
    for role, m in masks.items():
        if role != "Body":
            organs |= m.any(axis=(0, 2))
    jj = np.flatnonzero(organs)
    scan = (float(ys[jj[0]]), float(ys[jj[-1]]))
    center, semi = fit_body(masks["Body"], grid, (ys >= scan[0]) & (ys <= scan[1]))
    _split_lungs(masks, center[0], grid, warnings)
    if "GTV" in masks:
        for side in ("Right Lung", "Left Lung"):
            if side in masks:
                masks[side] = masks[side] & ~masks["GTV"]
    protocol = options.structures.protocol or _site_protocol(masks)
    if protocol == "none" and not options.structures.limits:
        warnings.append("the target is not in lung: no clinical protocol applies (the clinical "
                        "check has no rows); name limits in a --structures file")
    name = options.name or folder.resolve().name
    phantom = _phantom(name, density, masks, grid, rx, scan, center, semi, frame,
                       geometry.position)
    for role in ROLES:
        if role not in masks and role not in ("GTV",):
            warnings.append(f"no {role} contoured: its dose score, penalty and limits are left out")
    return ImportedImage(name, phantom, rx, rois, ignored, warnings, protocol, len(cts),
                         (geometry.rows, geometry.cols, len(cts)))


def _site_protocol(masks: dict[str, np.ndarray]) -> str:
    """Lung SBRT where at least 1 % of the PTV lies in a lung (as contoured), else none."""
    lungs = np.zeros_like(masks["Target"])
    for side in ("Right Lung", "Left Lung"):
        if side in masks:
            lungs |= masks[side]
    ptv = masks["Target"]
    share = (ptv & lungs).sum() / max(1, ptv.sum())
    return "lung-sbrt-5fx" if share >= 0.01 else "none"


def _phantom(name: str, density: np.ndarray, masks: dict[str, np.ndarray], grid: _Grid,
             rx: float, scan: tuple[float, float], center: tuple[float, float],
             semi: tuple[float, float], frame: str, position: str) -> Phantom:
    xs, ys, zs = grid.axes()
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij", sparse=True)
    ptv = masks["Target"]
    centers = np.column_stack([np.broadcast_to(a, ptv.shape)[ptv] for a in (X, Y, Z)])
    c = centers.mean(axis=0)
    radius = float(np.sqrt(((centers - c) ** 2).sum(axis=1)).max())  # the fine region's sphere
    spec = PhantomSpec(name=name, tumor_center=tuple(float(v) for v in c),  # type: ignore[arg-type]
                       tumor_radius_mm=radius, ptv_margin_mm=0.0, spacing_mm=grid.spacing,
                       extent_mm=tuple(float(n * grid.spacing) for n in grid.shape),  # type: ignore
                       body_semi_axes_xz=semi, scan_half_length_mm=(scan[1] - scan[0]) / 2,
                       prescription_gy=rx)
    return Phantom(spec=spec, density=density, masks=masks, origin=grid.origin.copy(),
                   spacing=grid.spacing, scan_y_mm=scan, body_center_xz=center, frame_uid=frame,
                   patient_position=position)


# ----- the patient -----------------------------------------------------------------------------
@dataclass
class ImportedPatient:
    image: ImportedImage
    patient: PatientData
    instance: Instance
    constraints: tuple[Constraint, ...]  # the clinical check this patient is judged by


def constraints_for(protocol: str, limits: tuple = ()) -> tuple[Constraint, ...]:
    """The clinical check of an imported patient: the lung SBRT protocol (or none) plus the
    structure map's own limits."""
    base = LUNG_SBRT_5FX if protocol == "lung-sbrt-5fx" else ()
    extra = tuple(Constraint(lim.structure, lim.metric, lim.limit, lim.sense, "--structures")
                  for lim in limits)
    return (*base, *extra)


def source_record(folder: Path, options: ImportOptions, paths: dict[str, str | None]) -> dict:
    """What an instance file keeps of its import, enough to import it again."""
    return {"kind": "dicom", "folder": str(Path(folder).resolve()), "rx_gy": options.rx_gy,
            "structures": paths.get("structures"), "ct_curve": paths.get("ct_curve"),
            "n_nodes": options.n_nodes, "node_phase": options.node_phase,
            "n_beams": options.n_beams, "spread_K": options.spread_K, "name": options.name,
            "grid_mm": options.grid_mm}


def options_from_source(src: dict) -> ImportOptions:
    smap = StructureMap.load(src["structures"]) if src.get("structures") else StructureMap()
    curve = (CTCalibration.from_csv(src["ct_curve"]) if src.get("ct_curve")
             else CTCalibration.default())
    return ImportOptions(rx_gy=src.get("rx_gy"), structures=smap, calibration=curve,
                         n_nodes=int(src["n_nodes"]), node_phase=float(src["node_phase"]),
                         n_beams=int(src["n_beams"]), spread_K=float(src["spread_K"]),
                         name=src.get("name"), grid_mm=float(src.get("grid_mm", GRID_MM)))


def imported_layout(folder: str | Path, options: ImportOptions) -> tuple[ImportedImage,
                                                                          PatientLayout]:
    """The folder read, and the patient's layout (node set, scored rows), without dose."""
    folder = Path(folder)
    if not 1 <= options.n_beams < options.n_nodes:
        raise DicomImportError(f"--n-beams must be in [1, --nodes) (values: {options.n_beams}, "
                               f"{options.n_nodes})")
    image = read_dicom(folder, options)
    case = PatientCase(image.phantom.spec, n_beams_nodes=options.n_nodes,
                       node_phase=options.node_phase, n_beams=options.n_beams)
    try:
        layout = layout_of(image.name, case, image.phantom)
    except ValueError as exc:  # the workspace leaves too few nodes
        raise DicomImportError(f"{folder}: {exc}") from None
    return image, layout


def import_patient(folder: str | Path, options: ImportOptions | None = None, *,
                   paths: dict[str, str | None] | None = None, progress: bool = True,
                   cache_dir: Path | None = None) -> ImportedPatient:
    """Read the folder, build (or read from the cache) the dose matrix, make the instance."""
    folder = Path(folder)
    options = options or ImportOptions()
    image, layout = imported_layout(folder, options)
    kw = {} if cache_dir is None else {"cache_dir": cache_dir}
    patient = load_patient(image.name, layout=layout, progress=progress, **kw)
    inst = patient_instance(patient, weights=dict(options.structures.weights),
                            spread_K=options.spread_K,
                            source=source_record(folder, options, paths or {}))
    return ImportedPatient(image, patient, inst,
                           constraints_for(image.protocol, options.structures.limits))
