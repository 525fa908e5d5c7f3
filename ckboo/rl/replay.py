"""Prioritized experience replay (Schaul et al. 2016): proportional priorities in a sum tree.

P(i) = p_i^alpha / sum_k p_k^alpha, p_i = |TD error| + eps; importance-sampling weights
w_i = (N P(i))^-beta / max_j w_j, with beta annealed to 1 by the trainer.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    def __init__(self, capacity: int):
        self.capacity = 1 << int(np.ceil(np.log2(max(capacity, 2))))
        self.tree = np.zeros(2 * self.capacity)

    def update(self, idx: np.ndarray, value: np.ndarray) -> None:
        pos = np.asarray(idx) + self.capacity
        for p, v in zip(pos.tolist(), np.asarray(value, dtype=float).tolist(), strict=True):
            self.tree[p] = v
            p //= 2
            while p >= 1:
                self.tree[p] = self.tree[2 * p] + self.tree[2 * p + 1]
                p //= 2

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def find(self, mass: np.ndarray) -> np.ndarray:
        """Leaf index whose prefix-sum interval contains each mass."""
        idx = np.ones(mass.size, dtype=np.int64)
        m = mass.astype(float).copy()
        while idx[0] < self.capacity:
            left = 2 * idx
            go_right = m > self.tree[left]
            m = np.where(go_right, m - self.tree[left], m)
            idx = np.where(go_right, left + 1, left)
        return idx - self.capacity


class PrioritizedReplay:
    """A ring of transitions (any fields, as numpy arrays) with proportional priorities."""

    def __init__(self, capacity: int, fields: dict[str, tuple[tuple[int, ...], np.dtype]],
                 alpha: float = 0.6, eps: float = 1e-4):
        self.capacity = capacity
        self.alpha, self.eps = alpha, eps
        self.data = {k: np.zeros((capacity, *shape), dtype=dt) for k, (shape, dt) in fields.items()}
        self.tree = SumTree(capacity)
        self.size = 0
        self.pos = 0
        self.max_priority = 1.0

    def add(self, **batch: np.ndarray) -> None:
        n = len(next(iter(batch.values())))
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in batch.items():
            self.data[k][idx] = v
        self.tree.update(idx, np.full(n, self.max_priority ** self.alpha))
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, batch: int, beta: float
               ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
        total = self.tree.total
        seg = total / batch
        mass = (np.arange(batch) + rng.random(batch)) * seg  # stratified
        idx = np.clip(self.tree.find(np.minimum(mass, total * (1 - 1e-12))), 0, self.size - 1)
        p = self.tree.tree[idx + self.tree.capacity] / total
        w = (self.size * np.maximum(p, 1e-12)) ** (-beta)
        return idx, {k: v[idx] for k, v in self.data.items()}, (w / w.max()).astype(np.float32)

    def update_priorities(self, idx: np.ndarray, td: np.ndarray) -> None:
        pr = np.abs(td) + self.eps
        self.max_priority = max(self.max_priority, float(pr.max()))
        self.tree.update(idx, pr ** self.alpha)
