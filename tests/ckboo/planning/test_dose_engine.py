"""Physics checks of the pencil-beam engine against published 6 MV behaviour."""

import numpy as np
import pytest

from ckboo.planning.dose_engine import (
    PUBLISHED_OUTPUT_FACTORS,
    PUBLISHED_PDD,
    PUBLISHED_PERIPHERAL,
    BeamGeometry,
    BeamModel,
    DensityGrid,
    DoseMatrix,
    beam_dose,
    square_beamlets,
)

SPACING = 3.0


def slab_grid(layers, surface_z=0.0, depth_mm=330.0, half_width=120.0) -> DensityGrid:
    """Water-like slabs below ``surface_z`` (beam from +z); layers: [(from, to, density)] in
    depth mm, the rest water."""
    nx = int(2 * half_width / SPACING)
    nz = int((depth_mm + 30) / SPACING)
    origin = np.array([-half_width + SPACING / 2, -half_width + SPACING / 2,
                       surface_z - depth_mm + SPACING / 2])
    z = origin[2] + SPACING * np.arange(nz)
    depth = surface_z - z
    rho_z = np.where(depth >= 0, 1.0, 0.0)
    for d0, d1, rho in layers:
        rho_z = np.where((depth >= d0) & (depth < d1), rho, rho_z)
    density = np.broadcast_to(rho_z, (nx, nx, nz)).copy()
    return DensityGrid(density, origin, SPACING)


def axis_dose(grid, source_z, depths, field_mm, surface_z=0.0, model=None, rho=None, step=5.0):
    model = model or BeamModel()
    src = np.array([0.0, 0.0, source_z])
    iso = np.array([0.0, 0.0, 0.0])
    pts = np.stack([np.zeros_like(depths), np.zeros_like(depths), surface_z - depths], axis=1)
    local = grid.sample(pts) if rho is None else np.full(len(depths), rho)
    geom = BeamGeometry(src, iso, square_beamlets(field_mm, step))
    prim, rows, vals = beam_dose(grid, pts, local, geom, model)
    dm = DoseMatrix(prim, _scatter_col(rows, vals, len(depths)), np.zeros(prim.shape[1], int),
                    geom.beamlets)
    return dm.dose(np.ones(prim.shape[1]))


def _scatter_col(rows, vals, n):
    import scipy.sparse as sp
    # the engine's scatter is the whole aperture at 1 MU per beamlet: one column per beam
    return sp.csc_matrix((vals, (rows, np.zeros(rows.size, dtype=int))), shape=(n, 1))


def test_depth_of_maximum_is_the_published_15_mm():
    depths = np.arange(1.5, 60.0, 1.5)
    d = axis_dose(slab_grid([]), 1000.0, depths, 100.0)  # iso on the surface: SSD = SAD
    assert 10.0 <= depths[np.argmax(d)] <= 20.0


@pytest.mark.parametrize(("side", "depth", "published"), PUBLISHED_PDD)
def test_depth_dose_within_two_points_of_published_6mv(side, depth, published):
    """Field-size dependence: the 2 x 2 cm field's PDD(10) lies ~9 points below 10 x 10's."""
    depths = np.r_[np.arange(9.0, 24.0, 1.5), depth]
    d = axis_dose(slab_grid([]), 1000.0, depths, side, step=2.5)
    assert 100.0 * d[-1] / d[:-1].max() == pytest.approx(published, abs=2.0)


@pytest.mark.parametrize(("cone", "published"), [r for r in PUBLISHED_OUTPUT_FACTORS if r[0] >= 10])
def test_small_field_output_factor_within_3_percent(cone, published):
    """A square of the cone's area, 15 mm deep at 800 mm SAD, against the 60 mm cone's."""
    grid = slab_grid([], surface_z=15.0)
    side = cone * np.sqrt(np.pi) / 2
    ref = axis_dose(grid, 800.0, np.array([15.0]), 60.0 * np.sqrt(np.pi) / 2, surface_z=15.0,
                    step=2.5)
    d = axis_dose(grid, 800.0, np.array([15.0]), side, surface_z=15.0, step=2.5)
    assert d[0] / ref[0] == pytest.approx(published, rel=0.03)


@pytest.mark.parametrize(("distance", "published"), PUBLISHED_PERIPHERAL)
def test_peripheral_dose_follows_petti_2006(distance, published):
    """Dose per MU 10 cm deep at a distance from a 60 mm field's edge (Petti: 0.16 % at 18 cm)."""
    grid = slab_grid([], depth_mm=150.0, half_width=60.0)
    x = 30.0 * 900.0 / 800.0 + distance  # the field edge at 10 cm depth, then outward
    pts = np.array([[x, 0.0, -100.0]])
    geom = BeamGeometry(np.array([0.0, 0.0, 800.0]), np.zeros(3), square_beamlets(60.0, 5.0))
    prim, rows, vals = beam_dose(grid, pts, np.ones(1), geom)
    dose = float(prim.sum()) + float(vals.sum())
    assert dose / 100.0 == pytest.approx(published / 100.0, rel=0.1)  # cGy per MU -> fraction
    if distance == 180.0:
        assert 0.001 <= dose <= 0.002  # the published range: 0.1-0.2 % of MU


def test_exponential_falloff_past_buildup():
    grid = slab_grid([])
    depths = np.arange(40.0, 250.0, 6.0)
    d = axis_dose(grid, 1000.0, depths, 100.0,
                  model=BeamModel(scatter=(), leakage_fraction=0.0))
    t = 1000.0 + depths
    slope, _ = np.polyfit(depths, np.log(d * t**2), 1)  # inverse-square removed
    assert slope == pytest.approx(-BeamModel().mu_per_mm, rel=0.05)


