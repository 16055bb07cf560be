"""``PlanningEnv``: a Gymnasium driving env whose action is a plan (closed-loop planning).

    env = gymnasium.make("coworld/Planning-v0", family="highway", variant="braking_leader")
    obs, info = env.reset(seed=10_000_000)
    obs, reward, terminated, truncated, info = env.step(plan)      # plan (8, 3), ego frame

Simulation. One episode of :mod:`coworld_rl.envs.scenarios` (the same :class:`~coworld_rl.envs.scenarios.Episode`
loop that collection runs: same builders, reactive IDM/MOBIL traffic, the same scripted braking
leaders, cut-ins, obstacles, merges and junction turns). The expert drives the warm-up
(``warmup_s`` of the scenario, so 1.5 s of history exists); from then on the action drives the ego.
Each step the plan (8 centre poses at 0.5 ... 4 s in the ego frame, metres / radians, +y to the
driver's right) is tracked with the scorer's reference, fits, longitudinal LQR and kinematic bicycle
on the rear axle and the lateral law ``controller`` (:mod:`coworld_rl.rewards.tracking`; with
``controller="navsim-lqr"`` equal to :func:`coworld_rl.rewards.simulate.simulate`); the
first 0.5 s (5 states at 10 Hz) are applied to highway-env's ego vehicle while the traffic steps
with it, then the env returns the next observation (replanning every 0.5 s). The tracker's state
(speed, acceleration, steering, yaw rate) carries over between steps. Collisions are highway-env's
own (``Road.step``). Plans are clipped to :data:`ACTION_LOW` / :data:`ACTION_HIGH`.

Traffic (``reactive``). Reactive (default, nuPlan's R): the IDM/MOBIL traffic reacts to the ego.
Non-reactive (``reactive=False``, nuPlan's NR): the episode's own ego object keeps being the IDM/MOBIL
expert, so every agent, script and spawn is the expert's own episode, tick for tick, whatever the
plan does; the planned ego is a copy of it taken at the end of the warm-up, off the road's vehicle
list (no agent sees it), moved by the tracker and tested against the agents with highway-env's
collision test; the log's ego row, lanes and frames show the planned ego, never the expert.
:meth:`PlanningEnv.logged_plan` gives that log's ego trajectory (log replay).

Observation (``spaces.Dict``; ego frame at the step's time t0, nothing from after t0):

=====================  =====================  ================================================
key                    space                  content
=====================  =====================  ================================================
``frames``             (H, 3, n, n) uint8     top-down frames at -1.5, -1, -0.5, 0 s (last = now)
``history``            (H, 3) float32         ego poses at -1.5 ... 0 s (last row 0)
``velocity``           (2,) float32           ego centre velocity
``acceleration``       (2,) float32           (d|v|/dt, v * yaw rate)
``yaw_rate``           (1,) float32           rad/s
``steering``           (1,) float32           front-wheel angle (rad)
``ego_size``           (2,) float32           (length, width)
``command``            Discrete(4)            :class:`~coworld_rl.types.Command`, from the route
``scenario``           Discrete(4)            index in :data:`~coworld_rl.types.SCENARIO_FAMILIES`
``time``               (1,) float32           seconds since the episode started
``agents``             (N, 5) float32         boxes (x, y, psi, length, width) at t0, nearest first
``agents_valid``       (N,) int8 {0, 1}       which rows are agents
``agents_velocity``    (N, 2) float32         agent velocities at t0
``lanes``              (L, P, 2) float32      lane centrelines (as :class:`~coworld_rl.types.Scene`)
``lanes_valid``        (L, P) int8 {0, 1}
``lane_widths``        (L, P) float32
``lane_on_route``      (L,) int8 {0, 1}       route flags, as in Scene
``lane_on_centerline`` (L,) int8 {0, 1}
``lane_in_junction``   (L,) int8 {0, 1}
``lane_speed_limit``   (L,) float32
=====================  =====================  ================================================

``N = max_agents`` (32), ``L = max_lanes`` (48), ``P = max_points`` (112), ``H = 4``, ``n`` the
render size (64). Rows past the valid ones are zero. Float entries are bounded by
:data:`OBS_BOUND`; masks are ``Box(0, 1, int8)`` (TorchRL's Gym conversion rejects a 2-D
``MultiBinary``). :func:`to_observation` rebuilds the planner's
:class:`~coworld_rl.types.Observation` from it at every step; :func:`to_scene` a Scene for the
privileged PDM-Closed-style planner, with the agents forecast at constant velocity (as
PDM-Closed forecasts them), never their real future.

Step reward (PDMS-shaped; the named parts are in ``info["rewards"]``)::

    r = nc * dac * (5 * ep + 5 * ttc + 2 * comfort) / 12          in [0, 1]

* ``nc`` — 0 if the ego had an *at-fault* collision during the 0.5 s (with an obstacle, or with a
  vehicle whose centre is not behind the ego's rear axle; being rear-ended is not at fault), else 1.
* ``dac`` — 0 if a corner of the ego box left the drivable area (farther than half a lane width +
  ``offroad_tolerance`` from every lane-centre sample, as the frames draw the road) at any of the
  5 states, else 1.
* ``ep`` — progress along the route's centreline during the step over what the lane's speed limit
  allows in that time, clipped to [0, 1].
* ``ttc`` — what the plan commits to: 0 if the tracked plan (the same tracker, all 4 s) overlaps an
  agent forecast at constant velocity from t0 within ``ttc_horizon_s``, else 1.
* ``comfort`` — 1 if the tracked 4 s plan passes NAVSIM's comfort bounds (the scorer's thresholds
  and Savitzky–Golay filters), else 0.

Termination: any collision, leaving the drivable area (``dac == 0``) or reaching the route's end
(the scenario's goal: past the merge zone, 20–25 m down the exit lane of a junction, past the
obstacle) terminate; the scenario's duration or ``horizon_s`` truncates. ``info`` also holds
``crashed``, ``at_fault``, ``offroad``, ``goal_reached``, ``progress`` (m along the route since
reset), ``events`` (scripted events so far), ``family``, ``variant``, ``seed``; with
``expert_labels=True`` also ``expert_plan`` ((8, 3) float32, :meth:`PlanningEnv.expert_plan` in the
ego frame of the returned observation: the DAgger label of that state; privileged, never in the observation).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from coworld_rl.envs.cutting import STEP, CutConfig, SceneCutter, centerline_lanes
from coworld_rl.envs.scenarios import VARIANTS, Episode, EpisodeLog, ScenarioConfig
from coworld_rl.envs.vehicles import ExpertVehicle, is_vehicle
from coworld_rl.frames import ego_to_world_poses, world_to_ego_poses, wrap_angle
from coworld_rl.rewards.step import (
    REWARD_PARTS,
    RouteLine,
    at_fault,
    box_corners,
    on_road,
    progress_part,
    step_reward,
    ttc_part,
)
from coworld_rl.rewards.tracking import CONTROLLERS, comfort, rear_to_centre, track
from coworld_rl.sealed import public_id
from coworld_rl.types import (
    AGENT_RANGE,
    DT_PLAN,
    DT_SIM,
    H_HIST,
    S_STATES,
    SCENARIO_FAMILIES,
    T_PLAN,
    Observation,
    Scene,
)

ACTION_LOW = np.tile(np.array([-20.0, -40.0, -math.pi], np.float32), (T_PLAN, 1))
ACTION_HIGH = np.tile(np.array([160.0, 40.0, math.pi], np.float32), (T_PLAN, 1))
"""Bounds of a plan (x, y, psi per pose): 4 s at 40 m/s ahead, +-40 m sideways."""
OBS_BOUND = 1.0e4
"""Bound of every float observation entry (metres, m/s, rad; far beyond any value that occurs)."""
TICKS = int(round(DT_PLAN / DT_SIM))
HIST_TICKS = (H_HIST - 1) * STEP
TTC_PREFILTER = True
"""The ttc part's exact shortcuts (:func:`plan_meets_forecast`; the same answer, off only to time it)."""


