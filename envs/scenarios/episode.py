"""The one simulation loop: :class:`Episode` (collection's :func:`run_episode` and
:class:`~coworld_rl.envs.planning.PlanningEnv` both step it), and which variant an episode seed draws."""

from __future__ import annotations

import contextlib

import numpy as np
from highway_env.road.road import Road

from coworld_rl.envs.fastroad import scalar_clip
from coworld_rl.envs.kernels import fast_kernels
from coworld_rl.envs.scenarios.common import _FAST
from coworld_rl.envs.scenarios.config import VARIANTS, ScenarioConfig
from coworld_rl.envs.scenarios.highway import _build_highway
from coworld_rl.envs.scenarios.intersection import _build_intersection
from coworld_rl.envs.scenarios.log import EpisodeLog, ScriptEvent, _Recorder
from coworld_rl.envs.scenarios.merge import _build_merge
from coworld_rl.envs.scenarios.roundabout import _build_roundabout
from coworld_rl.envs.vehicles import ExpertVehicle, ScriptedVehicle, guard_idm_class_attrs
from coworld_rl.types import DT_SIM, SCENARIO_FAMILIES

_BUILDERS = {
    "highway": _build_highway,
    "merge": _build_merge,
    "intersection": _build_intersection,
    "roundabout": _build_roundabout,
}


class _Context:
    """Handed to scheduled hooks: take over vehicles for scripts and log events."""

    def __init__(self, rec: _Recorder, time_fn):
        self.rec = rec
        self.time_fn = time_fn
        self.events: list[ScriptEvent] = []
        self._once: set[tuple[str, int]] = set()

    def script(self, vehicle):
        if isinstance(vehicle, ScriptedVehicle):
            return vehicle
        new = ScriptedVehicle.take_over(vehicle)
        self.rec.alias(new, vehicle)
        return new

    def event(self, name: str, actor) -> None:
        self.events.append(ScriptEvent(round(self.time_fn(), 3), name, self.rec.key(actor)))

    def event_once(self, name: str, actor) -> None:
        k = (name, self.rec.key(actor))
        if k not in self._once:
            self._once.add(k)
            self.event(name, actor)


