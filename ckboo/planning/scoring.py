"""Which voxels the dose matrix scores, and how much volume each of its rows stands for.

The dose is scored over the planning-CT length (``PhantomSpec.scan_half_length_mm`` either side
of the thorax's middle), at two resolutions:

- every voxel (3 mm) within ``fine_margin_mm`` of the PTV, where the dose and its gradients
  are, and where every constraint that can bind lives (the PTV, the organs it abuts);
- one voxel per 2 x 2 x 2 block elsewhere (6 mm), standing for the block's scanned voxels.

A row's ``volume`` is the number of 3 mm voxels it stands for (1 or up to 8); every dose-volume
metric, FMO term and beam feature weights rows by it, so the volumes stay right. A coarse row
belongs to the structures of the voxel that represents it. This keeps the dose matrix to about a
sixth of the rows of a full 3 mm grid of the scanned body; ``scripts/bench_scoring.py`` measures
what it changes in the plan metrics against the full grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ckboo.planning.phantom import Phantom

FINE_MARGIN_MM = 40.0
# a coarse block's representative: the first of its voxels, in this order, that is scanned
_BLOCK_ORDER = ((0, 0, 0), (1, 1, 1), (1, 0, 0), (0, 1, 1), (0, 1, 0), (1, 0, 1), (0, 0, 1),
                (1, 1, 0))


@dataclass(frozen=True)
class DoseRows:
    voxel_index: np.ndarray  # flat (C order) phantom index of each row's voxel, ascending
    volume: np.ndarray  # 3 mm voxels each row stands for (float64)
    voxel_row: np.ndarray  # per phantom voxel: the row holding its dose, -1 if not scanned


def scanned(phantom: Phantom) -> np.ndarray:
    """Body voxels within the planning-CT length."""
    return phantom.masks["Body"] & phantom.in_scan()


def fine_region(phantom: Phantom, margin_mm: float) -> np.ndarray:
    """Voxels within ``margin_mm`` of the PTV sphere."""
    spec = phantom.spec
    axes = [phantom.origin[k] + phantom.spacing * np.arange(phantom.shape[k]) for k in range(3)]
    r = spec.tumor_radius_mm + spec.ptv_margin_mm + margin_mm
    c = spec.tumor_center
    d2 = ((axes[0] - c[0]) ** 2)[:, None, None] + ((axes[1] - c[1]) ** 2)[None, :, None] \
        + ((axes[2] - c[2]) ** 2)[None, None, :]
    return d2 <= r * r


def dose_rows(phantom: Phantom, fine_margin_mm: float = FINE_MARGIN_MM) -> DoseRows:
    scan = scanned(phantom)
    fine = fine_region(phantom, fine_margin_mm)
    shape = scan.shape
    blocks = tuple((n + 1) // 2 for n in shape)
    I, J, K = np.nonzero(scan)  # noqa: E741 - voxel indices along x, y, z
    flat = np.ravel_multi_index((I, J, K), shape)
    bflat = np.ravel_multi_index((I // 2, J // 2, K // 2), blocks)
    fine_block = np.zeros(int(np.prod(blocks)), dtype=bool)
    fine_block[bflat[fine[I, J, K]]] = True
    # a coarse block's representative: its first scanned voxel in _BLOCK_ORDER
    rank = np.zeros(flat.size, dtype=np.int64)
    for k, o in enumerate(_BLOCK_ORDER):
        rank[(o[0] == I % 2) & (o[1] == J % 2) & (o[2] == K % 2)] = k
    order = np.lexsort((rank, bflat))
    first = np.r_[True, bflat[order][1:] != bflat[order][:-1]]
    rep_of_block = np.full(fine_block.size, -1, dtype=np.int64)
    rep_of_block[bflat[order][first]] = flat[order][first]
    is_fine = fine_block[bflat]
    holder = np.where(is_fine, flat, rep_of_block[bflat])  # the voxel whose row holds the dose
    voxel_index, volume = np.unique(holder, return_counts=True)
    pos = np.full(scan.size, -1, dtype=np.int32)
    pos[voxel_index] = np.arange(voxel_index.size, dtype=np.int32)
    voxel_row = np.full(scan.size, -1, dtype=np.int32)
    voxel_row[flat] = pos[holder]
    return DoseRows(voxel_index=voxel_index, volume=volume.astype(np.float64),
                    voxel_row=voxel_row.reshape(shape))
