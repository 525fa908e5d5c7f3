"""Dose-volume metrics of a dose distribution (voxels of equal volume), in Gy and %.

D_X = the dose received by at least X % of the structure's volume (the (100 - X)-th percentile,
lower interpolation-free: the largest dose d with V(>= d) >= X %); V_Y = % of the volume
receiving at least Y Gy. Dmax is the hottest voxel (3 mm voxels are 0.027 cc, close to the
0.03 cc point dose of the protocols).
"""

from __future__ import annotations

import numpy as np


def dose_at_volume(dose: np.ndarray, percent: float) -> float:
    """D_X: the dose that at least ``percent`` % of the voxels receive."""
    if dose.size == 0:
        return float("nan")
    s = np.sort(dose)[::-1]  # hottest first
    k = int(np.ceil(percent / 100.0 * s.size)) - 1
    return float(s[min(max(k, 0), s.size - 1)])


def volume_at_dose(dose: np.ndarray, gy: float) -> float:
    """V_Y: % of the voxels that receive at least ``gy``."""
    if dose.size == 0:
        return float("nan")
    return float(100.0 * np.count_nonzero(dose >= gy) / dose.size)


def target_metrics(dose: np.ndarray) -> dict[str, float]:
    return {"D95": dose_at_volume(dose, 95), "D98": dose_at_volume(dose, 98),
            "Dmax": float(dose.max()), "Dmean": float(dose.mean())}


def oar_metrics(dose: np.ndarray) -> dict[str, float]:
    return {"Dmax": float(dose.max()), "Dmean": float(dose.mean()),
            "V20Gy": volume_at_dose(dose, 20.0)}


def conformity(body_dose: np.ndarray, target_voxels: int, prescription: float) -> dict[str, float]:
    """R100 and R50: body volume at >= 100 % / 50 % of the prescription over the PTV volume."""
    return {"R100": float(np.count_nonzero(body_dose >= prescription) / target_voxels),
            "R50": float(np.count_nonzero(body_dose >= 0.5 * prescription) / target_voxels)}


def dvh_curve(dose: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Cumulative DVH: % volume receiving at least each dose in ``bins``."""
    s = np.sort(dose)
    return 100.0 * (s.size - np.searchsorted(s, bins, side="left")) / max(s.size, 1)
