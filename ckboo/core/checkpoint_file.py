"""Checkpoint files that cannot run code: named tensors and JSON text, nothing else.

A checkpoint is something researchers send each other, so opening one must be as safe as opening
an instance file. A pickle can name any Python callable and have the loader call it; torch's
``weights_only=True`` unpickler refuses every callable outside its small allow-list (tensors,
containers, numbers, strings) before calling anything, and this module adds nothing to that list.
On top, the loaded object must have exactly this shape:

    {"format": "ckboo-checkpoint/1", "kind": "dqn" | "nco", "config": "<JSON>",
     "meta": "<JSON>", "tensors": {name: tensor, ...}}

so the model's configuration and every number of its history are JSON, parsed by ``json`` (which
builds only dicts, lists, strings and numbers). Files of the older pickled format
(``ckboo-dqn/2``, whose metadata were arbitrary Python objects) are refused with the command that
converts a trusted one (:func:`convert_legacy`).

torch is imported inside the functions: the core layer stays importable without it.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ckboo.core.atomic import write_bytes_atomic

FORMAT = "ckboo-checkpoint/1"
# old pickled formats -> (the solver, config fields they implied)
LEGACY_FORMATS: dict[str, tuple[str, dict[str, Any]]] = {"ckboo-dqn/2": ("dqn", {"inputs": 2})}
CONVERT_HINT = ("if you trust where the file came from, convert it once with "
                "`ckboo convert-checkpoint {path} NEW.pt --trust-pickle` (that runs its pickle)")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class CheckpointData:
    kind: str
    config: dict[str, Any]
    meta: dict[str, Any]
    tensors: dict[str, Any]  # name -> torch.Tensor


def _json_text(value: Any, what: str) -> str:
    try:
        return json.dumps(value, sort_keys=True, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {what} is not JSON-serializable: {exc}") from None


def _plain(value: Any) -> Any:
    """Tuples to lists, numpy scalars to floats: what JSON can hold, recursively."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str | bytes):
        return value.item()
    return value


def save_checkpoint_file(path: str | Path, kind: str, config: Mapping[str, Any],
                         tensors: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> Path:
    """Write atomically; ``tensors`` is a state dict (tensors only)."""
    import torch

    bad = [k for k, v in tensors.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"checkpoint tensors: {bad[0]!r} is not a tensor")
    blob = {"format": FORMAT, "kind": str(kind), "config": _json_text(_plain(dict(config)), "config"),
            "meta": _json_text(_plain(dict(meta or {})), "meta"),
            "tensors": {str(k): v.detach().cpu().contiguous() for k, v in tensors.items()}}
    buf = io.BytesIO()
    torch.save(blob, buf)
    return write_bytes_atomic(path, buf.getvalue())


def _read_safely(p: Path) -> Any:
    import pickle

    import torch

    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        named = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if named is None:  # not a callable: the bytes are no pickle torch can read
            raise CheckpointError(f"{p}: not a readable checkpoint (its pickle stream is "
                                  f"malformed or uses unsupported instructions)") from None
        raise CheckpointError(
            f"{p}: refused: loading it would run code named in the file ({named.group(1)}); "
            f"ckboo checkpoints hold only tensors and JSON; "
            f"{CONVERT_HINT.format(path=p)}") from None
    except Exception as exc:
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(exc).__name__}: "
                              f"{str(exc)[:200]})") from None


def load_checkpoint_file(path: str | Path, kind: str) -> CheckpointData:
    """Read and check a checkpoint of ``kind``; every problem is a :class:`CheckpointError`."""
    import torch

    p = Path(path)
    blob = _read_safely(p)
    fmt = blob.get("format") if isinstance(blob, dict) else None
    if fmt in LEGACY_FORMATS:
        raise CheckpointError(f"{p}: field 'format': {fmt!r} is the old pickled format, which this "
                              f"version does not load; {CONVERT_HINT.format(path=p)}")
    if fmt != FORMAT:
        got = fmt if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"{p}: field 'format': expected {FORMAT!r} (value: {got!r})")
    extra = sorted(set(blob) - {"format", "kind", "config", "meta", "tensors"})
    if extra:
        raise CheckpointError(f"{p}: unknown field {extra[0]!r}")
    if blob.get("kind") != kind:
        raise CheckpointError(f"{p}: field 'kind': expected {kind!r} (value: {blob.get('kind')!r}); "
                              f"a checkpoint of one solver does not load into another")
    parsed = {}
    for field in ("config", "meta"):
        text = blob.get(field)
        if not isinstance(text, str):
            raise CheckpointError(f"{p}: field {field!r}: expected JSON text (value type: "
                                  f"{type(text).__name__})")
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{p}: field {field!r}: not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise CheckpointError(f"{p}: field {field!r}: expected a JSON object")
        parsed[field] = value
    tensors = blob.get("tensors")
    if not isinstance(tensors, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()):
        raise CheckpointError(f"{p}: field 'tensors': expected a mapping of names to tensors")
    return CheckpointData(kind=kind, config=parsed["config"], meta=parsed["meta"], tensors=dict(tensors))


def convert_legacy(src: str | Path, dst: str | Path) -> Path:
    """Rewrite a trusted old-format checkpoint (a full pickle) in the safe format. This is the one
    place that unpickles without the allow-list, and only on an explicit request of the user."""
    import torch

    p = Path(src)
    try:
        blob = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") not in LEGACY_FORMATS:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"{p}: field 'format': expected one of {list(LEGACY_FORMATS)} "
                              f"(value: {got!r})")
    kind, implied = LEGACY_FORMATS[blob["format"]]
    try:
        config = {**dict(blob["model_config"]), **implied}
        tensors = dict(blob["state_dict"])
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{p}: missing field ({exc})") from None
    meta = {k: v for k, v in blob.items() if k not in ("format", "model_config", "state_dict")}
    meta["converted_from"] = blob["format"]
    return save_checkpoint_file(dst, kind, config, tensors, meta)
