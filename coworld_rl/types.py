"""Core data types shared by every part of coworld-rl.

Shape legend (used in docstrings everywhere)::

    B  batch                     G  samples per scene (group)
    T  planned poses (8, 0.5 s)  D  pose dims = 3 (x, y, psi)
    K  denoising steps           N  agents
    S  10 Hz states (41 = 0..4 s) H  history poses (4: -1.5, -1.0, -0.5, 0 s)
    E  expert token groups       L  lanes, P points per lane polyline
    F  future frames (8, 2 Hz)   h, w  image height, width

Frames: every pose in a :class:`Scene` is a *vehicle-centre* pose in the **ego frame** of the
scene's current time: origin at the ego centre, +x along the ego heading, and highway-env's
handedness kept (+y points to the driver's right, so a left lane change has y < 0 and a left turn
has psi < 0). :mod:`coworld_rl.frames` converts between highway-env's world frame and this one.

This module has no torch dependency: scenes are numpy records. :func:`collate` (in
:mod:`coworld_rl.data`) turns a list of scenes into padded torch tensors.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from coworld_rl.sealed import owned_readonly, public_id

T_PLAN = 8
"""Planned poses per trajectory."""
DT_PLAN = 0.5
"""Seconds between planned poses (2 Hz)."""
H_HIST = 4
"""History poses, at -1.5, -1.0, -0.5 and 0 s."""
S_STATES = 41
"""10 Hz states over the 4 s horizon, t = 0.0 ... 4.0 s."""
DT_SIM = 0.1
"""Seconds between simulated / scored states (10 Hz)."""
POSE_DIM = 3
"""(x, y, psi)."""
AGENT_RANGE = 80.0
"""Metres: the objects an Observation holds are those within this distance of the ego at t0, from a
Scene (:meth:`Observation.from_scene`) and from the live env alike. A Scene keeps every object
that comes within ``CutConfig.agent_range`` (at least this) at any of its 41 states, which the
scorer needs but a planner must not see."""


class Command(enum.IntEnum):
    """Navigation command, as NAVSIM's driving command."""

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UNKNOWN = 3

    @property
    def phrase(self) -> str:
        return {0: "turn left", 1: "go straight", 2: "turn right", 3: "unknown"}[int(self)]


SCENARIO_FAMILIES: tuple[str, ...] = ("highway", "merge", "intersection", "roundabout")
"""The four scenario families. A scene's ``scenario`` is one of these."""

EVENT_NAMES: tuple[str, ...] = ("lane_change", "braking", "turn", "cut_in", "leader_braking", "merge", "yield")
"""Event tags a scene may carry (what happens in its 4 s future or at its start)."""

SPLITS: tuple[str, ...] = ("train", "val", "test")
"""Data splits, from disjoint seed ranges. Settings are chosen on ``val``; ``test`` is read only by
``eval`` and the final table rows."""


class SceneValidationError(ValueError):
    """A scene (or a shard holding it) is malformed. The message names the source and the field."""


@dataclass(frozen=True)
class FieldSpec:
    """Expected dtype kind and shape of one array field. ``None`` in a shape is a free size; a
    string is a named size that must agree across fields of one scene."""

    shape: tuple[int | str | None, ...]
    kind: str  # numpy dtype kinds accepted: "f" float, "u" unsigned, "b" bool, "i" int
    finite: bool = True


