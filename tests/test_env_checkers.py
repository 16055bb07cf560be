"""Every registered ``coworld/*`` env passes Gymnasium's ``check_env``, SB3's ``check_env`` and
TorchRL's ``check_env_specs`` (through ``GymEnv``), with every warning an error (issue 31, part 2).

SB3's checker runs its API checks (spaces, reset / step values, NaN) with ``warn=False`` on the
registered envs: ``warn=True`` adds SB3's layout advice (flatten multi-dimensional Dict entries,
normalise Box actions to [-1, 1]), which the planning contract contradicts on purpose (plans are
(8, 3) poses in metres, agents and lanes are arrays). The SB3 view of PlanningEnv that the SB3
baseline trains on follows that advice, and passes ``warn=True`` with no warning."""

from __future__ import annotations

import warnings

import gymnasium as gym
import pytest

import coworld_rl.envs  # noqa: F401  (registers the ids)


def _small_kwargs() -> dict[str, dict]:
    """Construction arguments that keep each env fast here (the checkers reset and step many times)."""
    from coworld_rl.envs.scenarios import HighwayConfig, ScenarioConfig
    from coworld_rl.rewards import metric_cache
    from coworld_rl.testing import synthetic_scenes

    sc = ScenarioConfig(highway=HighwayConfig(lanes=(2,), gap_range=(55.0, 65.0), warmup_s=1.5))
    return {
        "coworld/Planning-v0": {"family": "highway", "variant": "plain", "scenario": sc, "horizon_s": 1.5},
        "coworld/SceneReplay-v0": {"scenes": metric_cache(synthetic_scenes(3, seed=7))},
    }


IDS = sorted(k for k in gym.registry if k.startswith("coworld/"))


def test_the_registry_holds_the_coworld_envs():
    assert {"coworld/Planning-v0", "coworld/SceneReplay-v0"} <= set(IDS)


@pytest.fixture(scope="module")
def kwargs():
    return _small_kwargs()


@pytest.mark.parametrize("env_id", IDS)
def test_env_passes_all_three_checkers_without_warnings(env_id, kwargs):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    kw = kwargs.get(env_id, {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id, disable_env_checker=True, **kw).unwrapped
        gym_check(env, skip_render_check=True)
        env.close()
        env = gym.make(env_id, disable_env_checker=True, **kw).unwrapped
        sb3_check(env, warn=False)
        env.close()
        tenv = GymEnv(env_id, disable_env_checker=True, **kw)
        check_env_specs(tenv, seed=0)
        tenv.close()


def test_sb3_view_passes_sb3_check_with_its_advice_on():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    from coworld_rl.baselines.sb3 import SB3PlanningEnv
    from coworld_rl.envs.scenarios import HighwayConfig, ScenarioConfig

    sc = ScenarioConfig(highway=HighwayConfig(lanes=(2,), gap_range=(55.0, 65.0), warmup_s=1.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = SB3PlanningEnv(("highway",), (0, 100), scenario=sc, horizon_s=1.5)
        sb3_check(env, warn=True)
        env.close()
