"""Deprecated module name: the closed-loop PPO job lives in :mod:`coworld_rl.rl.ppo`, its env in
:mod:`coworld_rl.envs.training` and the observation pieces in :mod:`coworld_rl.rl.observations`.
Kept so that older imports (and ``rl-closed`` checkpoints' loader path) keep working."""

from coworld_rl.rl.ppo import *  # noqa: F403
from coworld_rl.rl.ppo import (  # noqa: F401  (the names older code imported from here)
    DAGGER_COEF,
    DAGGER_DEMOS,
    DAGGER_REPLAY,
    INFO_KEYS,
    LABEL_KEY,
    PLANNING_ID,
    POLICY_KEYS,
    PRESETS,
    RESUME_MAY_DIFFER,
    STAGE,
    PPOConfig,
    PPOJobConfig,
    TrainingEnv,
    chain_actor,
    closed_loop_eval,
    features_of_observations,
    full,
    iteration_seed,
    load_planner,
    main,
    make_env,
    observation_batch,
    observation_features,
    rollout_logs,
    rollout_tensordict,
    run,
    tiny,
    update,
)

ClosedLoopConfig = PPOJobConfig
"""Deprecated alias of :class:`~coworld_rl.rl.ppo.PPOJobConfig` (``coworld_rl.eval.closed_loop`` has
:class:`~coworld_rl.eval.closed_loop.ClosedLoopEvalConfig`)."""
