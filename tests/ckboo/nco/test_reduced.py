"""The reduced instance: its objective plus the prefix's cost is the full objective (the shared
evaluator decides), and the network's view of it does not depend on node numbering or on
motions of the node set that keep the objective."""

import numpy as np
import pytest
import torch

from ckboo.core.instance import Instance
from ckboo.core.objective import evaluate
from ckboo.data.nco_family import nco_family_instance
from ckboo.nco.decode import collate, rollouts
from ckboo.nco.model import NcoConfig, NcoPolicy, make_policy
from ckboo.nco.reduced import Problem, Reduced, step_tokens


@pytest.mark.parametrize("seed", range(8))
def test_reduced_objective_plus_prefix_cost_is_the_full_objective(seed):
    inst = nco_family_instance(seed)
    rng = np.random.default_rng(seed)
    prob = Problem.of(inst)
    for _ in range(5):
        seq = None
        while seq is None or not np.isfinite(evaluate(inst, seq).total):
            seq = [int(v) for v in rng.choice(inst.beam_nodes, inst.n_beams, replace=False)]
            if inst.forbidden:  # random sequences over forbidden legs: take a feasible one
                seq = rollouts(NcoPolicy(NcoConfig(dim=8, heads=2, layers=1, ffn=8)), inst)[0]
        t = int(rng.integers(0, inst.n_beams + 1))
        red = Reduced(prob, seq[:t])
        total = red.prefix_cost() + red.reduced_cost(seq[t:])
        assert total == pytest.approx(evaluate(inst, seq).total, rel=1e-12)


def _moved(inst: Instance, perm: np.ndarray, rot: np.ndarray, shift: np.ndarray) -> Instance:
    """The instance with nodes renumbered by ``perm`` (new i = old perm[i]), rotated by ``rot``
    about the isocenter and translated by ``shift``."""
    d = inst.to_dict()
    c = (np.asarray(d["coords_mm"]) - inst.isocenter) @ rot.T + inst.isocenter + shift
    inv = np.argsort(perm)
    d["coords_mm"] = c[perm].tolist()
    d["isocenter_mm"] = (inst.isocenter + shift).tolist()
    d["home"] = int(inv[inst.home])
    d["dose"] = {k: [v[i] for i in perm] for k, v in d["dose"].items()}
    if "forbidden" in d:
        d["forbidden"] = [[int(inv[a]), int(inv[b])] for a, b in d["forbidden"]]
    d.pop("generator", None)
    return Instance.from_dict(d)


def _quarter_turns(rng) -> np.ndarray:
    """A random composition of quarter turns and mirrors: it permutes and flips the axes, so the
    objective's distance unit L (the largest axis-aligned extent) is unchanged."""
    m = np.eye(3)[rng.permutation(3)]
    return m * rng.choice([-1.0, 1.0], 3)[None, :]


@pytest.mark.parametrize("decoder", ["heavy", "light"])
@pytest.mark.parametrize("seed", range(3))
def test_greedy_decisions_invariant_to_renumbering_translation_and_rotation(seed, decoder):
    torch.manual_seed(seed)
    net = make_policy(NcoConfig(dim=16, heads=2, layers=2, ffn=32, window=24, decoder=decoder)).eval()
    inst = nco_family_instance(100 + seed)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(inst.n_nodes)
    moved = _moved(inst, perm, _quarter_turns(rng), rng.uniform(-300, 300, 3))
    assert moved.scale == pytest.approx(inst.scale, rel=1e-12)
    a = rollouts(net, inst)[0]
    b = rollouts(net, moved)[0]
    assert a is not None and b is not None
    assert [int(perm[v]) for v in b] == a
    if decoder == "light":
        return
    # and the logits themselves, at the first step
    ra, rb = Reduced(Problem.of(inst)), Reduced(Problem.of(moved))
    ca, cb = ra.window(24), rb.window(24)
    assert sorted(int(perm[v]) for v in cb) == sorted(int(v) for v in ca)
    with torch.inference_mode():
        la = net(*collate([step_tokens(ra, ca)]))[0, 2:].numpy()
        lb = net(*collate([step_tokens(rb, cb)]))[0, 2:].numpy()
    order_b = {int(perm[v]): x for v, x in zip(cb, lb, strict=True)}
    np.testing.assert_allclose(la, [order_b[int(v)] for v in ca], rtol=1e-4, atol=1e-5)
