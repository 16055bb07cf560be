"""highway-env's per-lane and per-vehicle hot functions on Python floats: the same values, bit for bit.

After :mod:`~coworld_rl.envs.fastroad` took the road-level scans, most of a highway-env tick is
spent in small functions that each run a handful of numpy operations on 2-vectors and scalars
(lane coordinates, IDM, the steering controller, the bicycle step, the closest-lane search's
distance). numpy's per-call dispatch costs far more than the arithmetic. The versions here do the
same IEEE operations in the same order on Python floats: ``+ - * /`` are the same doubles, a
2-element ``np.dot`` is ``a0 * b0 + a1 * b1``, the trigonometry is numpy's own scalar ufuncs
(whatever kernels numpy picks on the CPU, highway-env gets the same), and square roots are
correctly rounded either way (``tests/test_envs.py`` runs whole episodes of every family with and
without the fast path and compares their logs exactly; ``bench/sim.py`` times both). The
closest-lane search itself (every vehicle, every tick, on the merge and junction networks) computes
that distance only for the lanes whose bounding box can still hold a nearer lane
(:func:`closest_lane_index`: the same lane, tested against highway-env's scan).

:func:`fast_kernels` swaps them into highway-env's classes for the duration of a simulation block
(``Episode.simulating``) and restores the originals after it, like
:class:`~coworld_rl.envs.fastroad.scalar_clip`, so code outside the block, and any other user of
highway-env in the process, sees highway-env unchanged.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.utils import not_zero, wrap_to_pi  # plain Python on floats: called as they are
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

_PI = math.pi
# numpy's own scalar functions for everything transcendental: numpy may dispatch float64 sin, cos,
# tan, arctan, arcsin, arctan2 to SIMD (SVML) kernels on some CPUs, which need not equal libm's
# (``math``); called on one float they return what highway-env's scalar calls return on any CPU.
# ``math.sqrt`` stays: IEEE square roots are correctly rounded everywhere.
_sin, _cos, _tan, _atan, _asin, _atan2 = np.sin, np.cos, np.tan, np.arctan, np.arcsin, np.arctan2


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


# ----------------------------------------------------------------------------------- lanes
def _floats(lane, *names: str) -> tuple[float, ...]:
    """The lane's 2-vectors ``names`` as one tuple of floats, cached on the lane (lanes never move)."""
    key = "_kernel_" + "_".join(names)
    f = lane.__dict__.get(key)
    if f is None:
        f = lane.__dict__[key] = tuple(float(x) for name in names for x in getattr(lane, name))
    return f


def _frame(lane: StraightLane) -> tuple[float, ...]:
    """``(start, direction, direction_lateral)`` of a straight lane as six floats."""
    return _floats(lane, "start", "direction", "direction_lateral")


def straight_local_coordinates(self, position) -> tuple[float, float]:
    sx, sy, dx_, dy_, lx, ly = _frame(self)
    dx, dy = float(position[0]) - sx, float(position[1]) - sy
    return dx * dx_ + dy * dy_, dx * lx + dy * ly


def straight_position(self, longitudinal: float, lateral: float) -> np.ndarray:
    sx, sy, dx_, dy_, lx, ly = _frame(self)
    return np.array([sx + longitudinal * dx_ + lateral * lx, sy + longitudinal * dy_ + lateral * ly])


def sine_local_coordinates(self, position) -> tuple[float, float]:
    lon, lat = straight_local_coordinates(self, position)
    return lon, lat - self.amplitude * _sin(self.pulsation * lon + self.phase)


def sine_heading_at(self, longitudinal: float) -> float:
    return self.heading + _atan(self.amplitude * self.pulsation * _cos(self.pulsation * longitudinal + self.phase))


def circular_local_coordinates(self, position) -> tuple[float, float]:
    cx, cy = _floats(self, "center")
    dx, dy = float(position[0]) - cx, float(position[1]) - cy
    phi = _atan2(dy, dx)
    phi = self.start_phase + wrap_to_pi(phi - self.start_phase)
    r = math.sqrt(dx * dx + dy * dy)  # np.linalg.norm of a 2-vector: sqrt(x . x)
    return self.direction * (phi - self.start_phase) * self.radius, self.direction * (self.radius - r)


