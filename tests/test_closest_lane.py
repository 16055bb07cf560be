"""The pruned closest-lane search (kernels.closest_lane_index) picks highway-env's own lane."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import RoadNetwork

from coworld_rl.envs.kernels import closest_lane_index, fast_kernels
from coworld_rl.envs.scenarios import Episode


def test_closest_lane_index_equals_highway_env_on_every_family_network():
    rng = np.random.default_rng(0)
    original = RoadNetwork.__dict__["get_closest_lane_index"]
    checked = 0
    for fam, var in [("merge", "ramp"), ("intersection", "left"), ("roundabout", "right"), ("highway", "plain")]:
        ep = Episode(fam, var, 3)
        net = ep.road.network
        lanes = net.lanes_list()
        for _ in range(300):
            lane = lanes[rng.integers(len(lanes))]
            s = rng.uniform(-20, lane.length + 20)
            p = lane.position(s, rng.normal(0, 3)) + rng.normal(0, 1, 2)
            heading = [None, float(lane.heading_at(s) + rng.normal(0, 0.3)), float(rng.uniform(-4, 4))][checked % 3]
            with fast_kernels():  # the distances the fast path compares
                want = original(net, p, heading)
                got = closest_lane_index(net, p, heading)
            assert got == want, (fam, p, heading)
            checked += 1
    assert checked == 1200
