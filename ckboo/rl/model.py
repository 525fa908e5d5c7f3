"""Q-network: a graph-attention encoder over the complete instance graph and a per-node Q head.

Encoder (paper 3.3, 3.7): node features = static (coordinates from the isocenter in units of L,
dose features relative to the instance's median, the instance's bounded context; see
:mod:`ckboo.rl.env`) + dynamic flags (selected, current, home), embedded and passed through
transformer-style blocks whose multi-head attention over all node pairs carries the edge
information as an additive bias per head (a learned mix of the scaled distance and the cosine
of the angle between beam axes). Dense attention on the complete graph: on 2 CPU cores it is
one batched matmul per head, far cheaper than sparse message passing over 10^4 edges.

Head (paper 3.7): for every candidate node, an MLP with hidden layers 128-64-32, ReLU and no
output activation reads the candidate's embedding with the state context (current node's
embedding, mean embedding of the chosen beams, graph mean) and the candidate's step features
(distance from the current node, dose term, spread increment, return leg on the last step,
steps left; in the insertion MDP the path's cheapest increase replaces the first and the
return leg is 0, the path being closed throughout); a state-value MLP on the context adds the
part shared by all actions (the cost of the remaining steps, dueling-style). With ``residual`` the output is
Q = -reward_scale x (greedy step cost / sigma) + V(s) + f(s, a), the last layer of f starting
at zero, sigma the instance's typical step cost: training starts from the greedy policy and only
has to learn the look-ahead, and the bound on f means the same share of a step on every scale.
No positional encoding anywhere: the network is equivariant to renumbering the nodes.
Linear layers use Xavier-uniform initialization with gain sqrt(2) (paper 4.3).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ckboo.rl.env import N_STATIC, InstanceTensors, State

_FAR = 1e3  # log1p-compressed step features are clipped at this many typical step costs


def _unit(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """A cost in units of the instance's typical step cost, log-compressed and bounded."""
    return torch.log1p(torch.nan_to_num(x / sigma, posinf=_FAR).clamp(0.0, _FAR)).float()


def _mlp(x: torch.Tensor, layers) -> torch.Tensor:
    """Linear and ReLU modules applied in turn, called functionally: the same kernels as calling
    the modules, without nn.Module's per-call dispatch (~7 % of a greedy rollout)."""
    for layer in layers:
        x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else torch.relu(x)
    return x


@dataclass(frozen=True)
class StaticInputs:
    """What a rollout's states share, computed once per rollout instead of once per step
    (a greedy rollout is 25 small forward passes, so per-step work that does not change is a
    measurable share of its time). The same values the per-step path computes, bit for bit."""

    bias: torch.Tensor  # (B, heads, n, n) attention bias from the edges
    home: torch.Tensor  # (B, n) one-hot of the home node
    score: torch.Tensor  # (B, n) the dose term in step-cost units
    back: torch.Tensor  # (B, n) the return leg to home in step-cost units


@dataclass(frozen=True)
class ModelConfig:
    dim: int = 128
    heads: int = 8
    layers: int = 2
    ffn: int = 256
    hidden: tuple[int, int, int] = (128, 64, 32)
    residual: bool = True
    reward_scale: float = 0.05  # per unit of the instance's typical step cost (sigma)
    correction: float = 0.05  # |f| <= correction (scaled reward units, about one step cost)
    insert: bool = False  # the insertion MDP (ckboo.rl.env.State): trained and decoded with it

    def as_dict(self) -> dict:
        return asdict(self)


