"""Small synthetic scenes for tests and for model code that runs before real data exists.

:func:`synthetic_scene` builds a geometrically consistent :class:`~coworld_rl.types.Scene`:
a straight multi-lane road along +x, the ego in one lane at a given speed, a few agents driving at
constant speed in the other lanes, an expert future that keeps the lane (or changes lane when
``lane_change`` is set), and simple top-down frames that move with the ego. Everything is seeded.
"""

from __future__ import annotations

import numpy as np

from coworld_rl.types import DT_PLAN, DT_SIM, H_HIST, S_STATES, T_PLAN, Command, Scene

LANE_WIDTH = 4.0

TINY_VLM = dict(
    hidden_size=32,
    num_layers=1,
    num_heads=2,
    num_kv_heads=1,
    vision_depth=1,
    vision_hidden=32,
    image_size=32,
    n_sem=2,
    n_geo=3,
    n_dyn=2,
    n_traj=2,
    head_hidden=32,
)
"""``VLMConfig`` fields of the smallest expert-token VLM that builds (tests and examples on synthetic scenes)."""


def _render(
    ego_x: float, ego_y: float, agents_xy: np.ndarray, lanes_y: np.ndarray, size: int, metres: float = 64.0
) -> np.ndarray:
    """(3, size, size) uint8 top-down view centred on the ego (x up the image)."""
    img = np.full((3, size, size), 40, np.uint8)
    scale = size / metres

    def to_px(x, y):
        return int(size / 2 - (x - ego_x) * scale), int(size / 2 + (y - ego_y) * scale)

    for y in lanes_y:
        _, c0 = to_px(ego_x, y - LANE_WIDTH / 2)
        _, c1 = to_px(ego_x, y + LANE_WIDTH / 2)
        img[:, :, max(c0, 0) : max(min(c1, size), 0)] = 100
    for (x, y), colour in [((ego_x, ego_y), (60, 200, 60))] + [((ax, ay), (200, 200, 60)) for ax, ay in agents_xy]:
        r, c = to_px(x, y)
        r0, r1 = max(r - int(2.5 * scale), 0), min(r + int(2.5 * scale) + 1, size)
        c0, c1 = max(c - int(1 * scale), 0), min(c + int(1 * scale) + 1, size)
        if r0 < r1 and c0 < c1:
            img[:, r0:r1, c0:c1] = np.asarray(colour, np.uint8)[:, None, None]
    return img


def synthetic_scene(
    seed: int = 0,
    *,
    speed: float = 20.0,
    n_lanes: int = 3,
    ego_lane: int = 1,
    n_agents: int = 3,
    lane_change: int = 0,
    image_size: int = 32,
    split: str = "train",
    scenario: str = "highway",
) -> Scene:
    """A seeded synthetic straight-road scene. ``lane_change`` = -1 (left), 0, +1 (right)."""
    rng = np.random.default_rng(seed)
    lanes_y = (np.arange(n_lanes) - ego_lane) * LANE_WIDTH  # ego lane centre at y = 0
    # ego history: constant speed along the lane
    t_hist = np.arange(-(H_HIST - 1), 1) * DT_PLAN
    history = np.stack([speed * t_hist, np.zeros(H_HIST), np.zeros(H_HIST)], -1).astype(np.float32)
    # expert future: constant speed, optional smooth lane change over the first 3 s
    t_fut = np.arange(1, T_PLAN + 1) * DT_PLAN
    target = float(np.clip(lane_change, -ego_lane, n_lanes - 1 - ego_lane)) * LANE_WIDTH
    frac = np.clip(t_fut / 3.0, 0, 1)
    y = target * (3 * frac**2 - 2 * frac**3)
    dy = target * (6 * frac - 6 * frac**2) / 3.0 * (t_fut <= 3.0)
    future = np.stack([speed * t_fut, y, np.arctan2(dy, speed)], -1).astype(np.float32)
    command = Command.STRAIGHT if lane_change == 0 else (Command.LEFT if target < 0 else Command.RIGHT)
    # agents: constant speed in random lanes, at random gaps (never overlapping the ego at t=0)
    t_states = np.arange(S_STATES) * DT_SIM
    agent_lanes = rng.integers(0, n_lanes, n_agents)
    x0 = rng.uniform(15, 60, n_agents) * rng.choice([-1, 1], n_agents)
    v = speed + rng.uniform(-5, 5, n_agents)
    ax = x0[None] + (v - 0.0)[None] * t_states[:, None]
    ay = np.broadcast_to(lanes_y[agent_lanes][None], ax.shape)
    agents = np.stack([ax, ay, np.zeros_like(ax), np.full_like(ax, 5.0), np.full_like(ax, 2.0)], -1).astype(np.float32)
    agents_velocity = np.stack([np.broadcast_to(v[None], ax.shape), np.zeros_like(ax)], -1).astype(np.float32)
    # lanes: straight polylines every 2 m from -50 m to +150 m
    xs = np.arange(-50.0, 150.0 + 1e-6, 2.0)
    lanes = np.stack([np.stack([xs, np.full_like(xs, ly)], -1) for ly in lanes_y]).astype(np.float32)
    n_pts = lanes.shape[1]
    on_centerline = np.zeros(n_lanes, bool)
    on_centerline[ego_lane] = True
    # frames
    frames = []
    for k in range(-(H_HIST - 1), T_PLAN + 1):
        t = k * DT_PLAN
        ex, ey = (speed * t, 0.0) if k <= 0 else (future[k - 1, 0], future[k - 1, 1])
        idx = min(int(round(max(t, 0) / DT_SIM)), S_STATES - 1)
        axy = np.stack([x0 + v * t, lanes_y[agent_lanes]], -1) if k < 0 else agents[idx, :, :2]
        frames.append(_render(ex, ey, axy, lanes_y, image_size))
    frames = np.stack(frames)
    return Scene(
        scene_id=f"{scenario}-synthetic-s{seed}-e0-t0",
        split=split,
        scenario=scenario,
        variant="synthetic",
        seed=seed,
        episode=0,
        time=5.0,
        history=history,
        velocity=np.array([speed, 0.0], np.float32),
        acceleration=np.zeros(2, np.float32),
        yaw_rate=0.0,
        steering=0.0,
        ego_size=np.array([5.0, 2.0], np.float32),
        command=int(command),
        future=future,
        agents=agents,
        agents_valid=np.ones(agents.shape[:2], bool),
        agents_velocity=agents_velocity,
        lanes=lanes,
        lanes_valid=np.ones((n_lanes, n_pts), bool),
        lane_widths=np.full((n_lanes, n_pts), LANE_WIDTH, np.float32),
        lane_on_route=np.ones(n_lanes, bool),
        lane_on_centerline=on_centerline,
        lane_in_junction=np.zeros(n_lanes, bool),
        lane_speed_limit=np.full(n_lanes, 30.0, np.float32),
        history_frames=frames[:H_HIST],
        future_frames=frames[H_HIST:],
        events=("lane_change",) if lane_change else (),
    )


def synthetic_scenes(n: int, seed: int = 0, **kwargs) -> list[Scene]:
    """``n`` synthetic scenes with varied speed, lane, agents and lane changes."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(
            synthetic_scene(
                seed=seed * 100_003 + i,
                speed=float(rng.uniform(8, 30)),
                ego_lane=int(rng.integers(0, 3)),
                n_agents=int(rng.integers(1, 6)),
                lane_change=int(rng.integers(-1, 2)),
                **kwargs,
            )
        )
    return out
