"""Cut NAVSIM-style scenes from an :class:`~coworld_rl.envs.scenarios.EpisodeLog`.

A scene at tick ``k`` (time ``t = k * 0.1``, always on the 0.5 s grid) uses ticks ``k-15 … k+40``:
history poses at -1.5/-1.0/-0.5/0 s, the expert's future at +0.5 … +4.0 s, the other objects at
all 41 ticks ``k … k+40``. Everything is transformed into the ego frame at ``t``
(:mod:`coworld_rl.frames`, +y to the driver's right). No scene is cut unless its whole 4 s future
lies inside the episode (and on the map, for the merge road's finite length).

Which ticks become scenes: every 0.5 s tick after the warm-up inside an interaction window
(scripted events, the expert's own lane changes, the approach to an obstacle / merge zone /
junction), plus a ``background_prob`` share of the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import StraightLane

from coworld_rl.envs.render import EGO, RenderConfig, TopDownRenderer
from coworld_rl.envs.scenarios import EpisodeLog
from coworld_rl.frames import world_to_ego_points, world_to_ego_poses, world_to_ego_vectors, wrap_angle
from coworld_rl.types import AGENT_RANGE, DT_PLAN, H_HIST, S_STATES, Command, Scene

STEP = int(round(DT_PLAN / 0.1))  # ticks per 0.5 s
FUT = S_STATES - 1  # ticks in 4 s
HIST = (H_HIST - 1) * STEP


@dataclass
class CutConfig:
    """How scenes are cut from an episode."""

    agent_range: float = AGENT_RANGE
    """Objects closer than this to the ego at any of the 41 states are a scene's agents (m), the
    ones the scorer checks. At least :data:`~coworld_rl.types.AGENT_RANGE`: a planner's
    Observation, from a scene or from the live env, keeps the objects within ``AGENT_RANGE`` at t0,
    and a scene must hold all of them (a shorter range would keep only the far objects that come
    near later, which tells the future)."""
    max_agents: int = 32
    """At most this many agents per scene (nearest first)."""
    lane_window: tuple[float, float, float] = (-40.0, 150.0, 50.0)
    """Lane crop in the ego frame: (x back, x front, |y| max) in metres."""
    lane_step: float = 2.0
    """Spacing of lane polyline points (m)."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """Frame geometry."""
    command_min_lookahead: float = 50.0
    """Road-following families: a lane end of the route commands LEFT/RIGHT when it lies within
    the distance covered in 4 s at the current speed, but at least this far (m), so a slow or
    stopped ego on a merge lane still gets the lane change its route needs (see ``Scene.command``)."""

    def __post_init__(self) -> None:
        if self.agent_range < AGENT_RANGE:
            raise ValueError(
                f"CutConfig.agent_range must be >= AGENT_RANGE ({AGENT_RANGE} m, the Observation's range), "
                f"got {self.agent_range}"
            )
        if self.max_agents < 1:
            raise ValueError(f"CutConfig.max_agents must be >= 1, got {self.max_agents}")
        b, f, side = self.lane_window
        if not (b < 0 < f and side > 0):
            raise ValueError(f"CutConfig.lane_window must be (back < 0, front > 0, side > 0), got {self.lane_window}")
        if not 0.5 <= self.lane_step <= 10:
            raise ValueError(f"CutConfig.lane_step must be in [0.5, 10] m, got {self.lane_step}")
        if not 0 <= self.command_min_lookahead <= 500:
            raise ValueError(f"CutConfig.command_min_lookahead must be in [0, 500] m, got {self.command_min_lookahead}")


# ----------------------------------------------------------------------------------- map samples
@dataclass
class _Lane:
    index: tuple
    points: np.ndarray  # (M, 2) at 0.5 m
    width: float
    speed_limit: float
    connects: tuple | None = None
    """For a connector: the (from-lane, to-lane) indices it joins."""


def _sample_lane(lane, s0: float, s1: float, step: float) -> np.ndarray:
    s = np.arange(s0, s1 + 1e-9, step)
    if s[-1] < s1 - 1e-6:
        s = np.append(s, s1)
    if type(lane) is StraightLane:  # SineLane subclasses StraightLane: only plain ones are vectorised
        return lane.start[None, :] + s[:, None] * lane.direction[None, :]
    return np.asarray([lane.position(float(x), 0.0) for x in s])


def map_lanes(log: EpisodeLog, fine: float = 0.5) -> list[_Lane]:
    """Lane centres of the episode's map at ``fine`` spacing; long straight lanes (highway: 10 km)
    are cropped to the stretch the episode can see."""
    ego = log.pose[:, 0, :2]
    lo, hi = ego.min(0) - 250.0, ego.max(0) + 250.0
    out = []
    for index, lane in log.road.network.lanes_dict().items():
        s0, s1 = 0.0, float(lane.length)
        if type(lane) is StraightLane and lane.length > 1000:
            ss = [
                lane.local_coordinates(np.array(p))[0]
                for p in ((lo[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]), (hi[0], lo[1]))
            ]
            s0, s1 = max(0.0, min(ss)), min(float(lane.length), max(ss))
            if s1 <= s0:
                continue
        pts = _sample_lane(lane, s0, s1, fine)
        limit = lane.speed_limit if lane.speed_limit is not None else 30.0
        out.append(_Lane(index, pts, float(lane.width_at(0.0)), float(limit)))
    return out + connectors(log.road.network, fine)


def connectors(net, fine: float = 0.5, min_gap: float = 0.5, max_gap: float = 10.0) -> list[_Lane]:
    """Straight connector lanes over the gaps highway-env leaves between consecutive lanes.

    highway-env's roundabout entry/exit sine lanes end 5.6–7.7 m away from the ring lanes they
    lead to; cars drive across the gap (their controller steers to the next lane), so without a
    connector the expert's own path leaves the drivable area at every entry and exit.
    """
    out = []
    for a, tos in net.graph.items():
        for b, lanes in tos.items():
            for i, la in enumerate(lanes):
                end = la.position(la.length, 0.0)
                h_end = la.heading_at(la.length)
                for c, nxt in net.graph.get(b, {}).items():
                    j = int(np.argmin([np.linalg.norm(m.position(0.0, 0.0) - end) for m in nxt]))
                    lb = nxt[j]
                    start = lb.position(0.0, 0.0)
                    gap = float(np.linalg.norm(start - end))
                    if not min_gap < gap < max_gap:
                        continue
                    d = np.arctan2(start[1] - end[1], start[0] - end[0])
                    if abs(wrap_angle(d - h_end)) > np.pi / 3 or abs(wrap_angle(lb.heading_at(0.0) - d)) > np.pi / 3:
                        continue  # not a continuation (e.g. an exit and the entry of the same arm)
                    n = max(2, int(np.ceil(gap / fine)) + 1)
                    pts = end[None] + np.linspace(0, 1, n)[:, None] * (start - end)[None]
                    limit = la.speed_limit if la.speed_limit is not None else 30.0
                    # 2 m wider than the lanes: cars cross the gap on a curve, not on the chord
                    out.append(
                        _Lane(
                            (f"{a}>{b}", f"{b}>{c}", f"{i}>{j}"),
                            pts,
                            float(la.width_at(la.length)) + 2.0,
                            float(limit),
                            connects=((a, b, i), (b, c, j)),
                        )
                    )
    return out


def _successor(road, lanes_by_rb: dict, lane_index: tuple, next_rb: tuple) -> tuple | None:
    """Lane of roadblock ``next_rb`` that continues ``lane_index`` (nearest start to its end)."""
    cands = lanes_by_rb.get(next_rb)
    if not cands:
        return None
    lane = road.network.get_lane(lane_index)
    end = lane.position(lane.length, 0.0)
    return min(cands, key=lambda li: float(np.linalg.norm(road.network.get_lane(li).position(0.0, 0.0) - end)))


def centerline_lanes(log: EpisodeLog, lane_index: tuple, lanes_by_rb: dict) -> list[tuple]:
    """Start lane plus its successors along the route's roadblocks."""
    rbs = [tuple(r[:2]) for r in log.route]
    chain = [tuple(lane_index)]
    if tuple(lane_index[:2]) in rbs:
        for rb in rbs[rbs.index(tuple(lane_index[:2])) + 1 :]:
            nxt = _successor(log.road, lanes_by_rb, chain[-1], rb)
            if nxt is None:
                break
            chain.append(nxt)
    return chain


