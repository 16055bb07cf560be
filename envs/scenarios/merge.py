"""The merge family: the ego merges from the on-ramp (``ramp``) or a ramp car merges in front of it (``main``)."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from coworld_rl.envs.fastroad import FastRoad
from coworld_rl.envs.scenarios.common import _FAST, _Built, _expert, _holder, _route_lanes
from coworld_rl.envs.scenarios.config import ScenarioConfig
from coworld_rl.envs.scenarios.log import EpisodeLog
from coworld_rl.envs.vehicles import MergingTrafficVehicle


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
        merger = MergingTrafficVehicle(
            road, net.get_lane(("j", "k", 0)).position(ms, 0.0), speed=v0 + float(rng.uniform(-1, 1)), target_speed=20.0
        )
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
