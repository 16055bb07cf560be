"""The closed-loop RL env batched for TorchRL: N episodes in one ``GymWrapper`` with batch size ``[N]``.

    env = batched_env([env_fn] * 8, info_spec)        # env_fn() -> a gymnasium env (TrainingEnv)
    td = env.reset()                                   # td.batch_size == [8]

gymnasium's ``SyncVectorEnv`` holds the sub-envs in this process with ``AutoresetMode.DISABLED``,
the mode TorchRL asks for (gymnasium >= 1.1): TorchRL resets ended sub-envs itself
(``options["reset_mask"]``), so every rollout row keeps its own ``next`` observation. A collector on
this env calls the policy once per env step for all N sub-envs: one forward pass of the planner
(the SDE chain) for every live episode. ``env.set_seed(s)`` seeds sub-env i with ``s + i``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym


def batched_env(env_fns: Sequence[Callable[[], gym.Env]], info_spec: dict | None = None):
    """A TorchRL ``GymWrapper`` over ``SyncVectorEnv(env_fns, autoreset_mode=DISABLED)``;
    ``info_spec`` ({key: spec}, per sub-env) names the info entries kept per step."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv
    from torchrl.envs import GymWrapper
    from torchrl.envs.libs.gym import default_info_dict_reader

    if not env_fns:
        raise ValueError("batched_env: needs at least one env constructor")
    env = GymWrapper(SyncVectorEnv(list(env_fns), autoreset_mode=AutoresetMode.DISABLED))
    if info_spec:
        spec = {k: v.expand(len(env_fns), *v.shape) for k, v in info_spec.items()}
        env.set_info_dict_reader(default_info_dict_reader(list(info_spec), spec=spec))
    return env


__all__ = ["batched_env"]
