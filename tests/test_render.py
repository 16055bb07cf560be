"""The renderer's per-map cache (near-road grid, box pixel windows) gives the same frames, bit for
bit, as the plain renderer: on synthetic maps with boxes across the image edges, and on the
observations of PlanningEnv in every family."""

from __future__ import annotations

import numpy as np
import pytest

from coworld_rl.envs.render import NearRoadGrid, RenderConfig, TopDownRenderer


def _renderer(cfg: RenderConfig, pts, hw, on_route, cached: bool) -> TopDownRenderer:
    old = TopDownRenderer.cache_road
    TopDownRenderer.cache_road = cached
    try:
        r = TopDownRenderer(cfg, pts, hw, on_route)
    finally:
        TopDownRenderer.cache_road = old
    assert (r.near is not None) == cached
    return r


def _plain_copy(r: TopDownRenderer) -> TopDownRenderer:
    return _renderer(r.cfg, r.tree.data, r.half_width, r.on_route, cached=False)


def test_cached_frames_equal_uncached_synthetic():
    rng = np.random.default_rng(0)
    s = np.arange(0, 200, 0.5)
    lanes = [np.stack([s, np.full_like(s, 4.0 * i)], 1) for i in range(3)]  # straight
    a = np.linspace(0, 2 * np.pi, 300)
    lanes += [np.stack([60 + 25 * np.cos(a), 40 + 25 * np.sin(a)], 1)]  # a ring
    pts = np.concatenate(lanes)
    hw = np.concatenate([np.full(len(p), w) for p, w in zip(lanes, (2.0, 2.0, 3.0, 2.5))])
    on_route = np.concatenate([np.full(len(p), i % 2 == 0) for i, p in enumerate(lanes)])
    for cfg in (
        RenderConfig(),
        RenderConfig(image_size=48, meters_per_pixel=0.5, route_tint=False),
        RenderConfig(image_size=33, meters_per_pixel=1.7),
    ):
        fast, plain = _renderer(cfg, pts, hw, on_route, True), _renderer(cfg, pts, hw, on_route, False)
        painted = 0
        for _ in range(25):
            ego = np.array([rng.uniform(-20, 220), rng.uniform(-30, 70), rng.uniform(-np.pi, np.pi)])
            # boxes around the ego, many across the image border; kind 2 (the ego) on row 0
            b = np.column_stack(
                [
                    ego[0] + rng.uniform(-50, 50, 12),
                    ego[1] + rng.uniform(-50, 50, 12),
                    rng.uniform(-np.pi, np.pi, 12),
                    rng.uniform(1, 18, 12),
                    rng.uniform(1, 3, 12),
                ]
            )
            b[0, :3] = ego
            kinds = rng.integers(0, 2, 12)
            kinds[0] = 2
            fa, fb = fast.frame(ego, b, kinds), plain.frame(ego, b, kinds)
            np.testing.assert_array_equal(fa, fb)
            painted += int((fa != 0).any(0).sum())
        assert painted > 0


def test_near_road_grid_is_conservative():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (200, 2))
    grid = NearRoadGrid(pts, reach=3.5, cell=2.0)
    q = rng.uniform(-70, 70, (20000, 2))
    d = np.min(np.hypot(*(q[:, None] - pts[None]).transpose(2, 0, 1)), 1)
    near = grid.near(q[:, 0], q[:, 1])
    assert near[d <= 3.5].all()  # never drops a point that can be road or marking
    # dilation of ceil(3.5 / 2) + 1 = 3 cells, plus one cell of quantisation: <= 4 cells * sqrt(2) away
    assert not near[d > 4 * 2.0 * 2**0.5 + 1e-9].any()
    assert 0.05 < near.mean() < 0.9


@pytest.mark.parametrize(
    "family,variant", [("highway", "cut_in"), ("merge", "ramp"), ("intersection", "left"), ("roundabout", "right")]
)
def test_env_observation_frames_equal_uncached(family, variant):
    """Every frame of every observation of a short episode equals the plain renderer's frame, and
    its agents (cut at tick k only) are the first rows of the scene cutter's 41-tick agents."""
    from coworld_rl.envs.planning import PlanningEnv

    env = PlanningEnv(family=family, variant=variant, horizon_s=2.0)
    obs, _ = env.reset(seed=10_000_002)
    cut = env.cutter
    plain = _plain_copy(cut.renderer)
    seen = 0
    done = False
    while not done:
        plan = np.zeros((8, 3), np.float32)
        plan[:, 0] = float(np.hypot(*obs["velocity"])) * np.arange(1, 9) * 0.5
        ks = list(range(env.k - 15, env.k + 1, 5))
        fast = cut.renderer
        cut.renderer, saved = plain, {k: cut._frames.pop(k) for k in ks}
        try:
            ref = np.stack([cut.frame(k) for k in ks])
        finally:
            cut.renderer = fast
            cut._frames.update(saved)
        np.testing.assert_array_equal(obs["frames"], ref)
        agents, valid, vel = cut._agents(env.k, env.live.log.pose[env.k, 0])
        n = len(valid[0])
        assert n == int(obs["agents_valid"].sum()) and valid[0].all()
        np.testing.assert_array_equal(obs["agents"][:n], agents[0])
        np.testing.assert_array_equal(obs["agents_velocity"][:n], vel[0])
        seen += 1
        obs, _, term, trunc, _ = env.step(plan)
        done = term or trunc
    assert seen >= 2
