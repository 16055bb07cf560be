"""Vehicle behaviours for scene generation: the expert ego, scripted event vehicles, isolated traffic.

* :class:`ExpertVehicle` — the ego's expert: highway-env's IDM (longitudinal) + MOBIL (lane changes)
  following its route, with NAVSIM-comfortable limits: braking capped at ``brake_max`` (3.5 m/s²),
  acceleration at ``accel_max``, a jerk limit, and *soft* yielding (highway-env's RegulatedRoad
  yields by setting ``target_speed = 0``, which makes IDM brake at its -6 m/s² clip).
* :class:`ScriptedVehicle` — a traffic car whose own MOBIL is off (MOBIL re-decides every second and
  would undo a script) and that can be told to brake hard or to cut into a lane.
* :class:`IntersectionTrafficVehicle` — the class highway-env's intersection mutates. intersection-v0
  writes ``DISTANCE_WANTED/COMFORT_ACC_*`` onto ``config["other_vehicles_type"]`` for the whole
  process; pointing that key at this subclass keeps ``IDMVehicle`` itself untouched.
  :func:`guard_idm_class_attrs` restores the base attributes as a second line of defence.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

_IDM_ATTRS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA", "ACC_MAX")


@contextlib.contextmanager
def guard_idm_class_attrs() -> Iterator[None]:
    """Restore IDM class attributes (on IDMVehicle and our subclasses) after the block.

    highway-env's intersection env assigns IDM parameters onto a *class*; this guard makes sure no
    scenario changes the behaviour of traffic in scenarios built later in the same process.
    """
    classes = (IDMVehicle, ExpertVehicle, ScriptedVehicle, MergingTrafficVehicle)
    saved = [{a: c.__dict__[a] for a in _IDM_ATTRS if a in c.__dict__} for c in classes]
    try:
        yield
    finally:
        for c, attrs in zip(classes, saved):
            for a in _IDM_ATTRS:
                if a in attrs:
                    setattr(c, a, attrs[a])
                elif a in c.__dict__:
                    delattr(c, a)


class IntersectionTrafficVehicle(IDMVehicle):
    """Intersection traffic: highway-env sets its IDM parameters (low jam distance, ...) on this
    class only, via ``config["other_vehicles_type"]``."""

    DISTANCE_WANTED = 7.0
    COMFORT_ACC_MAX = 6.0
    COMFORT_ACC_MIN = -3.0


class UrgentMobilMixin:
    """MOBIL that merges when the own lane is blocked by an obstacle (a lane end, a stopped car
    marked as Obstacle): any gain counts and the follower may be asked to brake up to
    ``URGENT_BRAKING_IMPOSED``. Plain MOBIL (imposed braking <= 2 m/s²) never finds a gap once the
    car has slowed for the obstacle, so it stops at the lane end forever."""

    URGENT_BRAKING_IMPOSED = 4.5
    URGENT_RANGE = 90.0

    def mobil(self, lane_index) -> bool:
        front, _ = self.road.neighbour_vehicles(self)
        urgent = (
            front is not None and not isinstance(front, Vehicle) and self.lane_distance_to(front) < self.URGENT_RANGE
        )
        if not urgent:
            return super().mobil(lane_index)
        new_preceding, new_following = self.road.neighbour_vehicles(self, lane_index)
        clear = self.LENGTH + 4.0
        if new_following is not None and self.lane_distance_to(new_following) > -clear:
            return False  # someone beside or just behind us
        if new_preceding is not None and self.lane_distance_to(new_preceding) < clear:
            return False  # someone beside or just ahead
        if self.acceleration(ego_vehicle=self, front_vehicle=new_preceding) < -3.5:
            return False
        pred_a = self.acceleration(ego_vehicle=new_following, front_vehicle=self)
        return bool(pred_a >= -self.URGENT_BRAKING_IMPOSED)


class MergingTrafficVehicle(UrgentMobilMixin, IDMVehicle):
    """Traffic that must leave an ending lane (merge ramp cars)."""


class ExpertVehicle(UrgentMobilMixin, IDMVehicle):
    """The ego's expert: IDM + MOBIL along its route with comfort limits (see module doc).

    ``cruise_speed`` is the speed it wants; yielding never overwrites it.
    """

    brake_max: float = 3.5
    """Largest deceleration it commands (m/s²)."""
    accel_max: float = 2.0
    """Largest acceleration it commands (m/s²)."""
    jerk_max: float = 6.0
    """Largest change of commanded acceleration per second (m/s³)."""
    yield_decel: float = 3.0
    """Deceleration while a RegulatedRoad asks it to yield (m/s²), instead of IDM's stop-now brake."""
    dt: float = 0.1
    emergency_ttc: float = 1.5
    """Below this time to collision with its leader it brakes at IDM's full 6 m/s² (s)."""
    lat_accel_max: float = 2.5
    """Lateral acceleration it accepts in curves (m/s²); it slows down before turns."""
    curve_decel: float = 1.5
    """Deceleration it plans with when slowing for a curve (m/s²)."""
    junction_roadblocks: frozenset = frozenset()
    """Roadblocks (from, to) inside a junction, where a yield request is ignored."""
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 3.0  # merging needs to impose some braking on followers
    # Gentler lateral control than highway-env's 0.6 s: smoother lane changes (comfort, yaw rate)
    # that a scorer's tracker can follow without overshooting into the road edge.
    TAU_LATERAL = 1.0
    KP_LATERAL = 1.0 / TAU_LATERAL

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.cruise_speed = float(self.target_speed)
        self.last_accel = 0.0
        self.is_yielding = False
        self.was_yielding = False

    @classmethod
    def make(
        cls, road, lane_index, longitudinal: float, speed: float, cruise_speed: float, route=None
    ) -> ExpertVehicle:
        lane = road.network.get_lane(lane_index)
        v = cls(
            road,
            lane.position(longitudinal, 0.0),
            heading=lane.heading_at(longitudinal),
            speed=speed,
            target_lane_index=lane_index,
            target_speed=cruise_speed,
            route=route,
        )
        v.cruise_speed = float(cruise_speed)
        return v

    def _emergency(self) -> bool:
        """Time to collision with the object ahead in its lane below ``emergency_ttc``."""
        front, _ = self.road.neighbour_vehicles(self)
        if front is None:
            return False
        gap = self.lane_distance_to(front) - (self.LENGTH + getattr(front, "LENGTH", 0.0)) / 2
        closing = self.speed - float(np.dot(getattr(front, "velocity", np.zeros(2)), self.direction))
        return gap < 1.0 or (closing > 0 and gap / closing < self.emergency_ttc)

    def curve_speed(self) -> float:
        """Highest speed from which the car can still slow (at ``curve_decel``) to take the curved
        lanes ahead of it on its route at lateral acceleration ``lat_accel_max``."""
        net = self.road.network
        lane = net.get_lane(self.lane_index)
        s = lane.local_coordinates(self.position)[0]
        best = np.inf
        dist = 0.0
        lanes = [(lane, max(0.0, s))]
        for rb in self.route or []:
            if tuple(rb[:2]) == tuple(self.lane_index[:2]) or len(lanes) > 4:
                continue
            try:
                lanes.append((net.get_lane((rb[0], rb[1], rb[2] if rb[2] is not None else 0)), 0.0))
            except (KeyError, IndexError):
                break
        for ln, s0 in lanes:
            r = _min_radius(ln)
            if r is not None:
                v_curve = np.sqrt(self.lat_accel_max * r)
                best = min(best, np.sqrt(v_curve**2 + 2 * self.curve_decel * dist))
            dist += max(0.0, ln.length - s0)
            if dist > 60.0:
                break
        return float(best)

    def act(self, action=None):
        if self.crashed:
            return
        # RegulatedRoad writes target_speed = 0 to make a car yield; keep the cruise speed instead
        # and brake softly for as long as the yield lasts.
        yielding = bool(getattr(self, "is_yielding", False))
        if yielding and tuple(self.lane_index[:2]) in self.junction_roadblocks:
            yielding = False  # already inside the junction: clear it rather than stop in it
        self.was_yielding = self.was_yielding or yielding
        self.target_speed = min(self.cruise_speed, self.curve_speed())
        super().act()
        acc = float(self.action["acceleration"])
        if yielding:
            acc = min(acc, -self.yield_decel)
        if self._emergency():
            # Collision imminent: brake as hard as the car can (comfort gives way to safety).
            acc = float(min(acc, -self.brake_max))
            acc = float(max(acc, -self.ACC_MAX))
        else:
            acc = float(np.clip(acc, -self.brake_max, self.accel_max))
            step = self.jerk_max * self.dt
            acc = float(np.clip(acc, self.last_accel - step, self.last_accel + step))
        if self.speed + acc * self.dt < 0:  # never reverse
            acc = -self.speed / self.dt
        self.last_accel = acc
        self.action["acceleration"] = acc


