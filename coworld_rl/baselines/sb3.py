"""``coworld-rl baseline sb3 --algo ppo|sac``: stable-baselines3 policies trained from scratch in PlanningEnv.

    coworld-rl baseline sb3 --algo ppo --out runs/tiny            # -> runs/tiny/sb3-ppo/checkpoint
    coworld-rl eval --planner runs/tiny/sb3-ppo --data DIR        # open-loop row (test split)
    coworld-rl eval closed-loop --planner runs/tiny/sb3-ppo     # closed-loop row

Same env, reward and env-step budget as closed-loop RL (``coworld-rl rl ppo``'s tiny
preset: 8 iterations x 64 env steps = 512; families drawn uniformly per episode, seeds from the
train range). A ``MultiInputPolicy`` reads a Dict view of the observation, made by
:func:`features` from the planner's :class:`~coworld_rl.types.Observation` (so the open-loop
eval, which hands planners Observations, and the env see the same thing):

* ``image`` — the current 64x64 frame subsampled to 16x16 (every 4th pixel), flattened, in [0, 1]
  (a flat vector instead of SB3's CNN: the CNN costs more than the env at this budget);
* ``state`` — ego history (scaled), velocity, acceleration, yaw rate, steering, command and family
  one-hot, the 8 nearest agents at t0 (x, y, sin/cos heading, velocity, valid), and the lateral
  offset of the route's centreline at 0, 10, ..., 60 m ahead.

Action: ``a`` in ``[-1, 1]^(8 x 3)``, a residual on the constant-velocity plan:
``plan_k = cv_k + (2.5 k a_x m, 0.5 k a_y m, 0.05 k a_psi rad)`` for poses k = 1..8 (SAC needs a
bounded symmetric box; a zero action drives straight on at the current speed).

Saving: never SB3's zip (pickle). The policy's ``state_dict`` goes to ``model.safetensors`` with the
config as JSON (:func:`coworld_rl.checkpoint.save_checkpoint`, atomic); the model is rebuilt from
the config and the weights loaded. A checkpoint is written every ``ckpt_every`` env steps and at the
end; ``--resume`` continues from the last one: policy weights, step count, the optimiser states
(SAC: actor, critic and entropy coefficient with its optimiser), SAC's replay buffer and the
episode log, all in the checkpoint's ``trainer.pt`` (tensors, ``torch.load(weights_only=True)``),
written atomically with the weights. SB3's own ``save`` / ``save_replay_buffer`` pickle, so they
are not used. Not restored: the env's and the global RNG streams (a resumed run is not bit-exact).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from coworld_rl.checkpoint import load_checkpoint, save_checkpoint
from coworld_rl.config import cli
from coworld_rl.data import atomic_write_json
from coworld_rl.envs.planning import PlanningEnv, to_observation
from coworld_rl.types import DT_PLAN, SCENARIO_FAMILIES, T_PLAN

N_AGENTS = 8
AHEAD = np.arange(0.0, 61.0, 10.0)
STATE_DIM = 12 + 6 + 4 + 4 + N_AGENTS * 7 + len(AHEAD)
IMAGE_DIM = 3 * 16 * 16
RESIDUAL = np.array([2.5, 0.5, 0.05], np.float32)
"""Residual scale per pose index k (metres, metres, radians), times k."""


@dataclass
class SB3Config:
    """``coworld-rl baseline sb3`` options."""

    algo: str = "ppo"
    """``ppo`` or ``sac``."""
    out: Path = Path("runs/tiny")
    """Run folder; this job writes ``OUT/sb3-<algo>``."""
    steps: int = 512
    """Env-step budget (closed-loop RL's tiny preset: 8 iterations x 64)."""
    families: tuple[str, ...] = SCENARIO_FAMILIES
    """Families episodes are drawn from (uniformly)."""
    train_seeds: tuple[int, int] = (0, 5_000_000)
    """Episode seeds [low, high): collect's train range (held-out seeds are never trained on)."""
    horizon_s: float = 10.0
    """Truncate training episodes after this many seconds."""
    learning_rate: float = 3e-4
    n_steps: int = 64
    """PPO rollout length (env steps per update)."""
    batch_size: int = 32
    hidden: int = 64
    """Width of the two hidden layers of the policy and value MLPs."""
    ckpt_every: int = 128
    """Env steps between checkpoints."""
    resume: bool = False
    """Continue from ``OUT/sb3-<algo>/checkpoint`` if it exists."""
    seed: int = 0
    threads: int = 1
    progress: bool = True
    n_envs: int = 1
    """Episodes in lockstep (an SB3 ``VecEnv``, :func:`make_vec_env`; env i seeded ``seed + i``). PPO's
    rollout is then ``n_steps`` x ``n_envs`` env steps; 1 trains on the single env as before."""
    vec_env: str = "dummy"
    """SB3's ``VecEnv`` with ``n_envs > 1``: ``dummy`` (``DummyVecEnv``, this process) or ``subproc``
    (``SubprocVecEnv``, one process per env)."""

    def __post_init__(self) -> None:
        if self.algo not in ("ppo", "sac"):
            raise ValueError(f"SB3Config.algo must be 'ppo' or 'sac', got {self.algo!r}")
        if self.vec_env not in ("dummy", "subproc"):
            raise ValueError(f"SB3Config.vec_env must be 'dummy' or 'subproc', got {self.vec_env!r}")
        for name in ("steps", "n_steps", "batch_size", "hidden", "ckpt_every", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"SB3Config.{name} must be >= 1, got {getattr(self, name)}")
        self.families = tuple(self.families)
        if not self.families or any(f not in SCENARIO_FAMILIES for f in self.families):
            raise ValueError(f"SB3Config.families must be among {SCENARIO_FAMILIES}, got {self.families}")
        if not 0 <= self.train_seeds[0] < self.train_seeds[1]:
            raise ValueError(f"SB3Config.train_seeds must be [low, high), got {self.train_seeds}")
        self.out = Path(self.out)


def tiny() -> SB3Config:
    return SB3Config()


def full() -> SB3Config:
    return SB3Config(out=Path("runs/full"), steps=200 * 256 * 8, n_steps=256, batch_size=64, hidden=256)


PRESETS = {"tiny": tiny, "full": full}


# ----------------------------------------------------------------------------------- the view
def _first(a) -> float:
    return float(np.asarray(a).reshape(-1)[0])


def features(o: Any) -> dict[str, np.ndarray]:
    """The policy's Dict input from an :class:`~coworld_rl.types.Observation` (or a Scene: only its
    t0 fields are read)."""
    st = np.zeros(STATE_DIM, np.float32)
    i = 0

    def put(v):
        nonlocal i
        v = np.asarray(v, np.float32).reshape(-1)
        st[i : i + len(v)] = v
        i += len(v)

    put(np.asarray(o.history, np.float32) / np.array([50.0, 10.0, 1.0], np.float32))
    put(np.asarray(o.velocity) / 30.0)
    put(np.asarray(o.acceleration) / 5.0)
    put([_first(o.yaw_rate), _first(o.steering)])
    put(np.eye(4)[int(o.command)])
    put(np.eye(4)[SCENARIO_FAMILIES.index(o.scenario)])
    agents, valid, vel = (
        np.asarray(o.agents)[0],
        np.asarray(o.agents_valid)[0].astype(bool),
        np.asarray(o.agents_velocity)[0],
    )
    idx = np.nonzero(valid)[0]
    idx = idx[np.argsort(np.hypot(agents[idx, 0], agents[idx, 1]), kind="stable")][:N_AGENTS]
    rows = np.zeros((N_AGENTS, 7), np.float32)
    a = agents[idx]
    rows[: len(idx)] = (
        np.stack(
            [
                a[:, 0] / 50,
                a[:, 1] / 10,
                np.sin(a[:, 2]),
                np.cos(a[:, 2]),
                vel[idx, 0] / 30,
                vel[idx, 1] / 30,
                np.ones(len(idx)),
            ],
            -1,
        )
        if len(idx)
        else 0.0
    )
    put(rows)
    lanes = np.asarray(o.lanes)[np.asarray(o.lane_on_centerline, bool)]
    lv = np.asarray(o.lanes_valid)[np.asarray(o.lane_on_centerline, bool)]
    pts = lanes[lv.astype(bool)] if lanes.size else np.zeros((0, 2))
    if len(pts):
        j = np.abs(pts[None, :, 0] - AHEAD[:, None]).argmin(1)
        put(pts[j, 1] / 10.0)
    img = np.asarray(o.history_frames)[-1][:, ::4, ::4]
    return {"image": (img.reshape(-1).astype(np.float32) / 255.0), "state": st}


def observation_space() -> gym.spaces.Dict:
    return gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0.0, 1.0, (IMAGE_DIM,), np.float32),
            "state": gym.spaces.Box(-1e3, 1e3, (STATE_DIM,), np.float32),
        }
    )


