"""The three phantom lung patients: phantom -> node set -> dose matrix (cached) -> instance file.

| name     | tumour                                               | PTV    | beam nodes | Rx    |
|----------|------------------------------------------------------|-------:|-----------:|------:|
| patient1 | right lung, peripheral: the PTV touches the ribs | 34 cc  | 100        | 60 Gy |
| patient2 | left lung, large                                     | 82 cc  | 91         | 60 Gy |
| patient3 | right lung, central: PTV within 1 cm of heart and bronchus | 34 cc | 104   | 50 Gy |

The node sets are limited by the robot's workspace (:class:`ckboo.planning.nodes.Workspace`), so
no beam enters through the scanned length's ends and some must cross lung or mediastinum.

Regenerate the instance files (bit-identical; the dose matrices go to the user's cache,
:mod:`ckboo.core.cache`)::

    ckboo patients --write
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import binary_dilation
from tqdm import tqdm

from ckboo.core.atomic import write_atomic
from ckboo.core.cache import user_cache_dir
from ckboo.core.defaults import DEFAULT_K
from ckboo.core.instance import FORMAT, Instance
from ckboo.core.paths import safe_component
from ckboo.planning.dose_engine import (
    BeamGeometry,
    BeamModel,
    DensityGrid,
    DoseMatrix,
    beam_dose,
    local_density,
    project,
)
from ckboo.planning.nodes import NodeSet, Workspace, cyberknife_nodes
from ckboo.planning.phantom import Phantom, PhantomSpec, build_phantom
from ckboo.planning.scoring import FINE_MARGIN_MM, DoseRows, dose_rows


def dose_cache_dir() -> Path:
    """The user's dose-matrix cache, read when asked (``CKBOO_CACHE_DIR`` set later counts)."""
    return user_cache_dir("dose")
ENGINE_VERSION = "pb-2"
OARS = ("Right Lung", "Left Lung", "Ribs", "Heart", "Esophagus", "Spinal Cord", "Trachea")

# InCise MLC: 115 mm (leaf travel, u) x 100 mm (26 leaf pairs of 3.85 mm, v) at 800 mm.
MLC_FIELD_MM = (115.0, 100.0)
BEAMLET_MM = (5.0, 7.7)  # u: 5 mm steps of leaf travel; v: two leaves (2 x 3.85 mm)
FIELD_MARGIN_MM = 3.0


@dataclass(frozen=True)
class PatientCase:
    spec: PhantomSpec
    n_beams_nodes: int
    node_phase: float
    n_beams: int = 25


PATIENTS: dict[str, PatientCase] = {
    "patient1": PatientCase(
        PhantomSpec(name="patient1", tumor_center=(-130.0, 10.0, 20.0), tumor_radius_mm=15.0,
                    prescription_gy=60.0),
        n_beams_nodes=100, node_phase=0.0),
    "patient2": PatientCase(
        PhantomSpec(name="patient2", tumor_center=(91.0, -8.0, 5.0), tumor_radius_mm=22.0,
                    prescription_gy=60.0),
        n_beams_nodes=91, node_phase=0.7),
    "patient3": PatientCase(
        PhantomSpec(name="patient3", tumor_center=(-47.0, -20.0, 17.0), tumor_radius_mm=15.0,
                    prescription_gy=50.0),
        n_beams_nodes=104, node_phase=1.9),
}


@dataclass(frozen=True)
class RowSet:
    """Dose-matrix rows of a structure and the volume (3 mm voxels) each holds of it."""

    rows: np.ndarray
    volume: np.ndarray

    @property
    def size(self) -> int:
        return int(self.rows.size)

    def subset(self, k: np.ndarray) -> RowSet:
        return RowSet(self.rows[k], self.volume[k])


@dataclass
class PatientLayout:
    """A patient without its dose: phantom, node set, isocentre and the dose-matrix rows."""

    name: str
    case: PatientCase
    phantom: Phantom
    nodes: NodeSet
    isocenter: np.ndarray
    scoring: DoseRows  # which voxels the dose-matrix rows are, and the volume of each

    @property
    def oars(self) -> tuple[str, ...]:
        """The protocol's organs this patient has contoured (a phantom has them all)."""
        return tuple(o for o in OARS if o in self.phantom.masks and self.phantom.masks[o].any())

    @property
    def prescription_gy(self) -> float:
        return float(self.case.spec.prescription_gy)

    @property
    def voxel_index(self) -> np.ndarray:
        """Flat (C order) phantom index of each dose-matrix row's voxel."""
        return self.scoring.voxel_index

    def rows_in(self, mask: np.ndarray) -> RowSet:
        """The dose-matrix rows holding the dose of a boolean phantom mask's scanned voxels,
        each with the number of the mask's voxels it holds: a coarse row that stands for 8
        voxels of which 3 are in the mask weighs 3 for it, so every structure's volume and
        DVH are those of its own voxels."""
        vr = self.scoring.voxel_row[mask]
        rows, counts = np.unique(vr[vr >= 0], return_counts=True)
        return RowSet(rows.astype(np.int64), counts.astype(np.float64))

    def structure_rows(self) -> dict[str, RowSet]:
        """Rows of each structure, one structure per voxel (priority order)."""
        return {name: self.rows_in(m) for name, m in self.phantom.exclusive_masks().items()}

    def dose_volume(self, row_dose: np.ndarray) -> np.ndarray:
        """A per-row dose on the phantom grid (each voxel takes its row's dose; NaN where
        nothing is scored), for pictures."""
        out = np.full(self.scoring.voxel_row.shape, np.nan)
        has = self.scoring.voxel_row >= 0
        out[has] = np.asarray(row_dose)[self.scoring.voxel_row[has]]
        return out


