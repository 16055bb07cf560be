"""Scenario families and their variants, built on highway-env road networks and run at 10 Hz.

Every episode is fully determined by ``(family, variant, seed, config)``. We never call
``env.step``: the scenario builds a highway-env ``Road`` (reusing the env classes' ``_make_road``
on a bare holder object, so no observation/reward code runs — which also sidesteps the
merge/roundabout ``_rewards`` crash with continuous actions and the ``int(sim/policy)`` frame
truncation), puts an :class:`~coworld_rl.envs.vehicles.ExpertVehicle` in as the ego and steps
``road.act(); road.step(0.1)`` itself. The result is an :class:`EpisodeLog`: every vehicle's
world pose at every 0.1 s tick plus the scripted events, from which :mod:`coworld_rl.envs.cutting`
cuts scenes.

Variants (``family/variant``):

* ``highway/plain`` — IDM/MOBIL traffic, 3–4 lanes, density from low to high; no script.
* ``highway/braking_leader`` — the ego's leader (found within 70 m, lane changes off) brakes hard
  (4–6.5 m/s² down to 0–60 % of its speed); twice per episode, 4 s apart.
* ``highway/cut_in`` — a car in an adjacent lane 6–35 m ahead of the ego cuts into the ego's lane
  and slows down (scripted; its own MOBIL is off); twice per episode.
* ``highway/obstacle`` — a stopped obstacle in the ego's lane 110–170 m ahead forces a lane change
  (or a stop when the neighbour lanes are full).
* ``merge/ramp`` — the ego comes from the on-ramp and must find a gap (yield) before the merge lane
  ends; ``merge/main`` — the ego drives the main road's right lane while a ramp car merges in front.
* ``intersection/{left,straight,right}`` — highway-env's 4-way intersection with priorities
  (RegulatedRoad) and spawning traffic; the ego's route turns as named.
* ``roundabout/{left,straight,right}`` — highway-env's two-lane roundabout with entering and
  circulating traffic; the ego leaves by the named exit.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from coworld_rl.envs.fastroad import FastRegulatedRoad, FastRoad, FastRoadMixin, StraightHighwayNetwork, scalar_clip
from coworld_rl.envs.vehicles import (
    ExpertVehicle,
    IntersectionTrafficVehicle,
    MergingTrafficVehicle,
    ScriptedVehicle,
    guard_idm_class_attrs,
    is_vehicle,
)
from coworld_rl.frames import wrap_angle
from coworld_rl.types import DT_SIM, SCENARIO_FAMILIES

VARIANTS: dict[str, tuple[str, ...]] = {
    "highway": ("plain", "braking_leader", "cut_in", "obstacle"),
    "merge": ("ramp", "main"),
    "intersection": ("left", "straight", "right"),
    "roundabout": ("left", "straight", "right"),
}
"""Variants per family; a variant key is ``family/variant``."""

ALL_VARIANTS: tuple[str, ...] = tuple(f"{f}/{v}" for f, vs in VARIANTS.items() for v in vs)


def _check_range(name: str, r: tuple[float, float], lo: float = -np.inf, hi: float = np.inf) -> None:
    if len(r) != 2 or not (lo <= r[0] <= r[1] <= hi):
        raise ValueError(f"{name}: expected a range (low, high) with {lo} <= low <= high <= {hi}, got {r}")


# ----------------------------------------------------------------------------------- configs
@dataclass
class HighwayConfig:
    """Straight multi-lane highway (all highway variants)."""

    lanes: tuple[int, ...] = (3, 4)
    """Lane counts to draw from."""
    gap_range: tuple[float, float] = (25.0, 65.0)
    """Mean spacing between consecutive cars in a lane (m); drawn per episode: low value = dense."""
    window: tuple[float, float] = (-40.0, 125.0)
    """Traffic is placed from this far behind to this far ahead of the ego (m)."""
    ego_speed: tuple[float, float] = (22.0, 28.0)
    """Initial and cruise speed of the expert (m/s)."""
    traffic_speed: tuple[float, float] = (19.0, 27.0)
    """Initial speed of traffic (m/s)."""
    warmup_s: float = 2.5
    """Spawn transient skipped before any scene's current time (s); multiple of 0.5."""
    brake_decel: tuple[float, float] = (4.0, 6.5)
    """Deceleration of a scripted braking leader (m/s²)."""
    brake_to_fraction: tuple[float, float] = (0.0, 0.6)
    """A braking leader brakes to this fraction of its speed."""
    leader_range: float = 70.0
    """Leaders are looked for up to this distance ahead (m)."""
    cut_in_ahead: tuple[float, float] = (12.0, 35.0)
    """Centre distance ahead of the ego at which a neighbour may cut in (m)."""
    cut_in_slower: tuple[float, float] = (1.0, 5.0)
    """A cutter drives this much slower than the ego after cutting in (m/s)."""
    cut_in_decel: tuple[float, float] = (1.0, 2.5)
    """How hard a cutter slows to its lower speed (m/s²)."""
    obstacle_ahead: tuple[float, float] = (110.0, 170.0)
    """Initial distance of the stopped obstacle ahead of the ego (m)."""
    obstacle_gap_range: tuple[float, float] = (40.0, 75.0)
    """Traffic spacing in obstacle episodes (sparser, so that a lane change is possible)."""
    events_per_episode: int = 2
    """Scripted events per braking / cut-in episode."""
    event_spacing_s: float = 4.0
    """Seconds between scripted events of one episode."""

    def __post_init__(self) -> None:
        if not self.lanes or any(n < 2 or n > 6 for n in self.lanes):
            raise ValueError(f"HighwayConfig.lanes: lane counts must be 2..6, got {self.lanes}")
        for name in ("gap_range", "ego_speed", "traffic_speed", "brake_decel", "cut_in_ahead", "cut_in_slower",
                     "cut_in_decel", "obstacle_ahead", "obstacle_gap_range"):
            _check_range(f"HighwayConfig.{name}", getattr(self, name), 0.0)
        _check_range("HighwayConfig.brake_to_fraction", self.brake_to_fraction, 0.0, 1.0)
        if self.gap_range[0] < 8:
            raise ValueError(f"HighwayConfig.gap_range: spacing below 8 m overlaps cars, got {self.gap_range}")
        if self.warmup_s < 1.5 or round(self.warmup_s * 2) != self.warmup_s * 2:
            raise ValueError(f"HighwayConfig.warmup_s: must be a multiple of 0.5 and >= 1.5 (history), got {self.warmup_s}")
        if self.events_per_episode < 1 or self.event_spacing_s < 1.0:
            raise ValueError("HighwayConfig.events_per_episode must be >= 1 and event_spacing_s >= 1")


