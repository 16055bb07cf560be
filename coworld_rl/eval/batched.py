"""The batched closed-loop driver: up to ``batch`` episodes in lockstep, one planner call per env step.

    for index, row, reference in episodes(driver, tasks, batch=32):
        ...

Every live episode is a :class:`~coworld_rl.envs.planning.PlanningEnv` of its own (family, variant
and seed differ per episode; the envs share no state, so stepping them side by side changes none of
them). At each step the observations of all live episodes go to the planner at once
(:func:`batch_driver`): an HMEF planner (Stage 3, RL) plans them in one forward pass of the ODE chain
inside :func:`~coworld_rl.models.hmef.model.row_exact`, so each plan equals, bit for bit, the plan of
a batch of one, and the rows equal those of the one-episode driver
(:func:`coworld_rl.eval.closed_loop.run_episode`; tested). Planners that do not promise that
(constant velocity, PDM-Closed, the VLM-only and SB3 planners) and log replay (an expert simulation
per episode) are called once per live episode, as the serial driver calls them. When an episode
ends, the next pending one takes its slot; rows come back in task order. :func:`ray_episodes` runs
contiguous shares of the episodes as Ray tasks, each batched the same way (``--ray-address``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

BatchDriver = Callable[[list, list[dict]], np.ndarray]
"""``drive(envs, observations) -> plans (B, T, 3)`` for B live episodes."""


def hmef_planner(driver) -> Any | None:
    """The :class:`~coworld_rl.models.hmef.HMEFPlanner` behind a closed-loop driver, or None."""
    from coworld_rl.models.hmef import HMEFPlanner

    planner = getattr(driver, "planner", None)
    return planner if isinstance(planner, HMEFPlanner) else None


def batch_driver(driver) -> BatchDriver:
    """One call for every live episode: an HMEF planner plans them in one row-exact forward pass;
    any other driver is called per episode (module doc)."""
    planner = hmef_planner(driver)
    if planner is None:
        return lambda envs, obs: np.stack([np.asarray(driver(e, o), np.float32) for e, o in zip(envs, obs)])
    import torch

    from coworld_rl.data import collate
    from coworld_rl.envs.planning import to_observation
    from coworld_rl.models.hmef.model import row_exact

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
    from coworld_rl.eval.closed_loop import episode_score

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
        from coworld_rl.eval.closed_loop import _env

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
    from coworld_rl.eval.closed_loop import expert_progress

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
    import torch

    from coworld_rl.eval.closed_loop import make_driver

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


__all__ = ["BatchDriver", "batch_driver", "episode_row", "episodes", "hmef_planner", "ray_episodes"]
