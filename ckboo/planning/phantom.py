"""Voxel lung phantoms: the open stand-ins for the paper's three CHUM patients.

A phantom is a handful of analytic shapes in patient axes (x: patient's left, y: superior,
z: anterior; mm, origin at the middle of the thorax) voxelized on a regular grid. The body runs
the grid's whole length, 762 mm by default, far beyond the thorax (the rib cage spans
``thorax_half_length_mm`` either side of the origin): a beam from a low node towards the feet
crosses the abdomen as it would in a patient, instead of entering a 150 mm slab through its cut
end. The dose is scored over ``scan_half_length_mm`` either side (the lungs plus 30 mm, what a
planning CT covers; :mod:`ckboo.planning.scoring`). Every size,
position and density of a patient is a field of :class:`PhantomSpec`, so a new patient is a few
lines in :mod:`ckboo.planning.patients`.

Densities (g/cc, relative to water) follow ICRU 44 / ICRP 89 tissue values rounded: soft tissue
1.0, inflated lung 0.25, cortical/vertebral bone 1.6, tracheal air 0.0012.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SOFT, LUNG, BONE, AIR = 1.0, 0.25, 1.6, 0.0012

# Voxels in more than one structure belong to the one listed first (paper 4.4: the structure
# of higher priority): the target first, then serial organs, then the parallel ones.
STRUCTURE_PRIORITY = ("Target", "GTV", "Spinal Cord", "Esophagus", "Trachea", "Heart", "Ribs",
                      "Right Lung", "Left Lung", "Body")


@dataclass(frozen=True)
class Ellipsoid:
    center: tuple[float, float, float]
    semi_axes: tuple[float, float, float]

    def mask(self, X, Y, Z) -> np.ndarray:
        (cx, cy, cz), (a, b, c) = self.center, self.semi_axes
        return ((X - cx) / a) ** 2 + ((Y - cy) / b) ** 2 + ((Z - cz) / c) ** 2 <= 1.0


@dataclass(frozen=True)
class CylinderY:
    """An elliptic cylinder along the superior-inferior axis, clipped to [y0, y1]."""

    center_xz: tuple[float, float]
    semi_axes_xz: tuple[float, float]
    y_range: tuple[float, float] = (-1e9, 1e9)

    def mask(self, X, Y, Z) -> np.ndarray:
        (cx, cz), (a, c) = self.center_xz, self.semi_axes_xz
        inside = ((X - cx) / a) ** 2 + ((Z - cz) / c) ** 2 <= 1.0
        return inside & (self.y_range[0] <= Y) & (self.y_range[1] >= Y)


@dataclass(frozen=True)
class Tube:
    """A straight tube (a capsule) from ``start`` to ``end``: a main bronchus."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    radius_mm: float

    def mask(self, X, Y, Z) -> np.ndarray:
        a, b = np.asarray(self.start), np.asarray(self.end)
        ab = b - a
        t = np.clip(((X - a[0]) * ab[0] + (Y - a[1]) * ab[1] + (Z - a[2]) * ab[2]) / (ab @ ab), 0, 1)
        d2 = (X - a[0] - t * ab[0]) ** 2 + (Y - a[1] - t * ab[1]) ** 2 + (Z - a[2] - t * ab[2]) ** 2
        return d2 <= self.radius_mm**2


@dataclass(frozen=True)
class PhantomSpec:
    name: str
    tumor_center: tuple[float, float, float]
    tumor_radius_mm: float
    ptv_margin_mm: float = 5.0
    spacing_mm: float = 3.0
    extent_mm: tuple[float, float, float] = (372.0, 762.0, 246.0)  # x, y, z of the grid
    body_semi_axes_xz: tuple[float, float] = (175.0, 115.0)
    thorax_half_length_mm: float = 160.0
    scan_half_length_mm: float = 170.0
    right_lung: Ellipsoid = Ellipsoid((-88.0, 0.0, 5.0), (66.0, 140.0, 80.0))
    left_lung: Ellipsoid = Ellipsoid((88.0, 0.0, 5.0), (62.0, 140.0, 78.0))
    heart: Ellipsoid = Ellipsoid((22.0, -40.0, 25.0), (48.0, 45.0, 42.0))
    esophagus: CylinderY = CylinderY((8.0, -45.0), (8.0, 8.0))
    trachea: CylinderY = CylinderY((0.0, -20.0), (9.0, 9.0), (10.0, 1e9))
    # the proximal bronchial tree, part of "Trachea" (TG-101: trachea and large bronchus):
    # the main bronchi from the carina (y = 10) down and out into each lung
    bronchi: tuple[Tube, ...] = (Tube((0.0, 10.0, -20.0), (-42.0, -12.0, -16.0), 7.0),
                                 Tube((0.0, 10.0, -20.0), (40.0, -18.0, -16.0), 6.0))
    spinal_cord: CylinderY = CylinderY((0.0, -85.0), (6.0, 6.0))
    vertebra: CylinderY = CylinderY((0.0, -80.0), (18.0, 18.0))
    rib_thickness_mm: float = 9.0
    rib_inset_mm: float = 12.0  # ribs' outer surface below the skin
    rib_pitch_mm: float = 25.0  # one rib and one intercostal space along y
    rib_width_mm: float = 12.0
    densities: dict[str, float] = field(default_factory=lambda: {
        "soft": SOFT, "lung": LUNG, "bone": BONE, "air": AIR})
    prescription_gy: float = 60.0

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(round(e / self.spacing_mm)) for e in self.extent_mm)  # type: ignore

    @property
    def origin(self) -> np.ndarray:
        """Centre of voxel (0, 0, 0)."""
        return -np.asarray(self.extent_mm) / 2 + self.spacing_mm / 2