@dataclass
class PlanningConfig:
    """Options of :class:`PlanningEnv` (every field is also a ``gymnasium.make`` keyword)."""

    family: str = "highway"
    """Scenario family, one of :data:`~coworld_rl.types.SCENARIO_FAMILIES`."""
    variant: str = ""
    """Variant of the family (``""``: drawn from the family's variants by the reset seed)."""
    horizon_s: float = 0.0
    """Truncate after this many seconds of planning (0: the scenario's duration)."""
    max_agents: int = 32
    max_lanes: int = 48
    max_points: int = 112
    offroad_tolerance: float = 0.5
    """Metres a box corner may lie outside a lane before it counts as off the drivable area."""
    ttc_horizon_s: float = 2.0
    """The plan's commitment checked by the ``ttc`` part (s)."""
    ego_driver: str = "plan"
    """``plan`` (the action drives) or ``expert`` (IDM/MOBIL drives itself, the action is ignored:
    the reference run of the closed-loop evaluation)."""
    controller: str = "feedforward"
    """The env's lateral tracking law (:data:`~coworld_rl.rewards.tracking.CONTROLLERS`): ``feedforward``
    (curvature feed-forward + state feedback, :func:`~coworld_rl.rewards.tracking.feedforward_command`) or
    ``navsim-lqr`` (the scorer's NAVSIM LQR; docs/closed_loop_controller.md compares them)."""
    controller_distance: float = 4.0
    """Shortest settling distance (m) of the ``feedforward`` law's feedback (it is ``max(this,
    FF_TIME * speed)``, :data:`~coworld_rl.rewards.tracking.FF_TIME` = 0.5 s)."""
    reactive: bool = True
    """Reactive traffic (nuPlan's "R"): the agents are highway-env's IDM/MOBIL cars reacting to the ego.
    ``False`` is nuPlan's non-reactive "NR" mode: every agent, script and spawn replays the expert's
    own episode (the same seed driven by the IDM/MOBIL expert, as ``ego_driver="expert"`` records it)
    and ignores the planned ego, which is then a separate vehicle that only collides with them. With
    ``ego_driver="expert"`` both modes are that same episode."""
    expert_labels: bool = False
    """Also return ``info["expert_plan"]`` at every reset and step: :meth:`PlanningEnv.expert_plan`, an
    ``(8, 3)`` float32 plan in the ego frame of the observation returned with it (labels for DAgger-style
    imitation; privileged, so in ``info``, never in the observation). Each call simulates a copy of the
    road for 4 s (the live episode is untouched): ~0.3 s on one CPU core, 5-7x the cost of a plain step."""
    label_every: int = 1
    """With ``expert_labels``: label the reset state and every ``label_every``-th step after it; the other
    steps' ``info["expert_plan"]`` is all NaN (unlabelled; the DAgger term skips those states). The labels
    stay exact and cost ``label_every`` times less per env step."""
    cut: CutConfig = field(default_factory=CutConfig)
    """Agent range, lane window and frame geometry (the scenes' own settings)."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)

    def __post_init__(self) -> None:
        if self.family not in SCENARIO_FAMILIES:
            raise ValueError(f"PlanningConfig.family must be one of {SCENARIO_FAMILIES}, got {self.family!r}")
        if self.variant and self.variant not in VARIANTS[self.family]:
            raise ValueError(
                f"PlanningConfig.variant of {self.family!r} must be one of {VARIANTS[self.family]}, got "
                f"{self.variant!r}"
            )
        if self.horizon_s < 0:
            raise ValueError(f"PlanningConfig.horizon_s must be >= 0, got {self.horizon_s}")
        for name in ("max_agents", "max_lanes", "max_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"PlanningConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.ego_driver not in ("plan", "expert"):
            raise ValueError(f"PlanningConfig.ego_driver must be 'plan' or 'expert', got {self.ego_driver!r}")
        if self.label_every < 1:
            raise ValueError(f"PlanningConfig.label_every must be >= 1, got {self.label_every}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"PlanningConfig.controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not self.controller_distance > 0:
            raise ValueError(f"PlanningConfig.controller_distance must be > 0, got {self.controller_distance}")
        if not 0.1 <= self.ttc_horizon_s <= 4.0:
            raise ValueError(f"PlanningConfig.ttc_horizon_s must be in [0.1, 4], got {self.ttc_horizon_s}")


# ----------------------------------------------------------------------------------- live log
class _LiveLog:
    """An :class:`EpisodeLog` filled tick by tick from the episode's recorder, so that the scene
    cutter's frame, lane, agent and command code reads the live episode exactly as it reads a
    finished one (arrays sized for the whole episode plus 4 s; rows after ``k`` are absent)."""

    def __init__(self, ep: Episode):
        self.ep = ep
        ticks = ep.max_ticks + S_STATES + 1
        self.log = EpisodeLog(
            family=ep.family,
            variant=ep.variant,
            seed=ep.seed,
            dt=DT_SIM,
            pose=np.full((ticks, 8, 3), np.nan),
            speed=np.zeros((ticks, 8)),
            steering=np.zeros((ticks, 8)),
            present=np.zeros((ticks, 8), bool),
            size=np.zeros((0, 2)),
            is_obstacle=np.zeros(0, bool),
            ego_crashed=np.zeros(ticks, bool),
            ego_lane=ep.rec.ego_lane,
            ego_changing_lane=np.zeros(ticks, bool),
            ego_yielding=np.zeros(ticks, bool),
            events=ep.ctx.events,
            road=ep.road,
            route=ep.built.route,
            warmup_s=ep.built.warmup_s,
            windows=[],
            background_prob=0.0,
            max_time=0.0,
            turn_command=ep.built.turn_command,
            post_junction=tuple(ep.built.post_junction),
            junction_roadblocks=ep.built.junction_roadblocks,
        )

    def sync(self) -> int:
        """Copy the newest recorded tick into the arrays; returns its index."""
        log, rec = self.log, self.ep.rec
        k = len(rec.rows) - 1
        v = len(rec.size)
        if v > log.pose.shape[1]:
            grow = max(v, 2 * log.pose.shape[1]) - log.pose.shape[1]
            log.pose = np.concatenate([log.pose, np.full((len(log.pose), grow, 3), np.nan)], 1)
            for name in ("speed", "steering", "present"):
                a = getattr(log, name)
                setattr(log, name, np.concatenate([a, np.zeros((len(a), grow), a.dtype)], 1))
        if v != len(log.size):
            log.size = np.asarray(rec.size, float)
            log.is_obstacle = np.asarray(rec.obstacle, bool)
        row = np.asarray(rec.rows[k])
        idx = row[:, 0].astype(int)
        log.pose[k, idx] = row[:, 1:4]
        log.speed[k, idx] = row[:, 4]
        log.steering[k, idx] = row[:, 5]
        log.present[k, idx] = True
        log.ego_crashed[k] = rec.ego_crashed[k]
        return k


class _TrackedEgo(ExpertVehicle):
    """The ego while a plan drives it (the class of the episode's ego object is swapped, so every
    script that holds the ego keeps working): ``act`` does nothing, ``step`` moves to the next
    tracked state. Collisions stay highway-env's (``Road.step`` checks the pairs)."""

    def act(self, action=None):
        pass

    def step(self, dt: float) -> None:
        x, y, heading, speed, acc, steer = self.next_state
        self.position = np.array([x, y], float)
        self.heading = float(heading)
        self.speed = float(speed)
        self.action = {"acceleration": float(acc), "steering": float(steer)}
        if self.impact is not None:
            self.crashed = True
            self.impact = None
        self.on_state_update()
        self.target_lane_index = self.lane_index


