"""Dose-volume metrics of a dose distribution, in Gy and %, each voxel weighted by its volume.

D_X = the dose received by at least X % of the structure's volume (the largest dose d with
V(>= d) >= X %, interpolation-free); V_Y = % of the volume receiving at least Y Gy. Dmax is the
hottest voxel (3 mm voxels are 0.027 cc, close to the 0.03 cc point dose of the protocols; the
dose matrix scores every voxel near the PTV at 3 mm, :mod:`ckboo.planning.scoring`).
``volume`` gives each dose value's volume (in voxels); omitted, all voxels weigh the same.
"""

from __future__ import annotations

import numpy as np


def _weights(dose: np.ndarray, volume: np.ndarray | None) -> np.ndarray:
    if volume is None:
        return np.ones(dose.size)
    volume = np.asarray(volume, dtype=float)
    if volume.shape != dose.shape:
        raise ValueError(f"dvh: {volume.shape} volumes for {dose.shape} doses")
    return volume


def dose_at_volume(dose: np.ndarray, percent: float, volume: np.ndarray | None = None) -> float:
    """D_X: the dose that at least ``percent`` % of the volume receives."""
    if dose.size == 0:
        return float("nan")
    w = _weights(dose, volume)
    order = np.argsort(dose, kind="stable")[::-1]  # hottest first
    cum = np.cumsum(w[order])
    k = int(np.searchsorted(cum, percent / 100.0 * cum[-1] * (1 - 1e-12), side="left"))
    return float(dose[order[min(k, order.size - 1)]])


def volume_at_dose(dose: np.ndarray, gy: float, volume: np.ndarray | None = None) -> float:
    """V_Y: % of the volume that receives at least ``gy``."""
    if dose.size == 0:
        return float("nan")
    w = _weights(dose, volume)
    return float(100.0 * w[dose >= gy].sum() / w.sum())


def mean_dose(dose: np.ndarray, volume: np.ndarray | None = None) -> float:
    w = _weights(dose, volume)
    return float((dose * w).sum() / w.sum())


def target_metrics(dose: np.ndarray, volume: np.ndarray | None = None) -> dict[str, float]:
    return {"D95": dose_at_volume(dose, 95, volume), "D98": dose_at_volume(dose, 98, volume),
            "Dmax": float(dose.max()), "Dmean": mean_dose(dose, volume)}


def oar_metrics(dose: np.ndarray, volume: np.ndarray | None = None) -> dict[str, float]:
    return {"Dmax": float(dose.max()), "Dmean": mean_dose(dose, volume),
            "V20Gy": volume_at_dose(dose, 20.0, volume)}


def conformity(body_dose: np.ndarray, target_volume: float, prescription: float,
               volume: np.ndarray | None = None) -> dict[str, float]:
    """R100 and R50: body volume at >= 100 % / 50 % of the prescription over the PTV volume
    (``target_volume`` in the same voxel units as ``volume``)."""
    w = _weights(body_dose, volume)
    return {"R100": float(w[body_dose >= prescription].sum() / target_volume),
            "R50": float(w[body_dose >= 0.5 * prescription].sum() / target_volume)}


def dvh_curve(dose: np.ndarray, bins: np.ndarray, volume: np.ndarray | None = None) -> np.ndarray:
    """Cumulative DVH: % volume receiving at least each dose in ``bins``."""
    w = _weights(dose, volume)
    order = np.argsort(dose, kind="stable")
    s, cw = dose[order], np.r_[0.0, np.cumsum(w[order])]
    return 100.0 * (cw[-1] - cw[np.searchsorted(s, bins, side="left")]) / max(cw[-1], 1e-300)