def distance_with_heading(self, position, heading, heading_weight: float = 1.0):
    if heading is None:
        return self.distance(position)
    s, r = self.local_coordinates(position)
    angle = abs(wrap_to_pi(heading - self.heading_at(s)))
    return abs(r) + max(s - self.length, 0) + max(0 - s, 0) + heading_weight * angle


def on_lane(self, position, longitudinal=None, lateral=None, margin: float = 0) -> bool:
    if longitudinal is None or lateral is None:
        longitudinal, lateral = self.local_coordinates(position)
    return (
        abs(lateral) <= self.width_at(longitudinal) / 2 + margin
        and -self.VEHICLE_LENGTH <= longitudinal < self.length + self.VEHICLE_LENGTH
    )


def _lane_box(lane) -> tuple[float, float, float, float, float] | None:
    """``(xmin, ymin, xmax, ymax, k)``: a box holding the lane's centreline and a factor with
    ``k * distance_with_heading >= `` the distance to that box (cached; None: no bound known)."""
    box = lane.__dict__.get("_kernel_box", False)
    if box is not False:
        return box
    box, kind = None, type(lane)
    if kind is StraightLane or kind is SineLane:
        # straight: |r| + overshoot >= the Euclidean distance to the segment; a sine lane's centreline
        # lies within its amplitude of the segment, and beyond its ends the bound grows by sqrt(1 + (A w)^2)
        a = abs(float(lane.amplitude)) if kind is SineLane else 0.0
        k = math.sqrt(1.0 + (float(lane.amplitude) * float(lane.pulsation)) ** 2) if kind is SineLane else 1.0
        (x0, y0), (x1, y1) = (float(v) for v in lane.start), (float(v) for v in lane.end)
        box = (min(x0, x1) - a, min(y0, y1) - a, max(x0, x1) + a, max(y0, y1) + a, k)
    elif kind is CircularLane:  # the arc lies on its circle; |r| + arc overshoot >= the chord distance
        cx, cy = _floats(lane, "center")
        rad = float(lane.radius)
        box = (cx - rad, cy - rad, cx + rad, cy + rad, 1.0)
    lane.__dict__["_kernel_box"] = box
    return box


def closest_lane_index(self, position, heading=None):
    """``RoadNetwork.get_closest_lane_index``: the same lane (the first of the smallest
    ``distance_with_heading`` in graph order), computing that distance only for the lanes whose box
    lower bound does not exceed the best distance found so far (nearest boxes first)."""
    x, y = float(position[0]), float(position[1])
    cands = []
    i = 0
    for _from, to_dict in self.graph.items():
        for _to, lanes in to_dict.items():
            for _id, lane in enumerate(lanes):
                box = _lane_box(lane)
                if box is None:
                    bound = 0.0
                else:
                    dx = max(box[0] - x, 0.0, x - box[2])
                    dy = max(box[1] - y, 0.0, y - box[3])
                    bound = math.sqrt(dx * dx + dy * dy) / box[4] - 1e-6  # margin for rounding
                cands.append((bound, i, (_from, _to, _id), lane))
                i += 1
    cands.sort(key=lambda c: (c[0], c[1]))
    best = best_i = best_index = None
    for bound, i, index, lane in cands:
        if best is not None and bound > best:
            break
        d = lane.distance_with_heading(position, heading)
        if best is None or d < best or (d == best and i < best_i):
            best, best_i, best_index = d, i, index
    return best_index


# ----------------------------------------------------------------------------------- vehicles
def direction(self) -> np.ndarray:
    return np.array([_cos(self.heading), _sin(self.heading)])


def idm_acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
    if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
        return 0
    target = getattr(ego_vehicle, "target_speed", 0)
    lane = ego_vehicle.lane
    if lane and lane.speed_limit is not None:
        target = _clip(target, 0, lane.speed_limit)
    acc = self.COMFORT_ACC_MAX * (1 - np.power(max(ego_vehicle.speed, 0) / abs(not_zero(target)), self.DELTA))
    if front_vehicle:
        d = ego_vehicle.lane_distance_to(front_vehicle)
        g = self.desired_gap(ego_vehicle, front_vehicle) / not_zero(d)
        acc -= self.COMFORT_ACC_MAX * (g * g)  # np.power(g, 2) squares (x ** 2 is C's pow: not always g * g)
    return acc