def test_inverse_square_along_the_axis_through_air():
    """A water slab moved along the axis in air: dose at 15 mm depth scales as 1 / t^2."""
    out = []
    for surface in (100.0, 0.0, -100.0):
        grid = slab_grid([], surface_z=surface)
        d = axis_dose(grid, 800.0, np.array([15.0]), 100.0, surface_z=surface,
                      model=BeamModel(scatter=(), leakage_fraction=0.0))
        t = 800.0 - surface + 15.0
        out.append(d[0] * t**2)
    assert np.ptp(out) / np.mean(out) < 0.01


def test_reference_calibration_one_cgy_per_mu():
    grid = slab_grid([], surface_z=15.0)  # iso at 15 mm depth, SAD 800
    d = axis_dose(grid, 800.0, np.array([15.0]), 60.0, surface_z=15.0)
    assert d[0] == pytest.approx(1.0, rel=0.03)


def test_dose_beyond_lung_exceeds_dose_beyond_water():
    depths = np.array([150.0])
    water = axis_dose(slab_grid([]), 800.0, depths, 60.0)
    lung = axis_dose(slab_grid([(30.0, 100.0, 0.25)]), 800.0, depths, 60.0)
    assert lung[0] > 1.1 * water[0]


def _penumbra(grid, rho):
    xs = np.arange(-40.0, 40.0, 0.5)
    pts = np.stack([xs, np.zeros_like(xs), np.full_like(xs, -50.0)], axis=1)
    geom = BeamGeometry(np.array([0.0, 0.0, 800.0]), np.zeros(3), square_beamlets(30.0, 5.0))
    prim, _, _ = beam_dose(grid, pts, np.full(xs.size, rho), geom, BeamModel(scatter=()))
    prof = np.asarray(prim.sum(axis=1)).ravel()
    prof /= prof.max()
    right = xs > 0
    x80 = np.interp(0.8, prof[right][::-1], xs[right][::-1])
    x20 = np.interp(0.2, prof[right][::-1], xs[right][::-1])
    return x20 - x80


def test_lateral_profile_widens_in_lung():
    water = _penumbra(slab_grid([]), 1.0)
    lung = _penumbra(slab_grid([(0.0, 330.0, 0.25)]), 0.25)
    assert 3.5 <= water <= 7.0  # 6 MV 80-20 % penumbra in water, small field: ~5 mm
    assert lung > 1.5 * water


def test_off_axis_scatter_is_low_but_present():
    grid = slab_grid([])
    xs = np.array([0.0, 60.0, 80.0, 110.0])
    pts = np.stack([xs, np.zeros_like(xs), np.full_like(xs, -50.0)], axis=1)
    geom = BeamGeometry(np.array([0.0, 0.0, 800.0]), np.zeros(3), square_beamlets(60.0, 5.0))
    prim, rows, vals = beam_dose(grid, pts, np.ones(4), geom)
    dm = DoseMatrix(prim, _scatter_col(rows, vals, 4), np.zeros(prim.shape[1], int), geom.beamlets)
    d = dm.dose(np.ones(prim.shape[1]))
    assert np.allclose(dm.matrix() @ np.ones(prim.shape[1]), d)  # factored == materialized
    rel = d / d[0]
    assert 0.005 < rel[1] < 0.06  # 3 cm outside the field edge
    assert 0.0005 < rel[3] < rel[2] < rel[1]  # 8 cm outside: a few tenths of a percent


LUNG_SLAB = [(30.0, 130.0, 0.25)]
DISEQUILIBRIUM = {"disequilibrium_lung": 0.25, "disequilibrium_sigma_mm": 5.0,
                  "disequilibrium_upstream_mm": 15.0}


def _plane_dose(grid, field_mm, depth, xs, model):
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, -depth)], axis=1)
    geom = BeamGeometry(np.array([0.0, 0.0, 800.0]), np.zeros(3), square_beamlets(field_mm, 5.0))
    prim, rows, vals = beam_dose(grid, pts, grid.sample(pts), geom, model)
    d = np.asarray(prim.sum(axis=1)).ravel()
    d[rows] += vals
    return d.reshape(X.shape)


def test_disequilibrium_leaves_water_alone():
    depths = np.array([30.0, 80.0, 150.0])
    plain = axis_dose(slab_grid([]), 800.0, depths, 20.0, model=BeamModel())
    with_it = axis_dose(slab_grid([]), 800.0, depths, 20.0, model=BeamModel(**DISEQUILIBRIUM))
    assert np.allclose(with_it, plain, rtol=1e-3)


def test_disequilibrium_lowers_a_small_field_in_lung_more_than_a_large_one():
    grid = slab_grid(LUNG_SLAB)
    ratio = {}
    for field in (20.0, 50.0):
        plain = axis_dose(grid, 800.0, np.array([80.0]), field, model=BeamModel())
        with_it = axis_dose(grid, 800.0, np.array([80.0]), field,
                            model=BeamModel(**DISEQUILIBRIUM))
        ratio[field] = with_it[0] / plain[0]
    assert ratio[20.0] < ratio[50.0] < 1.0
    assert ratio[20.0] < 0.9


def test_disequilibrium_moves_dose_sideways_and_keeps_it():
    """The primary it takes from the narrow kernel lands in the wide one: the dose integrated
    over a plane in the lung stays, while the axis loses."""
    grid = slab_grid(LUNG_SLAB)
    xs = np.arange(-90.0, 90.1, 3.0)
    plain = _plane_dose(grid, 20.0, 80.0, xs, BeamModel())
    with_it = _plane_dose(grid, 20.0, 80.0, xs, BeamModel(**DISEQUILIBRIUM))
    assert with_it.sum() == pytest.approx(plain.sum(), rel=0.01)
    mid = xs.size // 2
    assert with_it[mid, mid] < 0.9 * plain[mid, mid]
