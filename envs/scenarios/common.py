"""Shared machinery of the scenario builders: the bare env holder, the leader search, route and
turn-command helpers, the expert ego, and :class:`_Built` (what a builder hands the episode)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.road import Road

from coworld_rl.envs.scenarios.config import ExpertConfig
from coworld_rl.envs.vehicles import ExpertVehicle
from coworld_rl.frames import wrap_angle
from coworld_rl.types import DT_SIM, Command

_FAST = [True]
"""Use the vectorised roads of :mod:`coworld_rl.envs.fastroad` (tests compare both)."""


def _holder(env_cls, rng: np.random.Generator, **config):
    """A bare instance of a highway-env env class, enough to call its ``_make_road`` (and the
    intersection's spawn helpers) without building observations, actions or rewards."""
    h = env_cls.__new__(env_cls)
    h.config = env_cls.default_config()
    h.config.update(config)
    h.np_random = rng
    return h


def _leader(road: Road, ego, max_distance: float, vehicles_only: bool = True):
    """Nearest object ahead of ``ego`` in its lane (or target lane), within ``max_distance``.

    highway-env's ``neighbour_vehicles`` sees one lane segment and includes obstacles; this scans
    the ego's lane by its own local coordinates instead.
    """
    lane = road.network.get_lane(ego.lane_index)
    s0 = lane.local_coordinates(ego.position)[0]
    best, best_d = None, max_distance
    for v in road.vehicles + ([] if vehicles_only else road.objects):
        if v is ego:
            continue
        s, r = lane.local_coordinates(v.position)
        d = s - s0
        if 0 < d < best_d and abs(r) < lane.width_at(s) / 2:
            best, best_d = v, d
    return best


def _heading_change_command(entry_heading: float, exit_heading: float) -> int:
    """Command from the heading change of a route (y-right frame: +dpsi is a right turn)."""
    d = float(wrap_angle(exit_heading - entry_heading))
    if d < -np.pi / 4:
        return int(Command.LEFT)
    if d > np.pi / 4:
        return int(Command.RIGHT)
    return int(Command.STRAIGHT)


def _route_lanes(road: Road, start_lane, destination: str) -> list:
    path = road.network.shortest_path(start_lane[1], destination)
    return [start_lane] + [(path[i], path[i + 1], None) for i in range(len(path) - 1)]


@dataclass
class _Built:
    road: Road
    ego: ExpertVehicle
    route: list
    duration: float
    warmup_s: float
    schedule: list = field(default_factory=list)
    """(time, fn(ctx)) hooks run before ``road.act`` at that tick."""
    every_second: Callable | None = None
    every_tick: Callable | None = None
    windows_fn: Callable | None = None
    """fn(log) -> windows; computed after simulation."""
    background_prob: float = 0.15
    max_time_fn: Callable | None = None
    """fn(log) -> latest scene time."""
    stop_fn: Callable | None = None
    """fn(ego) -> True to end the episode early (still 4 s after the last scene)."""
    turn_command: int = 1
    post_junction: tuple = ()
    junction_roadblocks: frozenset = frozenset()


def _expert(cfg: ExpertConfig, road, lane_index, s: float, speed: float, cruise: float, route=None) -> ExpertVehicle:
    ego = ExpertVehicle.make(road, lane_index, s, speed, cruise, route=route)
    ego.brake_max, ego.accel_max, ego.jerk_max, ego.yield_decel = (
        cfg.brake_max,
        cfg.accel_max,
        cfg.jerk_max,
        cfg.yield_decel,
    )
    ego.dt = DT_SIM
    return ego


def _grid(t: float) -> float:
    return round(t * 2) / 2


_TURNS = {"left": 0, "straight": 1, "right": 2}


def _pick_destination(road: Road, start_lane, candidates: list[str], want: int) -> tuple[str, int]:
    """Choose the destination whose route turns as ``want`` (a Command value), by geometry."""
    entry = road.network.get_lane(start_lane).heading_at(0.0)
    for dest in candidates:
        route = _route_lanes(road, start_lane, dest)
        last = road.network.get_lane((route[-1][0], route[-1][1], 0))
        cmd = _heading_change_command(entry, last.heading_at(last.length))
        if cmd == want:
            return dest, cmd
    raise RuntimeError(f"no destination among {candidates} turns as command {want}")