@dataclass
class MergeConfig:
    """highway-env's merge road (two main lanes, an on-ramp ending in an obstacle)."""

    traffic_gap: tuple[float, float] = (25.0, 55.0)
    """Spacing of main-road traffic (m)."""
    traffic_speed: tuple[float, float] = (15.0, 20.0)
    """Main-road traffic speed (m/s; the lanes' limit is 20)."""
    ego_speed: tuple[float, float] = (15.0, 20.0)
    """Expert initial / cruise speed (m/s)."""
    warmup_s: float = 2.0
    """Spawn transient skipped (s)."""

    def __post_init__(self) -> None:
        for name in ("traffic_gap", "traffic_speed", "ego_speed"):
            _check_range(f"MergeConfig.{name}", getattr(self, name), 0.0)
        if self.traffic_gap[0] < 8:
            raise ValueError(f"MergeConfig.traffic_gap must start at >= 8 m, got {self.traffic_gap}")
        if self.warmup_s < 1.5:
            raise ValueError(f"MergeConfig.warmup_s must be >= 1.5, got {self.warmup_s}")


@dataclass
class IntersectionConfig:
    """highway-env's 4-way intersection (priority road east-west; the ego comes from the south)."""

    initial_vehicles: int = 10
    """Traffic spawned before the ego (as intersection-v0's initial_vehicle_count)."""
    spawn_probability: float = 0.6
    """Chance per second that a new car enters."""
    ego_start: tuple[float, float] = (35.0, 60.0)
    """Ego start, metres along the 100 m approach lane."""
    warmup_s: float = 1.5
    """Skipped at the start (the ego spawns fresh, traffic is pre-simulated 3 s)."""

    def __post_init__(self) -> None:
        if self.initial_vehicles < 1:
            raise ValueError(f"IntersectionConfig.initial_vehicles must be >= 1, got {self.initial_vehicles}")
        if not 0 <= self.spawn_probability <= 1:
            raise ValueError(f"IntersectionConfig.spawn_probability must be in [0, 1], got {self.spawn_probability}")
        _check_range("IntersectionConfig.ego_start", self.ego_start, 0.0, 95.0)
        if self.warmup_s < 1.5:
            raise ValueError(f"IntersectionConfig.warmup_s must be >= 1.5, got {self.warmup_s}")