def _pad(a: np.ndarray, shape: tuple, dtype) -> np.ndarray:
    out = np.zeros(shape, dtype)
    sl = tuple(slice(0, min(s, t)) for s, t in zip(a.shape, shape))
    out[sl] = a[sl]
    return out


def _detached_copy(vehicle, road):
    """A copy of ``vehicle`` on ``road`` (lanes and network shared), not on the road's vehicle list."""
    memo = {id(road): road, id(road.network): road.network}
    for lane in road.network.lanes_list():
        memo[id(lane)] = lane
    return copy.deepcopy(vehicle, memo)


# ----------------------------------------------------------------------------------- the env
class PlanningEnv(gym.Env):
    """Closed-loop planning in live highway-env (module doc: spaces, reward, termination)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, config: PlanningConfig | None = None, render_mode: str | None = None, **overrides):
        cfg = config or PlanningConfig()
        if overrides:
            import dataclasses

            cfg = dataclasses.replace(cfg, **overrides)
        self.cfg = cfg
        self.render_mode = render_mode
        n = cfg.cut.render.image_size
        na, nl, npt = cfg.max_agents, cfg.max_lanes, cfg.max_points
        box = lambda *shape: spaces.Box(-OBS_BOUND, OBS_BOUND, shape, np.float32)  # noqa: E731
        mask = lambda *shape: spaces.Box(0, 1, shape, np.int8)  # noqa: E731
        self.observation_space = spaces.Dict(
            {
                "frames": spaces.Box(0, 255, (H_HIST, 3, n, n), np.uint8),
                "history": box(H_HIST, 3),
                "velocity": box(2),
                "acceleration": box(2),
                "yaw_rate": box(1),
                "steering": box(1),
                "ego_size": box(2),
                "command": spaces.Discrete(4),
                "scenario": spaces.Discrete(len(SCENARIO_FAMILIES)),
                "time": box(1),
                "agents": box(na, 5),
                "agents_valid": mask(na),
                "agents_velocity": box(na, 2),
                "lanes": box(nl, npt, 2),
                "lanes_valid": mask(nl, npt),
                "lane_widths": box(nl, npt),
                "lane_on_route": mask(nl),
                "lane_on_centerline": mask(nl),
                "lane_in_junction": mask(nl),
                "lane_speed_limit": box(nl),
            }
        )
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (T_PLAN, 3), np.float32)
        self.ep: Episode | None = None

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg = self.cfg
        ep_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        variants = VARIANTS[cfg.family]
        variant = cfg.variant or variants[int(np.random.default_rng([ep_seed, 31337]).integers(len(variants)))]
        self.ep = ep = Episode(cfg.family, variant, ep_seed, cfg.scenario)
        self.live = _LiveLog(ep)
        warm = int(round(ep.built.warmup_s / DT_SIM))
        for _ in range(warm):
            ep.record()
            self.live.sync()
            ep.advance()
        ep.record()
        self.k = self.live.sync()
        self.k0 = self.k
        self.cutter = self._cutter()
        self.length = float(ep.ego.LENGTH)
        ego = ep.ego
        beta = math.atan(0.5 * math.tan(float(ego.action.get("steering", 0.0))))
        log = self.live.log
        self.state = {
            "vx": float(ego.speed) * math.cos(beta),
            "ax": float(getattr(ego, "last_accel", 0.0)),
            "steering": float(ego.action.get("steering", 0.0)),
            "yaw_rate": float(wrap_angle(log.pose[self.k, 0, 2] - log.pose[self.k - 1, 0, 2]) / DT_SIM),
        }
        self.shadow = None  # non-reactive: the logged expert, who still drives the episode's traffic
        if cfg.ego_driver == "plan" and not cfg.reactive:
            self.shadow, ego = ego, _detached_copy(ego, ep.road)
        if cfg.ego_driver == "plan":
            ego.__class__ = _TrackedEgo
        self.ego = ego
        self._partners: list = []
        self._logged = None
        self._route_line()
        self.s0 = self.s = self._progress(log.pose[self.k, 0, :2])
        steps = int(round((ep.max_ticks - 1 - self.k) / TICKS))
        if cfg.horizon_s > 0:
            steps = min(steps, int(round(cfg.horizon_s / DT_PLAN)))
        self.max_steps = max(1, steps)
        self.steps = 0
        self.obs = self._observation()
        return dict(self.obs), self._info(crashed=False, at_fault=False, offroad=False, goal=False, rewards=None)

    def _cutter(self) -> SceneCutter:
        """A scene cutter over the live log; long straight lanes are cropped around the stretch the
        ego can reach within the episode (the log's ego rows are filled with that reach for the
        crop only)."""
        log, k = self.live.log, self.k
        saved = log.pose[k + 1 :, 0].copy()
        reach = 40.0 * (self.ep.max_ticks - k) * DT_SIM
        x, y, h = log.pose[k, 0]
        log.pose[k + 1 :, 0] = (x + reach * math.cos(h), y + reach * math.sin(h), h)
        try:
            return SceneCutter(log, self.cfg.cut, "test", 0)
        finally:
            log.pose[k + 1 :, 0] = saved

    def _route_line(self) -> None:
        cut = self.cutter
        chain = centerline_lanes(self.live.log, tuple(self.live.log.ego_lane[self.k]), cut.lanes_by_rb)
        by_index = {tuple(ln.index): ln for ln in cut.lanes}
        self.route = RouteLine(np.concatenate([by_index[c].points for c in chain if c in by_index]))

    def _progress(self, p: np.ndarray) -> float:
        return self.route.progress(np.asarray(p, float))

    # ------------------------------------------------------------------ observation
    def _observation(self) -> dict:
        cfg, log, k, cut = self.cfg, self.live.log, self.k, self.cutter
        origin = log.pose[k, 0].copy()
        hist = world_to_ego_poses(log.pose[k - HIST_TICKS : k + 1 : STEP, 0], origin)
        speed, steer = float(log.speed[k, 0]), float(log.steering[k, 0])
        beta = math.atan(0.5 * math.tan(steer))
        yaw_rate = float(wrap_angle(log.pose[k, 0, 2] - log.pose[k - 1, 0, 2]) / DT_SIM)
        acc = (speed - float(log.speed[k - 1, 0])) / DT_SIM
        # no future rows exist yet; the range is Observation.from_scene's, whatever range cuts scenes
        agents, valid, avel = cut._agents(k, origin, ticks=1, agent_range=AGENT_RANGE)
        lanes = cut._lanes(k, origin)
        na, nl, npt = cfg.max_agents, cfg.max_lanes, cfg.max_points
        if len(lanes["lanes"]) > nl:  # keep the route's centreline, then the nearest lanes
            d = np.where(lanes["lanes_valid"], np.hypot(*lanes["lanes"].transpose(2, 0, 1)), np.inf).min(1)
            keep = np.sort(np.argsort(d - 1e6 * lanes["lane_on_centerline"], kind="stable")[:nl])
            lanes = {key: val[keep] for key, val in lanes.items()}
        f32 = np.float32
        obs = {
            "frames": np.stack([cut.frame(j) for j in range(k - HIST_TICKS, k + 1, STEP)]),
            "history": hist.astype(f32),
            "velocity": np.array([speed * math.cos(beta), speed * math.sin(beta)], f32),
            "acceleration": np.array([acc, speed * yaw_rate], f32),
            "yaw_rate": np.array([yaw_rate], f32),
            "steering": np.array([steer], f32),
            "ego_size": log.size[0].astype(f32),
            "command": int(cut._command(k)),
            "scenario": SCENARIO_FAMILIES.index(cfg.family),
            "time": np.array([k * DT_SIM], f32),
            "agents": _pad(agents[0], (na, 5), f32),
            "agents_valid": _pad(valid[0], (na,), np.int8),
            "agents_velocity": _pad(avel[0], (na, 2), f32),
            "lanes": _pad(lanes["lanes"], (nl, npt, 2), f32),
            "lanes_valid": _pad(lanes["lanes_valid"], (nl, npt), np.int8),
            "lane_widths": _pad(lanes["lane_widths"], (nl, npt), f32),
            "lane_on_route": _pad(lanes["lane_on_route"], (nl,), np.int8),
            "lane_on_centerline": _pad(lanes["lane_on_centerline"], (nl,), np.int8),
            "lane_in_junction": _pad(lanes["lane_in_junction"], (nl,), np.int8),
            "lane_speed_limit": _pad(lanes["lane_speed_limit"], (nl,), f32),
        }
        return obs

    # ------------------------------------------------------------------ step
    def step(self, action):
        if self.ep is None:
            raise RuntimeError("PlanningEnv.step before reset")
        cfg, ep, log = self.cfg, self.ep, self.live.log
        plan = np.clip(np.nan_to_num(np.asarray(action, np.float64).reshape(T_PLAN, 3)), ACTION_LOW, ACTION_HIGH)
        origin = log.pose[self.k, 0].copy()
        st = track(plan, self.state, self.length, controller=cfg.controller, lookahead=cfg.controller_distance)
        centre = rear_to_centre(st["x"], st["y"], st["heading"], self.length)  # (S, 3) plan frame
        world = ego_to_world_poses(centre, origin)
        beta = np.arctan(0.5 * np.tan(st["steering"]))
        crashed = at_fault = offroad = False
        # the executed poses are the tracked ones: one drivable-area query for the five ticks
        on_road = self._on_road(world[1 : TICKS + 1]) if cfg.ego_driver == "plan" else None
        j = 0
        for j in range(1, TICKS + 1):
            if cfg.ego_driver == "plan":
                self.ego.next_state = (*world[j], st["vx"][j] / math.cos(beta[j]), st["ax"][j], st["steering"][j])
            ep.advance()
            if self.shadow is not None:  # the logged traffic has moved; now the planned ego, on its own
                self._step_detached()
            ep.record()
            self.k = self.live.sync()
            if self.shadow is not None:
                self._sync_detached()
            if self.ego.crashed:
                crashed, at_fault = True, self._at_fault()
            if not (on_road[j - 1] if on_road is not None else self._on_road(log.pose[self.k, 0][None])[0]):
                offroad = True
            if crashed or offroad:
                break
        if cfg.ego_driver == "plan":
            self.state = {key: float(st[key][j]) for key in ("vx", "ax", "steering", "yaw_rate")}
        else:
            e = ep.ego
            b = math.atan(0.5 * math.tan(float(e.action.get("steering", 0.0))))
            self.state = {
                "vx": float(e.speed) * math.cos(b),
                "ax": float(e.action.get("acceleration", 0.0)),
                "steering": float(e.action.get("steering", 0.0)),
                "yaw_rate": float(wrap_angle(log.pose[self.k, 0, 2] - log.pose[self.k - 1, 0, 2]) / DT_SIM),
            }
        s_new = self._progress(log.pose[self.k, 0, :2])
        limit = self._speed_limit()
        parts = {
            "nc": 0.0 if at_fault else 1.0,
            "dac": 0.0 if offroad else 1.0,
            "ep": progress_part(s_new, self.s, limit, j),
            "ttc": self._ttc(centre),
            "comfort": self._comfort(st),
        }
        self.s = s_new
        reward = step_reward(parts)
        self.steps += 1
        goal = bool(ep.built.stop_fn is not None and ep.built.stop_fn(self.ego))
        terminated = crashed or offroad or goal
        truncated = not terminated and (self.steps >= self.max_steps or ep.k + TICKS >= ep.max_ticks)
        self.obs = self._observation()  # kept for the ttc part; callers get a shallow copy (TorchRL edits it)
        return dict(self.obs), float(reward), terminated, truncated, self._info(crashed, at_fault, offroad, goal, parts)

    def _info(self, crashed, at_fault, offroad, goal, rewards) -> dict:
        ep = self.ep
        info = {
            "rewards": dict(rewards) if rewards else {k: 1.0 for k in REWARD_PARTS},
            "crashed": bool(crashed),
            "at_fault": bool(at_fault),
            "offroad": bool(offroad),
            "goal_reached": bool(goal),
            "progress": float(self.s - self.s0),
            "events": [e.name for e in ep.ctx.events],
            "family": ep.family,
            "variant": ep.variant,
            "seed": ep.seed,
            "time": self.k * DT_SIM,
        }
        if self.cfg.expert_labels:  # the ego frame of self.k: the observation returned with this info
            labelled = self.steps % self.cfg.label_every == 0
            info["expert_plan"] = self.expert_plan() if labelled else np.full((T_PLAN, 3), np.nan, np.float32)
        return info

    # ------------------------------------------------------------------ non-reactive ego
    def _step_detached(self) -> None:
        """Move the planned ego (not on the road's vehicle list) one tick and test it against the
        traffic with highway-env's own test (:meth:`~highway_env.vehicle.objects.RoadObject.handle_collisions`,
        impact one tick ahead included), marking only the ego: the logged agents never learn of it."""
        ego, road = self.ego, self.ep.road
        with self.ep.simulating():
            ego.step(DT_SIM)
            for o in road.vehicles + road.objects:
                if o is self.shadow or not (ego.check_collisions or o.check_collisions):
                    continue
                if not (ego.collidable and o.collidable and ego.solid and o.solid):
                    continue
                intersecting, will_intersect, transition = ego._is_colliding(o, DT_SIM)
                if will_intersect:
                    ego.impact = transition if not is_vehicle(o) else transition / 2
                if intersecting:
                    ego.crashed = True
                if intersecting or will_intersect:
                    self._partners.append(o)

    def _sync_detached(self) -> None:
        """Tick ``k``'s ego row of the live log from the planned ego (the recorder logged the expert)."""
        log, k, e = self.live.log, self.k, self.ego
        log.pose[k, 0] = (e.position[0], e.position[1], e.heading)
        log.speed[k, 0] = e.speed
        log.steering[k, 0] = float(e.action.get("steering", 0.0))
        log.ego_crashed[k] = bool(e.crashed)
        log.ego_lane[k] = e.lane_index

    # ------------------------------------------------------------------ reward parts (coworld_rl.rewards.step)
    def _corners(self, poses: np.ndarray) -> np.ndarray:
        """``poses (M, 3)`` world centre poses -> ``(M, 4, 2)`` ego box corners."""
        length, width = self.live.log.size[0]
        return box_corners(poses, length, width)

    def _on_road(self, poses: np.ndarray) -> np.ndarray:
        """``(M,)`` bool: every corner of the ego box at each pose lies on a lane (+ tolerance)."""
        r = self.cutter.renderer
        return on_road(self._corners(poses), r.tree, r.half_width, self.cfg.offroad_tolerance)

    def _at_fault(self) -> bool:
        """Collision partner: an obstacle, or a vehicle whose centre is not behind the ego's rear axle."""
        ego = self.ego
        if self.shadow is not None:  # non-reactive: the planned ego's own partners (the log never learns of it)
            others = ((o.position, is_vehicle(o), True) for o in self._partners if o is not ego)
        else:
            others = (
                (o.position, is_vehicle(o), getattr(o, "crashed", False) or getattr(o, "hit", False))
                for o in self.ep.road.vehicles + self.ep.road.objects
                if o is not ego
            )
        return at_fault(ego.position, ego.heading, ego.LENGTH, others)

    def _speed_limit(self) -> float:
        lane = self.ep.road.network.get_lane(self.ego.lane_index)
        return float(lane.speed_limit) if lane.speed_limit else 30.0

    def _ttc(self, centre: np.ndarray) -> float:
        obs = self.obs
        length, width = self.live.log.size[0]
        return ttc_part(
            centre,
            length,
            width,
            obs["agents"],
            obs["agents_velocity"],
            obs["agents_valid"],
            self.cfg.ttc_horizon_s,
            prefilter=TTC_PREFILTER,
        )

    def _comfort(self, st: dict) -> float:
        return comfort(st["ax"], st["heading"])

    # ------------------------------------------------------------------ privileged helpers
    def observation_id(self) -> str:
        """An opaque id of the current observation (:func:`~coworld_rl.sealed.public_id` of
        ``family-variant-sSEED-tMS``, unique per episode and tick; it encodes neither seed nor
        variant, and seeds noise as that internal id does): a planner that seeds its sampling noise by scene id
        (HMEF, :func:`~coworld_rl.models.hmef.model.scene_noise`) then draws fresh noise at every
        replanning step, as it does for every scene of the open-loop test split, and the same noise
        when the same episode is driven again. :func:`to_observation`'s default id is one constant,
        which would repeat a single draw at every step of every episode."""
        if self.ep is None:
            raise RuntimeError("PlanningEnv.observation_id before reset")
        return public_id(f"{self.ep.family}-{self.ep.variant}-s{self.ep.seed}-t{int(round(self.k * DT_SIM * 1000))}")

    def expert_plan(self, reach: float = 100.0) -> np.ndarray:
        """The expert's plan (8, 3) in the current ego frame: IDM/MOBIL drives the ego for 4 s in a
        copy of the live road holding the traffic within ``reach`` metres (reactive). Privileged: it
        sees how the traffic will react; the closed-loop evaluation's log-replay row."""
        ep = self.ep
        road, me = ep.road, self.ego
        # non-reactive: the planned ego replaces the logged expert in the copy (its traffic then reacts
        # to it there: the expert's forecast, while the live traffic keeps to the log)
        near = [
            v
            for v in road.vehicles
            if v is not self.shadow and (v is me or np.linalg.norm(v.position - me.position) < reach)
        ]
        if self.shadow is not None:
            near.insert(0, me)
        shallow = copy.copy(road)
        shallow.vehicles, shallow.objects = near, list(road.objects)
        memo = {id(road.network): road.network, id(road): shallow, id(ep.ctx): None}
        for lane in road.network.lanes_list():
            memo[id(lane)] = lane
        with ep.simulating():
            sim_road = copy.deepcopy(shallow, memo)  # only the near vehicles are copied
            for obj in sim_road.vehicles + sim_road.objects:
                obj.road = sim_road
            ego = sim_road.vehicles[near.index(me)]
            ego.__class__ = ExpertVehicle
            rbs = [tuple(r[:2]) for r in (ego.route or [])]
            if rbs and tuple(ego.lane_index[:2]) not in rbs:
                # a tracked ego can lie nearer an off-route lane where lanes meet (the ring beside a
                # roundabout exit): keep to the route's nearest lane rather than re-route from there
                net = sim_road.network
                best = min(
                    ((a, b, i) for a, b in rbs for i in range(len(net.graph[a][b]))),
                    key=lambda li: net.get_lane(li).distance_with_heading(ego.position, ego.heading),
                )
                if net.get_lane(best).distance(ego.position) < 4.0:
                    ego.lane_index = best
            if tuple(ego.lane_index[:2]) in rbs:
                ego.route = list(ego.route[rbs.index(tuple(ego.lane_index[:2])) :])
            elif ego.route:
                ego.plan_route_to(ego.route[-1][1])
            ego.target_lane_index = ego.lane_index
            ego.last_accel = self.state["ax"]
            poses = []
            for i in range(1, T_PLAN * TICKS + 1):
                sim_road.act()
                sim_road.step(DT_SIM)
                if i % TICKS == 0:
                    poses.append((ego.position[0], ego.position[1], ego.heading))
        origin = self.live.log.pose[self.k, 0]
        return world_to_ego_poses(np.asarray(poses, float), origin).astype(np.float32)

    def logged_plan(self) -> np.ndarray:
        """The logged expert's poses at 0.5 ... 4 s (8, 3) in the current ego frame: nuPlan's
        non-reactive log replay. The log is the expert's own episode (this seed driven by the
        IDM/MOBIL expert, the episode the non-reactive traffic replays; simulated once per reset, on
        the first call); past the log's end the last pose repeats. Privileged."""
        if self.ep is None:
            raise RuntimeError("PlanningEnv.logged_plan before reset")
        if self._logged is None:
            ep = self.ep
            logged = Episode(ep.family, ep.variant, ep.seed, self.cfg.scenario)
            for _ in range(ep.max_ticks):
                logged.record()
                logged.advance()
            rows = [[r[1:4] for r in row if r[0] == 0] for row in logged.rec.rows]  # the ego's log id is 0
            self._logged = np.asarray([r[0] for r in rows if r], float)
        ticks = np.minimum(self.k + TICKS * np.arange(1, T_PLAN + 1), len(self._logged) - 1)
        return world_to_ego_poses(self._logged[ticks], self.live.log.pose[self.k, 0]).astype(np.float32)

    def render(self):
        return self.obs["frames"][-1].transpose(1, 2, 0) if self.ep is not None else None


