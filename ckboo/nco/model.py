"""The ``nco`` policy: a transformer over the reduced instance of each step (a heavy decoder,
BQ-NCO style), scoring every candidate as the next beam; and the alternative it was measured
against (:class:`NcoLightPolicy`: the encoder runs once on the whole instance, a light decoder
scores each step's candidates from their embeddings and the step's features, POMO style).

Tokens are the current node, home and the candidates (:func:`ckboo.nco.reduced.step_tokens`);
every token carries the step's global features. Attention is biased, per head and per layer, by
a small network of each pair's leg cost, spread penalty and whether the leg is allowed, so the
network sees the graph through costs only. No coordinate and no index enters: the policy is
exactly invariant to renumbering the nodes and to any motion of the node set that leaves the
objective's matrices unchanged (translations; rotations about the isocenter that keep the
objective's distance unit L), and sees a dose scale only through costs in units of the
instance's typical step cost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ckboo.nco.reduced import N_GLOBAL, N_PAIR, N_STATIC, N_STATIC_GLOBAL, N_TOKEN


@dataclass(frozen=True)
class NcoConfig:
    dim: int = 64
    heads: int = 4
    layers: int = 4
    ffn: int = 128
    pair_hidden: int = 16
    window: int = 64  # candidates per step: the remaining nodes nearest the current one
    decoder: str = "heavy"  # or "light": the encoder runs once, a small network scores each step

    def as_dict(self) -> dict:
        return asdict(self)


class _Block(nn.Module):
    def __init__(self, cfg: NcoConfig):
        super().__init__()
        self.heads = cfg.heads
        self.norm1 = nn.LayerNorm(cfg.dim)
        self.qkv = nn.Linear(cfg.dim, 3 * cfg.dim)
        self.out = nn.Linear(cfg.dim, cfg.dim)
        self.norm2 = nn.LayerNorm(cfg.dim)
        self.ff = nn.Sequential(nn.Linear(cfg.dim, cfg.ffn), nn.ReLU(), nn.Linear(cfg.ffn, cfg.dim))

    def forward(self, h: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        B, n, d = h.shape
        q, k, v = self.qkv(self.norm1(h)).view(B, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        h = h + self.out(a.transpose(1, 2).reshape(B, n, d))
        return h + self.ff(self.norm2(h))


class CostBiasedEncoder(nn.Module):
    """Token features (with the global ones appended to each) -> embeddings, through layers of
    attention biased per head by a small network of each pair's relations; padding keys masked."""

    def __init__(self, cfg: NcoConfig, n_token: int, n_global: int):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Linear(n_token + n_global, cfg.dim)
        self.pair = nn.Sequential(nn.Linear(N_PAIR, cfg.pair_hidden), nn.ReLU(),
                                  nn.Linear(cfg.pair_hidden, cfg.heads * cfg.layers))
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, tokens: torch.Tensor, glob: torch.Tensor, pairs: torch.Tensor,
                pad: torch.Tensor | None = None, check: Callable[[], None] | None = None
                ) -> torch.Tensor:
        """(B, n, dim) for tokens (B, n, F), glob (B, G), pairs (B, n, n, N_PAIR), pad (B, n)
        True on padding; ``check`` runs between layers (a wall limit)."""
        B, n, _ = tokens.shape
        cfg = self.cfg
        h = self.embed(torch.cat([tokens, glob[:, None, :].expand(B, n, glob.shape[-1])], dim=-1))
        bias = self.pair(pairs).view(B, n, n, cfg.layers, cfg.heads).permute(3, 0, 4, 1, 2)
        if pad is not None:
            bias = bias.masked_fill(pad[None, :, None, None, :], float("-inf"))
        for layer, block in enumerate(self.blocks):
            if check is not None:
                check()
            h = block(h, bias[layer])
        return self.norm(h)


