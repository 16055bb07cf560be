"""Perturbed starts with expert relabelling (PlanTF / ChauffeurNet-style anti-drift data), at collection.

With probability ``p`` per cut scene (:class:`PerturbConfig`), the ego's state at the scene's t0 is
displaced: a longitudinal and a lateral offset in the ego frame (+y to the driver's right), a heading
offset and a relative speed change, each drawn uniformly within its bound (PlanTF's
``state_perturbation``: p 0.5, +-1.0 m, +-0.75 m, +-0.35 rad). The scene is then re-cut from that
state, and its ground truth is the plan the EXPERT drives from there: no smoothing, the IDM/MOBIL
expert itself, in the episode's own reactive traffic.

The exact and cheap way to get that plan. The episode is deterministic in ``(family, variant, seed,
config)``, so it is simulated a second time up to the last perturbed tick; at each perturbed tick the
live :class:`~coworld_rl.envs.scenarios.Episode` is forked (:func:`fork_episode`: a deep copy of the
road, its vehicles and random generator, with the scenario's scripted hooks re-bound to the copy, the
static road network shared), the fork's ego is displaced, and the fork runs 4 s of the same loop
(scripted events included) while the original goes on. Cost per episode: one more simulation of
the episode plus 40 ticks per perturbed scene (instead of a fresh replay of the whole prefix per
scene). An unperturbed fork reproduces the log bit for bit (tested), so a perturbed scene differs
from its original only by the displacement and its consequences.

What a perturbed scene holds (all consistent with the displaced pose ``P'``):

* ``future``: the fork's ego poses at +0.5 ... +4 s in the frame of ``P'`` (the expert's plan from
  the perturbed state); ``agents`` / ``agents_velocity``: the fork's traffic over 0 ... 4 s (it reacts
  to the displaced expert); ``expert_crashed``, ``events`` and the command (from the route at ``P'``)
  from the fork as well.
* history (``history_mode="rigid"``): the ego's logged past moves rigidly with its t0 pose, and its
  positions in the ego frame are scaled by the speed factor, so the history's finite-difference speed,
  the acceleration and the yaw rate match the perturbed speed: the ego-frame ``history`` is the
  original one with ``x, y`` times ``1 + dv``. ``history_mode="zero"`` writes a still history (all
  rows 0) instead, as a planner without ego history would see it.
* frames: re-rendered, the history frames with the ego at its moved past poses and the traffic as
  logged, the current one at ``P'``, the future frames from the fork.
* lanes: cut around ``P'``.
* ``perturbation``: ``(dx, dy, dpsi, dv)`` (m, m, rad, relative speed change), and the scene id gets
  the suffix ``-p``; unperturbed scenes keep ``()`` and their shard bytes are those of a collection
  without this option.

Steering stays the logged command at t0 (the expert's controller corrects the heading error from the
next tick on). Perturbed scenes go through the scene filter like any other (a displacement that
makes the expert leave the road or crash drops the scene there).
"""

from __future__ import annotations

import copy
import types
from dataclasses import dataclass

import numpy as np

from coworld_rl.envs.cutting import FUT, HIST, CutConfig, SceneCutter
from coworld_rl.envs.scenarios import Episode, EpisodeLog, ScenarioConfig
from coworld_rl.envs.scenarios.episode import _Context
from coworld_rl.envs.scenarios.log import _Recorder
from coworld_rl.frames import ego_to_world_poses, world_to_ego_poses
from coworld_rl.types import DT_SIM, SPLITS, Scene

HISTORY_MODES = ("rigid", "zero")