@dataclass
class RoundaboutConfig:
    """highway-env's two-lane roundabout (radius 20 m); the ego enters from the south."""

    ring_vehicles: tuple[int, int] = (2, 4)
    """Circulating cars at the start (inclusive range)."""
    entering_vehicles: tuple[int, int] = (2, 4)
    """Cars on the other three access roads (inclusive range)."""
    ego_start: tuple[float, float] = (70.0, 105.0)
    """Ego start, metres along its 127 m access lane."""
    ego_speed: tuple[float, float] = (7.0, 10.0)
    """Expert initial / cruise speed (m/s)."""
    warmup_s: float = 1.5
    """Skipped at the start (s)."""

    def __post_init__(self) -> None:
        _check_range("RoundaboutConfig.ring_vehicles", self.ring_vehicles, 0, 8)
        _check_range("RoundaboutConfig.entering_vehicles", self.entering_vehicles, 0, 9)
        _check_range("RoundaboutConfig.ego_start", self.ego_start, 0.0, 125.0)
        _check_range("RoundaboutConfig.ego_speed", self.ego_speed, 1.0, 20.0)
        if self.warmup_s < 1.5:
            raise ValueError(f"RoundaboutConfig.warmup_s must be >= 1.5, got {self.warmup_s}")


@dataclass
class ExpertConfig:
    """Limits of the expert ego (IDM + MOBIL)."""

    brake_max: float = 3.5
    """Braking cap (m/s²): IDM alone brakes at -6 whenever a car enters its gap, failing comfort."""
    accel_max: float = 2.0
    """Acceleration cap (m/s²)."""
    jerk_max: float = 6.0
    """Rate limit on the commanded acceleration (m/s³)."""
    yield_decel: float = 3.0
    """Soft braking while yielding at a junction (m/s²)."""

    def __post_init__(self) -> None:
        for name in ("brake_max", "accel_max", "jerk_max", "yield_decel"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ExpertConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass
class ScenarioConfig:
    """Everything that shapes an episode (one per collection; stored in the manifest)."""

    highway: HighwayConfig = field(default_factory=HighwayConfig)
    merge: MergeConfig = field(default_factory=MergeConfig)
    intersection: IntersectionConfig = field(default_factory=IntersectionConfig)
    roundabout: RoundaboutConfig = field(default_factory=RoundaboutConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)


# ----------------------------------------------------------------------------------- the log
@dataclass
class ScriptEvent:
    """A scripted event that started at ``time`` (s): ``leader_braking`` / ``cut_in`` / ``merge``."""

    time: float
    name: str
    actor: int
    """Log id of the vehicle that acts."""


@dataclass
class EpisodeLog:
    """Everything recorded from one episode at 10 Hz (world frame, vehicle-centre poses).

    Shapes: ``K`` ticks, ``V`` objects ever seen (index 0 is the ego).
    """

    family: str
    variant: str
    seed: int
    dt: float
    pose: np.ndarray
    """(K, V, 3) float64 world (x, y, psi); NaN where absent."""
    speed: np.ndarray
    """(K, V) float64 m/s."""
    steering: np.ndarray
    """(K, V) float64 front-wheel steering command (rad)."""
    present: np.ndarray
    """(K, V) bool."""
    size: np.ndarray
    """(V, 2) float64 (length, width)."""
    is_obstacle: np.ndarray
    """(V,) bool: static obstacle rather than a vehicle."""
    ego_crashed: np.ndarray
    """(K,) bool."""
    ego_lane: list
    """(K,) highway-env lane index of the ego at each tick."""
    ego_changing_lane: np.ndarray
    """(K,) bool: the ego's target lane differs from its lane (a lane change is under way)."""
    ego_yielding: np.ndarray
    """(K,) bool: a RegulatedRoad made the ego yield."""
    events: list[ScriptEvent]
    road: Road
    """The road (network used for lanes; vehicles are in their final state)."""
    route: list
    """The ego's initial route: list of highway-env lane indices (lane id may be None)."""
    warmup_s: float
    windows: list[tuple[float, float]]
    """Time windows (s) of interaction, for oversampling scene times."""
    background_prob: float
    """Probability of keeping a scene time outside every window."""
    max_time: float
    """Latest scene time whose ego future stays on the map (s)."""
    turn_command: int
    """Command while the ego is before / in the junction (junction families; STRAIGHT otherwise)."""
    post_junction: tuple
    """Roadblocks (from, to) after the junction: command becomes STRAIGHT there."""
    junction_roadblocks: frozenset
    """Roadblocks (from, to) inside the junction (lane_in_junction)."""

    @property
    def num_ticks(self) -> int:
        return int(self.pose.shape[0])

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.num_ticks) * self.dt


