"""The planner input contract: planners get Observations (a scene at t0), never the future."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from coworld_rl.data import collate
from coworld_rl.eval.evaluate import planner_batch, score_planner
from coworld_rl.rewards import REFERENCE_PLANNERS, metric_cache
from coworld_rl.testing import TINY_VLM, synthetic_scene
from coworld_rl.types import Observation, is_privileged, observe

FUTURE_FIELDS = (
    "future",
    "future_frames",
    "events",
    "expert_crashed",
    "variant",
    "reference_progress",
    "cv_pdms",
    "expert_pdms",
    "split",
    "seed",
    "episode",
)


def _pair():
    """Two scenes (same map and ego state kinds) whose futures differ: one keeps the lane, one
    changes lane; the agents move differently after t0."""
    a = synthetic_scene(3, image_size=32, lane_change=0)
    b = synthetic_scene(4, image_size=32, lane_change=-1, n_agents=3, speed=15.0)
    return a, b


def _swap_futures(a, b):
    """``a`` with ``b``'s future (expert poses, future frames, agents after t0) and vice versa."""

    def take(dst, src):
        agents, valid, vel = dst.agents.copy(), dst.agents_valid.copy(), dst.agents_velocity.copy()
        agents[1:], valid[1:], vel[1:] = (
            src.agents[1:, : dst.num_agents],
            src.agents_valid[1:, : dst.num_agents],
            src.agents_velocity[1:, : dst.num_agents],
        )
        return dst.replace(
            future=src.future.copy(),
            future_frames=src.future_frames.copy(),
            agents=agents,
            agents_valid=valid,
            agents_velocity=vel,
            events=src.events,
        )

    return take(a, b), take(b, a)


class Spy:
    """A planner that records what it can reach; plans constant velocity."""

    privileged = False

    def __init__(self):
        self.reached: list[str] = []
        self.seen: list = []

    def plan(self, batch):
        self.seen.append(batch)
        for name in ("future", "future_frames", "reference_progress"):
            try:
                getattr(batch, name)
                self.reached.append(f"batch.{name}")
            except AttributeError:
                pass
        for obs in batch.scenes:
            for name in FUTURE_FIELDS:
                try:
                    getattr(obs, name)
                    self.reached.append(f"obs.{name}")
                except AttributeError:
                    pass
        return REFERENCE_PLANNERS["constant-velocity"]().plan(batch)


def test_planner_reaches_no_future_field():
    scenes = metric_cache(list(_pair()))
    spy = Spy()
    rows = score_planner(spy, scenes, batch_size=2, progress=False)
    assert len(rows) == 2 and spy.reached == []
    batch = spy.seen[0]
    assert all(isinstance(o, Observation) for o in batch.scenes)
    assert batch.agents.shape[1] == 1 and batch.agents_valid.shape[1] == 1  # t0 only
    obs = scenes[0].observation()
    with pytest.raises(AttributeError):
        _ = obs.future
    with pytest.raises((AttributeError, TypeError, dataclasses.FrozenInstanceError)):
        obs.future = scenes[0].future  # no attribute can be added (slots) or changed (frozen)
    with pytest.raises(ValueError):
        obs.history[0, 0] = 1.0  # arrays are read-only views
    assert scenes[0].history[0, 0] == obs.history[0, 0]  # ... of the scene's own data
    a0 = scenes[0].agents[0]
    assert scenes[0].agents_valid[0].all() and np.hypot(a0[:, 0], a0[:, 1]).max() < 80  # all observed, nearest first
    np.testing.assert_array_equal(obs.agents[0], a0[np.argsort(np.hypot(a0[:, 0], a0[:, 1]), kind="stable")])


def test_reference_planners_privilege_flags():
    assert is_privileged(REFERENCE_PLANNERS["log-replay"]())
    assert is_privileged(REFERENCE_PLANNERS["pdm-closed"]())
    assert not is_privileged(REFERENCE_PLANNERS["constant-velocity"]())
    scenes = list(_pair())
    assert isinstance(planner_batch(REFERENCE_PLANNERS["log-replay"](), scenes).scenes[0], type(scenes[0]))
    assert isinstance(planner_batch(REFERENCE_PLANNERS["constant-velocity"](), scenes).scenes[0], Observation)


class _Teachers(torch.nn.Module):
    """Frozen-teacher stand-in: tokens from the current frame's pixels."""

    def __init__(self, d: int = 8):
        super().__init__()
        self.w = torch.nn.Linear(3, d)

    def _tok(self, frames):  # (B, F, 3, h, w) -> (B, F, 4, d)
        x = frames.float().mean((3, 4)) / 255
        return self.w(x)[:, :, None].expand(-1, -1, 4, -1)

    def jepa_tokens(self, frames):
        return self._tok(frames)

    def geo_tokens(self, frames):
        return self._tok(frames) * 2