def idm_desired_gap(self, ego_vehicle, front_vehicle=None, projected: bool = True) -> float:
    ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
    v = ego_vehicle.speed
    if projected:
        # np.dot(v_e * dir_e - v_f * dir_f, dir_e), element by element
        ce, se = _cos(ego_vehicle.heading), _sin(ego_vehicle.heading)
        vf, hf = front_vehicle.speed, front_vehicle.heading
        dv = (v * ce - vf * _cos(hf)) * ce + (v * se - vf * _sin(hf)) * se
    else:
        dv = v - front_vehicle.speed
    return self.DISTANCE_WANTED + v * self.TIME_WANTED + v * dv / (2 * math.sqrt(ab))


def steering_control(self, target_lane_index) -> float:
    lane = self.road.network.get_lane(target_lane_index)
    lon, lat = lane.local_coordinates(self.position)
    future_heading = lane.heading_at(lon + self.speed * self.TAU_PURSUIT)
    heading_command = _asin(_clip(-self.KP_LATERAL * lat / not_zero(self.speed), -1, 1))
    heading_ref = future_heading + _clip(heading_command, -_PI / 4, _PI / 4)
    heading_rate = self.KP_HEADING * wrap_to_pi(heading_ref - self.heading)
    slip = _asin(_clip(self.LENGTH / 2 / not_zero(self.speed) * heading_rate, -1, 1))
    return float(_clip(_atan(2 * _tan(slip)), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


def vehicle_step(self, dt: float) -> None:
    self.clip_actions()
    beta = _atan(1 / 2 * _tan(self.action["steering"]))
    h, v = self.heading + beta, self.speed
    p = self.position  # in place, as ``position += v * dt``
    p[0] = p[0] + v * _cos(h) * dt
    p[1] = p[1] + v * _sin(h) * dt
    if self.impact is not None:
        self.position += self.impact
        self.crashed = True
        self.impact = None
    self.heading += self.speed * _sin(beta) / (self.LENGTH / 2) * dt
    self.speed += self.action["acceleration"] * dt
    self.on_state_update()


# (class, attribute, fast function); properties are wrapped as properties
KERNELS = (
    (StraightLane, "local_coordinates", straight_local_coordinates),
    (StraightLane, "position", straight_position),
    (SineLane, "local_coordinates", sine_local_coordinates),
    (SineLane, "heading_at", sine_heading_at),
    (CircularLane, "local_coordinates", circular_local_coordinates),
    (AbstractLane, "distance_with_heading", distance_with_heading),
    (RoadNetwork, "get_closest_lane_index", closest_lane_index),
    (AbstractLane, "on_lane", on_lane),
    (RoadObject, "direction", property(direction)),
    (IDMVehicle, "acceleration", idm_acceleration),
    (IDMVehicle, "desired_gap", idm_desired_gap),
    (ControlledVehicle, "steering_control", steering_control),
    (Vehicle, "step", vehicle_step),
)


class fast_kernels:
    """Context manager: the :data:`KERNELS` in place of highway-env's own for the block (re-entrant;
    the originals come back when the outermost block ends)."""

    enabled = True
    """False leaves highway-env's own functions in place (``bench/sim.py`` times both)."""
    _depth = 0
    _saved: list = []

    def __enter__(self):
        if fast_kernels._depth == 0 and fast_kernels.enabled:
            fast_kernels._saved = [(cls, name, cls.__dict__[name]) for cls, name, _ in KERNELS]
            for cls, name, fn in KERNELS:
                setattr(cls, name, fn)
        fast_kernels._depth += 1
        return self

    def __exit__(self, *exc):
        fast_kernels._depth -= 1
        if fast_kernels._depth == 0:
            for cls, name, orig in fast_kernels._saved:
                setattr(cls, name, orig)
            fast_kernels._saved = []
        return False