class _Recorder:
    """Collects per-tick states of every object, keyed by a stable id set on first sight."""

    def __init__(self, road: Road, ego):
        self.road = road
        self.ego = ego
        self.ids: dict[int, int] = {id(ego): 0}
        self.size = [(ego.LENGTH, ego.WIDTH)]
        self.obstacle = [False]
        self.rows: list[list[tuple]] = []
        self.ego_lane, self.ego_crashed, self.ego_changing, self.ego_yield = [], [], [], []

    def key(self, obj) -> int:
        k = self.ids.get(id(obj))
        if k is None:
            k = self.ids[id(obj)] = len(self.size)
            self.size.append((obj.LENGTH, obj.WIDTH))
            self.obstacle.append(not is_vehicle(obj))
        return k

    def alias(self, new, old) -> None:
        """``new`` replaces ``old`` (scripted take-over): keep the id."""
        self.ids[id(new)] = self.ids[id(old)]

    def record(self) -> None:
        row = []
        for v in self.road.vehicles:
            row.append((self.key(v), v.position[0], v.position[1], v.heading, v.speed, float(v.action.get("steering", 0.0))))
        for o in self.road.objects:
            row.append((self.key(o), o.position[0], o.position[1], o.heading, 0.0, 0.0))
        self.rows.append(row)
        e = self.ego
        self.ego_lane.append(e.lane_index)
        self.ego_crashed.append(bool(e.crashed))
        # A lane change is a target lane of the same roadblock (not the next segment of a route).
        self.ego_changing.append(e.target_lane_index[:2] == e.lane_index[:2] and e.target_lane_index != e.lane_index)
        self.ego_yield.append(bool(getattr(e, "is_yielding", False)))

    def arrays(self):
        k, v = len(self.rows), len(self.size)
        pose = np.full((k, v, 3), np.nan)
        speed = np.zeros((k, v))
        steer = np.zeros((k, v))
        present = np.zeros((k, v), bool)
        for t, row in enumerate(self.rows):
            if not row:
                continue
            a = np.asarray(row)
            idx = a[:, 0].astype(int)
            pose[t, idx] = a[:, 1:4]
            speed[t, idx] = a[:, 4]
            steer[t, idx] = a[:, 5]
            present[t, idx] = True
        return pose, speed, steer, present


# ----------------------------------------------------------------------------------- helpers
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
    from coworld_rl.types import Command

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
    ego.brake_max, ego.accel_max, ego.jerk_max, ego.yield_decel = cfg.brake_max, cfg.accel_max, cfg.jerk_max, cfg.yield_decel
    ego.dt = DT_SIM
    return ego


def _grid(t: float) -> float:
    return round(t * 2) / 2