@dataclass
class Scene:
    """One NAVSIM-style planning sample cut from a highway-env episode.

    All poses and velocities are in the ego frame of the scene's current time (see module doc).
    Angles are radians. Distances are metres, speeds m/s, accelerations m/s^2.
    """

    # --- identity -------------------------------------------------------------------------
    scene_id: str
    """Unique id: ``{scenario}-{variant}-s{seed}-e{episode}-t{time_ms}``."""
    split: str
    """One of :data:`SPLITS` (``train`` / ``val`` / ``test``; seed ranges are disjoint)."""
    scenario: str
    """Scenario family, one of :data:`SCENARIO_FAMILIES`."""
    variant: str
    """Generator inside the family, e.g. ``braking_leader``, ``cut_in``, ``lane_drop``, ``dense``."""
    seed: int
    episode: int
    time: float
    """Seconds since the episode started."""

    # --- ego ------------------------------------------------------------------------------
    history: np.ndarray
    """(H, 3) float32: past ego poses at -1.5, -1.0, -0.5, 0 s; the last row is (0, 0, 0)."""
    velocity: np.ndarray
    """(2,) float32: ego velocity of the vehicle centre, ego frame."""
    acceleration: np.ndarray
    """(2,) float32: (d|v|/dt along heading, lateral = v * yaw rate), ego frame."""
    yaw_rate: float
    """rad/s at the current time."""
    steering: float
    """Front-wheel steering angle at the current time (rad, highway-env sign)."""
    ego_size: np.ndarray
    """(2,) float32: ego (length, width)."""
    command: int
    """:class:`Command` value, from the route only (never from what the expert did later):

    * intersection / roundabout: the turn the route takes through the junction (LEFT / STRAIGHT /
      RIGHT by the heading change from entry to exit), STRAIGHT once the ego is on the exit road;
    * highway / merge: LEFT or RIGHT only where the route itself needs a lane change soon — the
      ego's current lane ends (a ramp merging into the main road, a lane drop) within the
      distance it covers in 4 s at its current speed (at least ``CutConfig.command_min_lookahead``
      metres), towards the lane that continues; else STRAIGHT. An obstacle or a slow leader never
      sets LEFT/RIGHT: deciding to change lanes around it is the planner's job.

    Inputs are the map, the route and the ego's state at t0 (see ``SceneCutter._command``)."""
    future: np.ndarray
    """(T, 3) float32: the expert's next 8 poses at 2 Hz (ground truth)."""

    # --- other agents (non-reactive log, 10 Hz) ----------------------------------------------
    agents: np.ndarray
    """(S, N, 5) float32: boxes (x, y, psi, length, width) at t = 0 ... 4 s. Zero where invalid."""
    agents_valid: np.ndarray
    """(S, N) bool: the agent exists at that state."""
    agents_velocity: np.ndarray
    """(S, N, 2) float32: agent velocity, ego frame."""

    # --- map --------------------------------------------------------------------------------
    lanes: np.ndarray
    """(L, P, 2) float32: lane centreline polylines, in driving order, zero-padded."""
    lanes_valid: np.ndarray
    """(L, P) bool: which polyline points exist (a prefix of each row)."""
    lane_widths: np.ndarray
    """(L, P) float32: lane width at each point."""
    lane_on_route: np.ndarray
    """(L,) bool: lane belongs to the route's roadblocks (all same-direction lanes; DDC)."""
    lane_on_centerline: np.ndarray
    """(L,) bool: start lane and its successors along the route (EP, LK)."""
    lane_in_junction: np.ndarray
    """(L,) bool: lane lies inside an intersection or roundabout junction (LK skips it)."""
    lane_speed_limit: np.ndarray
    """(L,) float32: m/s."""

    # --- frames -----------------------------------------------------------------------------
    history_frames: np.ndarray
    """(H, 3, h, w) uint8: ego-centred top-down RGB at -1.5 ... 0 s; the last one is :attr:`image`."""
    future_frames: np.ndarray
    """(F, 3, h, w) uint8: the same view at +0.5 ... +4.0 s."""

    # --- labels, metric cache ----------------------------------------------------------------
    events: tuple[str, ...] = ()
    """Tags from :data:`EVENT_NAMES`."""
    expert_crashed: bool = False
    """The expert itself crashed within the scene's future (kept, flagged)."""
    reference_progress: float = float("nan")
    """PDM-Closed-style progress along the centreline (m): EP's reference; NaN until cached."""
    cv_pdms: float = float("nan")
    """Constant-velocity PDMS (filter cache); NaN until computed."""
    expert_pdms: float = float("nan")
    """Log-replay PDMS (filter cache); NaN until computed."""
    perturbation: tuple[float, ...] = ()
    """``()`` for a scene cut from the expert's own state; ``(dx, dy, dpsi, dv)`` for a perturbed start
    (:mod:`coworld_rl.envs.perturb`: the ego displaced by dx, dy metres in the ego frame, dpsi rad and
    a relative speed change dv at t0, the ground truth the expert's plan from there). A label, never
    part of the :class:`Observation`. Written to a shard only when non-empty."""

    SPECS: ClassVar[dict[str, FieldSpec]] = {
        "history": FieldSpec((H_HIST, POSE_DIM), "f"),
        "velocity": FieldSpec((2,), "f"),
        "acceleration": FieldSpec((2,), "f"),
        "ego_size": FieldSpec((2,), "f"),
        "future": FieldSpec((T_PLAN, POSE_DIM), "f"),
        "agents": FieldSpec((S_STATES, "N", 5), "f"),
        "agents_valid": FieldSpec((S_STATES, "N"), "b"),
        "agents_velocity": FieldSpec((S_STATES, "N", 2), "f"),
        "lanes": FieldSpec(("L", "P", 2), "f"),
        "lanes_valid": FieldSpec(("L", "P"), "b"),
        "lane_widths": FieldSpec(("L", "P"), "f"),
        "lane_on_route": FieldSpec(("L",), "b"),
        "lane_on_centerline": FieldSpec(("L",), "b"),
        "lane_in_junction": FieldSpec(("L",), "b"),
        "lane_speed_limit": FieldSpec(("L",), "f"),
        "history_frames": FieldSpec((H_HIST, 3, "h", "w"), "u"),
        "future_frames": FieldSpec((T_PLAN, 3, "h", "w"), "u"),
    }
    """Array fields and their expected shapes; checked by :meth:`validate`."""

    def __post_init__(self) -> None:
        self.validate()

    @property
    def image(self) -> np.ndarray:
        """(3, h, w) uint8: the current ego-centred top-down view."""
        return self.history_frames[-1]

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))

    @property
    def num_agents(self) -> int:
        return int(self.agents.shape[1])

    def validate(self, source: str = "") -> None:
        """Check shapes, dtypes, finiteness and identity fields.

        Raises :class:`SceneValidationError` naming ``source`` (a file, or the scene id) and the
        field at fault.
        """
        where = source or f"scene {self.scene_id!r}"
        _check_fields(self, where)
        if self.split not in SPLITS:
            raise SceneValidationError(f"{where}: field 'split' is {self.split!r}, expected one of {SPLITS}")
        unknown = set(self.events) - set(EVENT_NAMES)
        if unknown:
            raise SceneValidationError(f"{where}: field 'events' has unknown tags {sorted(unknown)}")
        self.perturbation = tuple(float(x) for x in self.perturbation)
        if len(self.perturbation) not in (0, 4) or not np.all(np.isfinite(self.perturbation)):
            raise SceneValidationError(
                f"{where}: field 'perturbation' must be () or 4 finite numbers, got {self.perturbation}"
            )

    @property
    def perturbed(self) -> bool:
        """The scene starts from a perturbed ego state (see :attr:`perturbation`)."""
        return bool(self.perturbation)

    def observation(self) -> Observation:
        """What a planner may see of this scene (:class:`Observation`: nothing after t0)."""
        return Observation.from_scene(self)

    # --- (de)serialisation helpers, used by coworld_rl.data ---------------------------------------
    ARRAY_FIELDS: ClassVar[tuple[str, ...]] = tuple(SPECS)
    SCALAR_FIELDS: ClassVar[tuple[str, ...]] = (
        "scene_id",
        "split",
        "scenario",
        "variant",
        "seed",
        "episode",
        "time",
        "yaw_rate",
        "steering",
        "command",
        "events",
        "expert_crashed",
        "reference_progress",
        "cv_pdms",
        "expert_pdms",
    )

    def scalars(self) -> dict[str, Any]:
        """JSON-ready identity, labels and metric-cache fields."""
        out = {name: getattr(self, name) for name in self.SCALAR_FIELDS}
        out["events"] = list(self.events)
        if self.perturbation:  # only then: shards without perturbed scenes keep their bytes
            out["perturbation"] = list(self.perturbation)
        return out

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)


