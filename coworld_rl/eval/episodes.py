"""Closed-loop episodes: the drivers (a planner, or log replay, at one env step), one episode at a
time (:func:`run_episode`), and up to ``batch`` episodes in lockstep with one planner call per env step
(:func:`episodes`). :mod:`coworld_rl.eval.closed_loop` is the job built on them.

    for index, row, reference in episodes(driver, tasks, batch=32):
        ...

Every live episode is a :class:`~coworld_rl.envs.planning.PlanningEnv` of its own (family, variant
and seed differ per episode; the envs share no state, so stepping them side by side changes none of
them). At each step the observations of all live episodes go to the planner at once
(:func:`batch_driver`): an HMEF planner (Stage 3, RL) plans them in one forward pass of the ODE chain
inside :func:`~coworld_rl.models.hmef.model.row_exact`, so each plan equals, bit for bit, the plan of
a batch of one, and the rows equal those of the one-episode driver
(:func:`run_episode`; tested). Planners that do not promise that
(constant velocity, PDM-Closed, the VLM-only and SB3 planners) and log replay (an expert simulation
per episode) are called once per live episode, as the serial driver calls them. When an episode
ends, the next pending one takes its slot; rows come back in task order. :func:`ray_episodes` runs
contiguous shares of the episodes as Ray tasks, each batched the same way (``--ray-address``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coworld_rl.data import collate
from coworld_rl.envs.planning import PlanningEnv, to_observation, to_scene
from coworld_rl.models.hmef import HMEFPlanner
from coworld_rl.models.hmef.model import row_exact
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.rewards import REFERENCE_PLANNERS
from coworld_rl.rewards.planners import PDMClosedPlanner

# ----------------------------------------------------------------------------------- drivers
Driver = Callable[[Any, dict], np.ndarray]
"""``driver(env, obs) -> plan (T, 3)``: what a planner does at one env step."""


def planner_driver(planner) -> Driver:
    """A planner's ``plan(batch) -> (B, T, 3)`` on the env's observation, rebuilt as the planner's
    :class:`~coworld_rl.types.Observation` (a Scene with constant-velocity agent forecasts for
    scorer-based planners, which read agents over the 4 s)."""
    scene_based = isinstance(planner, PDMClosedPlanner)

    def drive(env, obs) -> np.ndarray:
        sid = env.unwrapped.observation_id()  # per step: a noise-seeded planner draws afresh at each replan
        rec = to_scene(obs, sid) if scene_based else to_observation(obs, sid)
        with torch.no_grad():
            plan = planner.plan([rec] if scene_based else collate([rec]))
        return np.asarray(torch.as_tensor(plan).detach().cpu()[0], np.float32)

    drive.planner = planner  # the batched driver plans every live episode with it at once
    return drive


def log_replay(env, obs) -> np.ndarray:
    """The expert row: in reactive traffic the IDM/MOBIL expert's plan from the current state
    (:meth:`~coworld_rl.envs.planning.PlanningEnv.expert_plan`), in non-reactive traffic the logged
    expert's trajectory (:meth:`~coworld_rl.envs.planning.PlanningEnv.logged_plan`, nuPlan's log replay)."""
    env = env.unwrapped
    return env.expert_plan() if env.cfg.reactive else env.logged_plan()


def make_driver(spec: str, device: str = "cpu") -> tuple[str, Driver, bool]:
    """``(name, driver, privileged)`` for a ``--planner`` entry."""
    if spec == "log-replay":
        return spec, log_replay, True
    if spec in REFERENCE_PLANNERS:
        return spec, planner_driver(REFERENCE_PLANNERS[spec]()), False
    path = Path(spec)
    if not path.exists():
        raise SystemExit(
            f"closed-loop: --planner {spec!r} is neither one of {sorted(REFERENCE_PLANNERS)} "
            "nor an existing checkpoint directory"
        )
    planner = planner_from_checkpoint(path, device)
    if hasattr(planner, "eval"):
        planner.eval()
    return make_name(spec), planner_driver(planner), bool(getattr(planner, "privileged", False))


def make_name(spec: str) -> str:
    """The table name of a ``--planner`` entry: the reference planner's name, or the run folder's."""
    path = Path(spec)
    return spec if not path.exists() else (path.name if path.name != "checkpoint" else path.parent.name)


# ----------------------------------------------------------------------------------- one episode
def _env(family: str, variant: str, horizon_s: float, **overrides):
    return PlanningEnv(family=family, variant=variant, horizon_s=horizon_s, **overrides)


def expert_progress(family: str, variant: str, seed: int, horizon_s: float = 0.0, **overrides) -> dict:
    """The expert driving itself (``ego_driver="expert"``): its route progress and whether it
    reached the goal, the reference of ``completion``."""
    env = _env(family, variant, horizon_s, ego_driver="expert", **overrides)
    env.reset(seed=seed)
    dummy = np.zeros((8, 3), np.float32)
    while True:
        _, _, term, trunc, info = env.step(dummy)
        if term or trunc:
            return {"progress": info["progress"], "goal": info["goal_reached"], "crashed": info["crashed"]}


def run_episode(
    driver: Driver,
    family: str,
    variant: str,
    seed: int,
    horizon_s: float = 0.0,
    reference: dict | None = None,
    **overrides,
) -> dict:
    """Drive one episode; returns its row (see module doc)."""
    env = _env(family, variant, horizon_s, **overrides)
    obs, _ = env.reset(seed=seed)
    rewards, ttc, comfort = [], [], []
    info: dict = {}
    while True:
        obs, r, term, trunc, info = env.step(driver(env, obs))
        rewards.append(r)
        ttc.append(info["rewards"]["ttc"])
        comfort.append(info["rewards"]["comfort"])
        if term or trunc:
            break
    ref = reference or expert_progress(family, variant, seed, horizon_s, **overrides)
    return episode_row(family, variant, seed, rewards, ttc, comfort, info, ref)


MIN_PROGRESS = 0.2
"""nuPlan's "ego is making progress" multiplier: a route completion below this scores 0."""