@dataclass(frozen=True)
class Phantom:
    spec: PhantomSpec
    density: np.ndarray  # (nx, ny, nz) g/cc
    masks: dict[str, np.ndarray]  # structure -> boolean (nx, ny, nz), overlaps allowed
    origin: np.ndarray
    spacing: float
    # An imported patient's frame (:mod:`ckboo.planning.dicom_import`); a built phantom has none:
    # the scored length is then ``spec.scan_half_length_mm`` either side of y = 0, the body is
    # centred on x = z = 0, and the DICOM export makes up its own frame of reference.
    scan_y_mm: tuple[float, float] | None = None
    body_center_xz: tuple[float, float] = (0.0, 0.0)
    frame_uid: str | None = None
    patient_position: str = "HFS"

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.density.shape  # type: ignore[return-value]

    def voxel_centers(self) -> np.ndarray:
        idx = np.indices(self.shape).reshape(3, -1).T
        return self.origin + idx * self.spacing

    def exclusive_masks(self) -> dict[str, np.ndarray]:
        """Each voxel in at most one structure, by :data:`STRUCTURE_PRIORITY`."""
        taken = np.zeros(self.shape, dtype=bool)
        out = {}
        for name in STRUCTURE_PRIORITY:
            if name in self.masks:
                m = self.masks[name] & ~taken
                out[name] = m
                taken |= m
        return out

    def in_scan(self) -> np.ndarray:
        """Voxels within the planning-CT length (any tissue)."""
        y = self.origin[1] + self.spacing * np.arange(self.shape[1])
        if self.scan_y_mm is None:
            inside = np.abs(y) <= self.spec.scan_half_length_mm
        else:
            lo, hi = self.scan_y_mm
            inside = (y >= lo - 1e-6) & (y <= hi + 1e-6)
        return np.broadcast_to(inside[None, :, None], self.shape)

    def volume_cc(self, name: str) -> float:
        """The structure's volume within the planning-CT length, as it would be contoured."""
        return float((self.masks[name] & self.in_scan()).sum()) * self.spacing**3 / 1000.0

    @property
    def target_centroid(self) -> np.ndarray:
        return self.voxel_centers()[self.masks["Target"].ravel()].mean(axis=0)


def build_phantom(spec: PhantomSpec) -> Phantom:
    nx, ny, nz = spec.shape
    o = spec.origin
    xs = o[0] + spec.spacing_mm * np.arange(nx)
    ys = o[1] + spec.spacing_mm * np.arange(ny)
    zs = o[2] + spec.spacing_mm * np.arange(nz)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    a, c = spec.body_semi_axes_xz
    body = CylinderY((0.0, 0.0), (a, c)).mask(X, Y, Z)
    # ribs: a banded elliptic shell just under the skin, interrupted along y (intercostal gaps)
    outer = CylinderY((0.0, 0.0), (a - spec.rib_inset_mm, c - spec.rib_inset_mm)).mask(X, Y, Z)
    inner = CylinderY((0.0, 0.0), (a - spec.rib_inset_mm - spec.rib_thickness_mm,
                                   c - spec.rib_inset_mm - spec.rib_thickness_mm)).mask(X, Y, Z)
    bands = np.mod(Y, spec.rib_pitch_mm) < spec.rib_width_mm  # fixed to y = 0, not the grid
    ribs = (outer & ~inner & bands & (-c + 40.0 < Z)  # none on the flat posterior couch side
            & (np.abs(Y) <= spec.thorax_half_length_mm))
    vertebra = spec.vertebra.mask(X, Y, Z) & body
    cord = spec.spinal_cord.mask(X, Y, Z) & body
    heart = spec.heart.mask(X, Y, Z) & body
    eso = spec.esophagus.mask(X, Y, Z) & body
    trachea = spec.trachea.mask(X, Y, Z) & body
    for tube in spec.bronchi:
        trachea |= tube.mask(X, Y, Z) & body
    mediastinum = heart | eso | trachea | vertebra
    rlung = spec.right_lung.mask(X, Y, Z) & inner & ~mediastinum
    llung = spec.left_lung.mask(X, Y, Z) & inner & ~mediastinum
    tc = np.asarray(spec.tumor_center)
    r2 = (X - tc[0]) ** 2 + (Y - tc[1]) ** 2 + (Z - tc[2]) ** 2
    gtv = (r2 <= spec.tumor_radius_mm**2) & body
    ptv = (r2 <= (spec.tumor_radius_mm + spec.ptv_margin_mm) ** 2) & body

    d = spec.densities
    rho = np.zeros(spec.shape)
    rho[body] = d["soft"]
    rho[rlung | llung] = d["lung"]
    rho[trachea] = d["air"]
    rho[ribs | vertebra] = d["bone"]
    rho[gtv] = d["soft"]  # a solid tumour in the lung
    masks = {"Target": ptv, "GTV": gtv, "Right Lung": rlung & ~gtv, "Left Lung": llung & ~gtv,
             "Ribs": ribs, "Heart": heart, "Esophagus": eso, "Spinal Cord": cord,
             "Trachea": trachea, "Body": body}
    return Phantom(spec=spec, density=rho, masks=masks, origin=o, spacing=spec.spacing_mm)
