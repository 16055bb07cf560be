"""Per-scene tensors the scorer needs, prepared once and reused (the metric-cache analogue).

``ScoringContext.from_scenes(scenes)`` turns ``B`` scenes into padded float64 torch tensors: ego
initial state and size, the logged agents at 10 Hz (extended to 5 s by constant velocity, for
v1's TTC look-ahead), the lane segments with a cell lookup grid (drivable area, lanes, route,
junctions), the centreline (EP, LK, PDM-Closed) and the reference progress. RL scores many
candidate groups on the same scenes: build the context once, call
:func:`coworld_rl.rewards.score` with it many times.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from coworld_rl.rewards.centerline import centerline_points, scene_chain
from coworld_rl.rewards.geometry import LANE_TOLERANCE, build_lane_grid, polyline_segments, stack_lane_grids
from coworld_rl.types import DT_SIM, H_HIST, Scene

TTC_FRAMES = 50
"""Agent frames kept (0 ... 4.9 s): NAVSIM v1's TTC looks up to 0.9 s past the last state."""
STOPPED_TRACK_SPEED = 0.05
"""m/s: nuPlan ``is_track_stopped`` threshold."""
LK_DEVIATION = 0.5
"""m: lane-keeping deviation limit (NAVSIM v2)."""


def _centerline(scene: Scene) -> np.ndarray:
    """(P, 2) float64 centreline: the start lane and its successors chained by geometry
    (:func:`~coworld_rl.rewards.centerline.scene_chain`; storage order is road-network order, not
    driving order). Falls back to the lane nearest the ego when a scene flags none."""
    if not len(scene.lanes):
        raise ValueError(f"scene {scene.scene_id!r}: no lane polyline to build a centreline from")
    try:
        return centerline_points(scene.lanes, scene.lanes_valid, scene_chain(scene))
    except ValueError as e:
        raise ValueError(f"scene {scene.scene_id!r}: {e}") from None


def _pad_stack(arrays: list[np.ndarray], fill, dtype) -> np.ndarray:
    """Stack arrays padded on axis 0 (and 1 for 2-D) to the largest size."""
    shape = [len(arrays)] + [max(a.shape[d] for a in arrays) for d in range(arrays[0].ndim)]
    shape = [max(s, 1) for s in shape]
    out = np.full(shape, fill, dtype)
    for i, a in enumerate(arrays):
        out[(i,) + tuple(slice(0, s) for s in a.shape)] = a
    return out


def _centerline_tensors(lines: list[np.ndarray], device) -> dict[str, torch.Tensor]:
    """Padded centreline segments for projections: ``start, direction (B, M, 2)``, ``length,
    radius0, cumlen (B, M)``; padded segments have ``radius0 = -1``."""
    segs = [polyline_segments(c[None], np.ones((1, len(c)), bool), np.full((1, len(c)), LK_DEVIATION)) for c in lines]
    raw = {
        "start": _pad_stack([g[0] for g in segs], 0.0, np.float64),
        "direction": _pad_stack([g[1] for g in segs], 0.0, np.float64),
        "length": _pad_stack([g[2] for g in segs], 1.0, np.float64),
        "radius0": _pad_stack([g[3] for g in segs], -1.0, np.float64),
        "cumlen": _pad_stack([g[8] for g in segs], 0.0, np.float64),
    }
    return {k: torch.as_tensor(v, dtype=torch.float64, device=device) for k, v in raw.items()}