def action_space() -> gym.spaces.Box:
    return gym.spaces.Box(-1.0, 1.0, (T_PLAN * 3,), np.float32)


def to_plan(action: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """``action (B, 24)`` in [-1, 1], ``speed (B,)`` -> plans ``(B, T, 3)`` (module doc)."""
    a = np.clip(np.asarray(action, np.float32).reshape(-1, T_PLAN, 3), -1.0, 1.0)
    k = np.arange(1, T_PLAN + 1, dtype=np.float32)
    plan = a * RESIDUAL[None, None] * k[None, :, None]
    plan[..., 0] += np.asarray(speed, np.float32)[:, None] * k[None] * DT_PLAN
    return plan


class SB3PlanningEnv(gym.Env):
    """PlanningEnv episodes (family and seed drawn per reset) seen through :func:`features`, with the
    residual action of :func:`to_plan`. Reward, termination and info are PlanningEnv's."""

    metadata = {"render_modes": []}

    def __init__(self, families: tuple[str, ...], seeds: tuple[int, int], seed: int = 0, **kwargs):
        self.envs = {f: PlanningEnv(family=f, **kwargs) for f in families}
        self.families, self.seeds = tuple(families), tuple(seeds)
        self.observation_space, self.action_space = observation_space(), action_space()
        self._draw = np.random.default_rng(seed)
        self.current = self.envs[self.families[0]]
        self._speed = 0.0

    def _view(self, obs: dict) -> dict:
        self._speed = float(np.hypot(*obs["velocity"]))
        return features(to_observation(obs))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._draw = np.random.default_rng(seed)
        self.current = self.envs[self.families[int(self._draw.integers(len(self.families)))]]
        obs, info = self.current.reset(seed=int(self._draw.integers(*self.seeds)))
        return self._view(obs), info

    def step(self, action):
        plan = to_plan(action, np.array([self._speed]))[0]
        obs, r, term, trunc, info = self.current.step(plan)
        return self._view(obs), r, term, trunc, info


def make_vec_env(cfg: SB3Config):
    """SB3's own ``VecEnv`` (``DummyVecEnv`` or ``SubprocVecEnv``, Monitor-wrapped by SB3's
    ``make_vec_env``) over ``cfg.n_envs`` :class:`SB3PlanningEnv` s; env i draws its episodes from
    ``seed + i`` (its first reset), so a batched run equals ``n_envs`` single runs with those seeds."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    return sb3_make_vec_env(
        SB3PlanningEnv,
        n_envs=cfg.n_envs,
        seed=cfg.seed,
        vec_env_cls=DummyVecEnv if cfg.vec_env == "dummy" else SubprocVecEnv,
        env_kwargs={"families": cfg.families, "seeds": cfg.train_seeds, "horizon_s": cfg.horizon_s},
    )


# ----------------------------------------------------------------------------------- model
def build_model(cfg: SB3Config, env: gym.Env | None = None):
    """The SB3 model for ``cfg`` (``env`` None: a spaces-only stand-in, to rebuild a saved policy)."""
    import torch
    from stable_baselines3 import PPO, SAC

    if env is None:
        env = _SpacesOnly()
    kw = dict(
        policy_kwargs={"net_arch": [cfg.hidden, cfg.hidden]},
        learning_rate=cfg.learning_rate,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    if cfg.algo == "ppo":
        return PPO("MultiInputPolicy", env, n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=4, **kw)
    torch.manual_seed(cfg.seed)
    return SAC(
        "MultiInputPolicy",
        env,
        buffer_size=max(cfg.steps, 1000),
        learning_starts=min(64, cfg.steps // 4),
        batch_size=cfg.batch_size,
        train_freq=1,
        gradient_steps=1,
        **kw,
    )


class _SpacesOnly(gym.Env):
    def __init__(self):
        self.observation_space, self.action_space = observation_space(), action_space()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, True, False, {}


def _config_dict(cfg: SB3Config) -> dict:
    d = asdict(cfg)
    d["out"] = str(cfg.out)
    return d


def save(model, cfg: SB3Config, path: Path, metrics: dict | None = None, episodes: list[dict] | None = None) -> Path:
    """Atomic checkpoint: policy weights (safetensors) + config/meta JSON + the resume state
    (:func:`training_state`, ``trainer.pt``); no pickle."""
    return save_checkpoint(
        path,
        state_dict=model.policy.state_dict(),
        config=_config_dict(cfg),
        stage="sb3",
        step=int(model.num_timesteps),
        metrics=metrics or {},
        meta_extra={"algo": cfg.algo},
        trainer_state=training_state(model, episodes or []),
    )


def _buffer_arrays(buf) -> dict[str, np.ndarray]:
    """The arrays of an SB3 (Dict)ReplayBuffer, by name (``observations/image``, ``actions``, ...)."""
    out = {}
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        a = getattr(buf, name, None)
        if isinstance(a, dict):
            out.update({f"{name}/{k}": v for k, v in a.items()})
        elif a is not None:
            out[name] = a
    return out


def training_state(model, episodes: list[dict]) -> dict:
    """What resuming needs beyond the policy weights, as tensors and plain values: every optimiser
    state SB3 itself would save (``model.get_parameters()`` less the policy), its extra tensors
    (SAC's ``log_ent_coef``), the filled part of the replay buffer, the update count, the episodes."""
    import torch

    _, tensors = model._get_torch_save_params()
    state = {
        "optimizers": {k: v for k, v in model.get_parameters().items() if k != "policy"},
        "tensors": {n: getattr(model, n).detach().clone() for n in tensors},
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "episodes": list(episodes),
    }
    buf = getattr(model, "replay_buffer", None)
    if buf is not None:
        n = buf.buffer_size if buf.full else buf.pos
        state["replay"] = {
            "pos": int(buf.pos),
            "full": bool(buf.full),
            "arrays": {k: torch.from_numpy(np.ascontiguousarray(a[:n])) for k, a in _buffer_arrays(buf).items()},
        }
    return state


def restore_training_state(model, state: dict, where: Path) -> list[dict]:
    """Put :func:`training_state` back into a freshly built ``model``; returns the episode log."""
    import torch

    model.set_parameters(state["optimizers"], exact_match=False)
    with torch.no_grad():
        for n, t in state["tensors"].items():
            getattr(model, n).copy_(t)
    model._n_updates = state["n_updates"]
    replay, buf = state.get("replay"), getattr(model, "replay_buffer", None)
    if replay is not None and buf is not None:
        arrays = _buffer_arrays(buf)
        for k, t in replay["arrays"].items():
            if k not in arrays or t.shape[1:] != arrays[k].shape[1:] or len(t) > len(arrays[k]):
                raise SystemExit(
                    f"baseline sb3: {where}: replay buffer array {k!r} of shape {tuple(t.shape)} does not "
                    f"fit this run's buffer {arrays[k].shape if k in arrays else 'without it'}"
                )
            arrays[k][: len(t)] = t.numpy()
        buf.pos, buf.full = replay["pos"], replay["full"]
    return list(state["episodes"])


def load_model(path: Path | str):
    """``(model, cfg, meta)`` from a checkpoint folder written by :func:`save`."""
    ck = load_checkpoint(path, stage="sb3")
    raw = dict(ck.config)
    raw["out"] = Path(raw["out"])
    raw["families"] = tuple(raw["families"])
    raw["train_seeds"] = tuple(raw["train_seeds"])
    cfg = SB3Config(**raw)
    model = build_model(cfg)
    model.policy.load_state_dict(ck.state_dict)
    model.num_timesteps = int(ck.meta["step"])
    return model, cfg, ck.meta


class SB3Planner:
    """A trained SB3 policy as a planner: ``plan(batch) -> (B, T, 3)`` (deterministic)."""

    privileged = False

    def __init__(self, model, name: str = "sb3"):
        self.model, self.name = model, name

    def plan(self, batch):
        import torch

        recs = batch.scenes if hasattr(batch, "scenes") else list(batch)
        feats = [features(o) for o in recs]
        obs = {k: np.stack([f[k] for f in feats]) for k in ("image", "state")}
        action, _ = self.model.predict(obs, deterministic=True)
        speed = np.array([float(np.hypot(*o.velocity)) for o in recs])
        return torch.as_tensor(to_plan(action, speed))


def load_planner(path: Path, device: str = "cpu") -> SB3Planner:
    """Registry loader (``meta.json`` stage ``sb3``)."""
    model, cfg, _ = load_model(path)
    return SB3Planner(model, f"sb3-{cfg.algo}")


# ----------------------------------------------------------------------------------- training
def train(cfg: SB3Config) -> Path:
    """Train (or resume) and save; returns the checkpoint folder."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(cfg.threads)
    run_dir = cfg.out / f"sb3-{cfg.algo}"
    ckpt = run_dir / "checkpoint"
    if cfg.n_envs > 1:
        env = make_vec_env(cfg)
    else:
        env = SB3PlanningEnv(cfg.families, cfg.train_seeds, seed=cfg.seed, horizon_s=cfg.horizon_s)
    model = build_model(cfg, env)
    done, episodes = 0, []
    if cfg.resume and (ckpt / "meta.json").exists():
        ck = load_checkpoint(ckpt, stage="sb3")
        model.policy.load_state_dict(ck.state_dict)
        state = ck.trainer_state()
        if state is not None:  # checkpoints before the resume state: weights and step count only
            episodes = restore_training_state(model, state, ckpt)
        done = int(ck.meta["step"])
        print(f"baseline sb3: resuming {ckpt} at step {done}", file=sys.stderr)
    model.num_timesteps = done
    run_dir.mkdir(parents=True, exist_ok=True)

    class Log(BaseCallback):
        def __init__(self):
            super().__init__()
            self.last = done

        def _on_step(self) -> bool:
            for info, d in zip(self.locals.get("infos", []), self.locals.get("dones", [])):
                if d and "episode" in info:
                    episodes.append(
                        {
                            "step": int(self.num_timesteps),
                            "return": float(info["episode"]["r"]),
                            "length": int(info["episode"]["l"]),
                            "crashed": bool(info.get("crashed")),
                            "offroad": bool(info.get("offroad")),
                        }
                    )
            if self.num_timesteps - self.last >= cfg.ckpt_every:
                self.last = self.num_timesteps
                save(model, cfg, ckpt, _metrics(episodes), episodes)
            return True

    remaining = cfg.steps - done
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Log(), progress_bar=cfg.progress, reset_num_timesteps=False)
    metrics = _metrics(episodes)
    save(model, cfg, ckpt, metrics, episodes)
    atomic_write_json(run_dir / "episodes.json", episodes)
    print(json.dumps({"checkpoint": str(ckpt), "steps": int(model.num_timesteps), **metrics}))
    return ckpt


def _metrics(episodes: list[dict]) -> dict:
    if not episodes:
        return {"episodes": 0}
    last = episodes[-20:]
    return {
        "episodes": len(episodes),
        "mean_return_last20": float(np.mean([e["return"] for e in last])),
        "crash_rate_last20": float(np.mean([e["crashed"] for e in last])),
        "offroad_rate_last20": float(np.mean([e["offroad"] for e in last])),
    }


run = train
"""The job's ``run(cfg)``: :func:`train`."""


def main(argv: list[str] | None = None) -> int:
    cfg = cli(PRESETS, argv, prog="coworld-rl baseline sb3", description=__doc__.split("\n\n")[0])
    train(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
