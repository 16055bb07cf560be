"""What one episode records: :class:`EpisodeLog` (every object's world pose at every 0.1 s tick,
the scripted events, the route and the scene-time windows) and the recorder that fills it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import Road

from coworld_rl.envs.vehicles import is_vehicle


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
    """Collects per-tick states of every object, keyed by a stable id set on first sight.

    Keys are looked up by ``id(obj)``, so every keyed object is kept alive here (``_keyed``): a
    vehicle that leaves the road would otherwise be freed, and a vehicle spawned later could get
    its address, hence its slot (intersections despawn and spawn traffic; the log then depended on
    the process's allocation history)."""

    def __init__(self, road: Road, ego):
        self.road = road
        self.ego = ego
        self.ids: dict[int, int] = {id(ego): 0}
        self._keyed: list = [ego]
        self.size = [(ego.LENGTH, ego.WIDTH)]
        self.obstacle = [False]
        self.rows: list[list[tuple]] = []
        self.ego_lane, self.ego_crashed, self.ego_changing, self.ego_yield = [], [], [], []

    def key(self, obj) -> int:
        k = self.ids.get(id(obj))
        if k is None:
            k = self.ids[id(obj)] = len(self.size)
            self._keyed.append(obj)
            self.size.append((obj.LENGTH, obj.WIDTH))
            self.obstacle.append(not is_vehicle(obj))
        return k

    def alias(self, new, old) -> None:
        """``new`` replaces ``old`` (scripted take-over): keep the id."""
        self.ids[id(new)] = self.ids[id(old)]
        self._keyed.append(new)

    def record(self) -> None:
        row = []
        for v in self.road.vehicles:
            row.append(
                (self.key(v), v.position[0], v.position[1], v.heading, v.speed, float(v.action.get("steering", 0.0)))
            )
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