@dataclass
class PerturbConfig:
    """Perturbed starts at collection (module doc). Off by default (``p = 0``); PlanTF uses ``p = 0.5``
    with the bounds below."""

    p: float = 0.0
    """Probability that a cut scene is replaced by its perturbed version (0: off, shards unchanged)."""
    longitudinal: float = 1.0
    """Bound of the longitudinal offset (m, ego frame +x), drawn uniformly in [-b, b]."""
    lateral: float = 0.75
    """Bound of the lateral offset (m, ego frame +y = driver's right)."""
    heading: float = 0.35
    """Bound of the heading offset (rad)."""
    speed: float = 0.1
    """Bound of the relative speed change: speed times 1 + u, u in [-b, b]."""
    splits: tuple[str, ...] = ("train",)
    """Splits whose scenes are perturbed (val / test stay the benchmark's unperturbed scenes)."""
    history_mode: str = "rigid"
    """``rigid``: the logged past moves with the t0 pose (speed-scaled, see module doc); ``zero``: a
    still history (every row 0)."""

    def __post_init__(self) -> None:
        self.splits = tuple(self.splits)
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"PerturbConfig.p must be in [0, 1], got {self.p}")
        for name, hi in (("longitudinal", 5.0), ("lateral", 2.0), ("heading", 1.0), ("speed", 0.5)):
            v = getattr(self, name)
            if not 0.0 <= v <= hi:
                raise ValueError(f"PerturbConfig.{name} must be in [0, {hi}], got {v}")
        if set(self.splits) - set(SPLITS):
            raise ValueError(f"PerturbConfig.splits must be a subset of {SPLITS}, got {self.splits}")
        if self.history_mode not in HISTORY_MODES:
            raise ValueError(f"PerturbConfig.history_mode must be one of {HISTORY_MODES}, got {self.history_mode!r}")

    @property
    def enabled(self) -> bool:
        return self.p > 0.0

    def applies(self, split: str) -> bool:
        return self.enabled and split in self.splits

    @property
    def bounds(self) -> np.ndarray:
        """``(4,)`` bounds of (dx, dy, dpsi, dv)."""
        return np.array([self.longitudinal, self.lateral, self.heading, self.speed], float)


def draw(cfg: PerturbConfig, seed: int, tick: int) -> np.ndarray | None:
    """The perturbation ``(dx, dy, dpsi, dv)`` of the scene at ``tick`` of episode ``seed``, or None
    (probability ``1 - p``). Seeded by (seed, tick) only: the same scene gets the same draw whatever
    the worker, shard or stride."""
    rng = np.random.default_rng([int(seed), int(tick), 0x9E3779B1])
    u = rng.random()
    delta = rng.uniform(-1.0, 1.0, 4) * cfg.bounds
    return delta if u < cfg.p else None


# ----------------------------------------------------------------------------------- forking
def _clone(value, memo: dict):
    """Deep copy through ``memo``; functions with closures are rebuilt over copied cells (deepcopy
    itself shares functions, which would leave a scripted hook acting on the original road)."""
    if isinstance(value, types.FunctionType):
        if id(value) in memo:
            return memo[id(value)]
        if not value.__closure__:
            return value
        cells = []
        for cell in value.__closure__:
            try:
                cells.append(types.CellType(_clone(cell.cell_contents, memo)))
            except ValueError:  # an empty cell (a name assigned later in the builder)
                cells.append(types.CellType())
        fn = types.FunctionType(value.__code__, value.__globals__, value.__name__, value.__defaults__, tuple(cells))
        fn.__kwdefaults__ = value.__kwdefaults__
        memo[id(value)] = fn
        return fn
    if isinstance(value, (list, tuple)) and any(isinstance(v, types.FunctionType) for v in value):
        return type(value)(_clone(v, memo) for v in value)
    return copy.deepcopy(value, memo)


def fork_episode(ep: Episode) -> Episode:
    """A copy of the live episode ``ep`` that runs on by itself: road, vehicles, random generator,
    scripted hooks and events are copied (the road network, static, is shared); its recorder starts
    empty and keeps the log ids of the objects it shares with ``ep``. ``ep`` is left untouched."""
    built = ep.built
    net = built.road.network
    memo: dict = {id(net): net}
    for lane in net.lanes_list():
        memo[id(lane)] = lane
    fork = copy.copy(ep)  # settings shared; the state below is replaced by copies
    nb = copy.copy(built)
    nb.road = copy.deepcopy(built.road, memo)
    nb.ego = copy.deepcopy(built.ego, memo)
    nb.schedule = [(t, _clone(fn, memo)) for t, fn in built.schedule]
    for name in ("every_second", "every_tick", "windows_fn", "max_time_fn", "stop_fn"):
        setattr(nb, name, _clone(getattr(built, name), memo))
    fork.built = nb
    rec, old = _Recorder.__new__(_Recorder), ep.rec
    rec.road, rec.ego = nb.road, nb.ego
    rec.ids, rec._keyed = {}, []
    for obj in old._keyed:
        if id(obj) in memo:  # on the road now (objects that left it are not copied)
            twin = memo[id(obj)]
            rec.ids[id(twin)] = old.ids[id(obj)]
            rec._keyed.append(twin)
    rec.size, rec.obstacle = list(old.size), list(old.obstacle)
    rec.rows, rec.ego_lane, rec.ego_crashed, rec.ego_changing, rec.ego_yield = [], [], [], [], []
    fork.rec = rec
    fork.ctx = _Context(rec, lambda: fork.k * DT_SIM)
    fork.ctx.events = list(ep.ctx.events)
    fork.ctx._once = set(ep.ctx._once)
    fork.schedule = [(t, i, _clone(fn, memo)) for t, i, fn in ep.schedule]
    return fork