MAX_ABS_EGO = 1e5
"""Largest absolute ego-frame position / velocity / acceleration a scene may hold (100 km): a range
check that catches corrupted shards, far beyond any highway-env road."""
_RANGE_CHECKED = ("history", "future", "velocity", "acceleration", "agents", "agents_velocity", "lanes", "lane_widths")


def _check_fields(obj: Any, where: str) -> None:
    """Shape / dtype / finiteness checks of ``obj.SPECS`` plus the fields a Scene and an
    Observation share (scenario, command, finite scalars, history ending at the origin)."""
    sizes: dict[str, int] = {}
    for name, spec in obj.SPECS.items():
        value = getattr(obj, name)
        if not isinstance(value, np.ndarray):
            raise SceneValidationError(f"{where}: field {name!r} must be a numpy array, got {type(value).__name__}")
        if value.dtype.kind not in spec.kind:
            raise SceneValidationError(f"{where}: field {name!r} has dtype {value.dtype}, expected kind {spec.kind!r}")
        if value.ndim != len(spec.shape):
            raise SceneValidationError(
                f"{where}: field {name!r} has shape {value.shape}, expected {len(spec.shape)} dims {spec.shape}"
            )
        for dim, (got, want) in enumerate(zip(value.shape, spec.shape)):
            if isinstance(want, int) and got != want:
                raise SceneValidationError(f"{where}: field {name!r} has shape {value.shape}, expected {spec.shape}")
            if isinstance(want, str):
                if sizes.setdefault(want, got) != got:
                    raise SceneValidationError(
                        f"{where}: field {name!r} has {want}={got} in dim {dim}, other fields have {want}={sizes[want]}"
                    )
        if spec.finite and value.dtype.kind == "f" and not np.isfinite(value).all():
            raise SceneValidationError(f"{where}: field {name!r} holds NaN or inf")
        if name in _RANGE_CHECKED and value.size and np.abs(value).max() > MAX_ABS_EGO:
            raise SceneValidationError(
                f"{where}: field {name!r} holds {np.abs(value).max():.3g}, beyond the ego-frame "
                f"range ±{MAX_ABS_EGO:g} (m, m/s, m/s^2): corrupted data"
            )
    for name in ("yaw_rate", "steering", "time"):
        if not np.isfinite(getattr(obj, name)):
            raise SceneValidationError(f"{where}: field {name!r} is not finite: {getattr(obj, name)!r}")
    if obj.scenario not in SCENARIO_FAMILIES:
        raise SceneValidationError(
            f"{where}: field 'scenario' is {obj.scenario!r}, expected one of {SCENARIO_FAMILIES}"
        )
    if int(obj.command) not in {c.value for c in Command}:
        raise SceneValidationError(f"{where}: field 'command' is {obj.command!r}, expected 0..3")
    if np.abs(obj.history[-1]).max() > 1e-3:
        raise SceneValidationError(f"{where}: field 'history' must end at the ego origin, got {obj.history[-1]}")


