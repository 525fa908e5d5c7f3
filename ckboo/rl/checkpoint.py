"""Checkpoints of the Q-network, in the safe container of :mod:`ckboo.core.checkpoint_file`
(tensors and JSON only: opening one cannot run code), written atomically, validated on load."""

from __future__ import annotations

from pathlib import Path

from ckboo.core.checkpoint_file import (
    CheckpointError,
    load_checkpoint_file,
    save_checkpoint_file,
)
from ckboo.rl.model import ModelConfig, QNetwork

KIND = "dqn"
INPUTS = 2  # per-instance normalized inputs (ckboo.rl.env); nets of other input versions do not load

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint"]


def save_checkpoint(path: str | Path, net: QNetwork, **extra) -> Path:
    return save_checkpoint_file(path, KIND, {**net.cfg.as_dict(), "inputs": INPUTS},
                                net.state_dict(), extra)


def load_checkpoint(path: str | Path) -> tuple[QNetwork, dict]:
    p = Path(path)
    data = load_checkpoint_file(p, KIND)
    cfg_dict = dict(data.config)
    if cfg_dict.pop("inputs", None) != INPUTS:
        raise CheckpointError(f"{p}: field 'config.inputs': expected {INPUTS} (this network reads "
                              f"another version of the inputs)")
    try:
        cfg_dict["hidden"] = tuple(cfg_dict["hidden"])
        cfg = ModelConfig(**cfg_dict)
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{p}: field 'config': invalid ({exc})") from None
    net = QNetwork(cfg)
    try:
        net.load_state_dict(data.tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{p}: field 'tensors' does not match the model: {exc}") from None
    net.eval()
    return net, {"model_config": cfg.as_dict(), **data.meta}