class NcoPolicy(nn.Module):
    def __init__(self, cfg: NcoConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = CostBiasedEncoder(cfg, N_TOKEN, N_GLOBAL)
        self.head = nn.Linear(cfg.dim, 1)

    def forward(self, tokens: torch.Tensor, glob: torch.Tensor, pairs: torch.Tensor,
                pad: torch.Tensor) -> torch.Tensor:
        """Logits (B, n) for tokens (B, n, N_TOKEN), glob (B, N_GLOBAL), pairs (B, n, n, N_PAIR)
        and pad (B, n) True where a token is padding; tokens 0 and 1 (current, home) get -inf,
        as do padding tokens (the caller masks illegal candidates)."""
        logits = self.head(self.encoder(tokens, glob, pairs, pad)).squeeze(-1)
        logits = logits.masked_fill(pad, float("-inf"))
        logits[:, :2] = float("-inf")
        return logits


class NcoLightPolicy(nn.Module):
    """Encoder once over every node (static features, the same cost-biased attention), then per
    step a small network of each candidate's embedding, the current node's, and the step's own
    features (:func:`ckboo.nco.reduced.step_tokens` without pairs)."""

    def __init__(self, cfg: NcoConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = CostBiasedEncoder(cfg, N_STATIC, N_STATIC_GLOBAL)
        self.dec = nn.Sequential(nn.Linear(2 * cfg.dim + N_TOKEN + N_GLOBAL, cfg.ffn), nn.ReLU(),
                                 nn.Linear(cfg.ffn, cfg.ffn), nn.ReLU(), nn.Linear(cfg.ffn, 1))

    def encode(self, tokens: torch.Tensor, glob: torch.Tensor, pairs: torch.Tensor,
               check: Callable[[], None] | None = None) -> torch.Tensor:
        """(n, dim) node embeddings for one instance: tokens (n, N_STATIC), glob
        (N_STATIC_GLOBAL,), pairs (n, n, N_PAIR)."""
        return self.encoder(tokens[None], glob[None], pairs[None], check=check)[0]

    def decode(self, emb: torch.Tensor, current: torch.Tensor, cand: torch.Tensor, pad: torch.Tensor,
               step: torch.Tensor, glob: torch.Tensor) -> torch.Tensor:
        """Logits (E, k) for E steps: current (E,) node ids, cand (E, k) node ids (padding: any
        id, masked by pad), step (E, k, N_TOKEN) the candidates' step features, glob (E, N_GLOBAL)."""
        E, k = cand.shape
        x = torch.cat([emb[cand], emb[current][:, None, :].expand(E, k, emb.shape[1]), step,
                       glob[:, None, :].expand(E, k, glob.shape[1])], dim=-1)
        return self.dec(x).squeeze(-1).masked_fill(pad, float("-inf"))


@torch.no_grad()
def grow_from(net: NcoPolicy | NcoLightPolicy, src: NcoPolicy | NcoLightPolicy) -> None:
    """Start ``net`` as ``src``, the same function, with ``net``'s extra layers (if any) as the
    identity: why a deeper network can be fine-tuned from a trained one instead of from scratch.
    The new blocks' output projections and their attention biases start at zero, so each adds
    nothing until training moves it."""
    a, b = net.cfg, src.cfg
    same = ("decoder", "dim", "heads", "ffn", "pair_hidden")
    if any(getattr(a, f) != getattr(b, f) for f in same) or a.layers < b.layers:
        raise ValueError(f"cannot grow a network of {b.as_dict()} into {a.as_dict()}: "
                         f"{', '.join(same)} must match and layers may only grow")
    state = net.state_dict()
    last = "encoder.pair.2"
    for k, v in src.state_dict().items():
        if k.startswith(last):  # per (layer, head) outputs, layer-major: the old layers first
            state[k].zero_()
            state[k][: v.shape[0]] = v
        else:
            state[k].copy_(v)
    for layer in range(b.layers, a.layers):
        for part in ("out", "ff.2"):
            state[f"encoder.blocks.{layer}.{part}.weight"].zero_()
            state[f"encoder.blocks.{layer}.{part}.bias"].zero_()
    net.load_state_dict(state)


def make_policy(cfg: NcoConfig) -> nn.Module:
    if cfg.decoder not in ("heavy", "light"):
        raise ValueError(f"NcoConfig.decoder must be 'heavy' or 'light', got {cfg.decoder!r}")
    return NcoPolicy(cfg) if cfg.decoder == "heavy" else NcoLightPolicy(cfg)
