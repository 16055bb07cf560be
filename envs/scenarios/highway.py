"""The highway family: plain traffic, a braking leader, a cut-in, a stopped obstacle."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from coworld_rl.envs.fastroad import FastRoad, StraightHighwayNetwork
from coworld_rl.envs.scenarios.common import _FAST, _Built, _expert, _grid, _leader
from coworld_rl.envs.scenarios.config import ScenarioConfig
from coworld_rl.envs.scenarios.log import EpisodeLog
from coworld_rl.envs.vehicles import ScriptedVehicle
from coworld_rl.types import DT_SIM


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
    ego = _expert(
        cfg.expert, road, ("0", "1", ego_lane_id), x0, v0, v0 + float(rng.uniform(0, 2)), route=[("0", "1", None)]
    )
    road.vehicles.append(ego)
    gap = float(rng.uniform(*(hc.obstacle_gap_range if variant == "obstacle" else hc.gap_range)))
    blocked: list[tuple[int, float, float]] = [(ego_lane_id, x0 - 10, x0 + 10)]

    leader_x = None
    if variant == "braking_leader":
        leader_x = x0 + float(rng.uniform(25.0, 45.0))
        lv = ScriptedVehicle.make(
            road, ("0", "1", ego_lane_id), leader_x, v0 + float(rng.uniform(-1, 1)), v0 - float(rng.uniform(0, 3))
        )
        road.vehicles.append(lv)
        blocked.append((ego_lane_id, x0 + 10, leader_x + 10))
    elif variant == "cut_in":
        sides = [i for i in (ego_lane_id - 1, ego_lane_id + 1) if 0 <= i < n_lanes]
        side = int(rng.choice(sides))
        cx = x0 + float(rng.uniform(14.0, 30.0))
        cv = ScriptedVehicle.make(
            road, ("0", "1", side), cx, v0 - float(rng.uniform(0, 2)), v0 - float(rng.uniform(0, 2))
        )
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
                v = IDMVehicle(
                    road,
                    lane.position(x, 0.0),
                    heading=0.0,
                    speed=lane_speed + float(rng.uniform(-1, 1)),
                    target_speed=lane_speed + float(rng.uniform(0, 3)),
                )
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
        best.start_cut_in(
            ego.lane_index,
            max(2.0, min(best.speed, ego.speed) - float(rng.uniform(*hc.cut_in_slower))),
            decel=float(rng.uniform(*hc.cut_in_decel)),
        )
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
