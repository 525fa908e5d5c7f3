"""CT calibration: Hounsfield units <-> mass density (g/cc), one piecewise-linear curve.

The dose engine needs density; a CT holds HU. The default curve runs through the nominal
physical densities of the inserts of a CIRS 062M electron-density phantom (air, lung inhale and
exhale, adipose, water, muscle, trabecular and dense bone) at HU values typical of a 120 kVp
scan. It is generic, not any scanner's own: a clinic's curve replaces it with ``--ct-curve
FILE.csv`` (two columns ``hu,density``, HU increasing). Below the first point the density is
the first point's, above the last it is the last's (no extrapolation).

The DICOM exporter writes HU through the inverse of the same curve, so that a phantom exported
and imported again keeps its densities up to HU rounding (1 HU: at most 0.001 g/cc in lung).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# (HU, g/cc): CIRS 062M nominal densities; the phantoms' soft tissue 1.0 sits at 0 HU, their
# lung (0.25) at -750, bone (1.6) at +1073, tracheal air (0.0012) at -1000, vacuum at -1024.
DEFAULT_POINTS: tuple[tuple[float, float], ...] = (
    (-1024.0, 0.0),  # outside the field of view (the scanner's padding value)
    (-1000.0, 0.0012),  # air
    (-800.0, 0.20),  # lung, inhale
    (-500.0, 0.50),  # lung, exhale
    (-70.0, 0.96),  # adipose
    (0.0, 1.00),  # water
    (40.0, 1.06),  # muscle
    (240.0, 1.16),  # trabecular bone (200 mg/cc HA)
    (950.0, 1.53),  # dense bone (800 mg/cc HA)
    (1600.0, 1.90),  # cortical bone
    (3000.0, 2.70),  # the top of a 12-bit CT
)


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class CTCalibration:
    hu: tuple[float, ...]
    density: tuple[float, ...]
    source: str = "default (CIRS 062M nominal densities)"

    def __post_init__(self) -> None:
        h, d = np.asarray(self.hu, float), np.asarray(self.density, float)
        if h.size < 2 or h.size != d.size:
            raise CalibrationError(f"{self.source}: a CT curve needs at least two (HU, density) "
                                   f"points, got {h.size}")
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(d))):
            raise CalibrationError(f"{self.source}: HU and density must be finite numbers")
        if np.any(np.diff(h) <= 0):
            k = int(np.flatnonzero(np.diff(h) <= 0)[0])
            raise CalibrationError(f"{self.source}: HU must increase row by row (row {k + 2}: "
                                   f"{h[k + 1]:g} after {h[k]:g})")
        if np.any(d < 0) or np.any(np.diff(d) <= 0):
            raise CalibrationError(f"{self.source}: density must be >= 0 and increase with HU")

    def to_density(self, hu: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(hu, dtype=np.float64), self.hu, self.density)

    def to_hu(self, density: np.ndarray) -> np.ndarray:
        """The inverse (the curve is strictly increasing), for the exporter."""
        return np.interp(np.asarray(density, dtype=np.float64), self.density, self.hu)

    @classmethod
    def default(cls) -> CTCalibration:
        hu, rho = zip(*DEFAULT_POINTS, strict=True)
        return cls(tuple(hu), tuple(rho))

    @classmethod
    def from_csv(cls, path: str | Path) -> CTCalibration:
        """A ``hu,density`` CSV (a header row of those names, then one point per row)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read the CT curve: {exc.strerror}") from None
        rows = list(csv.reader(text.splitlines()))
        if not rows or [c.strip().lower() for c in rows[0]] != ["hu", "density"]:
            raise CalibrationError(f"{path}: the first row must be the header 'hu,density'")
        hu: list[float] = []
        rho: list[float] = []
        for n, row in enumerate(rows[1:], start=2):
            if not row or not "".join(row).strip():
                continue
            try:
                h, d = (float(v) for v in row)
            except ValueError:
                raise CalibrationError(f"{path}: row {n}: expected two numbers, got "
                                       f"{','.join(row)!r}") from None
            if hu and h <= hu[-1]:
                raise CalibrationError(f"{path}: row {n}: HU must increase row by row ({h:g} "
                                       f"after {hu[-1]:g})")
            hu.append(h)
            rho.append(d)
        return cls(tuple(hu), tuple(rho), source=str(path))