# ----------------------------------------------------------------------------------- converters
def _trim(obs: dict) -> tuple[int, int, int]:
    n = int(np.asarray(obs["agents_valid"]).astype(bool).sum())
    lv = np.asarray(obs["lanes_valid"]).astype(bool)
    nl = int(lv.any(1).sum())
    npt = int(lv.sum(1).max()) if nl else 1
    return n, max(nl, 0), max(npt, 1)


def to_observation(obs: dict, scene_id: str = "planning-env") -> Observation:
    """The planner's :class:`~coworld_rl.types.Observation` from one (unbatched) env observation.
    Pass ``scene_id=env.observation_id()`` when driving a planner that seeds its noise by scene id
    (HMEF): with the default id every step would replan from the same draw."""
    n, nl, npt = _trim(obs)
    a = lambda key, dtype=np.float32: np.asarray(obs[key]).astype(dtype)  # noqa: E731
    return Observation(
        scene_id=scene_id,
        scenario=SCENARIO_FAMILIES[int(obs["scenario"])],
        time=float(np.asarray(obs["time"]).reshape(-1)[0]),
        history=a("history"),
        velocity=a("velocity"),
        acceleration=a("acceleration"),
        yaw_rate=float(np.asarray(obs["yaw_rate"]).reshape(-1)[0]),
        steering=float(np.asarray(obs["steering"]).reshape(-1)[0]),
        ego_size=a("ego_size"),
        command=int(obs["command"]),
        agents=a("agents")[None, :n],
        agents_valid=a("agents_valid", bool)[None, :n],
        agents_velocity=a("agents_velocity")[None, :n],
        lanes=a("lanes")[:nl, :npt],
        lanes_valid=a("lanes_valid", bool)[:nl, :npt],
        lane_widths=a("lane_widths")[:nl, :npt],
        lane_on_route=a("lane_on_route", bool)[:nl],
        lane_on_centerline=a("lane_on_centerline", bool)[:nl],
        lane_in_junction=a("lane_in_junction", bool)[:nl],
        lane_speed_limit=a("lane_speed_limit")[:nl],
        history_frames=np.asarray(obs["frames"], np.uint8),
    )


