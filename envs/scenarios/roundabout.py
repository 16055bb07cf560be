"""The roundabout family: highway-env's two-lane roundabout with entering and circulating traffic."""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle

from coworld_rl.envs.fastroad import FastRoadMixin
from coworld_rl.envs.scenarios.common import _FAST, _TURNS, _Built, _expert, _holder, _pick_destination, _route_lanes
from coworld_rl.envs.scenarios.config import ScenarioConfig

_RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")


def _build_roundabout(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    from highway_env.envs.roundabout_env import RoundaboutEnv

    rc = cfg.roundabout
    h = _holder(RoundaboutEnv, rng)
    h._make_road()
    # Priorities via RegulatedRoad (the plain Road lets entering cars ignore circulating ones).
    road = (_SafeFastRegulatedRoad if _FAST[0] else _SafeRegulatedRoad)(
        network=h.road.network, np_random=rng, neighbour_vehicles_connected_lanes=True
    )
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
        v = IDMVehicle.make_on_lane(
            road, lane_index, longitudinal=float(rng.uniform(0, lane.length)), speed=float(rng.uniform(7, 11))
        )
        v.plan_route_to(str(rng.choice(dests)))
        v.randomize_behavior()
        road.vehicles.append(v)
    n_enter = int(rng.integers(rc.entering_vehicles[0], rc.entering_vehicles[1] + 1))
    entries = [("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0)]
    for k in range(n_enter):
        lane_index = entries[k % 3]
        v = IDMVehicle.make_on_lane(
            road,
            lane_index,
            longitudinal=float(rng.uniform(20, 110)) - 40.0 * (k // 3),
            speed=float(rng.uniform(7, 11)),
        )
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
    built = _Built(
        road=road,
        ego=ego,
        route=route,
        duration=25.0,
        warmup_s=rc.warmup_s,
        background_prob=1.0,
        turn_command=cmd,
        post_junction=(exit_rb,),
        junction_roadblocks=frozenset((a, b) for a in _RING for b in net.graph.get(a, {}) if b in _RING),
    )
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