class Episode:
    """One live episode at 10 Hz: the only simulation loop (``run_episode`` for collection and
    :class:`~coworld_rl.envs.planning.PlanningEnv` both step it).

    ``record()`` stores the current tick; ``advance()`` runs the scripted hooks due at this tick,
    then ``road.act(); road.step(0.1)`` and moves to the next tick. Whoever steps the episode decides
    when it ends (collection: 4 s after the goal or a stall; the env: its own termination).
    """

    def __init__(self, family: str, variant: str, seed: int, cfg: ScenarioConfig | None = None, fast: bool = True):
        _FAST[0] = fast
        if family not in SCENARIO_FAMILIES:
            raise ValueError(f"family must be one of {SCENARIO_FAMILIES}, got {family!r}")
        if variant not in VARIANTS[family]:
            raise ValueError(f"variant of {family!r} must be one of {VARIANTS[family]}, got {variant!r}")
        self.family, self.variant, self.seed, self.fast = family, variant, int(seed), fast
        self.cfg = cfg or ScenarioConfig()
        rng = np.random.default_rng([seed, SCENARIO_FAMILIES.index(family), VARIANTS[family].index(variant)])
        with self.simulating():
            self.built = _BUILDERS[family](variant, rng, self.cfg)
        self.built.ego.junction_roadblocks = self.built.junction_roadblocks
        self.rec = _Recorder(self.built.road, self.built.ego)
        self.k = 0
        self.ctx = _Context(self.rec, lambda: self.k * DT_SIM)
        self.schedule = sorted(((int(round(t / DT_SIM)), i, fn) for i, (t, fn) in enumerate(self.built.schedule)))
        self.max_ticks = int(round(self.built.duration / DT_SIM)) + 1

    def simulating(self):
        """Context for any highway-env call on this episode's road (IDM class attributes guarded,
        the scalar-clip shim on the fast path)."""
        stack = contextlib.ExitStack()
        stack.enter_context(guard_idm_class_attrs())
        if self.fast:
            stack.enter_context(scalar_clip())
            stack.enter_context(fast_kernels())
        return stack

    @property
    def road(self) -> Road:
        return self.built.road

    @property
    def ego(self) -> ExpertVehicle:
        return self.built.ego

    @property
    def time(self) -> float:
        return self.k * DT_SIM

    def record(self) -> None:
        self.rec.record()

    def advance(self) -> None:
        """Hooks due at tick ``k``, then one 0.1 s step of every vehicle; ``k += 1``."""
        built, k = self.built, self.k
        with self.simulating():
            while self.schedule and self.schedule[0][0] == k:
                self.schedule.pop(0)[2](self.ctx)
            if built.every_tick is not None:
                built.every_tick(self.ctx)
            if built.every_second is not None and k > 0 and k % int(round(1.0 / DT_SIM)) == 0:
                built.every_second(self.ctx)
            built.road.act()
            built.road.step(DT_SIM)
        self.k = k + 1

    def log(self) -> EpisodeLog:
        """The :class:`EpisodeLog` of every tick recorded so far."""
        built, rec = self.built, self.rec
        pose, speed, steer, present = rec.arrays()
        log = EpisodeLog(
            family=self.family,
            variant=self.variant,
            seed=self.seed,
            dt=DT_SIM,
            pose=pose,
            speed=speed,
            steering=steer,
            present=present,
            size=np.asarray(rec.size, float),
            is_obstacle=np.asarray(rec.obstacle, bool),
            ego_crashed=np.asarray(rec.ego_crashed, bool),
            ego_lane=rec.ego_lane,
            ego_changing_lane=np.asarray(rec.ego_changing, bool),
            ego_yielding=np.asarray(rec.ego_yield, bool),
            events=self.ctx.events,
            road=built.road,
            route=built.route,
            warmup_s=built.warmup_s,
            windows=[],
            background_prob=built.background_prob,
            max_time=0.0,
            turn_command=built.turn_command,
            post_junction=tuple(built.post_junction),
            junction_roadblocks=built.junction_roadblocks,
        )
        log.windows = built.windows_fn(log) if built.windows_fn else []
        t_end = (log.num_ticks - 1) * DT_SIM - 4.0
        log.max_time = min(t_end, built.max_time_fn(log)) if built.max_time_fn else t_end
        return log


def run_episode(
    family: str, variant: str, seed: int, cfg: ScenarioConfig | None = None, fast: bool = True
) -> EpisodeLog:
    """Build and simulate one episode at 10 Hz; deterministic in ``(family, variant, seed, cfg)``.

    The expert drives; the episode ends 4 s after the expert passes its goal (``stop_fn``) or has
    stood still for 2 s, or at the scenario's duration. ``fast=False`` uses highway-env's own Road
    classes (same results, slower; for tests).
    """
    ep = Episode(family, variant, seed, cfg, fast)
    built = ep.built
    stop_at = None
    stopped = 0
    for k in range(ep.max_ticks):
        ep.record()
        if stop_at is not None and k >= stop_at:
            break
        stopped = stopped + 1 if built.ego.speed < 0.5 else 0
        if stop_at is None and ((built.stop_fn is not None and built.stop_fn(built.ego)) or stopped * DT_SIM >= 2.0):
            # End 4 s later: past the goal, or stalled (a stopped expert makes no useful scene).
            stop_at = k + int(round(4.0 / DT_SIM)) + 1
        ep.advance()
    return ep.log()


def sample_variant(seed: int, mix: dict[str, float]) -> tuple[str, str]:
    """The ``(family, variant)`` of episode ``seed`` under the weights ``mix`` (deterministic)."""
    keys = sorted(mix)
    w = np.asarray([mix[k] for k in keys], float)
    u = np.random.default_rng([seed, 7919]).random()
    key = keys[int(np.searchsorted(np.cumsum(w) / w.sum(), u, side="right").clip(0, len(keys) - 1))]
    family, variant = key.split("/")
    return family, variant
