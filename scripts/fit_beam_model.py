"""Fit the starred constants of :class:`ckboo.planning.dose_engine.BeamModel` to published
6 MV data, with the engine itself in a water phantom, and print the residuals.

    python scripts/fit_beam_model.py            # check the committed constants
    python scripts/fit_beam_model.py --fit      # re-fit (about a minute)

The data (their sources are in ``ckboo.planning.dose_engine``'s docstring): PDD(10 cm) of
2 x 2, 5 x 5 and 10 x 10 cm fields at 100 cm SSD and PDD(20 cm) of the 10 x 10 cm field; the
output factor of a 10 mm CyberKnife cone relative to the 60 mm cone (15 mm deep, 800 mm SAD),
with the 5 and 7.5 mm cones at a low weight (one Gaussian source cannot follow them).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares

from ckboo.planning.dose_engine import (
    PUBLISHED_OUTPUT_FACTORS,
    PUBLISHED_PDD,
    PUBLISHED_PENUMBRA,
    BeamGeometry,
    BeamModel,
    DensityGrid,
    beam_dose,
    square_beamlets,
)

SPACING = 2.0
# fit weights: PDD(20 cm) half; the cones below 10 mm low (one Gaussian cannot follow them)
PDD_DATA = tuple((*row, 0.5 if row[1] > 100 else 1.0) for row in PUBLISHED_PDD)
OF_DATA = tuple((*row, 1.0 if row[0] >= 10 else 0.2) for row in PUBLISHED_OUTPUT_FACTORS)


def water(depth_mm: float = 330.0, half_width: float = 150.0) -> DensityGrid:
    nx, nz = int(2 * half_width / SPACING), int((depth_mm + 20) / SPACING)
    origin = np.array([-half_width + SPACING / 2, -half_width + SPACING / 2,
                       -depth_mm + SPACING / 2])
    z = origin[2] + SPACING * np.arange(nz)
    density = np.broadcast_to(np.where(z <= 0, 1.0, 0.0), (nx, nx, nz)).copy()
    return DensityGrid(density, origin, SPACING)


def axis_dose(grid: DensityGrid, model: BeamModel, sad: float, iso_depth: float,
              side_mm: float, depths: np.ndarray) -> np.ndarray:
    """Central-axis dose per MU (all beamlets at 1 MU) at ``depths`` below the surface z = 0,
    source at ``sad`` above the isocenter, which lies ``iso_depth`` below the surface."""
    iso = np.array([0.0, 0.0, -iso_depth])
    src = iso + np.array([0.0, 0.0, sad])
    pts = np.stack([np.zeros_like(depths), np.zeros_like(depths), -depths], axis=1)
    prim, rows, vals = beam_dose(grid, pts, np.ones(len(depths)),
                                 BeamGeometry(src, iso, square_beamlets(side_mm, 2.5)), model)
    wide = np.zeros(len(depths))
    wide[rows] = vals
    return np.asarray(prim.sum(axis=1)).ravel() + wide


def pdd(grid: DensityGrid, model: BeamModel, side_mm: float, depth_mm: float) -> float:
    depths = np.r_[np.arange(6.0, 30.0, 1.0), depth_mm]
    d = axis_dose(grid, model, 1000.0, 0.0, side_mm, depths)
    return float(100.0 * d[-1] / d[:-1].max())


def output_factor(grid: DensityGrid, model: BeamModel, cone_mm: float) -> float:
    """Square field of the cone's area (side = D sqrt(pi) / 2) against the 60 mm cone."""
    side = cone_mm * np.sqrt(np.pi) / 2
    ref = axis_dose(grid, model, 800.0, 15.0, 60.0 * np.sqrt(np.pi) / 2, np.array([15.0]))
    return float(axis_dose(grid, model, 800.0, 15.0, side, np.array([15.0]))[0] / ref[0])


def penumbra(grid: DensityGrid, model: BeamModel, side_mm: float, depth_mm: float) -> float:
    """80-20 % width of one edge of a square field's profile, ``depth_mm`` deep, SSD 1000."""
    iso = np.zeros(3)
    src = np.array([0.0, 0.0, 1000.0])
    x = np.arange(0.0, side_mm, 0.25)
    pts = np.stack([x, np.zeros_like(x), np.full_like(x, -depth_mm)], axis=1)
    prim, rows, vals = beam_dose(grid, pts, np.ones(x.size),
                                 BeamGeometry(src, iso, square_beamlets(side_mm, 2.5)), model)
    d = np.asarray(prim.sum(axis=1)).ravel()
    d[rows] += vals
    d /= d[0]
    edge = x > side_mm / 4
    return float(np.interp(0.2, d[edge][::-1], x[edge][::-1])
                 - np.interp(0.8, d[edge][::-1], x[edge][::-1]))


def with_params(model: BeamModel, p: np.ndarray) -> BeamModel:
    mu, sigma, k, w1, s1, w2, s2 = p
    return replace(model, mu_per_mm=mu, sigma_water_mm=sigma, sigma_depth_per_mm=k,
                   scatter=((w1, s1), (w2, s2)))


def residuals(grid: DensityGrid, model: BeamModel) -> list[tuple[str, float, float, float]]:
    out = [(f"PDD({d / 10:g} cm) {s / 10:g}x{s / 10:g} cm", pdd(grid, model, s, d), ref, w)
           for s, d, ref, w in PDD_DATA]
    out += [(f"output factor {c:g} mm cone", 100 * output_factor(grid, model, c), 100 * ref, w)
            for c, ref, w in OF_DATA]
    out += [(f"80-20 penumbra mm, {d / 10:g} cm deep, {s / 10:g} cm", penumbra(grid, model, s, d),
             ref, 1.0) for s, d, ref in PUBLISHED_PENUMBRA]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", action="store_true", help="re-fit the constants")
    a = ap.parse_args(argv)
    grid = water()
    model = BeamModel()
    if a.fit:
        m0 = model
        x0 = np.array([m0.mu_per_mm, m0.sigma_water_mm, m0.sigma_depth_per_mm, *m0.scatter[0],
                       *m0.scatter[1]])

        def f(p: np.ndarray) -> np.ndarray:
            return np.array([w * (v - ref) for _, v, ref, w in residuals(grid, with_params(m0, p))])

        res = least_squares(f, x0, bounds=([0.0044, 1.5, 0.0, 0.0, 5.0, 0.0, 40.0],
                                           [0.0052, 3.5, 0.1, 1.0, 60.0, 1.0, 200.0]),
                            diff_step=1e-3)
        model = with_params(m0, res.x)
        print("fitted:", ", ".join(f"{v:.5g}" for v in res.x))
    for name, value, ref, _w in residuals(grid, model):
        print(f"{name:28s} model {value:6.2f}  published {ref:6.2f}  diff {value - ref:+5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
