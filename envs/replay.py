"""Scene replay as an RL environment: one open-loop planning decision per scene (NAVSIM-style).

Each episode is one step: ``reset`` shows a scene, ``step`` takes a whole 4 s plan ``(T, 3)``
(ego frame, metres / rad), scores it with the batched non-reactive PDMS scorer against the logged
agents and ends (``done = terminated = True``). Two front ends over the same scoring:

* :class:`SceneReplayEnv` — a TorchRL ``EnvBase`` with batch size ``[B·G]``: every reset draws
  ``B`` scenes (from its own seeded generator) and repeats each ``G`` times, rows ``b·G … b·G+G−1``
  being scene b's group (for group-relative advantages). Observation keys: ``scene_index ()``
  int64 (into the env's scene list), ``history (H, 3)``, ``velocity (2,)``, ``acceleration (2,)``,
  ``command ()`` — all t0 information (:class:`~coworld_rl.types.Observation`) — and, when the RL
  loop hands it a table of cached frozen features (``features={name: (M, …)}`` one row per
  scene), ``features/<name>`` for the rows' scenes. Action: ``action (T, 3)`` float32. Step
  output: ``reward (1,)`` (the shaped reward of :mod:`coworld_rl.rewards.shaping`) and every
  sub-metric as its own key ``metrics/<name> (1,)`` (nc, dac, ddc, ttc, ep, comfort, pdms, epdms).
* :class:`SceneReplayGymEnv` — the same as a Gymnasium env (batch 1), registered as
  ``coworld/SceneReplay-v0``: ``gymnasium.make("coworld/SceneReplay-v0", data="data/tiny")``.
  Observation: a Dict of history, velocity, acceleration, command and the current image;
  ``info["observation"]`` is the :class:`~coworld_rl.types.Observation` (its own read-only copies,
  opaque id), ``info["rewards"]`` (after ``step``) the named sub-metrics and ``info["scene_id"]``
  the same opaque id.

Nothing here imports model code (DESIGN §2): features arrive as plain tensors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from coworld_rl.data import load_scenes, resolve_subset
from coworld_rl.rewards import ScoringContext, score
from coworld_rl.rewards.shaping import RewardConfig, reward_parts
from coworld_rl.sealed import public_id
from coworld_rl.types import H_HIST, MAX_ABS_EGO, POSE_DIM, T_PLAN, Command, Scene

REWARD_KEYS: tuple[str, ...] = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "epdms")
"""Sub-metrics every step reports under ``metrics/<name>``."""


def _ego_tensors(scenes: Sequence[Scene]) -> dict[str, torch.Tensor]:
    """The t0 ego fields of ``scenes`` as ``(M, …)`` tensors (what a planner may see of the ego)."""
    return {
        "history": torch.from_numpy(np.stack([s.history for s in scenes])).float(),
        "velocity": torch.from_numpy(np.stack([s.velocity for s in scenes])).float(),
        "acceleration": torch.from_numpy(np.stack([s.acceleration for s in scenes])).float(),
        "command": torch.tensor([int(s.command) for s in scenes], dtype=torch.long),
    }


def score_plans(
    scenes: Sequence[Scene], plans: torch.Tensor, reward: RewardConfig, context: ScoringContext | None = None
) -> dict[str, torch.Tensor]:
    """``plans (B, G, T, 3)`` on ``B`` scenes -> ``{"reward": (B, G), <sub-metric>: (B, G)}`` float32."""
    ctx = context if context is not None else ScoringContext.from_scenes(scenes)
    res = score(ctx, plans.detach().double())
    return {"reward": reward_parts(res, reward)["reward"].float(), **{k: res[k].float() for k in REWARD_KEYS}}


class SceneReplayEnv(EnvBase):
    """Batched one-step scene replay for TorchRL (see the module doc for keys and shapes).

    ``scenes``: the scenes to draw from (with their EP reference cached, as the data loader gives
    them). ``features``: optional per-scene tensors ``{name: (M, …)}``, M = len(scenes).
    ``reward``: the shaping (default PDMS). ``seed`` seeds the scene draws.
    """

    def __init__(
        self,
        scenes: Sequence[Scene],
        group_size: int = 8,
        scenes_per_reset: int = 32,
        features: Mapping[str, torch.Tensor] | None = None,
        reward: RewardConfig | None = None,
        seed: int = 0,
        device: str = "cpu",
    ):
        if not scenes:
            raise ValueError("SceneReplayEnv: no scenes")
        if group_size < 1 or scenes_per_reset < 1:
            raise ValueError(
                f"SceneReplayEnv: group_size and scenes_per_reset must be >= 1, got {group_size}, {scenes_per_reset}"
            )
        super().__init__(device=device, batch_size=torch.Size([scenes_per_reset * group_size]))
        self.scenes, self.group_size, self.scenes_per_reset = list(scenes), group_size, scenes_per_reset
        self.reward_cfg = reward or RewardConfig()
        self.features = {k: v for k, v in (features or {}).items()}
        for k, v in self.features.items():
            if v.shape[0] != len(self.scenes):
                raise ValueError(f"SceneReplayEnv: features[{k!r}] has {v.shape[0]} rows for {len(self.scenes)} scenes")
        self.ego = _ego_tensors(self.scenes)
        self.rng = torch.Generator().manual_seed(int(seed))
        self._current: torch.Tensor | None = None  # (B,) scene indices of the open episodes
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n = self.batch_size
        obs = {
            "scene_index": Unbounded(shape=n, dtype=torch.long),
            "history": Unbounded(shape=(*n, H_HIST, POSE_DIM)),
            "velocity": Unbounded(shape=(*n, 2)),
            "acceleration": Unbounded(shape=(*n, 2)),
            "command": Categorical(len(Command), shape=n, dtype=torch.long),
            "metrics": Composite({k: Unbounded(shape=(*n, 1)) for k in REWARD_KEYS}, shape=n),
        }
        if self.features:
            obs["features"] = Composite(
                {k: Unbounded(shape=(*n, *v.shape[1:]), dtype=v.dtype) for k, v in self.features.items()}, shape=n
            )
        self.observation_spec = Composite(obs, shape=n)
        self.action_spec = Unbounded(shape=(*n, T_PLAN, POSE_DIM))
        self.reward_spec = Unbounded(shape=(*n, 1))
        flag = lambda: Categorical(2, shape=(*n, 1), dtype=torch.bool)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=n)

    # ------------------------------------------------------------------ rng (part of an exact resume)
    def get_rng_state(self) -> torch.Tensor:
        return self.rng.get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        self.rng.set_state(state)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(int(seed or 0))

    # ------------------------------------------------------------------ episodes
    @property
    def current_scenes(self) -> list[Scene]:
        """The B scenes of the open episodes (row b·G + g is scene b)."""
        return [self.scenes[i] for i in self._current.tolist()]

    def _observation(self, idx: torch.Tensor) -> dict:
        rows = idx.repeat_interleave(self.group_size)
        out = {
            "scene_index": rows,
            **{k: v[rows] for k, v in self.ego.items()},
            "metrics": TensorDict({k: torch.zeros(len(rows), 1) for k in REWARD_KEYS}, batch_size=[len(rows)]),
        }
        if self.features:
            out["features"] = TensorDict({k: v[rows] for k, v in self.features.items()}, batch_size=[len(rows)])
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        m, b = len(self.scenes), self.scenes_per_reset
        idx = torch.randperm(m, generator=self.rng)[:b] if b <= m else torch.randint(m, (b,), generator=self.rng)
        self._current = idx
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {**self._observation(idx), "done": done, "terminated": done.clone(), "truncated": done.clone()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._current is None:
            raise RuntimeError("SceneReplayEnv.step before reset")
        b, g = self.scenes_per_reset, self.group_size
        plans = tensordict["action"].reshape(b, g, T_PLAN, POSE_DIM)
        parts = score_plans(self.current_scenes, plans, self.reward_cfg)
        obs = self._observation(self._current)
        obs["metrics"] = TensorDict({k: parts[k].reshape(-1, 1) for k in REWARD_KEYS}, batch_size=[b * g])
        done = torch.ones(b * g, 1, dtype=torch.bool)
        return TensorDict(
            {
                **obs,
                "reward": parts["reward"].reshape(-1, 1),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
            batch_size=self.batch_size,
            device=self.device,
        )


class SceneReplayGymEnv(gym.Env):
    """One-step scene replay for Gymnasium (registered as ``coworld/SceneReplay-v0``).

    ``data``: a scene data directory (``coworld-rl collect``), or pass ``scenes`` directly.
    ``split`` / ``subset``: which scenes (``coworld_rl.data.load_scenes``). ``reward``: a
    :class:`RewardConfig` (default PDMS). The action is the plan ``(T, 3)`` in the ego frame.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        data: str | Path | None = None,
        scenes: Sequence[Scene] | None = None,
        split: str = "train",
        subset: str = "auto",
        reward: RewardConfig | None = None,
        limit: int | None = None,
    ):
        if scenes is None:
            if data is None:
                raise ValueError("SceneReplayGymEnv: pass data= (a scene directory) or scenes=")
            scenes = load_scenes(data, split, resolve_subset(data, subset), limit=limit)
        if not scenes:
            raise ValueError(f"SceneReplayGymEnv: no {split} scenes in {data}")
        self.scenes, self.reward_cfg = list(scenes), reward or RewardConfig()
        img = self.scenes[0].image
        # finite bounds (checkers warn on infinite ones): Scene validation keeps every pose within ±MAX_ABS_EGO
        box = lambda *shape: gym.spaces.Box(-MAX_ABS_EGO, MAX_ABS_EGO, shape, np.float32)  # noqa: E731
        self.observation_space = gym.spaces.Dict(
            {
                "history": box(H_HIST, POSE_DIM),
                "velocity": box(2),
                "acceleration": box(2),
                "command": gym.spaces.Discrete(len(Command)),
                "image": gym.spaces.Box(0, 255, img.shape, np.uint8),
            }
        )
        self.action_space = gym.spaces.Box(-200.0, 200.0, (T_PLAN, POSE_DIM), np.float32)
        self._scene: Scene | None = None

    def _obs(self, scene: Scene) -> dict:
        """Fresh writable arrays every call (checkers and wrappers may edit them; nothing reaches the scene)."""
        o = scene.observation()
        return {
            "history": np.array(o.history, np.float32),
            "velocity": np.array(o.velocity, np.float32),
            "acceleration": np.array(o.acceleration, np.float32),
            "command": int(o.command),
            "image": np.array(o.image, np.uint8),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        i = int(options["scene"]) if options and "scene" in options else int(self.np_random.integers(len(self.scenes)))
        self._scene = self.scenes[i]
        return self._obs(self._scene), {"observation": self._scene.observation(), "scene_index": i}

    def step(self, action):
        if self._scene is None:
            raise RuntimeError("SceneReplayGymEnv.step before reset")
        plan = torch.as_tensor(np.asarray(action, np.float64)).reshape(1, 1, T_PLAN, POSE_DIM)
        parts = score_plans([self._scene], plan, self.reward_cfg)
        rewards = {k: float(parts[k]) for k in REWARD_KEYS}
        obs, scene = self._obs(self._scene), self._scene
        self._scene = None
        return obs, float(parts["reward"]), True, False, {"rewards": rewards, "scene_id": public_id(scene.scene_id)}


__all__ = ["REWARD_KEYS", "SceneReplayEnv", "SceneReplayGymEnv", "score_plans"]