def episode_score(row: dict) -> float:
    """nuPlan-style closed-loop score of one episode (module doc)."""
    gate = (
        (0.0 if row["at_fault"] else 1.0) * (0.0 if row["offroad"] else 1.0) * float(row["completion"] >= MIN_PROGRESS)
    )
    return gate * (5 * row["completion"] + 5 * row["ttc"] + 2 * row["comfort"]) / 12


_WORKER: dict = {}
"""The planner of an episode worker process (built once by :func:`_init_worker`)."""


def _init_worker(spec: str, device: str, threads: int) -> None:
    torch.set_num_threads(threads)
    _WORKER["driver"] = make_driver(spec, device)[1]


def _drive(driver: Driver, task: tuple) -> tuple[dict, dict]:
    """One episode: ``(row, expert reference)``; the reference is computed when the task has none."""
    family, variant, seed, horizon_s, ref, overrides = task
    ref = ref or expert_progress(family, variant, seed, horizon_s, **overrides)
    return run_episode(driver, family, variant, seed, horizon_s, ref, **overrides), ref


def _episode_task(task: tuple) -> tuple[dict, dict]:
    """:func:`_drive` in a worker process, with the planner :func:`_init_worker` built."""
    return _drive(_WORKER["driver"], task)


def _batched(driver: Driver, tasks: list[tuple], batch: int) -> list[tuple[dict, dict]]:
    """``(row, reference)`` of ``tasks`` driven ``batch`` at a time in lockstep (coworld_rl.eval.episodes)."""
    return [(row, ref) for _, row, ref in episodes(driver, tasks, batch)]


def _batched_task(args: tuple) -> list[tuple[dict, dict]]:
    """:func:`_batched` in a worker process, with the planner :func:`_init_worker` built."""
    return _batched(_WORKER["driver"], *args)


# ----------------------------------------------------------------------------------- episodes in lockstep
BatchDriver = Callable[[list, list[dict]], np.ndarray]
"""``drive(envs, observations) -> plans (B, T, 3)`` for B live episodes."""


def hmef_planner(driver) -> Any | None:
    """The :class:`~coworld_rl.models.hmef.HMEFPlanner` behind a closed-loop driver, or None."""
    planner = getattr(driver, "planner", None)
    return planner if isinstance(planner, HMEFPlanner) else None


def batch_driver(driver) -> BatchDriver:
    """One call for every live episode: an HMEF planner plans them in one row-exact forward pass;
    any other driver is called per episode (module doc)."""
    planner = hmef_planner(driver)
    if planner is None:
        return lambda envs, obs: np.stack([np.asarray(driver(e, o), np.float32) for e, o in zip(envs, obs)])

    def drive(envs, obs) -> np.ndarray:
        recs = [to_observation(o, e.unwrapped.observation_id()) for e, o in zip(envs, obs)]
        with torch.no_grad(), row_exact(planner.hmef):
            plan = planner.plan(collate(recs))
        return np.asarray(torch.as_tensor(plan).detach().cpu(), np.float32)

    return drive