def _extend_agents(scene: Scene, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agents ``(frames, N, 5)``, validity and velocity ``(frames, N, 2)``: the log, then constant
    velocity from the last frame."""
    boxes = scene.agents.astype(np.float64)
    valid = scene.agents_valid.copy()
    velocity = scene.agents_velocity.astype(np.float64)
    extra = frames - boxes.shape[0]
    if extra > 0:
        t = (np.arange(1, extra + 1) * DT_SIM)[:, None, None]
        last = boxes[-1][None]
        vel = scene.agents_velocity[-1].astype(np.float64)[None]
        ext = np.concatenate(
            [last[..., :2] + vel * t, np.broadcast_to(last[..., 2:], (extra,) + last.shape[1:-1] + (3,))], -1
        )
        boxes = np.concatenate([boxes, ext], 0)
        valid = np.concatenate([valid, np.broadcast_to(valid[-1][None], (extra, valid.shape[1]))], 0)
        velocity = np.concatenate([velocity, np.broadcast_to(velocity[-1][None], (extra,) + velocity.shape[1:])], 0)
    return boxes, valid, velocity


def _past_states(scene: Scene) -> dict[str, np.ndarray]:
    """NAVSIM v2 history-comfort states at -1.5 ... -0.2 s (14 samples, 0.1 s apart).

    NAVSIM reads logged ego states; a Scene keeps only 2 Hz history poses plus the current
    kinematics, so the past states are *derived*: headings interpolate the history, the speed of
    each 0.5 s history step is its displacement / 0.5 s, longitudinal acceleration interpolates the
    finite differences of those speeds and the current acceleration, yaw rate is the history's
    heading rate (piecewise constant), lateral acceleration = speed x yaw rate, yaw acceleration 0.
    """
    hist = scene.history.astype(np.float64)
    t_h = (np.arange(H_HIST) - (H_HIST - 1)) * 0.5
    t = np.arange(-1.5, 0.0, 0.1)[:-1]  # NAVSIM's arange(start, end, 0.1)[:-1]: 14 states
    heading = np.interp(t, t_h, np.unwrap(hist[:, 2]))
    step = np.diff(hist[:, :2], axis=0)
    seg_speed = np.hypot(step[:, 0], step[:, 1]) / 0.5
    t_mid = (t_h[:-1] + t_h[1:]) / 2
    speed_pts = np.concatenate([seg_speed, [float(np.hypot(*scene.velocity))]])
    t_speed = np.concatenate([t_mid, [0.0]])
    acc_t = (t_speed[:-1] + t_speed[1:]) / 2
    acc_pts = np.diff(speed_pts) / np.diff(t_speed)
    acc_t = np.concatenate([acc_t, [0.0]])
    acc_pts = np.concatenate([acc_pts, [float(scene.acceleration[0])]])
    ax = np.interp(t, acc_t, acc_pts)
    yaw_seg = np.diff(np.unwrap(hist[:, 2])) / 0.5
    seg_idx = np.clip(np.floor((t - t_h[0]) / 0.5).astype(int), 0, len(yaw_seg) - 1)
    yaw = yaw_seg[seg_idx]
    speed = np.interp(t, t_speed, speed_pts)
    return {"heading": heading, "ax": ax, "ay": speed * yaw, "yaw_rate": yaw, "yaw_acc": np.zeros_like(t)}


@dataclass
class ScoringContext:
    """Padded per-scene scorer inputs for ``B`` scenes (all float64 unless noted).

    Ego: ``length, width, v0, ax0, ay0, steering0, yaw_rate0 (B,)``; ``future (B, T, 3)`` the
    expert plan; ``past (dict of (B, 14))`` history-comfort states. Agents: ``agents (B, F, N, 5)``,
    ``agents_valid (B, F, N) bool``, ``agents_velocity (B, F, N, 2)`` with F = :data:`TTC_FRAMES`,
    ``agent_stopped (B, N) bool``.
    Map: ``lanes`` (lane grid, :func:`~coworld_rl.rewards.geometry.stack_lane_grids`),
    ``lane_on_route, lane_in_junction (B, L) bool``; ``centerline`` (padded segments, for
    projections) and ``centerline_grid`` (its area of radius :data:`LK_DEVIATION`, for LK),
    ``speed_limit (B,)`` of the start lane. ``reference_progress (B,)`` (NaN where not cached).
    """

    scenes: list[Scene]
    length: torch.Tensor
    width: torch.Tensor
    v0: torch.Tensor
    ax0: torch.Tensor
    ay0: torch.Tensor
    steering0: torch.Tensor
    yaw_rate0: torch.Tensor
    future: torch.Tensor
    past: dict[str, torch.Tensor]
    agents: torch.Tensor
    agents_valid: torch.Tensor
    agents_velocity: torch.Tensor
    agent_stopped: torch.Tensor
    lanes: dict[str, torch.Tensor]
    lane_on_route: torch.Tensor
    lane_in_junction: torch.Tensor
    centerline: dict[str, torch.Tensor]
    centerline_grid: dict[str, torch.Tensor]
    speed_limit: torch.Tensor
    reference_progress: torch.Tensor
    device: str = "cpu"
    extras: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scenes)

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene], device: str = "cpu") -> ScoringContext:
        """Prepare ``B`` scenes (a list of :class:`Scene`, or a ``SceneBatch``'s ``.scenes``)."""
        scenes = list(getattr(scenes, "scenes", scenes))
        if not scenes:
            raise ValueError("ScoringContext.from_scenes: no scenes")
        f64 = torch.float64

        def t(values, dtype=f64):
            return torch.as_tensor(np.asarray(values), dtype=dtype, device=device)

        lane_grids, cl_grids, cl_lines, agents, valid, vels, stopped, speed_limit = [], [], [], [], [], [], [], []
        for s in scenes:
            lane_grids.append(
                build_lane_grid(
                    s.lanes, s.lanes_valid, s.lane_widths.astype(np.float64) / 2 + LANE_TOLERANCE, LANE_TOLERANCE
                )
            )
            cl = _centerline(s)
            cl_lines.append(cl)
            # LK: within 0.5 m of the centreline LineString (shapely distance: round end caps)
            cl_grids.append(
                build_lane_grid(
                    cl[None], np.ones((1, len(cl)), bool), np.full((1, len(cl)), LK_DEVIATION), float("inf")
                )
            )
            a, v, vel_ext = _extend_agents(s, TTC_FRAMES)
            agents.append(a.transpose(1, 0, 2))  # (N, F, 5) so padding runs over N
            valid.append(v.T)
            vels.append(vel_ext.transpose(1, 0, 2))
            first = v.argmax(0)
            vel = s.agents_velocity[first, np.arange(v.shape[1])] if v.shape[1] else np.zeros((0, 2))
            stopped.append(np.hypot(vel[:, 0], vel[:, 1]) <= STOPPED_TRACK_SPEED if v.shape[1] else np.zeros(0, bool))
            speed_limit.append(float(s.lane_speed_limit[scene_chain(s)[0]]) if len(s.lanes) else 0.0)
        n_max = max(1, max(a.shape[0] for a in agents))
        agents_arr = np.zeros((len(scenes), n_max, TTC_FRAMES, 5))
        valid_arr = np.zeros((len(scenes), n_max, TTC_FRAMES), bool)
        stopped_arr = np.zeros((len(scenes), n_max), bool)
        vel_arr = np.zeros((len(scenes), n_max, TTC_FRAMES, 2))
        for i, (a, v, st, ve) in enumerate(zip(agents, valid, stopped, vels)):
            agents_arr[i, : len(a)] = a
            vel_arr[i, : len(ve)] = ve
            valid_arr[i, : len(v)] = v
            stopped_arr[i, : len(st)] = st
        l_max = max(len(s.lanes) for s in scenes)
        on_route = np.zeros((len(scenes), l_max), bool)
        in_junction = np.zeros((len(scenes), l_max), bool)
        for i, s in enumerate(scenes):
            on_route[i, : len(s.lanes)] = s.lane_on_route
            in_junction[i, : len(s.lanes)] = s.lane_in_junction
        pasts = [_past_states(s) for s in scenes]
        return cls(
            scenes=scenes,
            length=t([s.ego_size[0] for s in scenes]),
            width=t([s.ego_size[1] for s in scenes]),
            v0=t([s.velocity[0] for s in scenes]),
            ax0=t([s.acceleration[0] for s in scenes]),
            ay0=t([s.acceleration[1] for s in scenes]),
            steering0=t([s.steering for s in scenes]),
            yaw_rate0=t([s.yaw_rate for s in scenes]),
            future=t(np.stack([s.future for s in scenes]).astype(np.float64)),
            past={k: t(np.stack([p[k] for p in pasts])) for k in pasts[0]},
            agents=t(agents_arr.transpose(0, 2, 1, 3)),
            agents_valid=t(valid_arr.transpose(0, 2, 1), torch.bool),
            agents_velocity=t(vel_arr.transpose(0, 2, 1, 3)),
            agent_stopped=t(stopped_arr, torch.bool),
            lanes=stack_lane_grids(lane_grids, l_max, device),
            lane_on_route=t(on_route, torch.bool),
            lane_in_junction=t(in_junction, torch.bool),
            centerline=_centerline_tensors(cl_lines, device),
            centerline_grid=stack_lane_grids(cl_grids, 1, device),
            speed_limit=t(speed_limit),
            reference_progress=t([s.reference_progress for s in scenes]),
            device=device,
        )

    def with_reference_progress(self, progress: torch.Tensor) -> ScoringContext:
        """A shallow copy with ``reference_progress (B,)`` replaced."""
        import dataclasses

        return dataclasses.replace(
            self, reference_progress=torch.as_tensor(progress, dtype=torch.float64, device=self.device)
        )
