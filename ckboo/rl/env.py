"""The beam-orientation MDP (paper 3.5), one instance or a batch of them as tensors.

State: the ordered partial trajectory (home first). Action: the next beam, among the unvisited
nodes reachable over an allowed edge (on the last step also allowed back to home when the
instance returns). Reward of a step: -(leg distance + the new beam's dose term + its spread
against the beams already chosen), and the last step also pays the return leg. Paying the spread
incrementally instead of all at the terminal step (the paper's form, ``shaped=False``) is
potential-based with undiscounted returns: every trajectory's return is unchanged, and equals
minus the shared evaluator's total (tested). Rewards are multiplied by ``reward_scale`` to keep
them near zero for the network (the paper's gamma).

:class:`BooEnv` is the Gymnasium-style single-instance interface (``reset``/``step``, action
mask, seedable); :class:`BatchEnv` steps many same-size instances at once for training and
greedy decoding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ckboo.instance import Instance


@dataclass
class InstanceTensors:
    """The per-instance matrices the agent sees, batch first (costs in float64, so that
    returns match the evaluator to rounding; network inputs in float32)."""

    dist: torch.Tensor  # (B, n, n) scaled distances, inf on forbidden edges
    score: torch.Tensor  # (B, n) dose term per node (0 at home)
    spread: torch.Tensor  # (B, n, n)
    cos: torch.Tensor  # (B, n, n) cosine of the angle between beam axes
    node_feats: torch.Tensor  # (B, n, F) static node features
    home: torch.Tensor  # (B,) long
    n_beams: int
    return_home: torch.Tensor  # (B,) bool

    @property
    def batch(self) -> int:
        return int(self.dist.shape[0])

    @property
    def n(self) -> int:
        return int(self.dist.shape[1])


N_STATIC = 6  # x, y, z (normalized), OAR dose, target dose, dose ratio


def static_features(inst: Instance) -> np.ndarray:
    xyz = (inst.coords - inst.isocenter) / inst.scale
    oar = sum(inst.structures[o].weight * inst.dose[o] for o in inst.oars)
    tgt = inst.dose[inst.target]
    f = np.stack([xyz[:, 0], xyz[:, 1], xyz[:, 2], oar / (tgt.mean() + 1e-12),
                  tgt / (tgt.mean() + 1e-12), inst.beam_score], axis=1)
    f[inst.home, 3:] = 0.0
    return f.astype(np.float32)


def stack_instances(insts: list[Instance]) -> InstanceTensors:
    n = {i.n_nodes for i in insts}
    N = {i.n_beams for i in insts}
    if len(n) != 1 or len(N) != 1:
        raise ValueError(f"a batch needs one node count and one n_beams, got {sorted(n)}, {sorted(N)}")
    dist = np.stack([np.where(i.allowed | np.eye(i.n_nodes, dtype=bool), i.dist, np.inf)
                     for i in insts])
    return InstanceTensors(
        dist=torch.tensor(dist, dtype=torch.float64),
        score=torch.tensor(np.stack([i.beam_score for i in insts]), dtype=torch.float64),
        spread=torch.tensor(np.stack([i.spread for i in insts]), dtype=torch.float64),
        cos=torch.tensor(np.stack([np.clip(i.directions @ i.directions.T, -1, 1) for i in insts]),
                         dtype=torch.float32),
        node_feats=torch.tensor(np.stack([static_features(i) for i in insts])),
        home=torch.tensor([i.home for i in insts], dtype=torch.long),
        n_beams=insts[0].n_beams,
        return_home=torch.tensor([i.return_home for i in insts], dtype=torch.bool),
    )


@dataclass
class State:
    """A batch of partial trajectories (each row may be at its own step t)."""

    d: InstanceTensors
    selected: torch.Tensor  # (B, n) bool, home included
    current: torch.Tensor  # (B,) long
    spread_acc: torch.Tensor  # (B, n) float64: spread of each node against the chosen beams
    t: torch.Tensor  # (B,) long: beams chosen so far

    def step_costs(self) -> torch.Tensor:
        """(B, n): the objective each candidate adds now (inf where not allowed)."""
        d = self.d
        ar = torch.arange(d.batch)
        cost = d.dist[ar, self.current] + d.score + self.spread_acc
        last = (self.t == d.n_beams - 1) & d.return_home
        back = d.dist[ar, :, d.home]
        return cost + torch.where(last[:, None], back, torch.zeros_like(back))

    def action_mask(self) -> torch.Tensor:
        return ~self.selected & torch.isfinite(self.step_costs())

    @classmethod
    def from_prefixes(cls, d: InstanceTensors, prefix: torch.Tensor, t: torch.Tensor) -> State:
        """States after the first t[b] beams of prefix[b] (replay sampling)."""
        B, n = d.batch, d.n
        ar = torch.arange(B)
        valid = torch.arange(prefix.shape[1])[None, :] < t[:, None]
        selected = torch.zeros(B, n, dtype=torch.bool)
        selected[ar, d.home] = True
        rows = ar[:, None].expand_as(prefix)[valid]
        selected[rows, prefix[valid]] = True
        chosen = selected.clone()
        chosen[ar, d.home] = False
        spread_acc = torch.bmm(d.spread, chosen.double()[..., None]).squeeze(-1)
        last = prefix[ar, (t - 1).clamp(min=0)]
        current = torch.where(t > 0, last, d.home)
        return cls(d, selected, current, spread_acc, t.clone())


class BatchEnv:
    """B same-size instances stepped together; all state is tensors."""

    def __init__(self, data: InstanceTensors, reward_scale: float = 1.0, shaped: bool = True):
        self.d = data
        self.reward_scale = reward_scale
        self.shaped = shaped
        self.reset()

    def reset(self) -> None:
        B, n = self.d.batch, self.d.n
        ar = torch.arange(B)
        self.selected = torch.zeros(B, n, dtype=torch.bool)
        self.selected[ar, self.d.home] = True  # home is visited, never a beam
        self.current = self.d.home.clone()
        self.t = 0
        self.sequence = torch.zeros(B, self.d.n_beams, dtype=torch.long)
        self.spread_acc = torch.zeros(B, n, dtype=torch.float64)  # sum of spread against the chosen beams

    @property
    def done(self) -> bool:
        return self.t >= self.d.n_beams

    def state(self) -> State:
        t = torch.full((self.d.batch,), self.t, dtype=torch.long)
        return State(self.d, self.selected, self.current, self.spread_acc, t)

    def step_costs(self) -> torch.Tensor:
        return self.state().step_costs()

    def action_mask(self) -> torch.Tensor:
        return self.state().action_mask()

    def step(self, action: torch.Tensor) -> torch.Tensor:
        """Apply one action per instance; returns the scaled rewards (B,)."""
        ar = torch.arange(self.d.batch)
        mask = self.action_mask()
        if not bool(mask[ar, action].all()):
            raise ValueError("an action picks a visited node or crosses a forbidden edge")
        last = self.t == self.d.n_beams - 1
        leg = self.d.dist[ar, self.current, action]
        spread_inc = self.spread_acc[ar, action]
        r = leg + self.d.score[ar, action]
        if self.shaped:
            r = r + spread_inc
        self.spread_acc = self.spread_acc + self.d.spread[ar, action]
        self.sequence[:, self.t] = action
        self.selected[ar, action] = True
        self.current = action
        self.t += 1
        if last:
            if not self.shaped:  # the paper's form: all of the spread at the terminal step
                seq = self.sequence
                pair = self.d.spread[ar[:, None, None], seq[:, :, None], seq[:, None, :]]
                r = r + torch.triu(pair, diagonal=1).sum(dim=(1, 2))
            back = self.d.dist[ar, action, self.d.home]
            r = r + torch.where(self.d.return_home, back, torch.zeros_like(back))
        return -r * self.reward_scale


class BooEnv:
    """Gymnasium-style interface on one instance: ``reset(seed) -> obs, info``,
    ``step(a) -> obs, reward, terminated, truncated, info``; ``info['action_mask']``."""

    def __init__(self, instance: Instance, reward_scale: float = 1.0, shaped: bool = True):
        self.instance = instance
        self._env = BatchEnv(stack_instances([instance]), reward_scale, shaped)
        self.np_random = np.random.default_rng()

    def _obs(self) -> dict:
        return {"sequence": self._env.sequence[0, :self._env.t].tolist(),
                "current": int(self._env.current[0])}

    def _info(self) -> dict:
        return {"action_mask": self._env.action_mask()[0].numpy()}

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        self._env.reset()
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        r = float(self._env.step(torch.tensor([int(action)]))[0])
        return self._obs(), r, self._env.done, False, self._info()

    def sample_action(self) -> int:
        return int(self.np_random.choice(np.flatnonzero(self._info()["action_mask"])))