class ScriptedVehicle(IDMVehicle):
    """Traffic car that follows a script: MOBIL off, then an optional hard brake or a cut-in.

    * :meth:`start_braking` — decelerate at ``decel`` until ``target_speed``, then hold it (IDM still
      applies, so it never drives into its own leader).
    * :meth:`start_cut_in` — steer into ``lane_index`` and drive at ``speed``.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("enable_lane_change", False)
        super().__init__(*args, **kwargs)
        self.enable_lane_change = False
        self.brake_decel: float | None = None
        self.hold_speed: float | None = None

    @classmethod
    def make(cls, road, lane_index, longitudinal: float, speed: float, target_speed: float) -> ScriptedVehicle:
        lane = road.network.get_lane(lane_index)
        v = cls(
            road,
            lane.position(longitudinal, 0.0),
            heading=lane.heading_at(longitudinal),
            speed=speed,
            target_lane_index=lane_index,
            target_speed=target_speed,
        )
        return v

    @classmethod
    def take_over(cls, vehicle: IDMVehicle) -> ScriptedVehicle:
        """Replace ``vehicle`` on its road by a scripted copy in the same state (same list slot)."""
        v = cls(
            vehicle.road,
            vehicle.position.copy(),
            heading=vehicle.heading,
            speed=vehicle.speed,
            target_lane_index=vehicle.lane_index,
            target_speed=vehicle.target_speed,
            route=vehicle.route,
        )
        v.action = dict(vehicle.action)
        v.DELTA = vehicle.DELTA
        v.timer = vehicle.timer
        vehicles = vehicle.road.vehicles
        vehicles[vehicles.index(vehicle)] = v
        return v

    def start_braking(self, decel: float, target_speed: float) -> None:
        self.brake_decel = float(decel)
        self.hold_speed = float(target_speed)
        self.target_speed = float(target_speed)

    def start_cut_in(self, lane_index, speed: float, decel: float = 1.5) -> None:
        """Steer into ``lane_index`` and slow to ``speed`` at ``decel`` (a *slow* cut-in: IDM's
        own free-road term would brake at over 4 m/s² towards a lower target speed)."""
        self.target_lane_index = lane_index
        if speed < self.speed:
            self.start_braking(decel, speed)
        else:
            self.target_speed = float(speed)

    def act(self, action=None):
        if self.crashed:
            return
        braking = self.brake_decel is not None and self.speed > self.hold_speed + 0.2
        if self.brake_decel is not None and not braking:
            self.brake_decel = None  # reached the hold speed: IDM keeps it from now on
        # While braking, IDM's free-road term is neutralised (target = current speed) so the car
        # brakes at exactly ``decel`` unless its own leader demands more.
        self.target_speed = max(self.speed, 0.1) if braking else self.target_speed
        super().act()
        if braking:
            self.action["acceleration"] = min(float(self.action["acceleration"]), -self.brake_decel)
            self.target_speed = self.hold_speed


def _min_radius(lane) -> float | None:
    """Smallest curvature radius of a lane (m), None for straight lanes."""
    from highway_env.road.lane import CircularLane, SineLane

    if isinstance(lane, CircularLane):
        return float(lane.radius)
    if isinstance(lane, SineLane):
        k = abs(lane.amplitude) * lane.pulsation**2
        return float(1.0 / k) if k > 1e-6 else None
    return None


def is_vehicle(obj) -> bool:
    """True for moving vehicles (not obstacles/landmarks)."""
    return isinstance(obj, Vehicle)