def displace_ego(ep: Episode, delta: np.ndarray) -> None:
    """Move the ego of ``ep`` by ``delta = (dx, dy, dpsi, dv)``: ego-frame offsets, a heading offset
    and a relative speed change; its lane is looked up again."""
    ego = ep.ego
    dx, dy, dpsi = (float(x) for x in delta[:3])
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    # written out (not frames.ego_to_world_poses, which wraps psi): a zero delta leaves the state exact
    ego.position = np.array([ego.position[0] + c * dx - s * dy, ego.position[1] + s * dx + c * dy], float)
    ego.heading = float(ego.heading) + dpsi
    ego.speed = float(ego.speed) * (1.0 + float(delta[3]))
    with ep.simulating():
        ego.on_state_update()


def run_fork(ep: Episode, ticks: int = FUT) -> dict:
    """Record the fork's current tick, then advance and record ``ticks`` more; the recorded arrays
    ``pose (ticks+1, V, 3)``, ``speed``, ``steering``, ``present``, the per-tick ego flags, object
    sizes and the events so far."""
    ep.record()
    for _ in range(ticks):
        ep.advance()
        ep.record()
    pose, speed, steer, present = ep.rec.arrays()
    return {
        "pose": pose,
        "speed": speed,
        "steering": steer,
        "present": present,
        "size": np.asarray(ep.rec.size, float),
        "is_obstacle": np.asarray(ep.rec.obstacle, bool),
        "ego_lane": list(ep.rec.ego_lane),
        "ego_crashed": np.asarray(ep.rec.ego_crashed, bool),
        "ego_changing_lane": np.asarray(ep.rec.ego_changing, bool),
        "ego_yielding": np.asarray(ep.rec.ego_yield, bool),
        "events": list(ep.ctx.events),
    }


def relabel_rollouts(
    log: EpisodeLog, deltas: dict[int, np.ndarray], scenario: ScenarioConfig | None = None, fast: bool = True
) -> dict[int, dict]:
    """Simulate the episode of ``log`` again and, at each tick ``k`` of ``deltas``, fork it, displace the
    fork's ego by ``deltas[k]`` and run it for 4 s (:func:`run_fork`). ``scenario`` and ``fast`` must be
    the ones that made ``log``; the replay is checked against it (a mismatch is an error, never a
    silently different label)."""
    if not deltas:
        return {}
    ep = Episode(log.family, log.variant, log.seed, scenario, fast)
    out: dict[int, dict] = {}
    last = max(deltas)
    for k in range(last + 1):
        ep.record()
        if k in deltas:
            got = np.asarray([ep.ego.position[0], ep.ego.position[1], ep.ego.heading])
            if not np.array_equal(got, log.pose[k, 0]):
                raise RuntimeError(
                    f"perturb: the replay of {log.family}/{log.variant} seed {log.seed} differs from its log at "
                    f"tick {k} (ego {got} vs {log.pose[k, 0]}): pass the ScenarioConfig that made the log"
                )
            fork = fork_episode(ep)
            displace_ego(fork, deltas[k])
            out[k] = run_fork(fork)
        ep.advance()
    return out