# ----------------------------------------------------------------------------------- highway
def _build_highway(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    hc = cfg.highway
    n_lanes = int(rng.choice(hc.lanes))
    if _FAST[0]:
        net = StraightHighwayNetwork.make(n_lanes, speed_limit=30.0)
        road = FastRoad(network=net, np_random=rng, record_history=False)
    else:
        net = RoadNetwork.straight_road_network(n_lanes, speed_limit=30.0)
        road = Road(network=net, np_random=rng, record_history=False)
    ego_lane_id = int(rng.integers(n_lanes))
    x0 = 300.0
    v0 = float(rng.uniform(*hc.ego_speed))
    ego = _expert(cfg.expert, road, ("0", "1", ego_lane_id), x0, v0, v0 + float(rng.uniform(0, 2)), route=[("0", "1", None)])
    road.vehicles.append(ego)
    gap = float(rng.uniform(*(hc.obstacle_gap_range if variant == "obstacle" else hc.gap_range)))
    blocked: list[tuple[int, float, float]] = [(ego_lane_id, x0 - 10, x0 + 10)]

    leader_x = None
    if variant == "braking_leader":
        leader_x = x0 + float(rng.uniform(25.0, 45.0))
        lv = ScriptedVehicle.make(road, ("0", "1", ego_lane_id), leader_x, v0 + float(rng.uniform(-1, 1)),
                                  v0 - float(rng.uniform(0, 3)))
        road.vehicles.append(lv)
        blocked.append((ego_lane_id, x0 + 10, leader_x + 10))
    elif variant == "cut_in":
        sides = [i for i in (ego_lane_id - 1, ego_lane_id + 1) if 0 <= i < n_lanes]
        side = int(rng.choice(sides))
        cx = x0 + float(rng.uniform(14.0, 30.0))
        cv = ScriptedVehicle.make(road, ("0", "1", side), cx, v0 - float(rng.uniform(0, 2)), v0 - float(rng.uniform(0, 2)))
        road.vehicles.append(cv)
        blocked.append((side, cx - 10, cx + 10))
    elif variant == "obstacle":
        ox = x0 + float(rng.uniform(*hc.obstacle_ahead))
        lane = net.get_lane(("0", "1", ego_lane_id))
        road.objects.append(Obstacle(road, lane.position(ox, 0.0)))
        blocked.append((ego_lane_id, x0, ox + 15))

    # Traffic: per lane, cars spaced ~gap apart over the window, with speeds near each other
    # (a consistent start keeps highway-env's spawn transient short).
    for lane_id in range(n_lanes):
        lane = net.get_lane(("0", "1", lane_id))
        lane_speed = float(rng.uniform(*hc.traffic_speed))
        x = x0 + hc.window[0] + float(rng.uniform(0, gap))
        while x < x0 + hc.window[1]:
            if not any(l == lane_id and a - 6 < x < b + 6 for l, a, b in blocked):
                v = IDMVehicle(road, lane.position(x, 0.0), heading=0.0, speed=lane_speed + float(rng.uniform(-1, 1)),
                               target_speed=lane_speed + float(rng.uniform(0, 3)))
                v.randomize_behavior()
                v.check_collisions = False  # as highway-fast: traffic-traffic pairs unchecked (the ego is)
                road.vehicles.append(v)
            x += gap * float(rng.uniform(0.6, 1.4))

    built = _Built(road=road, ego=ego, route=[("0", "1", None)], duration=0.0, warmup_s=hc.warmup_s)
    first = hc.warmup_s + _grid(float(rng.uniform(0.0, 1.0)))
    n_ev = hc.events_per_episode if variant in ("braking_leader", "cut_in") else 0

    def brake(ctx):
        lead = _leader(road, ego, hc.leader_range)
        if lead is None or lead.speed < 4.0:
            return
        lead = ctx.script(lead)
        lead.start_braking(float(rng.uniform(*hc.brake_decel)), lead.speed * float(rng.uniform(*hc.brake_to_fraction)))
        ctx.event("leader_braking", lead)

    def cut_in(ctx):
        lane = road.network.get_lane(ego.lane_index)
        s0 = lane.local_coordinates(ego.position)[0]
        best, best_d = None, np.inf
        for v in road.vehicles:
            if v is ego or not isinstance(v, IDMVehicle) or v.lane_index[:2] != ego.lane_index[:2]:
                continue
            if abs(v.lane_index[2] - ego.lane_index[2]) != 1 or v.target_lane_index != v.lane_index:
                continue
            d = lane.local_coordinates(v.position)[0] - s0
            if hc.cut_in_ahead[0] <= d <= hc.cut_in_ahead[1] and d < best_d:
                best, best_d = v, d
        if best is None:
            return
        best = ctx.script(best)
        best.start_cut_in(ego.lane_index, max(2.0, min(best.speed, ego.speed) - float(rng.uniform(*hc.cut_in_slower))),
                          decel=float(rng.uniform(*hc.cut_in_decel)))
        ctx.event("cut_in", best)

    for i in range(n_ev):
        built.schedule.append((first + i * hc.event_spacing_s, brake if variant == "braking_leader" else cut_in))

    if variant == "obstacle":
        built.duration = hc.warmup_s + 12.0

        def windows(log: EpisodeLog):
            ox = log.pose[0, log.is_obstacle.nonzero()[0][0], 0]
            ex, ev = log.pose[:, 0, 0], np.maximum(log.speed[:, 0], 1.0)
            near = (ox - ex < ev * 5.0 + 15.0) & (ox - ex > -5.0)
            ts = log.times[near]
            return [(float(ts[0]), float(ts[-1]))] if len(ts) else []

        built.windows_fn = windows
        built.background_prob = 0.05
        obstacle_x = ox
        built.stop_fn = lambda e: e.position[0] > obstacle_x + 10.0  # passed it: nothing left to learn
    elif n_ev:
        built.duration = first + (n_ev - 1) * hc.event_spacing_s + 1.0 + 4.0 + DT_SIM
        built.windows_fn = lambda log: [(e.time, e.time + 1.0) for e in log.events]
        built.background_prob = 0.02
    else:
        built.duration = hc.warmup_s + 10.0
        built.background_prob = 0.5
    return built


# ----------------------------------------------------------------------------------- merge
def _build_merge(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    from highway_env.envs.merge_env import MergeEnv

    mc = cfg.merge
    h = _holder(MergeEnv, rng, neighbour_vehicles_connected_lanes=True)
    h._make_road()
    road = h.road
    if _FAST[0]:
        fast = FastRoad(network=road.network, np_random=rng, neighbour_vehicles_connected_lanes=True)
        fast.objects = [type(o)(fast, o.position) for o in road.objects]
        road = fast
    net = road.network
    v0 = float(rng.uniform(*mc.ego_speed))
    if variant == "ramp":
        s = float(rng.uniform(90.0, 130.0))
        ego = _expert(cfg.expert, road, ("j", "k", 0), s, v0, 20.0)
        ego_x = s
    else:
        ego_x = float(rng.uniform(60.0, 110.0))
        ego = _expert(cfg.expert, road, ("a", "b", 1), ego_x, v0, 20.0)
    ego.route = _route_lanes(road, ego.lane_index, "d")
    route = list(ego.route)
    road.vehicles.append(ego)

    merger = None
    if variant == "main":
        # Ramp car timed to reach the merge section together with the ego, a little ahead of it.
        ms = ego_x + float(rng.uniform(5.0, 25.0))
        merger = MergingTrafficVehicle(road, net.get_lane(("j", "k", 0)).position(ms, 0.0),
                                       speed=v0 + float(rng.uniform(-1, 1)), target_speed=20.0)
        merger.route = _route_lanes(road, merger.lane_index, "d")
        road.vehicles.append(merger)

    gap = float(rng.uniform(*mc.traffic_gap))
    for lane_id in (0, 1):
        lane = net.get_lane(("a", "b", lane_id))
        x = float(rng.uniform(0, gap))
        sp = float(rng.uniform(*mc.traffic_speed))
        # Main-road traffic spans the road up to the merge section ahead of the ego.
        while x < 225.0:
            if not (lane_id == 1 and variant == "main" and abs(x - ego_x) < 12):
                v = IDMVehicle(road, lane.position(x, 0.0), speed=sp + float(rng.uniform(-1, 1)), target_speed=sp + 1.0)
                v.route = _route_lanes(road, v.lane_index, "d")
                v.randomize_behavior()
                v.check_collisions = False
                road.vehicles.append(v)
            x += gap * float(rng.uniform(0.6, 1.4))

    built = _Built(road=road, ego=ego, route=route, duration=30.0, warmup_s=mc.warmup_s)
    road_end = 460.0

    def max_time(log: EpisodeLog) -> float:
        x = log.pose[:, 0, 0]
        ok = log.times[(x < road_end - 12.0)]
        # latest t whose t + 4 s still has the ego on the road
        return float(ok[-1] - 4.0) if len(ok) else -1.0

    def windows(log: EpisodeLog):
        x = log.pose[:, 0, 0]
        zone = (x > 170.0) & (x < 330.0)
        ts = log.times[zone]
        out = [(float(ts[0]), float(ts[-1]))] if len(ts) else []
        return out + [(e.time - 0.5, e.time + 1.0) for e in log.events]

    def watch_merge(ctx):
        if merger is not None and merger.lane_index == ("b", "c", 2) and merger.target_lane_index != merger.lane_index:
            ctx.event_once("merge", merger)
        if ego.lane_index == ("b", "c", 2) and ego.target_lane_index != ego.lane_index:
            ctx.event_once("merge", ego)

    built.every_tick = watch_merge
    built.windows_fn = windows
    built.max_time_fn = max_time
    # past the merge zone (x > 345) nothing is left to learn; the road itself ends at 460 m
    built.stop_fn = lambda e: e.position[0] > 345.0
    built.background_prob = 0.1
    return built


# ----------------------------------------------------------------------------------- intersection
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


def _build_intersection(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    from highway_env.envs.intersection_env import IntersectionEnv

    ic = cfg.intersection
    with guard_idm_class_attrs():
        h = _holder(IntersectionEnv, rng, other_vehicles_type="coworld_rl.envs.vehicles.IntersectionTrafficVehicle",
                    spawn_probability=ic.spawn_probability)
        h._make_road()
        if _FAST[0]:
            h.road = FastRegulatedRoad(network=h.road.network, np_random=rng)
        road = h.road
        h.controlled_vehicles = []
        # As IntersectionEnv._make_vehicles: spawn traffic, pre-simulate 3 s, add a challenger.
        n = ic.initial_vehicles
        IntersectionTrafficVehicle.DISTANCE_WANTED, IntersectionTrafficVehicle.COMFORT_ACC_MAX = 7.0, 6.0
        IntersectionTrafficVehicle.COMFORT_ACC_MIN = -3.0
        for t in range(n - 1):
            h._spawn_vehicle(np.linspace(0, 80, n)[t])
        for _ in range(30):
            road.act()
            road.step(DT_SIM)
        h._spawn_vehicle(60, spawn_probability=1.0, go_straight=True, position_deviation=0.1, speed_deviation=0.0)
    start = ("o0", "ir0", 0)
    dest, cmd = _pick_destination(road, start, ["o1", "o2", "o3"], _TURNS[variant])
    lane = road.network.get_lane(start)
    s = float(rng.uniform(*ic.ego_start))
    ego = _expert(cfg.expert, road, start, s, lane.speed_limit * float(rng.uniform(0.8, 1.0)), lane.speed_limit)
    ego.route = _route_lanes(road, start, dest)
    route = list(ego.route)
    road.vehicles = [v for v in road.vehicles if np.linalg.norm(v.position - ego.position) >= 20]
    road.vehicles.append(ego)
    h.controlled_vehicles = [ego]

    def every_second(ctx):
        with guard_idm_class_attrs():
            h._clear_vehicles()
            h._spawn_vehicle(spawn_probability=ic.spawn_probability)

    exit_rb = (route[-1][0], route[-1][1])
    built = _Built(road=road, ego=ego, route=route, duration=20.0, warmup_s=ic.warmup_s, every_second=every_second,
                   background_prob=1.0, turn_command=cmd, post_junction=(exit_rb,),
                   junction_roadblocks=frozenset((a, b) for a in road.network.graph for b in road.network.graph[a]
                                                 if a.startswith("ir")))
    # End 4 s after the ego is 25 m down its exit lane.
    built.stop_fn = lambda e: e.lane_index[:2] == exit_rb and e.lane.local_coordinates(e.position)[0] > 25.0
    return built


# ----------------------------------------------------------------------------------- roundabout
_RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")


def _build_roundabout(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    from highway_env.envs.roundabout_env import RoundaboutEnv

    rc = cfg.roundabout
    h = _holder(RoundaboutEnv, rng)
    h._make_road()
    # Priorities via RegulatedRoad (the plain Road lets entering cars ignore circulating ones).
    road = (_SafeFastRegulatedRoad if _FAST[0] else _SafeRegulatedRoad)(
        network=h.road.network, np_random=rng, neighbour_vehicles_connected_lanes=True)
    net = road.network
    start = ("ser", "ses", 0)
    dest, cmd = _pick_destination(road, start, ["exr", "nxr", "wxr"], _TURNS[variant])
    s = float(rng.uniform(*rc.ego_start))
    v0 = float(rng.uniform(*rc.ego_speed))
    ego = _expert(cfg.expert, road, start, s, v0, v0 + 1.0)
    ego.route = _route_lanes(road, start, dest)
    route = list(ego.route)
    road.vehicles.append(ego)

    dests = ["exr", "sxr", "nxr", "wxr"]
    ring_lanes = [(a, b, i) for a, b in zip(_RING, _RING[1:] + _RING[:1]) for i in (0, 1)]
    n_ring = int(rng.integers(rc.ring_vehicles[0], rc.ring_vehicles[1] + 1))
    for li in rng.choice(len(ring_lanes), size=n_ring, replace=False):
        lane_index = ring_lanes[int(li)]
        lane = net.get_lane(lane_index)
        v = IDMVehicle.make_on_lane(road, lane_index, longitudinal=float(rng.uniform(0, lane.length)),
                                    speed=float(rng.uniform(7, 11)))
        v.plan_route_to(str(rng.choice(dests)))
        v.randomize_behavior()
        road.vehicles.append(v)
    n_enter = int(rng.integers(rc.entering_vehicles[0], rc.entering_vehicles[1] + 1))
    entries = [("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0)]
    for k in range(n_enter):
        lane_index = entries[k % 3]
        v = IDMVehicle.make_on_lane(road, lane_index, longitudinal=float(rng.uniform(20, 110)) - 40.0 * (k // 3),
                                    speed=float(rng.uniform(7, 11)))
        v.plan_route_to(str(rng.choice(dests)))
        v.randomize_behavior()
        road.vehicles.append(v)
    # Drop spawns that overlap anything already placed.
    kept = [ego]
    for v in road.vehicles[1:]:
        if all(np.linalg.norm(v.position - k.position) > 12 for k in kept):
            kept.append(v)
    road.vehicles = kept

    exit_rb = (route[-1][0], route[-1][1])
    built = _Built(road=road, ego=ego, route=route, duration=25.0, warmup_s=rc.warmup_s, background_prob=1.0,
                   turn_command=cmd, post_junction=(exit_rb,),
                   junction_roadblocks=frozenset((a, b) for a in _RING for b in net.graph.get(a, {}) if b in _RING))
    built.stop_fn = lambda e: e.lane_index[:2] == exit_rb and e.lane.local_coordinates(e.position)[0] > 20.0
    return built


class _SafeRegulatedRoad(RegulatedRoad):
    """RegulatedRoad for the roundabout. highway-env's route prediction indexes lane 1 of the
    one-lane exits for cars on the outer ring (IndexError); such pairs are treated as no conflict."""

    @staticmethod
    def is_conflict_possible(v1, v2, horizon: int = 3, step: float = 0.25) -> bool:
        try:
            return bool(RegulatedRoad.is_conflict_possible(v1, v2, horizon, step))
        except IndexError:
            return False


class _SafeFastRegulatedRoad(FastRoadMixin, _SafeRegulatedRoad):
    pass


_FAST = [True]
"""Use the vectorised roads of :mod:`coworld_rl.envs.fastroad` (tests compare both)."""


_BUILDERS = {"highway": _build_highway, "merge": _build_merge, "intersection": _build_intersection,
             "roundabout": _build_roundabout}


# ----------------------------------------------------------------------------------- running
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
            family=self.family, variant=self.variant, seed=self.seed, dt=DT_SIM, pose=pose, speed=speed,
            steering=steer, present=present, size=np.asarray(rec.size, float), is_obstacle=np.asarray(rec.obstacle, bool),
            ego_crashed=np.asarray(rec.ego_crashed, bool), ego_lane=rec.ego_lane,
            ego_changing_lane=np.asarray(rec.ego_changing, bool), ego_yielding=np.asarray(rec.ego_yield, bool),
            events=self.ctx.events, road=built.road, route=built.route, warmup_s=built.warmup_s, windows=[],
            background_prob=built.background_prob, max_time=0.0, turn_command=built.turn_command,
            post_junction=tuple(built.post_junction), junction_roadblocks=built.junction_roadblocks,
        )
        log.windows = built.windows_fn(log) if built.windows_fn else []
        t_end = (log.num_ticks - 1) * DT_SIM - 4.0
        log.max_time = min(t_end, built.max_time_fn(log)) if built.max_time_fn else t_end
        return log


def run_episode(family: str, variant: str, seed: int, cfg: ScenarioConfig | None = None,
                fast: bool = True) -> EpisodeLog:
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
        if stop_at is None and ((built.stop_fn is not None and built.stop_fn(built.ego))
                                or stopped * DT_SIM >= 2.0):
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


def config_dict(cfg: ScenarioConfig) -> dict:
    return dataclasses.asdict(cfg)


DEFAULT_LANE_WIDTH = AbstractLane.DEFAULT_WIDTH
