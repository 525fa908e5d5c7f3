"""Phantom patients: geometry, node sets, field shaping, and the committed instance files."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from ckboo.core.instance import load_instance
from ckboo.core.paths import PATIENTS_DIR
from ckboo.planning.dose_engine import (
    BeamGeometry,
    BeamModel,
    DensityGrid,
    beam_dose,
    local_density,
    project,
    radiological_depth,
)
from ckboo.planning.patients import (
    BEAMLET_MM,
    MLC_FIELD_MM,
    OARS,
    PATIENTS,
    load_patient,
    patient_instance,
    patient_nodes,
    shape_field,
)
from ckboo.planning.phantom import build_phantom
from ckboo.planning.scoring import dose_rows

EXPECTED_NODES = {"patient1": 100, "patient2": 91, "patient3": 104}
EXPECTED_RX = {"patient1": 60.0, "patient2": 60.0, "patient3": 50.0}
VOLUME_CC = {  # plausible ranges for the 34 cm planning-CT length of an adult thorax
    "Target": (25, 100), "GTV": (10, 50), "Right Lung": (1500, 3200), "Left Lung": (1400, 3200),
    "Heart": (200, 700), "Esophagus": (30, 100), "Spinal Cord": (20, 60), "Trachea": (15, 60),
    "Ribs": (300, 1500), "Body": (15000, 25000),
}


@pytest.fixture(scope="module")
def phantoms():
    return {name: build_phantom(case.spec) for name, case in PATIENTS.items()}


def test_grid_and_structure_volumes(phantoms):
    for name, ph in phantoms.items():
        assert ph.spacing <= 3.0
        for s, (lo, hi) in VOLUME_CC.items():
            assert lo <= ph.volume_cc(s) <= hi, (name, s, ph.volume_cc(s))
        d = ph.density
        assert d[ph.masks["Right Lung"]].max() == pytest.approx(0.25)
        assert d[ph.masks["Trachea"]].max() < 0.01
        assert np.all(d[ph.masks["Ribs"]] == 1.6)
        assert ph.masks["GTV"][ph.masks["Target"]].sum() == ph.masks["GTV"].sum()  # GTV in PTV
        excl = ph.exclusive_masks()
        total = sum(m.astype(int) for m in excl.values())
        assert total.max() == 1  # one structure per voxel after the priority rule


def test_the_body_is_full_length_and_the_scan_is_the_thorax(phantoms):
    for ph in phantoms.values():
        assert ph.density.shape[1] * ph.spacing >= 500.0  # cranio-caudal
        assert ph.masks["Body"][:, [0, -1], :].any(axis=(0, 2)).all()  # body at both grid ends
        rows = dose_rows(ph)
        scanned = (ph.masks["Body"] & ph.in_scan()).sum()
        assert rows.volume.sum() == scanned  # the coarse rows stand for every scanned voxel
        assert rows.voxel_index.size < 0.25 * scanned
        assert np.all(rows.volume[ph.masks["Target"].ravel()[rows.voxel_index]] == 1)  # fine


def test_hard_anatomies(phantoms):
    """patient1's PTV touches the ribs (as the paper's chest-wall tumours do); patient3's lies
    within 1 cm of the heart; patient2's is large (60-100 cc)."""
    def gap(ph, organ):
        dist = distance_transform_edt(~ph.masks["Target"], sampling=ph.spacing)
        return float(dist[ph.masks[organ]].min())

    assert gap(phantoms["patient1"], "Ribs") == 0.0  # PTV and ribs share voxels
    assert gap(phantoms["patient3"], "Heart") <= 10.0
    assert 60.0 <= phantoms["patient2"].volume_cc("Target") <= 100.0


@pytest.mark.parametrize("name", list(PATIENTS))
def test_depths_do_not_change_when_the_phantom_grows(name, phantoms):
    """Every node's water-equivalent depth to the isocenter moves < 1 % when the phantom is
    made 204 mm longer: no beam enters through an end of the modelled anatomy."""
    case = PATIENTS[name]
    ph = phantoms[name]
    x, y, z = case.spec.extent_mm
    longer = build_phantom(replace(case.spec, extent_mm=(x, y + 204.0, z)))
    iso = ph.target_centroid
    nodes = patient_nodes(case, iso)
    model = BeamModel()
    out = []
    for p in (ph, longer):
        grid = DensityGrid(p.density, p.origin, p.spacing)
        depths = []
        for src in nodes.coords[1:]:
            geom = BeamGeometry(src, iso, np.zeros((1, 4)))
            t, u, v = project(iso[None, :], geom)
            depths.append(radiological_depth(grid, geom, t, u, v, model)[0])
        out.append(np.array(depths))
    assert np.all(out[0] > 30.0)
    assert np.max(np.abs(out[1] / out[0] - 1.0)) < 0.01