@dataclass(frozen=True, slots=True)
class Observation:
    """What a planner may see: the :class:`Scene` at its current time t0, nothing from after it.

    This is the planner input contract (DESIGN §3). ``eval``, the RL env and the closed-loop env
    hand non-privileged planners Observations (batched by :func:`coworld_rl.data.collate`), never
    Scenes. There is no ``future``, ``future_frames``, agent state after t0, ``events``,
    ``expert_crashed``, ``variant`` (it names the scripted event to come), nor any scorer cache
    (``reference_progress`` is the scorer's EP reference, ``cv_pdms`` / ``expert_pdms`` are filter
    labels): reading one raises ``AttributeError`` (frozen, slotted).

    Every array is the Observation's own read-only copy (:func:`~coworld_rl.sealed.owned_readonly`,
    made on construction): no ``.base`` reaches the scene store, a shard or another scene, and
    ``flags.writeable = True`` is refused, so nothing a planner does to it reaches the Scene the
    scorer scores.

    The agents keep the Scene's layout with a state axis of length 1 (``agents (1, N, 5)``), so
    code that reads state 0 works on both. The command comes from the route (see
    :attr:`Scene.command`); the route's lanes (``lane_on_route``, ``lane_on_centerline``) are
    navigation information, as NAVSIM gives its route. ``scene_id`` is an opaque token
    (:func:`~coworld_rl.sealed.public_id`: a keyed hash of the scene's id, stable across runs, for
    caching and seeded noise) that encodes neither seed nor variant; the mapping stays with the scorer.

    Planners that need more are *privileged* (``planner.privileged = True``: log replay, the
    PDM-Closed-style planner that scores its proposals against the logged agents); they get the
    Scene and their rows are marked privileged in the tables and ``summary.json``.
    """

    scene_id: str
    scenario: str
    """Scenario family (the road type is visible in the map anyway)."""
    time: float
    """Seconds since the episode started."""
    history: np.ndarray
    """(H, 3) float32: past ego poses at -1.5 ... 0 s (last row (0, 0, 0))."""
    velocity: np.ndarray
    """(2,) float32."""
    acceleration: np.ndarray
    """(2,) float32."""
    yaw_rate: float
    steering: float
    ego_size: np.ndarray
    """(2,) float32 (length, width)."""
    command: int
    """:class:`Command` value, from the route."""
    agents: np.ndarray
    """(1, N, 5) float32: agent boxes at t0, the objects present within :data:`AGENT_RANGE` of the
    ego, nearest first (no slot says which objects come close later)."""
    agents_valid: np.ndarray
    """(1, N) bool."""
    agents_velocity: np.ndarray
    """(1, N, 2) float32: agent velocities at t0."""
    lanes: np.ndarray
    """(L, P, 2) float32 lane centrelines (map, as in :class:`Scene`)."""
    lanes_valid: np.ndarray
    lane_widths: np.ndarray
    lane_on_route: np.ndarray
    lane_on_centerline: np.ndarray
    lane_in_junction: np.ndarray
    lane_speed_limit: np.ndarray
    history_frames: np.ndarray
    """(H, 3, h, w) uint8: top-down frames at -1.5 ... 0 s; the last is :attr:`image`."""

    SPECS: ClassVar[dict[str, FieldSpec]] = {
        **{
            k: v
            for k, v in Scene.SPECS.items()
            if k not in ("future", "future_frames", "agents", "agents_valid", "agents_velocity")
        },
        "agents": FieldSpec((1, "N", 5), "f"),
        "agents_valid": FieldSpec((1, "N"), "b"),
        "agents_velocity": FieldSpec((1, "N", 2), "f"),
    }
    ARRAY_FIELDS: ClassVar[tuple[str, ...]] = tuple(SPECS)
    SCALAR_FIELDS: ClassVar[tuple[str, ...]] = ("scene_id", "scenario", "time", "yaw_rate", "steering", "command")

    def __post_init__(self) -> None:
        for name in self.ARRAY_FIELDS:  # the planner's own copies (see the class doc)
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                object.__setattr__(self, name, owned_readonly(value))
        _check_fields(self, f"observation {self.scene_id!r}")

    @classmethod
    def from_scene(cls, scene: Scene) -> Observation:
        """The t0 part of ``scene``, as owned read-only copies, under the scene's opaque id.

        The Scene's agents are the objects that come within range at any state, ordered by their
        closest approach: both set and order would tell a planner the future. The Observation keeps
        those present within :data:`AGENT_RANGE` at t0, ordered by their distance at t0, as
        :class:`~coworld_rl.envs.planning.PlanningEnv` observes them live."""
        arrays = {
            name: getattr(scene, name)
            for name in cls.ARRAY_FIELDS
            if name not in ("agents", "agents_valid", "agents_velocity")
        }
        a0 = scene.agents[0]
        dist = np.hypot(a0[:, 0].astype(np.float64), a0[:, 1].astype(np.float64))
        seen = np.nonzero(scene.agents_valid[0] & (dist < AGENT_RANGE))[0]
        order = seen[np.argsort(dist[seen], kind="stable")]
        for name in ("agents", "agents_valid", "agents_velocity"):
            arrays[name] = getattr(scene, name)[:1, order]
        return cls(
            scene_id=public_id(scene.scene_id),
            scenario=scene.scenario,
            time=float(scene.time),
            yaw_rate=float(scene.yaw_rate),
            steering=float(scene.steering),
            command=int(scene.command),
            **arrays,
        )

    @property
    def image(self) -> np.ndarray:
        """(3, h, w) uint8: the current ego-centred top-down view."""
        return self.history_frames[-1]

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))

    @property
    def num_agents(self) -> int:
        return int(self.agents.shape[1])

    def scalars(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.SCALAR_FIELDS}


def observe(scenes: Any) -> list[Observation]:
    """Observations of a sequence of scenes (Observations pass through)."""
    return [s if isinstance(s, Observation) else s.observation() for s in scenes]


def is_privileged(planner: Any) -> bool:
    """Whether ``planner`` declares itself privileged (it gets Scenes, see :class:`Observation`)."""
    return bool(getattr(planner, "privileged", False))
