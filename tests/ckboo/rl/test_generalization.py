"""What makes the learned solver trustworthy off its training distribution: exact invariances
of the greedy decision, bounded inputs at any dose scale, the training-domain warning, and the
Gymnasium interface."""

import numpy as np
import pytest
import torch

import solvers  # noqa: F401
from ckboo.core.instance import Instance, load_instance
from ckboo.core.objective import evaluate
from ckboo.core.paths import INSTANCES_DIR
from ckboo.data.generator import GeneratorConfig, random_instance
from ckboo.rl.domain import DomainRecorder, descriptor, outside
from ckboo.rl.env import (
    FEATURE_HIGH,
    FEATURE_LOW,
    BatchEnv,
    average_ranks,
    stack_instances,
    static_features,
)
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import augmented, augmented_decode, greedy_decode, symmetry_maps


def random_net(seed: int = 0, insert: bool = False) -> QNetwork:
    """A network whose decisions depend on every input (no residual greedy baseline)."""
    torch.manual_seed(seed)
    return QNetwork(ModelConfig(dim=32, heads=4, layers=2, ffn=64, residual=False,
                                insert=insert)).eval()


def renumbered(inst: Instance, perm: np.ndarray) -> Instance:
    """The same instance with new node i = old node perm[i]."""
    inv = np.argsort(perm)
    d = inst.to_dict()
    d["coords_mm"] = [d["coords_mm"][int(p)] for p in perm]
    d["dose"] = {k: [v[int(p)] for p in perm] for k, v in d["dose"].items()}
    d["home"] = int(inv[inst.home])
    if inst.forbidden:
        d["forbidden"] = [[int(inv[a]), int(inv[b])] for a, b in inst.forbidden]
    return Instance.from_dict(d)


@pytest.mark.parametrize("seed", [0, 1])
def test_greedy_decision_is_exactly_equivariant_to_renumbering_the_nodes(seed):
    inst = random_instance(seed, GeneratorConfig(n_beam_nodes=40, n_beams=10))
    inst = inst.with_changes(forbidden=[[3, 7], [5, 9], [0, 12]])
    perm = np.random.default_rng(seed).permutation(inst.n_nodes)
    other = renumbered(inst, perm)
    inv = np.argsort(perm)
    for net in (random_net(seed), random_net(seed + 10), random_net(seed, insert=True)):
        seq = greedy_decode(net, [inst])[0]
        assert greedy_decode(net, [other])[0] == [int(inv[v]) for v in seq]
        assert evaluate(other, [int(inv[v]) for v in seq]).total == pytest.approx(
            evaluate(inst, seq).total, rel=1e-12)


def test_greedy_decision_is_exactly_invariant_to_translating_and_scaling_coordinates():
    inst = random_instance(3, GeneratorConfig(n_beam_nodes=40, n_beams=10))
    shift = np.array([37.5, -120.25, 64.0])
    moved = inst.with_changes(coords_mm=(inst.coords + shift).tolist(),
                              isocenter_mm=(inst.isocenter + shift).tolist())
    cm = inst.with_changes(coords_mm=(inst.coords / 10.0).tolist(),
                           isocenter_mm=(inst.isocenter / 10.0).tolist())
    for x in (moved, cm):
        assert np.allclose(static_features(x), static_features(inst), atol=1e-6)
    for net in (random_net(4), random_net(4, insert=True)):
        seq = greedy_decode(net, [inst])[0]
        assert greedy_decode(net, [moved])[0] == seq and greedy_decode(net, [cm])[0] == seq


def test_symmetry_maps_are_fixed_orthogonal_maps_with_the_identity_first():
    maps = symmetry_maps(16)
    assert maps.shape == (16, 3, 3) and np.array_equal(maps[0], np.eye(3))
    for q in maps:
        assert np.allclose(q @ q.T, np.eye(3), atol=1e-12)
    dets = np.round(np.linalg.det(maps[1:]))
    assert set(dets) == {-1.0, 1.0}  # rotations and mirrors
    assert np.array_equal(symmetry_maps(16), maps) and np.array_equal(symmetry_maps(4), maps[:4])
    assert len({q.tobytes() for q in maps}) == 16


def test_an_augmented_copy_keeps_the_costs_and_maps_only_the_coordinates_seen():
    """Copy j of the batch has the instance's own costs and every input but x, y, z unchanged;
    its x, y, z are the instance's mapped about the isocenter (the map keeps the node set's
    shape: distances in mm and beam angles), so its greedy rollout is one of the same problem."""
    inst = random_instance(5, GeneratorConfig(n_beam_nodes=40, n_beams=10))
    maps = symmetry_maps(4)
    base = stack_instances([inst])
    aug = augmented(base, maps)
    assert aug.batch == 4
    xyz = base.node_feats[0, :, :3].double().numpy()
    for j, q in enumerate(maps):
        for f in ("dist", "score", "spread", "cos", "home", "return_home", "cost_scale"):
            assert torch.equal(getattr(aug, f)[j], getattr(base, f)[0]), f
        assert torch.equal(aug.node_feats[j, :, 3:], base.node_feats[0, :, 3:])
        assert np.allclose(aug.node_feats[j, :, :3].double().numpy(), xyz @ q.T, atol=1e-6)
        mapped = xyz @ q.T  # congruent: the same pairwise distances
        assert np.allclose(np.linalg.norm(mapped[:, None] - mapped[None], axis=2),
                           np.linalg.norm(xyz[:, None] - xyz[None], axis=2), atol=1e-9)
    net = random_net(2)
    seqs = augmented_decode(net, inst, 4)
    assert seqs[0] == greedy_decode(net, [inst])[0]  # the identity copy is dqn's rollout
    assert len({tuple(s) for s in seqs}) > 1  # the copies are different rollouts


