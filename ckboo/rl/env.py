"""The beam-orientation MDP (paper 3.5), one instance or a batch of them as tensors, and the
network's view of an instance.

State: the ordered partial trajectory (home first). Action: the next beam, among the unvisited
nodes reachable over an allowed edge (on the last step also allowed back to home when the
instance returns). Reward of a step: -(leg distance + the new beam's dose term + its spread
against the beams already chosen), and the last step also pays the return leg. Paying the spread
incrementally instead of all at the terminal step (the paper's form, ``shaped=False``) is
potential-based with undiscounted returns: every trajectory's return is unchanged, and equals
minus the shared evaluator's total (tested).

The insertion MDP (``insert=True``; a checkpoint's ``model_config`` says which it was trained
on) keeps the action, which beam comes next, and changes where it goes: the beam enters the
partial path between the two consecutive nodes where it lengthens the path least (the path is
closed at every step: back home, or to a free end on open paths), and the step pays that
increase. So the policy decides which beams and in what order of commitment, and cheapest
insertion decides the path's order; the return is again minus the evaluator's total of the
final path (tested). Why: on validation, the shipped append-MDP checkpoint's own beams put in a
locally best order (2-opt and or-opt on the order alone) are 4.9 % above the best known
against its 8.6 %: 3.6 of its 8.6 points are the order, which appending each beam after the
last cannot repair. For the network, rewards are divided by the
instance's typical step cost sigma (:func:`instance_scales`: median nearest-neighbour leg +
median beam score + median nearest-neighbour spread) and multiplied by ``reward_scale``, so
that Q-values have the same size on every instance; a positive factor per instance does not
change which trajectory is best.

What the network sees (:func:`static_features`), and the invariances that follow:

- Coordinates relative to the isocenter in units of L, distances in units of L, cosines between
  beam axes. **Exact:** translating every coordinate (isocenter included), and scaling all of
  them by one factor, leaves every input unchanged.
- No node index anywhere (no positional encoding, ranks computed per value). **Exact:**
  renumbering the nodes (home included) renumbers the decisions and changes nothing else.
- Dose features relative to the instance's own median (log ratio, clipped at e^+-5) and the
  rank of each beam's score; step costs in units of sigma, log-compressed. Scaling every dose by
  c therefore changes only the bounded context below; the policy's response to that (the
  trade-off between travel and dose moves) is **learned** from the training family, which spans
  c = 0.1 to 10.
- Context, bounded: log(median dose / sigma), log(median leg / sigma), log(median spread /
  sigma) (each clipped to [-8, 0] / 4), K as log1p(K / 0.002) / log1p(10), N / 40, N / M and
  return_home; steps left enter the head. How to use them is **learned**.

:class:`BatchEnv` steps many same-size instances at once for training and greedy decoding;
the Gymnasium environment (:mod:`ckboo.rl.gym_env`) steps one instance through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ckboo.core.instance import Instance
from ckboo.core.scales import Scales, instance_scales


@dataclass
class InstanceTensors:
    """The per-instance matrices the agent sees, batch first (costs in float64, so that
    returns match the evaluator to rounding; network inputs in float32)."""

    dist: torch.Tensor  # (B, n, n) scaled distances, inf on forbidden edges
    score: torch.Tensor  # (B, n) dose term per node (0 at home)
    spread: torch.Tensor  # (B, n, n)
    cos: torch.Tensor  # (B, n, n) cosine of the angle between beam axes
    node_feats: torch.Tensor  # (B, n, F) static node features + the instance's context
    home: torch.Tensor  # (B,) long
    n_beams: int
    return_home: torch.Tensor  # (B,) bool
    cost_scale: torch.Tensor  # (B,) float64: the instance's typical step cost (sigma)

    @property
    def batch(self) -> int:
        return int(self.dist.shape[0])

    @property
    def n(self) -> int:
        return int(self.dist.shape[1])


def _log_ratio(x: np.ndarray | float, ref: float, lim: float) -> np.ndarray:
    """log(x / ref), clipped to [-lim, lim] (0 where ref is 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.log(np.maximum(np.asarray(x, dtype=float), 1e-300) / ref) if ref > 0 else np.zeros_like(x)
    return np.clip(np.nan_to_num(r, nan=0.0), -lim, lim)


N_NODE = 6  # x, y, z (from the isocenter, / L), log score ratio, score rank, log target-dose ratio
N_CONTEXT = 7  # log(dose / sigma), log(leg / sigma), log(spread / sigma), K, N / 40, N / M, return
N_STATIC = N_NODE + N_CONTEXT
# the bounds of every static feature (coordinates clipped at 10 L: far beyond any CyberKnife set)
FEATURE_LOW = np.array([-10, -10, -10, -2, 0, -3, -2, -2, -2, 0, 0, 0, 0], dtype=np.float32)
FEATURE_HIGH = np.array([10, 10, 10, 2, 1, 3, 0, 0, 0, 3, 3, 1, 1], dtype=np.float32)


def context_features(inst: Instance, sc: Scales | None = None) -> np.ndarray:
    """The instance's objective parameters and term scales, each bounded (see the docstring)."""
    sc = sc or instance_scales(inst)
    sigma = sc.step
    return np.array([
        _log_ratio(sc.dose, sigma, 8.0) / 4.0, _log_ratio(sc.leg, sigma, 8.0) / 4.0,
        _log_ratio(max(sc.spread, 1e-300), sigma, 8.0) / 4.0,
        min(np.log1p(inst.spread_K / 0.002) / np.log1p(10.0), 3.0),
        min(inst.n_beams / 40.0, 3.0), inst.n_beams / (inst.n_nodes - 1), float(inst.return_home),
    ], dtype=np.float32)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x``, ties sharing the mean of their ranks: scipy.stats.rankdata's default
    (the same values, tested), without importing scipy.stats, which takes 0.8-3 s in every worker
    process that builds a DQN solver."""
    x = np.asarray(x)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    first = np.r_[True, xs[1:] != xs[:-1]]  # where each run of equal values starts
    bounds = np.r_[np.flatnonzero(first), x.size]
    ranks = np.empty(x.size)
    ranks[order] = (0.5 * (bounds[:-1] + 1 + bounds[1:]))[np.cumsum(first) - 1]
    return ranks


def static_features(inst: Instance, sc: Scales | None = None) -> np.ndarray:
    """(n, N_STATIC) network inputs. Every dose feature is relative to the instance's own median
    (log ratio, clipped) or a rank, so no dose value reaches the network on its raw scale; the
    scales themselves enter, bounded, through :func:`context_features`."""
    sc = sc or instance_scales(inst)
    b = inst.beam_nodes
    xyz = np.clip((inst.coords - inst.isocenter) / inst.scale, -10.0, 10.0)
    score = np.zeros(inst.n_nodes)
    score[b] = _log_ratio(inst.beam_score[b], sc.dose, 5.0) / 2.5
    rank = np.zeros(inst.n_nodes)
    rank[b] = (average_ranks(inst.beam_score[b]) - 0.5) / b.size
    tgt_all = inst.dose[inst.target]
    tgt = np.zeros(inst.n_nodes)
    tgt[b] = _log_ratio(tgt_all[b], float(np.median(tgt_all[b])), 3.0)
    node = np.stack([xyz[:, 0], xyz[:, 1], xyz[:, 2], score, rank, tgt], axis=1)
    ctx = np.broadcast_to(context_features(inst, sc), (inst.n_nodes, N_CONTEXT))
    return np.concatenate([node, ctx], axis=1).astype(np.float32)


def stack_instances(insts: list[Instance]) -> InstanceTensors:
    n = {i.n_nodes for i in insts}
    N = {i.n_beams for i in insts}
    if len(n) != 1 or len(N) != 1:
        raise ValueError(f"a batch needs one node count and one n_beams, got {sorted(n)}, {sorted(N)}")
    dist = np.stack([np.where(i.allowed | np.eye(i.n_nodes, dtype=bool), i.dist, np.inf)
                     for i in insts])
    scales = [instance_scales(i) for i in insts]
    return InstanceTensors(
        dist=torch.tensor(dist, dtype=torch.float64),
        score=torch.tensor(np.stack([i.beam_score for i in insts]), dtype=torch.float64),
        spread=torch.tensor(np.stack([i.spread for i in insts]), dtype=torch.float64),
        cos=torch.tensor(np.stack([np.clip(i.directions @ i.directions.T, -1, 1) for i in insts]),
                         dtype=torch.float32),
        node_feats=torch.tensor(np.stack([static_features(i, s) for i, s in zip(insts, scales,
                                                                                strict=True)])),
        home=torch.tensor([i.home for i in insts], dtype=torch.long),
        n_beams=insts[0].n_beams,
        return_home=torch.tensor([i.return_home for i in insts], dtype=torch.bool),
        cost_scale=torch.tensor([s.step for s in scales], dtype=torch.float64),
    )


def end_distances(d: InstanceTensors) -> torch.Tensor:
    """(B, n): from each node to the path's end: back home when the instance returns, else 0."""
    back = d.dist[torch.arange(d.batch), :, d.home]
    return torch.where(d.return_home[:, None], back, torch.zeros_like(back))


def extended_distances(d: InstanceTensors) -> torch.Tensor:
    """(B, n + 1, n + 1): the distances with the path's end as node n (0 from it)."""
    B, n = d.batch, d.n
    dx = torch.zeros(B, n + 1, n + 1, dtype=torch.float64)
    dx[:, :n, :n] = d.dist
    dx[:, :n, n] = end_distances(d)
    return dx


@dataclass
class State:
    """A batch of partial trajectories (each row may be at its own step t).

    ``tour`` is None in the paper's MDP (append each beam after the current one). With the
    insertion MDP it holds each row's partial path (B, N + 2): home, the chosen beams in path
    order, then n (the path's end) padding the rest; an action then enters the path where it
    lengthens it least, so the policy chooses which beams and the cheapest insertion where."""

    d: InstanceTensors
    selected: torch.Tensor  # (B, n) bool, home included
    current: torch.Tensor  # (B,) long (home throughout, with the insertion MDP)
    spread_acc: torch.Tensor  # (B, n) float64: spread of each node against the chosen beams
    t: torch.Tensor  # (B,) long: beams chosen so far
    tour: torch.Tensor | None = None
    dx: torch.Tensor | None = None  # extended_distances(d), shared by a rollout's states

    def insertion(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n) each node's cheapest insertion into the partial path (what it adds to the
        path's length; inf where no allowed pair of legs admits it) and (B, n) the edge index
        it enters at (edge k joins tour[k] and tour[k + 1])."""
        d, tour = self.d, self.tour
        dx = self.dx if self.dx is not None else extended_distances(d)
        B, n = d.batch, d.n
        a, b = tour[:, :-1], tour[:, 1:]
        E = a.shape[1]
        rows_a = dx.gather(1, a[..., None].expand(B, E, n + 1))  # (B, E, n + 1): dx[a_k, :]
        d_ax = rows_a[..., :n].transpose(1, 2)  # (B, n, E)
        d_xb = dx[:, :n, :].gather(2, b[:, None, :].expand(B, n, E))  # (B, n, E)
        base = rows_a.gather(2, b[..., None]).squeeze(-1)  # (B, E)
        ins = d_ax + d_xb - base[:, None, :]
        valid = torch.arange(E)[None, :] <= self.t[:, None]  # edges of the partial path
        ins = ins.masked_fill(~valid[:, None, :], float("inf"))
        cost, pos = ins.min(dim=2)
        return cost.clamp(min=0.0), pos

    def step_costs(self, insertion: torch.Tensor | None = None) -> torch.Tensor:
        """(B, n): the objective each candidate adds now (inf where not allowed). ``insertion``:
        this state's ``insertion()[0]``, where the caller has it already."""
        d = self.d
        if self.tour is not None:
            ins = self.insertion()[0] if insertion is None else insertion
            return ins + d.score + self.spread_acc
        ar = torch.arange(d.batch)
        cost = d.dist[ar, self.current] + d.score + self.spread_acc
        last = (self.t == d.n_beams - 1) & d.return_home
        back = d.dist[ar, :, d.home]
        return cost + torch.where(last[:, None], back, torch.zeros_like(back))

    def action_mask(self) -> torch.Tensor:
        return ~self.selected & torch.isfinite(self.step_costs())

    @classmethod
    def from_prefixes(cls, d: InstanceTensors, prefix: torch.Tensor, t: torch.Tensor,
                      insert: bool = False) -> State:
        """States after the first t[b] beams of prefix[b] (replay sampling; with ``insert``,
        the actions are replayed into the path one by one)."""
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
        if not insert:
            last = prefix[ar, (t - 1).clamp(min=0)]
            current = torch.where(t > 0, last, d.home)
            return cls(d, selected, current, spread_acc, t.clone())
        dx = extended_distances(d)
        tour = empty_tour(d)
        rows = ar[:, None]
        edges = torch.arange(tour.shape[1] - 1)[None, :]
        for k in range(int(t.max()) if t.numel() else 0):
            # the one node each row enters now: the same sums, in the same order, as insertion()
            a, b, x = tour[:, :-1], tour[:, 1:], prefix[:, k:k + 1]
            ins = dx[rows, a, x] + dx[rows, x, b] - dx[rows, a, b]
            pos = ins.masked_fill(edges > k, float("inf")).min(dim=1).indices
            tour = torch.where((k < t)[:, None], inserted(tour, pos, x[:, 0]), tour)
        return cls(d, selected, d.home.clone(), spread_acc, t.clone(), tour, dx)


def empty_tour(d: InstanceTensors) -> torch.Tensor:
    """(B, N + 2): home, then the path's end (n) everywhere else."""
    tour = torch.full((d.batch, d.n_beams + 2), d.n, dtype=torch.long)
    tour[:, 0] = d.home
    return tour


def inserted(tour: torch.Tensor, edge: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Each row's tour with x[b] entered on edge[b] (after position edge[b])."""
    idx = torch.arange(tour.shape[1])[None, :]
    shifted = torch.cat([tour[:, :1], tour[:, :-1]], dim=1)
    e = edge[:, None]
    return torch.where(idx <= e, tour, torch.where(idx == e + 1, x[:, None], shifted))


class BatchEnv:
    """B same-size instances stepped together; all state is tensors. ``insert`` selects the
    insertion MDP (:class:`State`); ``sequence`` always holds the actions in the order taken,
    :meth:`paths` the beam sequences they make."""

    def __init__(self, data: InstanceTensors, reward_scale: float = 1.0, shaped: bool = True,
                 normalized: bool = True, insert: bool = False):
        self.d = data
        self.reward_scale = reward_scale
        self.shaped = shaped
        self.insert = insert
        self._dx = extended_distances(data) if insert else None
        # rewards in units of each instance's typical step cost (what the network learns in)
        self._unit = reward_scale / data.cost_scale if normalized else torch.full_like(
            data.cost_scale, reward_scale)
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
        self.tour = empty_tour(self.d) if self.insert else None

    @property
    def done(self) -> bool:
        return self.t >= self.d.n_beams

    def state(self) -> State:
        t = torch.full((self.d.batch,), self.t, dtype=torch.long)
        return State(self.d, self.selected, self.current, self.spread_acc, t, self.tour, self._dx)

    def step_costs(self) -> torch.Tensor:
        return self.state().step_costs()

    def action_mask(self) -> torch.Tensor:
        return self.state().action_mask()

    def paths(self) -> list[list[int]]:
        """Each row's beam sequence so far: the actions in order, or the path they built."""
        if self.tour is None:
            return [row[:self.t].tolist() for row in self.sequence]
        return [row[1:1 + self.t].tolist() for row in self.tour]

    def step(self, action: torch.Tensor) -> torch.Tensor:
        """Apply one action per instance; returns the scaled rewards (B,)."""
        ar = torch.arange(self.d.batch)
        state = self.state()
        if self.insert:  # the insertion once: for the check, the reward and where it goes
            ins, pos = state.insertion()
        cost = state.step_costs(ins if self.insert else None)
        if not bool((~self.selected[ar, action] & torch.isfinite(cost[ar, action])).all()):
            raise ValueError("an action picks a visited node or crosses a forbidden edge")
        last = self.t == self.d.n_beams - 1
        spread_inc = self.spread_acc[ar, action]
        if self.insert:
            r = ins[ar, action] + self.d.score[ar, action]
            self.tour = inserted(self.tour, pos[ar, action], action)
        else:
            r = self.d.dist[ar, self.current, action] + self.d.score[ar, action]
        if self.shaped:
            r = r + spread_inc
        self.spread_acc = self.spread_acc + self.d.spread[ar, action]
        self.sequence[:, self.t] = action
        self.selected[ar, action] = True
        if not self.insert:
            self.current = action
        self.t += 1
        if last:
            if not self.shaped:  # the paper's form: all of the spread at the terminal step
                seq = self.sequence
                pair = self.d.spread[ar[:, None, None], seq[:, :, None], seq[:, None, :]]
                r = r + torch.triu(pair, diagonal=1).sum(dim=(1, 2))
            if not self.insert:  # the insertion MDP's path is closed at every step
                back = self.d.dist[ar, action, self.d.home]
                r = r + torch.where(self.d.return_home, back, torch.zeros_like(back))
        return -r * self._unit
