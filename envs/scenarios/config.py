"""The scenario families' variants and the settings that shape an episode (:class:`ScenarioConfig`,
one per collection, stored in the manifest)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane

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
        for name in (
            "gap_range",
            "ego_speed",
            "traffic_speed",
            "brake_decel",
            "cut_in_ahead",
            "cut_in_slower",
            "cut_in_decel",
            "obstacle_ahead",
            "obstacle_gap_range",
        ):
            _check_range(f"HighwayConfig.{name}", getattr(self, name), 0.0)
        _check_range("HighwayConfig.brake_to_fraction", self.brake_to_fraction, 0.0, 1.0)
        if self.gap_range[0] < 8:
            raise ValueError(f"HighwayConfig.gap_range: spacing below 8 m overlaps cars, got {self.gap_range}")
        if self.warmup_s < 1.5 or round(self.warmup_s * 2) != self.warmup_s * 2:
            raise ValueError(
                f"HighwayConfig.warmup_s: must be a multiple of 0.5 and >= 1.5 (history), got {self.warmup_s}"
            )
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


def config_dict(cfg: ScenarioConfig) -> dict:
    return dataclasses.asdict(cfg)


DEFAULT_LANE_WIDTH = AbstractLane.DEFAULT_WIDTH