def _learned_planners(scenes):
    """A tiny Stage 2 VLM planner and a tiny HMEF planner on top of it (random weights)."""
    from coworld_rl.models import hmef as H
    from coworld_rl.models.vlm import VLMConfig, VLMPlanner, batch_prompts, build_vlm

    tiny = {**TINY_VLM, "n_geo": 2}
    vlm = build_vlm(VLMConfig(**tiny), batch_prompts(collate(observe(scenes)))).eval()
    teachers = _Teachers().eval()
    feats = H.compute_features(vlm, teachers, collate(observe(scenes)))
    head = H.HMEF(
        H.HMEFConfig(d_model=32, n_heads=4, n_layers=1, expert_layers=1, n_latents=3, mlp_ratio=2.0, steps=3),
        H.input_dims(feats),
    )
    with torch.no_grad():  # adaLN-Zero is an identity at init: perturb so the plan depends on the inputs
        for p in head.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return {"stage2-vlm": VLMPlanner(vlm), "stage3-hmef": H.HMEFPlanner(head, vlm, teachers).eval()}


def test_swapping_futures_leaves_every_unprivileged_plan_unchanged():
    a, b = _pair()
    a2, b2 = _swap_futures(a, b)
    assert not np.allclose(a.future, a2.future) and not np.array_equal(a.future_frames, a2.future_frames)
    planners = {"constant-velocity": REFERENCE_PLANNERS["constant-velocity"](), **_learned_planners([a, b])}
    for name, planner in planners.items():
        assert not is_privileged(planner)
        with torch.no_grad():
            before = planner.plan(planner_batch(planner, [a, b]))
            after = planner.plan(planner_batch(planner, [a2, b2]))
        assert torch.equal(torch.as_tensor(before), torch.as_tensor(after)), name
        assert not torch.equal(torch.as_tensor(before)[0], torch.as_tensor(before)[1]), name  # plans do depend on t0
    # the privileged log replay does see the future: the swap moves its plan
    lr = REFERENCE_PLANNERS["log-replay"]()
    assert not torch.equal(lr.plan(planner_batch(lr, [a, b])), lr.plan(planner_batch(lr, [a2, b2])))


def test_scene_observation_and_scorer_records_declare_the_same_fields():
    """Scene, Observation and the scorer's SceneArrays restate one field list (frozen and mutable
    dataclasses cannot share a base): the same names and types, so the three cannot drift apart."""
    from coworld_rl.rewards.standalone import SceneArrays
    from coworld_rl.types import Scene

    scene = {f.name: f.type for f in dataclasses.fields(Scene)}
    after_t0 = {
        "future",
        "future_frames",
        "events",
        "expert_crashed",
        "variant",
        "reference_progress",
        "cv_pdms",
        "expert_pdms",
        "split",
        "seed",
        "episode",
        "perturbation",  # a label of how the scene was made (perturbed starts), never planner input
    }
    assert {f.name: f.type for f in dataclasses.fields(Observation)} == {
        k: v for k, v in scene.items() if k not in after_t0
    }
    scorer = {f.name: f.type for f in dataclasses.fields(SceneArrays)}
    assert scorer == {k: scene[k] for k in scorer}
    assert set(Observation.ARRAY_FIELDS) == {k for k, v in scene.items() if v == "np.ndarray"} - after_t0


def test_observation_agents_are_chosen_and_ordered_at_t0_only():
    """A Scene lists every object that comes within range in 4 s, by closest approach; an
    Observation must reveal neither: it keeps the objects present in range at t0, nearest first."""
    from coworld_rl.types import AGENT_RANGE

    base = synthetic_scene(5, image_size=32, n_agents=4)
    agents = np.zeros((base.agents.shape[0], 4, 5), np.float32)
    agents[..., 3:] = (4.5, 1.8)
    agents[:, 0, :2] = (30.0, 0.0)  # in range now, drives away
    agents[:, 1, :2] = (10.0, 4.0)  # nearest now
    agents[:, 2, :2] = (AGENT_RANGE + 20, 0.0)  # beyond range now, closes in later
    agents[10:, 2, :2] = (5.0, 0.0)
    agents[:, 3, :2] = (20.0, -4.0)  # not there at t0, appears later
    valid = np.ones(agents.shape[:2], bool)
    valid[0, 3] = False
    vel = np.zeros((*agents.shape[:2], 2), np.float32)
    vel[0, :, 0] = (1.0, 2.0, 3.0, 4.0)
    o = base.replace(agents=agents, agents_valid=valid, agents_velocity=vel).observation()
    np.testing.assert_array_equal(o.agents[0, :, :2], [[10.0, 4.0], [30.0, 0.0]])
    np.testing.assert_array_equal(o.agents_velocity[0, :, 0], [2.0, 1.0])
    assert o.agents_valid.shape == (1, 2) and o.agents_valid.all()
    # the same t0 in another slot order, with other futures: the same Observation
    perm = [3, 2, 0, 1]
    agents2, vel2 = agents[:, perm].copy(), vel[:, perm].copy()
    agents2[1:, :, :2] += 7.0
    o2 = base.replace(agents=agents2, agents_valid=valid[:, perm], agents_velocity=vel2).observation()
    for name in ("agents", "agents_valid", "agents_velocity"):
        np.testing.assert_array_equal(getattr(o2, name), getattr(o, name))