# ----------------------------------------------------------------------------------- re-cutting
def perturbed_log(log: EpisodeLog, k: int, delta: np.ndarray, roll: dict, history_mode: str = "rigid") -> EpisodeLog:
    """The log a perturbed scene at tick ``k`` is cut from: ticks ``< k`` from ``log`` with the ego's
    past moved (``history_mode``, module doc), ticks ``k ... k + 40`` from the fork ``roll``."""
    n = roll["pose"].shape[0]
    v = roll["pose"].shape[1]
    ticks = log.num_ticks
    v_k = min(v, log.pose.shape[1])
    pose = np.full((ticks, v, 3), np.nan)
    speed, steer = np.zeros((ticks, v)), np.zeros((ticks, v))
    present = np.zeros((ticks, v), bool)
    # objects seen before k have log ids below the fork's first new id: the log's own columns
    pose[:k, :v_k], speed[:k, :v_k] = log.pose[:k, :v_k], log.speed[:k, :v_k]
    steer[:k, :v_k], present[:k, :v_k] = log.steering[:k, :v_k], log.present[:k, :v_k]
    pose[k : k + n], speed[k : k + n] = roll["pose"], roll["speed"]
    steer[k : k + n], present[k : k + n] = roll["steering"], roll["present"]
    origin, new_origin = log.pose[k, 0], roll["pose"][0, 0]
    scale = 1.0 + float(delta[3])
    past = world_to_ego_poses(log.pose[:k, 0], origin)
    if history_mode == "rigid":
        past[:, :2] *= scale
        speed[:k, 0] = log.speed[:k, 0] * scale
    else:  # still: every past pose at the t0 pose, at the t0 speed (no motion cue from the past)
        past[:] = 0.0
        speed[:k, 0] = roll["speed"][0, 0]
        steer[:k, 0] = roll["steering"][0, 0]
    pose[:k, 0] = ego_to_world_poses(past, new_origin)

    def joined(a, b):
        return np.concatenate([np.asarray(a[:k]), np.asarray(b), np.asarray(a[k + n :])])

    plog = copy.copy(log)
    plog.pose, plog.speed, plog.steering, plog.present = pose, speed, steer, present
    plog.size, plog.is_obstacle = roll["size"], roll["is_obstacle"]
    plog.ego_lane = list(log.ego_lane[:k]) + list(roll["ego_lane"]) + list(log.ego_lane[k + n :])
    plog.ego_crashed = joined(log.ego_crashed, roll["ego_crashed"])
    plog.ego_changing_lane = joined(log.ego_changing_lane, roll["ego_changing_lane"])
    plog.ego_yielding = joined(log.ego_yielding, roll["ego_yielding"])
    plog.events = roll["events"]
    return plog


def perturbed_scene(
    cutter: SceneCutter, k: int, delta: np.ndarray, roll: dict, history_mode: str = "rigid"
) -> tuple[Scene, float]:
    """The scene at tick ``k`` cut from :func:`perturbed_log` with ``cutter``'s map, lanes and renderer
    (its own frame cache: the frames differ), tagged with ``perturbation``; and the render seconds."""
    pc = copy.copy(cutter)
    pc.log = perturbed_log(cutter.log, k, delta, roll, history_mode)
    pc._frames = {}
    pc.render_seconds = 0.0
    spd = pc.log.speed[:, 0]
    pc.ego_acc = np.concatenate([[0.0], np.diff(spd) / pc.log.dt])
    scene = pc.scene(k)
    # its own id: a cache keyed by scene ids must never take it for the unperturbed scene
    scene = scene.replace(scene_id=scene.scene_id + "-p", perturbation=tuple(float(x) for x in delta))
    return scene, pc.render_seconds


def cut_episode_perturbed(
    log: EpisodeLog,
    cfg: CutConfig,
    split: str,
    episode: int,
    perturb: PerturbConfig,
    scenario: ScenarioConfig | None = None,
    stride: int = 1,
    fast: bool = True,
) -> tuple[list[Scene], float]:
    """:func:`~coworld_rl.envs.cutting.cut_episode` with perturbed starts: each cut scene is replaced
    by its perturbed version with probability ``perturb.p`` (:func:`draw`). Returns the scenes (in
    tick order) and the render seconds."""
    if stride < 1:
        raise ValueError(f"cut_episode_perturbed: stride must be >= 1, got {stride}")
    cutter = SceneCutter(log, cfg, split, episode)
    ticks = cutter.scene_ticks()[::stride]
    deltas = {}
    for k in ticks:
        d = draw(perturb, log.seed, k)
        if d is not None and k >= HIST + 1:  # the yaw rate reads tick k - 1 of the moved past
            deltas[k] = d
    rolls = relabel_rollouts(log, deltas, scenario, fast)
    scenes, seconds = [], 0.0
    for k in ticks:
        if k in rolls:
            s, sec = perturbed_scene(cutter, k, deltas[k], rolls[k], perturb.history_mode)
            seconds += sec
        else:
            s = cutter.scene(k)
        scenes.append(s)
    return scenes, cutter.render_seconds + seconds


__all__ = [
    "PerturbConfig",
    "draw",
    "fork_episode",
    "displace_ego",
    "run_fork",
    "relabel_rollouts",
    "perturbed_log",
    "perturbed_scene",
    "cut_episode_perturbed",
]
