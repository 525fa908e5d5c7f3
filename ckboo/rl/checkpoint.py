"""Checkpoints of the Q-network: written atomically, validated on load."""

from __future__ import annotations

import io
from pathlib import Path

import torch

from ckboo.core.atomic import write_bytes_atomic
from ckboo.rl.model import ModelConfig, QNetwork

FORMAT = "ckboo-dqn/2"  # /2: per-instance normalized inputs (ckboo.rl.env); /1 nets do not load


class CheckpointError(ValueError):
    pass


def save_checkpoint(path: str | Path, net: QNetwork, **extra) -> Path:
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "model_config": net.cfg.as_dict(),
                "state_dict": net.state_dict(), **extra}, buf)
    return write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> tuple[QNetwork, dict]:
    p = Path(path)
    try:
        blob = torch.load(p, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise CheckpointError(f"{p}: no such checkpoint file") from None
    except Exception as exc:
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"{p}: field 'format': expected {FORMAT!r} (value: {got!r})")
    try:
        cfg_dict = dict(blob["model_config"])
        cfg_dict["hidden"] = tuple(cfg_dict["hidden"])
        cfg = ModelConfig(**cfg_dict)
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{p}: field 'model_config': invalid ({exc})") from None
    net = QNetwork(cfg)
    try:
        net.load_state_dict(blob["state_dict"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{p}: field 'state_dict' does not match the model: {exc}") from None
    net.eval()
    return net, {k: v for k, v in blob.items() if k not in ("state_dict",)}