def test_tumour_sides(phantoms):
    right = phantoms["patient1"].masks["Right Lung"]
    centroid = {n: ph.target_centroid for n, ph in phantoms.items()}
    assert centroid["patient1"][0] < 0 < centroid["patient2"][0]  # patient's right is -x
    assert centroid["patient3"][0] < 0 and abs(centroid["patient3"][0]) < 60  # central
    assert right.any()


@pytest.mark.parametrize("name", list(PATIENTS))
def test_node_sets(name, phantoms):
    iso = phantoms[name].target_centroid
    nodes = patient_nodes(PATIENTS[name], iso)
    beams = [i for i in range(nodes.coords.shape[0]) if i != nodes.home]
    assert len(beams) == EXPECTED_NODES[name]
    r = np.linalg.norm(nodes.coords[beams] - iso, axis=1)
    assert np.allclose(r, 800.0)
    assert np.all(nodes.coords[beams, 2] - iso[2] > 0)  # nothing from below the couch
    assert sorted(nodes.clinical_order) == beams
    assert abs(np.linalg.norm(nodes.coords[nodes.home] - iso) - 800.0) > 100


def test_field_shaping_covers_ptv_within_mlc(phantoms):
    ph = phantoms["patient1"]
    iso = ph.target_centroid
    ptv = ph.voxel_centers()[ph.masks["Target"].ravel()]
    src = iso + np.array([0.0, 0.0, 800.0])
    rects = shape_field(ptv, src, iso, ph.spacing)
    assert np.allclose(rects[:, 1] - rects[:, 0], BEAMLET_MM[0])
    assert np.allclose(rects[:, 3] - rects[:, 2], BEAMLET_MM[1])
    assert rects[:, 0].min() >= -MLC_FIELD_MM[0] / 2 and rects[:, 3].max() <= MLC_FIELD_MM[1] / 2
    width = rects[:, 1].max() - rects[:, 0].min()
    diameter = 2 * (PATIENTS["patient1"].spec.tumor_radius_mm + 5.0)
    assert diameter <= width <= diameter + 20  # PTV projection + margin, in 5 mm steps


def test_single_beam_dose_in_a_patient(phantoms):
    ph = phantoms["patient3"]
    iso = ph.target_centroid
    grid = DensityGrid(ph.density, ph.origin, ph.spacing)
    body = np.flatnonzero((ph.masks["Body"] & ph.in_scan()).ravel())
    pts = ph.voxel_centers()[body]
    local = local_density(grid).ravel()[body]
    src = iso + 800.0 * np.array([0.6, 0.0, 0.8])
    rects = shape_field(ph.voxel_centers()[ph.masks["Target"].ravel()], src, iso, ph.spacing)
    prim, rows, vals = beam_dose(grid, pts, local, BeamGeometry(src, iso, rects), BeamModel())
    d = np.asarray(prim.sum(axis=1)).ravel()
    d[rows] += vals
    pos = {v: k for k, v in enumerate(body)}
    target = [pos[i] for i in np.flatnonzero((ph.masks["Target"] & ph.in_scan()).ravel())]
    cord = [pos[i] for i in np.flatnonzero((ph.masks["Spinal Cord"] & ph.in_scan()).ravel())]
    assert d[target].mean() > 0.5  # cGy per MU per beamlet, ~SAD and a few cm deep
    assert d[cord].mean() < 0.1 * d[target].mean()
    assert d.min() >= 0


@pytest.mark.parametrize("name", list(PATIENTS))
def test_committed_instance_files(name, phantoms):
    inst = load_instance(PATIENTS_DIR / f"{name}.json")
    assert inst.n_nodes - 1 == EXPECTED_NODES[name] and inst.n_beams == 25
    assert inst.extra["patient"]["prescription_gy"] == EXPECTED_RX[name]
    assert set(inst.structures) == {"Target", *OARS}
    for k, arr in inst.dose.items():
        vals = arr[inst.beam_nodes]
        assert np.all(np.isfinite(vals)) and np.all(vals > 0), k
    # the geometry regenerates bit-identically from the phantom and node code
    ph = phantoms[name]
    iso = ph.target_centroid
    nodes = patient_nodes(PATIENTS[name], iso)
    assert np.array_equal(inst.isocenter, iso)
    assert np.array_equal(inst.coords, nodes.coords)
    assert list(inst.clinical_order) == nodes.clinical_order
    # ipsilateral lung gets more than contralateral on average
    ipsi, contra = ("Left Lung", "Right Lung") if name == "patient2" else ("Right Lung",
                                                                           "Left Lung")
    assert inst.dose[ipsi][inst.beam_nodes].mean() > inst.dose[contra][inst.beam_nodes].mean()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PATIENTS))
def test_instance_regenerates_bit_identically(name, tmp_path):
    """Recomputes the dose matrix from scratch (about 80 s per patient on 2 cores)."""
    pat = load_patient(name, cache_dir=tmp_path, progress=False)
    regenerated = patient_instance(pat).to_dict()
    committed = load_instance(PATIENTS_DIR / f"{name}.json").to_dict()
    assert regenerated == committed