LANE_DROP_GAP = 1.0
"""A lane whose nearest successor on the next route roadblock starts farther than this from its
end (m) ends there: the route needs a lane change (highway-env's merge lane: 4 m)."""


def route_lane_change(net, route: list, lane_index: tuple, position: np.ndarray, lookahead: float) -> int:
    """The :class:`Command` the ROUTE implies on a road-following map: LEFT / RIGHT when the ego's
    lane (``lane_index``, ego centre ``position`` in world coordinates, both at t0) ends within
    ``lookahead`` metres along the route's roadblocks, towards the lane that continues; else STRAIGHT.

    Reads only the map, the route and the current state, never the expert's future. A lane
    "ends" when the next route roadblock has no lane starting within :data:`LANE_DROP_GAP` of its
    end (a merge lane, a lane drop); the end of the route itself needs no lane change.
    """
    rbs = [tuple(r[:2]) for r in route]
    lane_index = tuple(lane_index)
    if lane_index[:2] not in rbs:
        return int(Command.STRAIGHT)
    i = rbs.index(lane_index[:2])
    lane = net.get_lane(lane_index)
    remaining = float(lane.length - lane.local_coordinates(np.asarray(position, float))[0])
    while remaining <= lookahead and i + 1 < len(rbs):
        a, b = rbs[i + 1]
        cands = net.graph.get(a, {}).get(b, [])
        if not cands:
            break
        end = lane.position(lane.length, 0.0)
        gaps = [float(np.linalg.norm(c.position(0.0, 0.0) - end)) for c in cands]
        j = int(np.argmin(gaps))
        if gaps[j] > LANE_DROP_GAP:
            # highway-env lateral coordinate: + is the driver's right
            lateral = float(lane.local_coordinates(cands[j].position(0.0, 0.0))[1])
            return int(Command.LEFT if lateral < 0 else Command.RIGHT)
        lane, i = cands[j], i + 1
        remaining += float(lane.length)
    return int(Command.STRAIGHT)


