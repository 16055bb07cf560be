"""The intersection family: highway-env's 4-way intersection with priorities and spawning traffic."""

from __future__ import annotations

import numpy as np

from coworld_rl.envs.fastroad import FastRegulatedRoad
from coworld_rl.envs.scenarios.common import _FAST, _TURNS, _Built, _expert, _holder, _pick_destination, _route_lanes
from coworld_rl.envs.scenarios.config import ScenarioConfig
from coworld_rl.envs.vehicles import IntersectionTrafficVehicle, guard_idm_class_attrs
from coworld_rl.types import DT_SIM


def _build_intersection(variant: str, rng: np.random.Generator, cfg: ScenarioConfig) -> _Built:
    from highway_env.envs.intersection_env import IntersectionEnv

    ic = cfg.intersection
    with guard_idm_class_attrs():
        h = _holder(
            IntersectionEnv,
            rng,
            other_vehicles_type="coworld_rl.envs.vehicles.IntersectionTrafficVehicle",
            spawn_probability=ic.spawn_probability,
        )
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
    built = _Built(
        road=road,
        ego=ego,
        route=route,
        duration=20.0,
        warmup_s=ic.warmup_s,
        every_second=every_second,
        background_prob=1.0,
        turn_command=cmd,
        post_junction=(exit_rb,),
        junction_roadblocks=frozenset(
            (a, b) for a in road.network.graph for b in road.network.graph[a] if a.startswith("ir")
        ),
    )
    # End 4 s after the ego is 25 m down its exit lane.
    built.stop_fn = lambda e: e.lane_index[:2] == exit_rb and e.lane.local_coordinates(e.position)[0] > 25.0
    return built