@pytest.mark.parametrize("c", [0.1, 1.0, 10.0, 1000.0])
def test_inputs_stay_bounded_at_any_dose_scale(c):
    inst = random_instance(5, GeneratorConfig(n_beam_nodes=40, n_beams=10))
    scaled = inst.with_changes(dose={k: (np.asarray(v) * (c if k != inst.target else 1.0)).tolist()
                                     for k, v in inst.to_dict()["dose"].items()})
    f = static_features(scaled)
    assert (f >= FEATURE_LOW - 1e-6).all() and (f <= FEATURE_HIGH + 1e-6).all()
    base = static_features(inst)
    # every per-node dose feature is relative to the instance's own median: unchanged by c
    assert np.allclose(f[:, :6], base[:, :6], atol=1e-5)
    if c != 1.0:
        assert not np.allclose(f[:, 6], base[:, 6])  # the scale itself is visible, bounded
    q = QNetwork(ModelConfig(dim=16, heads=2, layers=1, ffn=32))(BatchEnv(stack_instances([scaled])).state())
    assert torch.isfinite(q[torch.isfinite(q)]).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_average_ranks_equal_scipys_rankdata_with_and_without_ties(seed):
    from scipy.stats import rankdata

    rng = np.random.default_rng(seed)
    for x in (rng.random(97), rng.integers(0, 6, 40).astype(float), np.array([3.0]),
              np.array([2.0, 2.0, 2.0]), rng.standard_normal(300).round(1)):
        assert np.array_equal(average_ranks(x), rankdata(x))
    assert not np.array_equal(average_ranks(np.array([1.0, 1.0])), [1.0, 2.0])  # ties share


def test_split_head_equals_the_concatenated_head():
    net = random_net(7)
    h, ctx, step = torch.randn(2, 9, 32), torch.randn(2, 96), torch.randn(2, 9, 5)
    z = torch.cat([h, ctx[:, None, :].expand(2, 9, 96), step], dim=-1)
    assert torch.allclose(net._head(h, ctx, step), net.head(z).squeeze(-1), atol=1e-5)


def test_domain_check_flags_what_lies_outside_and_nothing_inside():
    rec = DomainRecorder()
    for s in range(5):
        rec.add(random_instance(s))
    ranges = rec.ranges()
    assert outside(random_instance(2), ranges) == []
    far = random_instance(2).with_changes(spread_K=0.05)
    msgs = outside(far, ranges)
    assert any(m.startswith("spread_K = 0.05 outside the training range") for m in msgs)
    assert descriptor(far)["spread_K"] == 0.05


def test_shipped_checkpoint_warns_on_a_planted_instance_and_not_on_validation():
    from ckboo.core.registry import make_solver

    dqn = make_solver("dqn")
    val = [load_instance(p) for p in sorted((INSTANCES_DIR / "validation").glob("*.json"))]
    warned = [i.name for i in val if dqn.solve(i, seed=0).extras.get("warnings")]
    assert warned == []
    planted = val[0].with_changes(spread_K=0.2)  # ten times the largest K trained on
    s = dqn.solve(planted, seed=0)
    assert s.status == "feasible" and any("spread_K" in w for w in s.extras["warnings"])
    big = random_instance(9, GeneratorConfig(n_beam_nodes=400, n_beams=25))  # trained up to 300
    assert any(w.startswith("nodes = 400") for w in dqn.solve(big, seed=0).extras["warnings"])


@pytest.mark.parametrize("insert", [False, True])
def test_gymnasium_env_passes_the_checker_and_returns_minus_the_objective(insert):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import ckboo.rl.gym_env  # noqa: F401  (registers the id)

    files = sorted((INSTANCES_DIR / "validation").glob("*.json"))[:3]
    env = gym.make("ckboo/BeamOrientation-v0", instances=files, insert=insert)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    total, done = 0.0, False
    while not done:
        a = int(np.flatnonzero(info["action_mask"])[0])
        obs, r, term, trunc, info = env.step(a)
        total, done = total + r, term or trunc
    u = env.unwrapped
    assert term and total == pytest.approx(-evaluate(u.instance, u.sequence).total, rel=1e-12)
    env.reset(seed=1)
    visited = int(np.flatnonzero(env.unwrapped.action_masks() == 0)[0])  # home
    _, r, term, _, info = env.step(visited)
    assert term and info["invalid_action"] and r == -100.0


def test_gymnasium_env_rejects_mixed_sizes_clearly():
    from ckboo.rl.gym_env import BeamOrientationEnv

    with pytest.raises(ValueError, match="share one node count"):
        BeamOrientationEnv([random_instance(0, GeneratorConfig(n_beam_nodes=20, n_beams=5)),
                            random_instance(0, GeneratorConfig(n_beam_nodes=30, n_beams=5))])