# ----------------------------------------------------------------------------------- cutting
class SceneCutter:
    """Cuts scenes (and renders frames, each 0.5 s tick once) from one episode log."""

    def __init__(self, log: EpisodeLog, cfg: CutConfig, split: str, episode: int):
        self.log, self.cfg, self.split, self.episode = log, cfg, split, episode
        self.lanes = map_lanes(log)
        self.lanes_by_rb: dict = {}
        for ln in self.lanes:
            self.lanes_by_rb.setdefault(tuple(ln.index[:2]), []).append(tuple(ln.index))
        self.route_rbs = {tuple(r[:2]) for r in log.route}
        sub = max(1, int(round(cfg.lane_step / 0.5)))
        self.poly = [
            ln.points[::sub] if (len(ln.points) - 1) % sub == 0 else np.vstack([ln.points[::sub], ln.points[-1:]])
            for ln in self.lanes
        ]
        self._index_polylines()
        self._centre: dict[tuple, set] = {}
        pts = np.concatenate([ln.points for ln in self.lanes])
        hw = np.concatenate([np.full(len(ln.points), ln.width / 2) for ln in self.lanes])
        on_route = np.concatenate([np.full(len(ln.points), self._on_route(ln)) for ln in self.lanes])
        self.renderer = TopDownRenderer(cfg.render, pts, hw, on_route)
        self._frames: dict[int, np.ndarray] = {}
        self.render_seconds = 0.0
        spd = log.speed[:, 0]
        self.ego_acc = np.concatenate([[0.0], np.diff(spd) / log.dt])

    def _index_polylines(self) -> None:
        """Every lane's polyline in one array (one transform per scene), with lane ids and lane ends."""
        sizes = np.array([len(p) for p in self.poly], int)
        self._poly_all = np.concatenate(self.poly) if self.poly else np.zeros((0, 2))
        self._poly_lane = np.repeat(np.arange(len(self.poly)), sizes)
        ends = np.cumsum(sizes)
        self._poly_first = np.zeros(len(self._poly_all), bool)
        self._poly_first[ends - sizes] = True
        self._poly_last = np.zeros(len(self._poly_all), bool)
        self._poly_last[ends - 1] = True

    def _on_route(self, ln: _Lane) -> bool:
        if ln.connects is not None:
            return all(tuple(c[:2]) in self.route_rbs for c in ln.connects)
        return tuple(ln.index[:2]) in self.route_rbs

    # -------------------------------------------------------------- which ticks
    def scene_ticks(self) -> list[int]:
        log = self.log
        ks = []
        first = int(np.ceil(log.warmup_s / log.dt - 1e-6))
        last = int(np.floor(log.max_time / log.dt + 1e-6))
        windows = list(log.windows)
        ch = log.ego_changing_lane
        starts = np.nonzero(ch[1:] & ~ch[:-1])[0] + 1
        windows += [(k * log.dt - 0.5, k * log.dt + 0.5) for k in starts]
        rng = np.random.default_rng([log.seed, 104729])
        for k in range(0, log.num_ticks, STEP):
            if k < max(first, HIST) or k > last or k + FUT >= log.num_ticks:
                continue
            t = k * log.dt
            inside = any(a - 1e-6 <= t <= b + 1e-6 for a, b in windows)
            u = rng.random()
            if inside or u < log.background_prob:
                ks.append(k)
        return ks

    # -------------------------------------------------------------- one frame
    def frame(self, k: int) -> np.ndarray:
        f = self._frames.get(k)
        if f is None:
            import time

            t0 = time.perf_counter()
            log = self.log
            pres = log.present[k]
            idx = np.nonzero(pres)[0]
            boxes = np.concatenate([log.pose[k, idx], log.size[idx]], 1)
            kinds = np.where(log.is_obstacle[idx], 1, 0)
            kinds[idx == 0] = 2
            f = self.renderer.frame(log.pose[k, 0], boxes, kinds)
            self._frames[k] = f
            self.render_seconds += time.perf_counter() - t0
        return f

    # -------------------------------------------------------------- one scene
    def scene(self, k: int) -> Scene:
        log = self.log
        dt = log.dt
        origin = log.pose[k, 0]
        hist = world_to_ego_poses(log.pose[k - HIST : k + 1 : STEP, 0], origin)
        fut = world_to_ego_poses(log.pose[k + STEP : k + FUT + 1 : STEP, 0], origin)
        speed = float(log.speed[k, 0])
        steer = float(log.steering[k, 0])
        beta = np.arctan(0.5 * np.tan(steer))
        yaw_rate = float(wrap_angle(log.pose[k, 0, 2] - log.pose[k - 1, 0, 2]) / dt)
        velocity = np.array([speed * np.cos(beta), speed * np.sin(beta)], np.float32)
        acceleration = np.array([self.ego_acc[k], speed * yaw_rate], np.float32)

        agents, valid, avel = self._agents(k, origin)
        lanes = self._lanes(k, origin)
        frames_h = np.stack([self.frame(j) for j in range(k - HIST, k + 1, STEP)])
        frames_f = np.stack([self.frame(j) for j in range(k + STEP, k + FUT + 1, STEP)])
        t = round(k * dt, 3)
        scene = Scene(
            scene_id=f"{log.family}-{log.variant}-s{log.seed}-e{self.episode}-t{int(round(t * 1000))}",
            split=self.split,
            scenario=log.family,
            variant=log.variant,
            seed=int(log.seed),
            episode=int(self.episode),
            time=float(t),
            history=hist.astype(np.float32),
            velocity=velocity,
            acceleration=acceleration,
            yaw_rate=yaw_rate,
            steering=steer,
            ego_size=log.size[0].astype(np.float32),
            command=self._command(k),
            future=fut.astype(np.float32),
            agents=agents,
            agents_valid=valid,
            agents_velocity=avel,
            history_frames=frames_h,
            future_frames=frames_f,
            events=self._events(k, fut),
            expert_crashed=bool(log.ego_crashed[k : k + FUT + 1].any()),
            **lanes,
        )
        return scene

    def _agents(self, k: int, origin: np.ndarray, ticks: int = FUT + 1, agent_range: float | None = None):
        """Agents over ticks ``k ... k + ticks - 1``, nearest approach first. A scene passes all 41
        ticks: the scorer needs every object that comes near. The live env, which has no future rows
        yet, passes tick k only: the objects in range now, nearest first, which is exactly what
        :meth:`~coworld_rl.types.Observation.from_scene` keeps of a scene (so the open-loop and
        closed-loop planners see the same agents). ``agent_range``: the distance rule (default
        ``CutConfig.agent_range``)."""
        log, cfg = self.log, self.cfg
        agent_range = cfg.agent_range if agent_range is None else agent_range
        sl = slice(k, k + ticks)
        pose = log.pose[sl]  # (S, V, 3)
        pres = log.present[sl].copy()
        pres[:, 0] = False
        d = np.hypot(pose[..., 0] - pose[:, :1, 0], pose[..., 1] - pose[:, :1, 1])
        d = np.where(pres, d, np.inf)
        near = (d < agent_range).any(0)
        cand = np.nonzero(near)[0]
        order = cand[np.argsort(d[:, cand].min(0), kind="stable")][: cfg.max_agents]
        n = len(order)
        agents = np.zeros((ticks, n, 5), np.float32)
        valid = pres[:, order]
        vel = np.zeros((ticks, n, 2), np.float32)
        if n:
            p = np.nan_to_num(pose[:, order])
            ego_frame = world_to_ego_poses(p, origin)
            agents[..., :3] = ego_frame
            agents[..., 3:] = log.size[order][None]
            spd = log.speed[sl][:, order]
            beta = np.arctan(0.5 * np.tan(log.steering[sl][:, order]))
            heading = p[..., 2] + beta
            wv = np.stack([spd * np.cos(heading), spd * np.sin(heading)], -1)
            vel[:] = world_to_ego_vectors(wv, origin[2])
            agents[~valid] = 0.0
            vel[~valid] = 0.0
        return agents, valid, vel

    def _lanes(self, k: int, origin: np.ndarray) -> dict:
        """Lane rows in the ego frame: for each lane, its longest run of points inside
        ``lane_window`` (all lanes' points transformed at once; the runs found with array ops)."""
        cfg = self.cfg
        back, front, side = cfg.lane_window
        ego_lane = tuple(self.log.ego_lane[k])
        centre = self._centre.get(ego_lane)
        if centre is None:  # the route's chain from a lane: static per map
            centre = self._centre[ego_lane] = set(centerline_lanes(self.log, ego_lane, self.lanes_by_rb))
        e = world_to_ego_points(self._poly_all, origin)
        m = (e[:, 0] >= back) & (e[:, 0] <= front) & (np.abs(e[:, 1]) <= side)
        first, last = self._poly_first, self._poly_last
        run_start = np.nonzero(m & (first | ~np.roll(m, 1)))[0]
        run_end = np.nonzero(m & (last | ~np.roll(m, -1)))[0] + 1  # runs never cross lanes (first / last)
        lane_of = self._poly_lane[run_start]
        # per lane, the longest run (the first of equal ones)
        order = np.lexsort((run_start, -(run_end - run_start), lane_of))
        keep = order[np.r_[True, lane_of[order][1:] != lane_of[order][:-1]]] if len(order) else order
        rows = []
        for r in keep[np.argsort(lane_of[keep], kind="stable")]:
            if run_end[r] - run_start[r] < 2:
                continue
            ln = self.lanes[int(lane_of[r])]
            seg = e[run_start[r] : run_end[r]]
            rb = tuple(ln.index[:2])
            if ln.connects is not None:  # connectors: inside the junction, on the centreline between two of its lanes
                on_centre = all(tuple(c) in centre or (c[0], c[1], None) in centre for c in ln.connects) or (
                    tuple(ln.connects[0]) in centre and ln.connects[1][:2] in {tuple(c[:2]) for c in centre}
                )
                rows.append((seg, ln.width, self._on_route(ln), on_centre, True, ln.speed_limit))
                continue
            rows.append(
                (
                    seg,
                    ln.width,
                    rb in self.route_rbs,
                    tuple(ln.index) in centre,
                    rb in self.log.junction_roadblocks,
                    ln.speed_limit,
                )
            )
        nl = len(rows)
        p = max([len(r[0]) for r in rows], default=1)
        lanes = np.zeros((nl, p, 2), np.float32)
        lvalid = np.zeros((nl, p), bool)
        widths = np.zeros((nl, p), np.float32)
        for i, r in enumerate(rows):
            lanes[i, : len(r[0])] = r[0]
            lvalid[i, : len(r[0])] = True
            widths[i, : len(r[0])] = r[1]
        return dict(
            lanes=lanes,
            lanes_valid=lvalid,
            lane_widths=widths,
            lane_on_route=np.array([r[2] for r in rows], bool).reshape(nl),
            lane_on_centerline=np.array([r[3] for r in rows], bool).reshape(nl),
            lane_in_junction=np.array([r[4] for r in rows], bool).reshape(nl),
            lane_speed_limit=np.array([r[5] for r in rows], np.float32).reshape(nl),
        )

    def _command(self, k: int) -> int:
        """The route's command at tick ``k`` (rule in ``Scene.command``): only the route, the map and
        the ego's state at ``k`` are read, never a later tick of the log."""
        log = self.log
        if log.family in ("intersection", "roundabout"):
            rb = tuple(log.ego_lane[k][:2])
            return int(Command.STRAIGHT) if rb in log.post_junction else int(log.turn_command)
        lookahead = max(float(log.speed[k, 0]) * FUT * log.dt, self.cfg.command_min_lookahead)
        return route_lane_change(log.road.network, log.route, tuple(log.ego_lane[k]), log.pose[k, 0, :2], lookahead)

    def _events(self, k: int, fut: np.ndarray) -> tuple[str, ...]:
        log = self.log
        t = k * log.dt
        sl = slice(k, k + FUT + 1)
        ev = []
        if log.ego_changing_lane[sl].any():
            ev.append("lane_change")
        if self.ego_acc[k + 1 : k + FUT + 1].min() < -2.0:
            ev.append("braking")
        if abs(float(wrap_angle(log.pose[k + FUT, 0, 2] - log.pose[k, 0, 2]))) > 0.35:
            ev.append("turn")
        for e in log.events:
            if t - 1.5 - 1e-6 <= e.time <= t + 4.0 + 1e-6 and e.name not in ev:
                ev.append(e.name)
        if log.ego_yielding[sl].any():
            ev.append("yield")
        return tuple(ev)


def cut_episode(
    log: EpisodeLog, cfg: CutConfig, split: str, episode: int, stride: int = 1
) -> tuple[list[Scene], float]:
    """The scenes of one episode (every ``stride``-th scene tick: val/test use 2, scenes 1 s apart)
    and the seconds spent rendering."""
    if stride < 1:
        raise ValueError(f"cut_episode: stride must be >= 1, got {stride}")
    cutter = SceneCutter(log, cfg, split, episode)
    scenes = [cutter.scene(k) for k in cutter.scene_ticks()[::stride]]
    return scenes, cutter.render_seconds


__all__ = ["CutConfig", "SceneCutter", "cut_episode", "map_lanes", "centerline_lanes", "route_lane_change", "EGO"]