@dataclass
class PatientData(PatientLayout):
    dose: DoseMatrix
    build_seconds: float = 0.0
    dose_hash: str = ""  # sha256 of the cached dose-matrix file: what a stored plan was made from



def beamlet_grid() -> np.ndarray:
    (fu, fv), (bu, bv) = MLC_FIELD_MM, BEAMLET_MM
    nu, nv = int(round(fu / bu)), int(round(fv / bv))
    u_edges = -nu * bu / 2 + bu * np.arange(nu + 1)
    v_edges = -nv * bv / 2 + bv * np.arange(nv + 1)
    return np.array([[u_edges[i], u_edges[i + 1], v_edges[j], v_edges[j + 1]]
                     for i in range(nu) for j in range(nv)])


def shape_field(ptv_points: np.ndarray, source: np.ndarray, iso: np.ndarray,
                voxel_mm: float) -> np.ndarray:
    """The MLC beamlets that cover the PTV's beam's-eye-view projection plus the margin."""
    grid = beamlet_grid()
    geom = BeamGeometry(source, iso, grid)
    _, u, v = project(ptv_points, geom)
    res = 0.5  # mm raster on the iso plane
    (fu, fv) = MLC_FIELD_MM
    nu, nv = int(fu / res), int(fv / res)
    iu = np.clip(((u + fu / 2) / res).astype(int), 0, nu - 1)
    iv = np.clip(((v + fv / 2) / res).astype(int), 0, nv - 1)
    raster = np.zeros((nu, nv), dtype=bool)
    raster[iu, iv] = True
    r = int(np.ceil((FIELD_MARGIN_MM + voxel_mm / 2) / res))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    raster = binary_dilation(raster, structure=(xx**2 + yy**2) <= r * r)
    sat = np.pad(raster.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    keep = []
    for k, (a0, a1, b0, b1) in enumerate(grid):
        i0, i1 = int(round((a0 + fu / 2) / res)), int(round((a1 + fu / 2) / res))
        j0, j1 = int(round((b0 + fv / 2) / res)), int(round((b1 + fv / 2) / res))
        if sat[i1, j1] - sat[i0, j1] - sat[i1, j0] + sat[i0, j0] > 0:
            keep.append(k)
    if not keep:
        raise ValueError("the PTV projects outside the MLC field")
    return grid[keep]


def _cache_key(case: PatientCase, model: BeamModel, nodes: NodeSet, content: str = "") -> str:
    h = hashlib.sha256()
    h.update(repr((ENGINE_VERSION, case, model, MLC_FIELD_MM, BEAMLET_MM,
                   FIELD_MARGIN_MM, FINE_MARGIN_MM)).encode())
    h.update(np.ascontiguousarray(nodes.coords).tobytes())
    h.update(content.encode())  # an imported patient's image and masks (a phantom: its spec)
    return h.hexdigest()[:16]


def layout_content_hash(phantom: Phantom) -> str:
    """What an imported patient's dose matrix depends on beyond its case: density and masks."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(phantom.density).tobytes())
    h.update(repr((phantom.density.shape, tuple(phantom.origin), phantom.spacing,
                   phantom.scan_y_mm)).encode())
    for name in sorted(phantom.masks):
        h.update(name.encode())
        h.update(np.packbits(phantom.masks[name]).tobytes())
    return h.hexdigest()


def _save_dose(path: Path, dm: DoseMatrix, voxel_index: np.ndarray) -> None:
    p, s = dm.primary, dm.scatter

    def write(fh) -> None:
        np.savez(fh, p_data=p.data, p_indices=p.indices, p_indptr=p.indptr,
                 p_shape=np.array(p.shape), s_data=s.data, s_indices=s.indices,
                 s_indptr=s.indptr, s_shape=np.array(s.shape), beamlet_beam=dm.beamlet_beam,
                 beamlets=dm.beamlets, voxel_index=voxel_index)

    write_atomic(path, write, binary=True)
    write_atomic(_hash_path(path), lambda fh: fh.write(_file_sha256(path) + "\n"))


def _hash_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            h.update(chunk)
    return h.hexdigest()


def dose_file_hash(path: Path) -> str | None:
    """The content hash of a cached dose matrix, from the file beside it (written with the
    matrix, so reading it costs nothing), or None where the matrix is not cached."""
    if not path.is_file():
        return None
    side = _hash_path(path)
    try:
        text = side.read_text().strip()
        if len(text) == 64:
            return text
    except OSError:
        pass
    digest = _file_sha256(path)  # a cache written before the hash file existed
    write_atomic(side, lambda fh: fh.write(digest + "\n"))
    return digest


def dose_cache_path(layout: PatientLayout, model: BeamModel | None = None,
                    cache_dir: Path | None = None, content: str | None = None) -> Path:
    """Where the layout's dose matrix is cached (whether or not it is there yet)."""
    model = model or BeamModel()
    if content is None:
        content = layout_content_hash(layout.phantom) if layout.phantom.scan_y_mm else ""
    key = _cache_key(layout.case, model, layout.nodes, content)
    return Path(cache_dir or dose_cache_dir()) / f"{safe_component(layout.name)}-{key}.npz"


def _load_dose(path: Path) -> tuple[DoseMatrix, np.ndarray]:
    z = np.load(path)
    primary = sp.csc_matrix((z["p_data"], z["p_indices"], z["p_indptr"]),
                            shape=tuple(z["p_shape"]))
    scatter = sp.csc_matrix((z["s_data"], z["s_indices"], z["s_indptr"]),
                            shape=tuple(z["s_shape"]))
    return DoseMatrix(primary, scatter, z["beamlet_beam"], z["beamlets"]), z["voxel_index"]


def compute_dose(phantom: Phantom, nodes: NodeSet, iso: np.ndarray, voxel_index: np.ndarray,
                 model: BeamModel, progress: bool = True) -> DoseMatrix:
    grid = DensityGrid(phantom.density, phantom.origin, phantom.spacing)
    centers = phantom.voxel_centers()
    points = centers[voxel_index]
    local = local_density(grid, model).ravel()[voxel_index]
    ptv = centers[phantom.masks["Target"].ravel()]
    beam_nodes = [i for i in range(nodes.coords.shape[0]) if i != nodes.home]
    prim_blocks, s_rows, s_vals, s_cols, bl_beam, bl_rects = [], [], [], [], [], []
    for b, node in enumerate(tqdm(beam_nodes, desc=f"dose {phantom.spec.name}", unit="beam",
                                  disable=not progress, leave=False)):
        src = nodes.coords[node]
        rects = shape_field(ptv, src, iso, phantom.spacing)
        prim, rows, vals = beam_dose(grid, points, local, BeamGeometry(src, iso, rects), model)
        prim_blocks.append(prim)
        s_rows.append(rows)
        s_vals.append(vals)
        s_cols.append(np.full(rows.size, b, dtype=np.int32))
        bl_beam.append(np.full(rects.shape[0], b, dtype=np.int32))
        bl_rects.append(rects)
    primary = sp.hstack(prim_blocks, format="csc", dtype=np.float32)
    scatter = sp.csc_matrix((np.concatenate(s_vals), (np.concatenate(s_rows),
                                                      np.concatenate(s_cols))),
                            shape=(points.shape[0], len(beam_nodes)), dtype=np.float32)
    return DoseMatrix(primary, scatter, np.concatenate(bl_beam), np.vstack(bl_rects))


def patient_nodes(case: PatientCase, iso: np.ndarray, model: BeamModel | None = None,
                  body_center_xz: tuple[float, float] = (0.0, 0.0)) -> NodeSet:
    """The case's node set, limited by the robot's workspace around its body."""
    model = model or BeamModel()
    return cyberknife_nodes(iso, case.n_beams_nodes, sad_mm=model.sad_mm, phase=case.node_phase,
                            workspace=Workspace(case.spec.body_semi_axes_xz,
                                                center_xz=body_center_xz))


def layout_of(name: str, case: PatientCase, phantom: Phantom, model: BeamModel | None = None
              ) -> PatientLayout:
    """The layout of a patient whose phantom is given (an imported CT), not built from a spec."""
    iso = phantom.target_centroid
    return PatientLayout(name, case, phantom, patient_nodes(case, iso, model,
                                                            phantom.body_center_xz),
                         iso, dose_rows(phantom))


def patient_layout(name: str, *, model: BeamModel | None = None,
                   case: PatientCase | None = None) -> PatientLayout:
    """A patient's phantom, node set, isocentre and dose-matrix rows, without its dose."""
    if case is None and name not in PATIENTS:
        raise KeyError(f"unknown patient {name!r}; known: {', '.join(PATIENTS)}")
    model = model or BeamModel()
    case = case or PATIENTS[name]
    phantom = build_phantom(case.spec)
    iso = phantom.target_centroid
    return PatientLayout(name, case, phantom, patient_nodes(case, iso, model), iso,
                         dose_rows(phantom))


def load_patient(name: str, *, model: BeamModel | None = None, cache_dir: Path | None = None,
                 progress: bool = True, use_cache: bool = True,
                 case: PatientCase | None = None, layout: PatientLayout | None = None
                 ) -> PatientData:
    """A patient with its dose matrix, from the cache or computed (and cached). ``case``
    plans a patient outside :data:`PATIENTS` (tests use small, coarse ones); ``layout`` one
    whose phantom came from elsewhere (an imported CT: its content is part of the cache key)."""
    model = model or BeamModel()
    lay = layout if layout is not None else patient_layout(name, model=model, case=case)
    voxel_index = lay.scoring.voxel_index
    path = dose_cache_path(lay, model, cache_dir)
    t0 = time.perf_counter()
    if use_cache and path.exists():
        dm, vi = _load_dose(path)
        if not np.array_equal(vi, voxel_index):
            raise ValueError(f"{path}: cached dose matrix does not match the phantom; delete it")
    else:
        dm = compute_dose(lay.phantom, lay.nodes, lay.isocenter, voxel_index, model, progress)
        if use_cache:
            _save_dose(path, dm, voxel_index)
    digest = dose_file_hash(path) if use_cache else ""
    return PatientData(lay.name, lay.case, lay.phantom, lay.nodes, lay.isocenter, lay.scoring,
                       dm, build_seconds=time.perf_counter() - t0, dose_hash=digest or "")


def beam_features(patient: PatientData) -> dict[str, np.ndarray]:
    """Mean dose per structure of each beam at unit beamlet intensity (the paper's d_i, d_tar),
    each row weighted by the volume it stands for."""
    dm = patient.dose
    rows = patient.structure_rows()
    names = ["Target", *patient.oars]
    n_vox = dm.primary.shape[0]
    # Mt: rows x structures, each column a volume-weighted average over one structure
    Mt = np.zeros((n_vox, len(names)))
    for k, n in enumerate(names):
        Mt[rows[n].rows, k] = rows[n].volume / rows[n].volume.sum()
    per_beamlet = dm.primary.T @ Mt  # beamlets x structures (sparse x dense: one pass)
    per_beam = np.zeros((dm.n_beams, len(names)))
    np.add.at(per_beam, dm.beamlet_beam, per_beamlet)
    # mean dose of each beam with all its beamlets at 1 MU: primary summed per beam + scatter
    means = (per_beam + dm.scatter.T @ Mt).T
    return {n: means[k] for k, n in enumerate(names)}


def patient_instance(patient: PatientData, *, weights: dict[str, float] | None = None,
                     spread_K: float = DEFAULT_K, source: dict | None = None) -> Instance:
    """The patient as an instance file's content. ``weights``: a structure's weight in the
    per-beam dose score (default 1); ``source``: where an imported patient came from (kept
    under ``patient.source``, so that the plan-quality stage can import it again)."""
    weights = weights or {}
    feats = beam_features(patient)
    n = patient.nodes.coords.shape[0]
    dose = {}
    for k, arr in feats.items():
        full = np.zeros(n)
        full[[i for i in range(n) if i != patient.nodes.home]] = arr
        dose[k] = [float(v) for v in full]
    spec = patient.case.spec
    data = {
        "format": FORMAT,
        "name": patient.name,
        "n_beams": patient.case.n_beams,
        "home": patient.nodes.home,
        "isocenter_mm": [float(v) for v in patient.isocenter],
        "coords_mm": [[float(v) for v in row] for row in patient.nodes.coords],
        "structures": {"Target": {"role": "target", "weight": weights.get("Target", 1.0)},
                       **{o: {"role": "oar", "weight": weights.get(o, 1.0)}
                          for o in patient.oars}},
        "dose": dose,
        "spread_K": spread_K,
        "return_home": True,
        "clinical_order": patient.nodes.clinical_order,
        "patient": {"prescription_gy": spec.prescription_gy,
                    "tumor_center_mm": list(spec.tumor_center),
                    "tumor_radius_mm": spec.tumor_radius_mm, "ptv_margin_mm": spec.ptv_margin_mm,
                    "engine": ENGINE_VERSION, "dose_unit": "cGy per MU per beamlet"},
    }
    if source is not None:
        data["patient"]["source"] = source
    return Instance.from_dict(data, source=patient.name)
