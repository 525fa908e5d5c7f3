"""The beam-orientation MDP as a Gymnasium environment, for agents from other libraries.

    import gymnasium as gym
    import ckboo.rl.gym_env  # registers the id; or gym.make("ckboo.rl.gym_env:ckboo/...")
    env = gym.make("ckboo/BeamOrientation-v0", instances="instances/validation")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(int(info["action_mask"].argmax()))

One episode is one instance: each action appends a beam (a node index); the episode ends after
``n_beams`` of them. With ``insert=True`` it is the insertion MDP instead (each beam enters the
path where it lengthens it least, :class:`ckboo.rl.env.State`; the MDP of the checkpoints whose
``model_config`` says ``insert``), and ``current`` stays at home. ``reset`` takes the next
instance of ``instances`` (a file, a folder of files, an :class:`~ckboo.core.instance.Instance` or a
list of them; all with one node count, so that the spaces are fixed), in an order drawn from
the reset seed. Rewards are minus what each step adds to the objective, in objective units:
an episode's return is minus the shared evaluator's total for the sequence built, so an agent
trained here is scored the same way as every solver.

Observations (a ``Dict``), the same normalized view the suite's DQN gets (:mod:`ckboo.rl.env`):
``node_features`` (n, 13: coordinates from the isocenter in units of L, dose features relative
to the instance's median, the bounded context), ``visited`` (n: home and chosen beams),
``current`` (the node the robot is at), ``step_cost`` (n: what each node would add now, in units
of the instance's typical step cost, capped at 1000, 0 where not allowed), ``steps_left``
(fraction of N). Every entry is bounded.

``info['action_mask']`` (and :meth:`action_masks`, as sb3-contrib's MaskablePPO expects) marks
the allowed actions. An action outside the mask ends the episode (``terminated``) with reward
``-invalid_penalty`` and ``info['invalid_action'] = True``; a dead end (forbidden edges leave no
allowed action) truncates it with the same penalty. Wrap the trained agent as a
:class:`~ckboo.core.registry.Solver` (register it, e.g. through ``CKBOO_PLUGINS``) to compare it through
the harness.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ckboo.core.instance import Instance, load_instance
from ckboo.rl.env import FEATURE_HIGH, FEATURE_LOW, N_STATIC, BatchEnv, stack_instances

ENV_ID = "ckboo/BeamOrientation-v0"
STEP_COST_CAP = 1e3  # step costs are observed in units of sigma, capped here


def _load(instances: Instance | str | Path | Sequence[Instance | str | Path]) -> list[Instance]:
    if isinstance(instances, Instance | str | Path):
        instances = [instances]
    out: list[Instance] = []
    for x in instances:
        if isinstance(x, Instance):
            out.append(x)
            continue
        p = Path(x)
        files = sorted(p.glob("*.json")) if p.is_dir() else [p]
        if not files:
            raise ValueError(f"{ENV_ID}: no instance files in {p}")
        out += [load_instance(f) for f in files]
    if not out:
        raise ValueError(f"{ENV_ID}: 'instances' is empty")
    sizes = sorted({i.n_nodes for i in out})
    if len(sizes) != 1:
        raise ValueError(f"{ENV_ID}: 'instances' must share one node count (fixed spaces), got {sizes}")
    return out


class BeamOrientationEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, instances: Instance | str | Path | Sequence[Instance | str | Path],
                 invalid_penalty: float = 100.0, insert: bool = False) -> None:
        self.instances = _load(instances)
        self.insert = bool(insert)
        self.invalid_penalty = float(invalid_penalty)
        n = self.instances[0].n_nodes
        self.observation_space = spaces.Dict({
            "node_features": spaces.Box(np.tile(FEATURE_LOW, (n, 1)), np.tile(FEATURE_HIGH, (n, 1)),
                                        (n, N_STATIC), np.float32),
            "visited": spaces.MultiBinary(n),
            "current": spaces.Discrete(n),
            "step_cost": spaces.Box(0.0, STEP_COST_CAP, (n,), np.float32),
            "steps_left": spaces.Box(0.0, 1.0, (1,), np.float32),
        })
        self.action_space = spaces.Discrete(n)
        self._order: np.ndarray = np.arange(len(self.instances))
        self._next = 0
        self._env: BatchEnv | None = None
        self.instance: Instance | None = None

    # ----- Gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._next >= len(self._order):
            self._order = self.np_random.permutation(len(self.instances))
            self._next = 0
        self.instance = self.instances[int(self._order[self._next])]
        self._next += 1
        # objective units: the return is minus the evaluator's total
        self._env = BatchEnv(stack_instances([self.instance]), reward_scale=1.0, normalized=False,
                             insert=self.insert)
        return self._observe(self.action_masks())

    def step(self, action):
        if self._env is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before step()")
        a = int(action)
        mask = self.action_masks()
        if not (0 <= a < mask.size and mask[a]):
            obs, info = self._observe(mask, invalid_action=True)
            return obs, -self.invalid_penalty, True, False, info
        r = float(self._env.step(torch.tensor([a]))[0])
        mask = self.action_masks()  # the new state's, computed once for the flags, obs and info
        terminated = self._env.done
        truncated = not terminated and not mask.any()
        if truncated:
            r -= self.invalid_penalty
        obs, info = self._observe(mask)
        return obs, r, terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        if self._env is None or self._env.done:
            return np.zeros(self.action_space.n, dtype=bool)
        return self._env.action_mask()[0].numpy().copy()

    # ----- helpers ------------------------------------------------------------------------------
    @property
    def sequence(self) -> list[int]:
        """The beam sequence built so far in this episode (with ``insert``: the path's order)."""
        return [] if self._env is None else self._env.paths()[0]

    def _observe(self, mask: np.ndarray, invalid_action: bool = False) -> tuple[dict, dict]:
        """(observation, info) of the current state, given its action mask."""
        env = self._env
        d = env.d
        cost = env.step_costs()[0] / d.cost_scale[0]
        cost = torch.where(torch.isfinite(cost) & torch.as_tensor(mask), cost, torch.zeros_like(cost))
        cost = cost.clamp(max=STEP_COST_CAP)
        obs = {
            "node_features": d.node_feats[0].numpy().copy(),
            "visited": env.selected[0].numpy().astype(np.int8),
            "current": int(env.current[0]),
            "step_cost": cost.numpy().astype(np.float32),
            "steps_left": np.array([(d.n_beams - env.t) / d.n_beams], dtype=np.float32),
        }
        info = {"action_mask": mask.astype(np.int8), "instance": self.instance.name}
        if invalid_action:
            info["invalid_action"] = True
        return obs, info


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="ckboo.rl.gym_env:BeamOrientationEnv")