def episode_row(
    family: str, variant: str, seed: int, rewards: list, ttc: list, comfort: list, info: dict, ref: dict
) -> dict:
    """One episode's row of ``closed_loop.json`` from its per-step rewards and parts, its last
    ``info`` and the expert reference (the module doc of :mod:`coworld_rl.eval.closed_loop`)."""
    goal = bool(info["goal_reached"])
    completion = 1.0 if goal else float(min(1.0, max(0.0, info["progress"]) / max(ref["progress"], 1.0)))
    row = {
        "family": family,
        "variant": variant,
        "seed": seed,
        "steps": len(rewards),
        "return": float(sum(rewards)),
        "mean_reward": float(np.mean(rewards)),
        "collision": bool(info["crashed"]),
        "at_fault": bool(info["at_fault"]),
        "offroad": bool(info["offroad"]),
        "goal": goal,
        "progress": float(info["progress"]),
        "completion": completion,
        "ttc": float(np.mean(ttc)),
        "comfort": float(np.mean(comfort)),
    }
    row["score"] = episode_score(row)
    return row


class _Live:
    """One running episode: its env, last observation and per-step records."""

    def __init__(self, index: int, task: tuple):
        self.index, self.task = index, task
        family, variant, seed, horizon_s, _, overrides = task
        self.env = _env(family, variant, horizon_s, **overrides)
        self.obs, _ = self.env.reset(seed=seed)
        self.rewards: list[float] = []
        self.ttc: list[float] = []
        self.comfort: list[float] = []


def episodes(driver, tasks: list[tuple], batch: int = 32) -> Iterator[tuple[int, dict, dict]]:
    """``(index, row, reference)`` of every task ``(family, variant, seed, horizon_s, reference or
    None, env overrides)``, in task order, driving up to ``batch`` of them in lockstep."""
    if batch < 1:
        raise ValueError(f"closed-loop: batch must be >= 1, got {batch}")
    drive = batch_driver(driver)
    pending = list(enumerate(tasks))[::-1]
    live: list[_Live] = []
    done: dict[int, tuple[dict, dict]] = {}
    emitted = 0
    while pending or live:
        while pending and len(live) < batch:
            live.append(_Live(*pending.pop()))
        plans = drive([s.env for s in live], [s.obs for s in live])
        still = []
        for slot, plan in zip(live, plans):
            slot.obs, r, term, trunc, info = slot.env.step(plan)
            slot.rewards.append(r)
            slot.ttc.append(info["rewards"]["ttc"])
            slot.comfort.append(info["rewards"]["comfort"])
            if not (term or trunc):
                still.append(slot)
                continue
            family, variant, seed, horizon_s, ref, overrides = slot.task
            ref = ref or expert_progress(family, variant, seed, horizon_s, **overrides)
            row = episode_row(family, variant, seed, slot.rewards, slot.ttc, slot.comfort, info, ref)
            done[slot.index] = (row, ref)
        live = still
        while emitted in done:
            yield (emitted, *done.pop(emitted))
            emitted += 1


def _ray_share(spec: str, device: str, threads: int, tasks: list[tuple], batch: int) -> list[tuple[dict, dict]]:
    """One Ray task: build the planner, drive ``tasks`` ``batch`` at a time, return ``(row, reference)``s."""
    torch.set_num_threads(threads)
    return [(row, ref) for _, row, ref in episodes(make_driver(spec, device)[1], tasks, batch)]


def ray_episodes(
    spec: str, tasks: list[tuple], batch: int, address: str, shares: int, device: str = "cpu", threads: int = 1
) -> list[tuple[dict, dict]]:
    """``(row, reference)`` of every task, in task order, driven by ``shares`` Ray tasks (one contiguous
    share of the episodes each, batched there; each builds the planner once). ``address``: ``local``
    starts (and then stops) a Ray instance in this process; anything else is ``ray.init``'s address."""
    try:
        import ray
    except ImportError as e:
        raise SystemExit("closed-loop: --ray-address needs Ray (pip install 'coworld-rl[ray]')") from e
    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(num_cpus=max(1, shares), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        run = ray.remote(num_cpus=1)(_ray_share)
        n = max(1, min(shares, len(tasks)))
        parts = [tasks[i * len(tasks) // n : (i + 1) * len(tasks) // n] for i in range(n)]
        return [x for part in ray.get([run.remote(spec, device, threads, p, batch) for p in parts]) for x in part]
    finally:
        if started:
            ray.shutdown()


__all__ = [
    "BatchDriver",
    "Driver",
    "MIN_PROGRESS",
    "batch_driver",
    "episode_row",
    "episode_score",
    "episodes",
    "expert_progress",
    "hmef_planner",
    "log_replay",
    "make_driver",
    "make_name",
    "planner_driver",
    "ray_episodes",
    "run_episode",
]
