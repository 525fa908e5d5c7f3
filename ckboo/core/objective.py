"""The one objective evaluator. Every solver, the harness and every test use this function.

Objective (lower is better) of a sequence s_1..s_N of beam nodes, for the path
home -> s_1 -> ... -> s_N (-> home when ``return_home``):

    distance = sum of Euclidean leg lengths / L          (L: largest coordinate extent)
    dose     = sum_b (sum_oar w_oar d_oar[b]) / (w_tar d_tar[b])
    spread   = sum over unordered pairs {a, b} of K / (1 - cos alpha_ab)
    total    = distance + dose + spread,  or +inf when a leg uses a forbidden edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ckboo.core.instance import Instance


class SequenceError(ValueError):
    """A sequence that is not a candidate solution (wrong length, repeats, home, bad index)."""


@dataclass(frozen=True)
class Breakdown:
    """The objective split into its terms, plus the physical arm distance of the same path."""

    distance: float
    dose: float
    spread: float
    total: float
    arm_distance_mm: float
    feasible: bool
    n_nodes: int

    def as_dict(self) -> dict[str, float | bool | int]:
        return asdict(self)


def check_sequence(instance: Instance, sequence: Sequence[int], *, full_length: bool = True
                   ) -> np.ndarray:
    """Return the sequence as an int array, or raise :class:`SequenceError` naming the fault."""
    seq = list(sequence)
    for k, v in enumerate(seq):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise SequenceError(f"{instance.name}: sequence[{k}] = {v!r} is not an integer node")
    arr = np.asarray(seq, dtype=np.int64)
    n = instance.n_nodes
    if full_length and arr.size != instance.n_beams:
        raise SequenceError(
            f"{instance.name}: sequence has {arr.size} beams, the instance asks for "
            f"n_beams = {instance.n_beams}")
    if arr.size == 0:
        raise SequenceError(f"{instance.name}: empty sequence")
    bad = np.flatnonzero((arr < 0) | (arr >= n))
    if bad.size:
        raise SequenceError(f"{instance.name}: sequence[{bad[0]}] = {arr[bad[0]]} is out of range "
                            f"0..{n - 1}")
    if np.any(arr == instance.home):
        raise SequenceError(f"{instance.name}: sequence contains home node {instance.home}")
    if np.unique(arr).size != arr.size:
        vals, counts = np.unique(arr, return_counts=True)
        raise SequenceError(f"{instance.name}: node {int(vals[counts > 1][0])} appears twice")
    return arr


def path_of(instance: Instance, seq: np.ndarray) -> np.ndarray:
    """The full robot path for a beam sequence: home first, and home last when it returns."""
    parts = [[instance.home], seq]
    if instance.return_home:
        parts.append([instance.home])
    return np.concatenate(parts).astype(np.int64)


def evaluate(instance: Instance, sequence: Sequence[int], *, full_length: bool = True) -> Breakdown:
    """Objective breakdown of ``sequence``. ``full_length=False`` admits any number of beams
    (the clinical reference visits all of them), with the same terms."""
    seq = check_sequence(instance, sequence, full_length=full_length)
    path = path_of(instance, seq)
    a, b = path[:-1], path[1:]
    distance = float(instance.dist[a, b].sum())
    arm_mm = float(instance.dist_mm[a, b].sum())
    dose = float(instance.beam_score[seq].sum())
    spread = float(np.triu(instance.spread[np.ix_(seq, seq)], k=1).sum())
    feasible = bool(instance.allowed[a, b].all())
    total = distance + dose + spread if feasible else math.inf
    return Breakdown(distance=distance, dose=dose, spread=spread, total=total,
                     arm_distance_mm=arm_mm, feasible=feasible, n_nodes=int(seq.size))
