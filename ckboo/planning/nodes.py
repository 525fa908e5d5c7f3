"""CyberKnife node sets: quasi-uniform beam nodes on the reachable part of an 800 mm sphere.

The robot places the linac on a sphere of 800 mm source-axis distance around the target
centroid; nothing comes from below the couch. Nodes are a spherical Fibonacci lattice restricted
to the cap with elevation >= ``min_elevation_deg`` (equal-area steps in z, golden-angle steps in
azimuth), so any count is exact and the set is deterministic. Home (the perch) sits off the
sphere. The clinical order walks rings of equal elevation, alternating direction ring by ring,
as the manufacturer's fixed paths do.

The robot's workspace (:class:`Workspace`): the linac must not touch the patient, who goes on
beyond the scanned thorax (head and abdomen, legs). A node is kept when the beam axis from the
source to the collimator face, ``face_mm`` from the isocenter (the head's front, an assumption:
280 mm in front of the source), stays ``clearance_mm`` outside the body's elliptic cylinder
extended indefinitely along the patient. So low nodes towards the head or the feet go, and
every kept beam enters through the body's side, never through an end of the scanned length.
The lattice is grown until exactly the wanted number of nodes survive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class Workspace:
    body_semi_axes_xz: tuple[float, float]  # the body's cross-section
    clearance_mm: float = 50.0
    face_mm: float = 520.0
    center_xz: tuple[float, float] = (0.0, 0.0)  # the cross-section's centre (x, z)

    def reachable(self, isocenter: np.ndarray, directions: np.ndarray, sad_mm: float) -> np.ndarray:
        a, c = (s + self.clearance_mm for s in self.body_semi_axes_xz)
        cx, cz = self.center_xz
        ok = np.ones(directions.shape[0], dtype=bool)
        for s in np.linspace(self.face_mm, sad_mm, 8):
            p = isocenter + s * directions
            ok &= ((p[:, 0] - cx) / a) ** 2 + ((p[:, 2] - cz) / c) ** 2 > 1.0
        return ok


@dataclass(frozen=True)
class NodeSet:
    coords: np.ndarray  # (n + 1, 3): home first, then the beam nodes
    home: int
    clinical_order: list[int]


def cap_directions(n: int, min_elevation_deg: float = 5.0, phase: float = 0.0) -> np.ndarray:
    zmin = np.sin(np.radians(min_elevation_deg))
    k = np.arange(n)
    z = zmin + (1.0 - zmin) * (k + 0.5) / n
    phi = phase + k * GOLDEN_ANGLE
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def ring_serpentine(directions: np.ndarray, n_rings: int | None = None) -> list[int]:
    """Indices into ``directions``: elevation rings low to high, azimuth alternating."""
    n = directions.shape[0]
    n_rings = n_rings or max(1, int(round(np.sqrt(n / 2))))
    elev = np.arcsin(np.clip(directions[:, 2], -1, 1))
    az = np.arctan2(directions[:, 1], directions[:, 0])
    edges = np.quantile(elev, np.linspace(0, 1, n_rings + 1))
    ring = np.clip(np.searchsorted(edges, elev, side="right") - 1, 0, n_rings - 1)
    order: list[int] = []
    for r in range(n_rings):
        members = np.flatnonzero(ring == r)
        idx = members[np.argsort(az[members], kind="stable")]
        order.extend((idx[::-1] if r % 2 else idx).tolist())
    return order


def workspace_directions(isocenter: np.ndarray, n: int, min_elevation_deg: float, phase: float,
                         workspace: Workspace, sad_mm: float) -> np.ndarray:
    """Exactly ``n`` reachable lattice directions: the smallest lattice with n reachable ones
    (or, when the count jumps past n, the first lattice above it, its lowest extras dropped)."""
    for m in range(n, 20 * n):
        dirs = cap_directions(m, min_elevation_deg, phase)
        dirs = dirs[workspace.reachable(isocenter, dirs, sad_mm)]
        if dirs.shape[0] >= n:
            keep = np.sort(np.argsort(-dirs[:, 2], kind="stable")[:n])
            return dirs[keep]
    raise ValueError(f"the workspace leaves fewer than {n} nodes")


def cyberknife_nodes(isocenter: np.ndarray, n_beams: int, *, sad_mm: float = 800.0,
                     min_elevation_deg: float = 5.0, phase: float = 0.0,
                     home_radius_mm: float = 1200.0, workspace: Workspace | None = None
                     ) -> NodeSet:
    """``n_beams`` beam nodes around ``isocenter`` plus a perch (node 0) above the feet."""
    if workspace is None:
        dirs = cap_directions(n_beams, min_elevation_deg, phase)
    else:
        dirs = workspace_directions(isocenter, n_beams, min_elevation_deg, phase, workspace,
                                    sad_mm)
    # patient axes: x left, y superior, z anterior (up, away from the couch)
    beams = isocenter + sad_mm * dirs
    home_dir = np.array([0.0, -np.cos(np.radians(40.0)), np.sin(np.radians(40.0))])
    home = isocenter + home_radius_mm * home_dir
    order = [i + 1 for i in ring_serpentine(dirs)]
    return NodeSet(coords=np.vstack([home, beams]), home=0, clinical_order=order)
