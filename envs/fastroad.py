"""Faster highway-env roads: the same behaviour, vectorised hot spots.

highway-env spends most of a step in ``Road.neighbour_vehicles`` (an O(N) Python scan with
``lane.local_coordinates`` per object, called several times per vehicle per step: O(N²)) and in
``RoadNetwork.get_closest_lane_index``. :class:`FastRoadMixin` caches every object's position
once per ``act()`` phase (positions do not change until ``step``) and answers the neighbour
query with numpy when all searched lanes are ``StraightLane`` (exactly the original rule:
first matching lane in search order, ``on_lane(margin=1)``, front ``s <= s_v``, rear ``s_v < s``);
other lane types fall back to highway-env's loop. :class:`StraightHighwayNetwork` answers the
closest-lane query for a straight parallel-lane highway by the lateral offset (what the original
computes there: every lane has the same heading, so the heading term does not change the choice).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Landmark


class FastRoadMixin:
    _cache = None

    _lanes_sorted = None

    def act(self) -> None:
        objs = [o for o in self.vehicles + self.objects if not isinstance(o, Landmark)]
        pos = np.array([o.position for o in objs], float).reshape(-1, 2)
        self._cache = (objs, pos, {id(o): i for i, o in enumerate(objs)})
        if isinstance(self.network, StraightHighwayNetwork):
            self._lanes_sorted = self.network.sorted_by_lane(objs, pos)
        try:
            for vehicle in self.vehicles:
                vehicle.act()
        finally:
            self._cache = None
            self._lanes_sorted = None

    def _search_lanes(self, lane_index):
        lane = self.network.get_lane(lane_index)
        out = [(lane, 0.0)]
        if self.neighbour_vehicles_connected_lanes:
            _from, _to, _id = lane_index
            for next_lanes in self.network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    out.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    out.append((next_lanes[0], lane.length))
            for to_dict in self.network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev = prev_lanes[_id]
                    elif prev_lanes:
                        prev = prev_lanes[0]
                    else:
                        continue
                    out.append((prev, -prev.length))
        return lane, out

    def neighbour_vehicles(self, vehicle, lane_index=None):
        cache = self._cache
        lane_index = lane_index or vehicle.lane_index
        if cache is None or not lane_index:
            return super().neighbour_vehicles(vehicle, lane_index)
        if self._lanes_sorted is not None:
            return self.network.query(self._lanes_sorted, vehicle, lane_index)
        lane, search = self._search_lanes(lane_index)
        if not all(type(sl) is StraightLane for sl, _ in search):
            return super().neighbour_vehicles(vehicle, lane_index)
        objs, pos, where = cache
        if not len(objs):
            return None, None
        s = lane.local_coordinates(vehicle.position)[0]
        s_all = np.full(len(objs), np.nan)
        assigned = np.zeros(len(objs), bool)
        for sl, offset in search:
            d = pos - sl.start
            sv = d @ sl.direction
            lv = d @ sl.direction_lateral
            on = (np.abs(lv) <= sl.width / 2 + 1) & (sv >= -sl.VEHICLE_LENGTH) & (sv < sl.length + sl.VEHICLE_LENGTH)
            new = on & ~assigned
            s_all[new] = sv[new] + offset
            assigned |= new
        me = where.get(id(vehicle))
        if me is not None:
            assigned[me] = False
        front_m = assigned & (s_all >= s)
        rear_m = assigned & (s_all < s)
        v_front = v_rear = None
        if front_m.any():
            # ties: the original keeps the *last* object with the smallest s_v (<= comparison)
            idx = np.nonzero(front_m)[0]
            vals = s_all[idx]
            v_front = objs[int(idx[np.nonzero(vals == vals.min())[0][-1]])]
        if rear_m.any():
            idx = np.nonzero(rear_m)[0]
            vals = s_all[idx]
            v_rear = objs[int(idx[np.nonzero(vals == vals.max())[0][0]])]
        return v_front, v_rear


class FastRoad(FastRoadMixin, Road):
    """``Road`` with the vectorised neighbour search."""


class FastRegulatedRoad(FastRoadMixin, RegulatedRoad):
    """``RegulatedRoad`` with the vectorised neighbour search."""


class StraightHighwayNetwork(RoadNetwork):
    """A one-roadblock network of parallel straight lanes along +x, 4 m apart (highway-env's
    ``straight_road_network`` with angle 0), with an O(1) closest-lane query."""

    @classmethod
    def make(cls, lanes: int, speed_limit: float = 30.0, length: float = 10000.0) -> StraightHighwayNetwork:
        net = cls()
        RoadNetwork.straight_road_network(lanes, length=length, speed_limit=speed_limit, net=net)
        net._n = lanes
        net._w = StraightLane.DEFAULT_WIDTH
        return net

    def sorted_by_lane(self, objs: list, pos: np.ndarray) -> list[tuple[list, list]]:
        """Per lane, the objects on it (``on_lane(margin=1)``) sorted by x, as (xs, objs)."""
        out = []
        half = self._w / 2 + 1
        length = self.graph["0"]["1"][0].length
        vl = StraightLane.VEHICLE_LENGTH
        okx = (pos[:, 0] >= -vl) & (pos[:, 0] < length + vl)
        for i in range(self._n):
            m = okx & (np.abs(pos[:, 1] - i * self._w) <= half)
            idx = np.nonzero(m)[0]
            idx = idx[np.argsort(pos[idx, 0], kind="stable")]
            out.append((pos[idx, 0].tolist(), [objs[j] for j in idx]))
        return out

    @staticmethod
    def query(lanes_sorted, vehicle, lane_index):
        """``Road.neighbour_vehicles`` on a straight highway from the per-lane sorted lists."""
        import bisect

        xs, objs = lanes_sorted[lane_index[2]]
        s = float(vehicle.position[0])
        j = bisect.bisect_left(xs, s)
        front = rear = None
        for k in range(j, len(xs)):
            if objs[k] is not vehicle:
                front = objs[k]
                break
        for k in range(j - 1, -1, -1):
            if objs[k] is not vehicle:
                rear = objs[k]
                break
        return front, rear

    def get_closest_lane_index(self, position, heading=None):
        i = int(np.clip(np.floor(position[1] / self._w + 0.5), 0, self._n - 1))
        return ("0", "1", i)


# ----------------------------------------------------------------------------------- scalar clip
class _ScalarClipNumpy:
    """Stand-in for the ``np`` module inside highway-env's vehicle modules: ``clip`` on Python /
    numpy scalars skips numpy's dispatch (a quarter of highway-env's step time) and returns the
    same ``np.float64`` value; everything else is numpy itself."""

    _scalars = (float, int, np.float64, np.float32, np.int64)

    def __getattr__(self, name):
        return getattr(np, name)

    def clip(self, a, a_min, a_max, *args, **kwargs):
        t = self._scalars
        if not args and not kwargs and type(a) in t and type(a_min) in t and type(a_max) in t:
            return np.float64(min(max(a, a_min), a_max))
        return np.clip(a, a_min, a_max, *args, **kwargs)


_SHIM = _ScalarClipNumpy()


class scalar_clip:
    """Context manager: swap :class:`_ScalarClipNumpy` into highway-env's vehicle modules for the
    duration of a simulation (restored afterwards, so nothing outside the block is affected)."""

    def __enter__(self):
        from highway_env.vehicle import behavior, controller, kinematics

        self._mods = [m for m in (behavior, controller, kinematics) if m.np is np]
        for m in self._mods:
            m.np = _SHIM
        return self

    def __exit__(self, *exc):
        for m in self._mods:
            m.np = np
        return False
