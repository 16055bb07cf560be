"""The closed-loop training env: :class:`~coworld_rl.envs.planning.PlanningEnv` episodes over
families and seeds, offered to TorchRL (:func:`make_env`). It imports no model code: the policy reads
its observations through :mod:`coworld_rl.rl.observations`."""

from __future__ import annotations

import functools
import json

import gymnasium as gym
import numpy as np
import torch

from coworld_rl.envs.planning import PlanningEnv
from coworld_rl.envs.vector import batched_env
from coworld_rl.types import POSE_DIM, T_PLAN

LABEL_KEY = "expert_plan"
"""The DAgger label (``info["expert_plan"]``, (8, 3) ego frame of the returned observation), kept only
when labels are asked for (``PPOConfig.dagger_coef > 0``)."""

PLANNING_ID = "coworld/Planning-v0"
INFO_KEYS = ("r_nc", "r_dac", "r_ep", "r_ttc", "r_comfort", "crashed", "offroad", "goal_reached")
"""Per-step info entries the collector keeps (the reward parts of ``info["rewards"]`` as ``r_*``)."""
POLICY_KEYS = ("frames", "history", "velocity", "acceleration", "command")
"""The PlanningEnv observation keys the HMEF policy reads (the learner keeps only these: the map
and agent arrays are large and the frozen models see the scene through the frames)."""


class TrainingEnv(gym.Env):
    """PlanningEnv episodes with the family drawn from ``families`` and the seed from ``seeds``
    ([low, high)) at every reset; ``reset(seed=s)`` re-seeds that draw (so ``collector.set_seed``
    fixes the sequence of episodes). One PlanningEnv per family is kept and reused. The observation
    keeps :data:`POLICY_KEYS`; ``info`` is flattened to :data:`INFO_KEYS` floats (torchrl's info
    reader keeps them per step), plus :data:`LABEL_KEY` when ``expert_labels=True`` (passed on to
    PlanningEnv)."""

    metadata = {"render_modes": []}

    def __init__(self, families: tuple[str, ...], seeds: tuple[int, int], **kwargs):
        self.families, self.seeds = tuple(families), tuple(seeds)
        self.envs = {f: PlanningEnv(family=f, **kwargs) for f in self.families}
        self.current = self.envs[self.families[0]]
        space = self.current.observation_space
        self.observation_space = gym.spaces.Dict({k: space[k] for k in POLICY_KEYS})
        self.action_space = self.current.action_space
        self._draw = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._draw = np.random.default_rng(seed)
        self.current = self.envs[self.families[int(self._draw.integers(len(self.families)))]]
        obs, info = self.current.reset(seed=int(self._draw.integers(*self.seeds)), options=options)
        return self._keep(obs), self._flat(info)

    def step(self, action):
        obs, r, term, trunc, info = self.current.step(action)
        return self._keep(obs), r, term, trunc, self._flat(info)

    @staticmethod
    def _keep(obs: dict) -> dict:
        return {k: obs[k] for k in POLICY_KEYS}

    @staticmethod
    def _flat(info: dict) -> dict[str, float]:
        out = {f"r_{k}": float(v) for k, v in info.get("rewards", {}).items()}
        out.update({k: float(info.get(k, 0.0)) for k in ("crashed", "offroad", "goal_reached")})
        flat = {k: np.asarray(out.get(k, 0.0), np.float32) for k in INFO_KEYS}
        if LABEL_KEY in info:
            flat[LABEL_KEY] = np.asarray(info[LABEL_KEY], np.float32)
        return flat


def make_env(
    env_id: str,
    env_kwargs: str,
    threads: int = 1,
    families: tuple[str, ...] = ("highway",),
    seeds: tuple[int, int] = (0, 5_000_000),
    expert_labels: bool = False,
    num_envs: int = 1,
):
    """TorchRL env on the Gymnasium env (runs in the collector worker; imports no models).

    ``expert_labels``: pass ``expert_labels=True`` to the env and keep its ``info["expert_plan"]``
    ((8, 3) float32) as :data:`LABEL_KEY` in the tensordict (root: the label of the observation
    there; ``next``: of the next one). Any other env id must accept that keyword too.
    ``num_envs > 1``: that many episodes in lockstep, batch size ``[num_envs]``
    (:func:`coworld_rl.envs.vector.batched_env`; the policy plans for all of them in one call)."""
    from torchrl.data import Unbounded
    from torchrl.envs import GymWrapper
    from torchrl.envs.libs.gym import default_info_dict_reader

    if threads:
        torch.set_num_threads(threads)
    kw = json.loads(env_kwargs)
    label_spec = {LABEL_KEY: Unbounded((T_PLAN, POSE_DIM), dtype=torch.float32)} if expert_labels else {}
    if expert_labels:
        kw["expert_labels"] = True
    if num_envs > 1:
        if env_id == PLANNING_ID:
            fn = functools.partial(TrainingEnv, families, seeds, **kw)
            return batched_env([fn] * num_envs, {k: Unbounded(()) for k in INFO_KEYS} | label_spec)
        return batched_env([functools.partial(gym.make, env_id, **kw)] * num_envs, label_spec)
    if env_id == PLANNING_ID:
        env = GymWrapper(TrainingEnv(families, seeds, **kw))
        spec = {k: Unbounded(()) for k in INFO_KEYS} | label_spec
        env.set_info_dict_reader(default_info_dict_reader(list(spec), spec=spec))
        return env
    env = GymWrapper(gym.make(env_id, **kw))
    if expert_labels:
        env.set_info_dict_reader(default_info_dict_reader([LABEL_KEY], spec=label_spec))
    return env
