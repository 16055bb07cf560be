"""N ``coworld/Planning-v0`` episodes in lockstep behind one call, through the ecosystem's own vector APIs.

    envs = gymnasium.make_vec("coworld/Planning-v0", num_envs=8, vectorization_mode="sync",
                              vector_kwargs={"autoreset_mode": AUTORESET_MODE}, family="highway")
    obs, info = envs.reset(seed=10_000_000)               # sub-env i gets seed 10_000_000 + i
    obs, reward, terminated, truncated, info = envs.step(plans)      # plans (N, 8, 3)

Nothing here re-implements a vector env: gymnasium's ``SyncVectorEnv`` (one process) and
``AsyncVectorEnv`` (one process per sub-env) batch :class:`~coworld_rl.envs.planning.PlanningEnv`
as they batch any registered env, TorchRL wraps the same ``SyncVectorEnv`` (a ``GymWrapper`` with
batch size ``[N]``; :func:`batched_env`), and SB3 uses its own
``DummyVecEnv`` / ``SubprocVecEnv`` (:func:`coworld_rl.baselines.sb3.make_vec_env`). Observation,
action and reward semantics are PlanningEnv's, each sub-env stacked on a leading ``N`` axis;
episodes end and restart independently. The sub-envs share no state (each owns its highway-env
road and RNG), so a batched run equals N serial runs episode by episode, bit for bit (tested).

Autoreset: :data:`AUTORESET_MODE` (``SAME_STEP``) is the mode this project uses with gymnasium
and SB3: the step that ends an episode returns the *next* episode's first observation, with the
last one in ``info["final_obs"]`` (SB3's ``terminal_observation``). TorchRL asks for ``DISABLED``
(it resets ended sub-envs itself with ``options["reset_mask"]``, gymnasium >= 1.1), and the
closed-loop evaluation drives its own episode schedule (:mod:`coworld_rl.eval.episodes`). A
sub-env's next episode draws its seed from the sub-env's own RNG, seeded by its first reset
(PlanningEnv's ``reset(seed=None)``), so the sequence of episodes is fixed by the reset seed.

A custom ``VectorEnv`` would only pay if the envs' work could itself be vectorised across
sub-envs; PlanningEnv's step is per-episode Python (highway-env), so the built-ins are used and
the batching that matters is the planner's (one forward pass for all live episodes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
from gymnasium.vector import AutoresetMode

PLANNING_ID = "coworld/Planning-v0"
AUTORESET_MODE = AutoresetMode.SAME_STEP
"""The autoreset mode of :func:`make_vec` (module doc)."""


def make_vec(
    num_envs: int,
    vectorization_mode: str = "sync",
    autoreset_mode: AutoresetMode = AUTORESET_MODE,
    **env_kwargs,
) -> gym.vector.VectorEnv:
    """``gymnasium.make_vec("coworld/Planning-v0", ...)`` with this project's autoreset mode;
    ``env_kwargs`` are :class:`~coworld_rl.envs.planning.PlanningConfig` fields."""
    if num_envs < 1:
        raise ValueError(f"make_vec: num_envs must be >= 1, got {num_envs}")
    if vectorization_mode not in ("sync", "async"):
        raise ValueError(f"make_vec: vectorization_mode must be 'sync' or 'async', got {vectorization_mode!r}")
    return gym.make_vec(
        PLANNING_ID,
        num_envs=num_envs,
        vectorization_mode=vectorization_mode,
        vector_kwargs={"autoreset_mode": autoreset_mode},
        **env_kwargs,
    )


def batched_env(env_fns: Sequence[Callable[[], gym.Env]], info_spec: dict | None = None):
    """The closed-loop RL env batched for TorchRL: N episodes in one ``GymWrapper`` with batch size
    ``[N]`` (``env.set_seed(s)`` seeds sub-env i with ``s + i``). A TorchRL ``GymWrapper`` over
    ``SyncVectorEnv(env_fns, autoreset_mode=DISABLED)``;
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


__all__ = ["AUTORESET_MODE", "PLANNING_ID", "batched_env", "make_vec"]
