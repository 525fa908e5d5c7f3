"""``nco`` checkpoints (the safe container of :mod:`ckboo.core.checkpoint_file`) and the training
domain they record, against which the solver warns on an instance that lies outside."""

from __future__ import annotations

from pathlib import Path

from ckboo.core.checkpoint_file import CheckpointError, load_checkpoint_file, save_checkpoint_file
from ckboo.core.instance import Instance
from ckboo.nco.model import NcoConfig, NcoPolicy, make_policy
from ckboo.nco.reduced import Problem, squash

KIND = "nco"


def save_nco(path: str | Path, net: NcoPolicy, **meta) -> Path:
    return save_checkpoint_file(path, KIND, net.cfg.as_dict(), net.state_dict(), meta)


def load_nco(path: str | Path) -> tuple[NcoPolicy, dict]:  # or an NcoLightPolicy
    p = Path(path)
    data = load_checkpoint_file(p, KIND)
    try:
        cfg = NcoConfig(**data.config)
        net = make_policy(cfg)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{p}: field 'config': invalid ({exc})") from None
    try:
        net.load_state_dict(data.tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{p}: field 'tensors' does not match the model: {exc}") from None
    net.eval()
    return net, data.meta


def instance_domain_values(inst: Instance, prob: Problem | None = None) -> dict[str, float]:
    """The quantities the training domain bounds, for one instance (``prob``: its matrices, when
    the caller has them)."""
    g = squash((prob or Problem.of(inst)).global_scales)
    n_pairs = (inst.n_nodes - 1) * (inst.n_nodes - 2) / 2
    return {"nodes": inst.n_nodes - 1, "n_beams": inst.n_beams, "spread_K": inst.spread_K,
            "forbidden_share": len(inst.forbidden) / n_pairs if n_pairs else 0.0,
            "dose_scale": float(g[0]), "leg_scale": float(g[1]), "spread_scale": float(g[2])}


def outside(inst: Instance, domain: dict[str, list[float]], slack: float = 0.05,
            prob: Problem | None = None) -> list[str]:
    """What of ``inst`` lies outside ``domain`` (relative slack on each range)."""
    vals = instance_domain_values(inst, prob)
    out = []
    for k, v in vals.items():
        if k not in domain:
            continue
        lo, hi = domain[k]
        pad = slack * (hi - lo)
        if v < lo - pad or v > hi + pad:
            out.append(f"{k} = {v:.4g} outside the training domain [{lo:.4g}, {hi:.4g}]")
    return out