class AttentionBlock(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(), nn.Linear(ffn, dim))

    def forward(self, h: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        # functional calls on the modules' own parameters (see _mlp)
        B, n, d = h.shape
        n1, n2 = self.norm1, self.norm2
        x = F.layer_norm(h, n1.normalized_shape, n1.weight, n1.bias, n1.eps)
        q, k, v = F.linear(x, self.qkv.weight, self.qkv.bias).view(
            B, n, 3, self.heads, d // self.heads).unbind(2)
        a = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                           attn_mask=bias)
        h = h + F.linear(a.transpose(1, 2).reshape(B, n, d), self.out.weight, self.out.bias)
        x = F.layer_norm(h, n2.normalized_shape, n2.weight, n2.bias, n2.eps)
        return h + _mlp(x, self.ff)


class QNetwork(nn.Module):
    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Linear(N_STATIC + 3, cfg.dim)
        self.edge = nn.Linear(2, cfg.heads)
        self.blocks = nn.ModuleList(AttentionBlock(cfg.dim, cfg.heads, cfg.ffn)
                                    for _ in range(cfg.layers))
        h1, h2, h3 = cfg.hidden
        self.head = nn.Sequential(nn.Linear(4 * cfg.dim + 5, h1), nn.ReLU(), nn.Linear(h1, h2),
                                  nn.ReLU(), nn.Linear(h2, h3), nn.ReLU(), nn.Linear(h3, 1))
        # state value: the part of Q shared by all actions (the cost of the remaining steps),
        # so that the per-action head only has to learn differences between actions
        self.value = nn.Sequential(nn.Linear(3 * cfg.dim + 1, h2), nn.ReLU(), nn.Linear(h2, 1))
        gain = math.sqrt(2.0)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight, gain=gain)
                nn.init.zeros_(m.bias)
        if cfg.residual:
            nn.init.zeros_(self.head[-1].weight)

    def _head(self, h: torch.Tensor, ctx: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """head([h, ctx, step]) with the first layer split by input: the context's share is
        computed once per state instead of once per node (the same function, 2x cheaper)."""
        first = self.head[0]
        dim = h.shape[-1]
        w = first.weight
        z = (F.linear(h, w[:, :dim]) + F.linear(ctx, w[:, dim:dim + ctx.shape[-1]], first.bias)[:, None, :]
             + F.linear(step, w[:, dim + ctx.shape[-1]:]))
        return _mlp(z, itertools.islice(self.head, 1, None)).squeeze(-1)

    def edge_bias(self, d) -> torch.Tensor:
        """(B, heads, n, n) attention bias from the instance's edges (static: a rollout reuses it).
        Made contiguous once here: the attention kernel copies a strided mask on every call,
        which was a tenth of a greedy rollout's time (the same values either way)."""
        dist = torch.nan_to_num(d.dist.float(), posinf=2.0).clamp(max=2.0)
        return self.edge(torch.stack([dist, d.cos], dim=-1)).permute(0, 3, 1, 2).contiguous()

    def static_inputs(self, d: InstanceTensors) -> StaticInputs:
        """The inputs that stay fixed over a rollout of these instances."""
        B, n = d.batch, d.n
        ar = torch.arange(B)
        home = torch.zeros(B, n)
        home[ar, d.home] = 1.0
        sigma = d.cost_scale[:, None]
        return StaticInputs(bias=self.edge_bias(d), home=home, score=_unit(d.score, sigma),
                            back=_unit(d.dist[ar, :, d.home], sigma))

    def forward(self, env: State, static: StaticInputs | None = None) -> torch.Tensor:
        """Q-values (B, n) of the states; -inf on masked actions. ``static``: this batch's
        :meth:`static_inputs`, where a rollout has it already."""
        d = env.d
        B, n = d.batch, d.n
        ar = torch.arange(B)
        if static is None:
            static = self.static_inputs(d)
        cur = torch.zeros(B, n)
        cur[ar, env.current] = 1.0
        x = torch.cat([d.node_feats, env.selected.float()[..., None], cur[..., None],
                       static.home[..., None]], dim=-1)
        h = F.linear(x, self.embed.weight, self.embed.bias)
        for blk in self.blocks:
            h = blk(h, static.bias)
        chosen = (env.selected & (torch.arange(n)[None, :] != d.home[:, None])).float()
        n_chosen = chosen.sum(1, keepdim=True).clamp(min=1.0)
        ctx = torch.cat([h[ar, env.current], (chosen[..., None] * h).sum(1) / n_chosen,
                         h.mean(1)], dim=-1)
        # step features in units of the instance's typical step cost, log-compressed: a heavy
        # tail or a large scale never reaches the network as a raw value far outside training
        sigma = d.cost_scale[:, None]
        ins = env.insertion()[0] if env.tour is not None else None
        cost = (env.step_costs() if ins is None else ins + d.score + env.spread_acc) / sigma
        finite = torch.isfinite(cost)
        allowed = ~env.selected & finite  # = env.action_mask(), without computing the costs twice
        last = ((env.t == d.n_beams - 1) & d.return_home).float()[:, None]
        if env.tour is None:  # the leg from the current node, and the return leg at the end
            travel, back = _unit(d.dist[ar, env.current], sigma), static.back * last
        else:  # what entering the path adds to its length (the path is closed throughout)
            travel, back = _unit(ins, sigma), torch.zeros(B, n)
        step = torch.stack([
            travel, static.score, _unit(env.spread_acc, sigma), back,
            ((d.n_beams - env.t).float() / d.n_beams)[:, None].expand(B, n)], dim=-1)
        steps_left = ((d.n_beams - env.t).float() / d.n_beams)[:, None]
        f = self._head(h, ctx, step)
        if self.cfg.residual:  # a bounded correction of the greedy step cost
            f = self.cfg.correction * torch.tanh(f / self.cfg.correction)
        q = f + _mlp(torch.cat([ctx, steps_left], dim=-1), self.value)
        if self.cfg.residual:
            q = q - self.cfg.reward_scale * torch.where(finite, cost, torch.zeros_like(cost)).float()
        return q.masked_fill(~allowed, float("-inf"))