def to_scene(obs: dict, scene_id: str = "planning-env", seed: int = 0, variant: str = "") -> Scene:
    """A :class:`~coworld_rl.types.Scene` from one env observation for scorer-based planners: the
    agents over 0 ... 4 s are a constant-velocity forecast from t0 (PDM-Closed's own forecast),
    ``future`` is the constant-velocity plan and ``future_frames`` repeat the current frame. No
    field holds the episode's real future."""
    o = to_observation(obs, scene_id)
    t = (np.arange(S_STATES) * DT_SIM).astype(np.float32)
    agents = np.repeat(o.agents, S_STATES, 0).copy()
    agents[..., 0] += t[:, None] * o.agents_velocity[0, :, 0]
    agents[..., 1] += t[:, None] * o.agents_velocity[0, :, 1]
    speed = float(np.hypot(*o.velocity))
    future = np.zeros((T_PLAN, 3), np.float32)
    future[:, 0] = speed * np.arange(1, T_PLAN + 1) * DT_PLAN
    return Scene(
        scene_id=scene_id,
        split="test",
        scenario=o.scenario,
        variant=variant or "planning",
        seed=int(seed),
        episode=0,
        time=o.time,
        history=o.history.copy(),
        velocity=o.velocity.copy(),
        acceleration=o.acceleration.copy(),
        yaw_rate=o.yaw_rate,
        steering=o.steering,
        ego_size=o.ego_size.copy(),
        command=o.command,
        future=future,
        agents=agents,
        agents_valid=np.repeat(o.agents_valid, S_STATES, 0).copy(),
        agents_velocity=np.repeat(o.agents_velocity, S_STATES, 0).copy(),
        lanes=o.lanes.copy(),
        lanes_valid=o.lanes_valid.copy(),
        lane_widths=o.lane_widths.copy(),
        lane_on_route=o.lane_on_route.copy(),
        lane_on_centerline=o.lane_on_centerline.copy(),
        lane_in_junction=o.lane_in_junction.copy(),
        lane_speed_limit=o.lane_speed_limit.copy(),
        history_frames=o.history_frames.copy(),
        future_frames=np.repeat(o.history_frames[-1:], T_PLAN, 0),
    )


__all__ = ["PlanningEnv", "PlanningConfig", "to_observation", "to_scene", "ACTION_LOW", "ACTION_HIGH", "REWARD_PARTS"]
