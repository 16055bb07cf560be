"""Perturbed starts with expert relabelling (coworld_rl.envs.perturb)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coworld_rl.data import read_shard
from coworld_rl.envs import collect as C
from coworld_rl.envs.cutting import STEP, CutConfig, SceneCutter
from coworld_rl.envs.perturb import (
    PerturbConfig,
    cut_episode_perturbed,
    displace_ego,
    draw,
    fork_episode,
    run_fork,
)
from coworld_rl.envs.render import RenderConfig
from coworld_rl.envs.scenarios import Episode, run_episode
from coworld_rl.frames import ego_to_world_poses, world_to_ego_poses
from coworld_rl.types import T_PLAN

CUT = CutConfig(render=RenderConfig(image_size=32))


@pytest.mark.parametrize(
    "family,variant,seed", [("highway", "cut_in", 4), ("intersection", "left", 5), ("roundabout", "right", 6)]
)
def test_unperturbed_fork_reproduces_the_log_bit_for_bit(family, variant, seed):
    """A fork of the live episode (copied road, re-bound scripted hooks and spawns) runs on exactly as
    the episode itself did: the 4 s after the fork equal the log's rows."""
    log = run_episode(family, variant, seed)
    k = 60
    ep = Episode(family, variant, seed)
    for _ in range(k):
        ep.record()
        ep.advance()
    ep.record()
    roll = run_fork(fork_episode(ep))
    v = roll["pose"].shape[1]
    assert roll["pose"].shape[0] == 41
    np.testing.assert_array_equal(np.isnan(roll["pose"]), np.isnan(log.pose[k : k + 41, :v]))
    np.testing.assert_array_equal(np.nan_to_num(roll["pose"]), np.nan_to_num(log.pose[k : k + 41, :v]))
    np.testing.assert_array_equal(roll["speed"], log.speed[k : k + 41, :v])
    # the original episode is untouched by its fork: it goes on as logged
    ep.advance()
    ep.record()
    assert np.array_equal(np.asarray([*ep.ego.position, ep.ego.heading]), log.pose[k + 1, 0])


def test_draw_respects_the_bounds_and_the_rate():
    cfg = PerturbConfig(p=0.5)
    got = [draw(cfg, s, k) for s in range(40) for k in range(0, 200, 5)]
    hit = np.array([d for d in got if d is not None])
    assert 0.42 < len(hit) / len(got) < 0.58
    assert (np.abs(hit) <= cfg.bounds + 1e-12).all()
    assert (np.abs(hit).max(0) > 0.9 * cfg.bounds).all()  # the bounds are reached, not a narrower box
    assert draw(PerturbConfig(p=0.0), 3, 40) is None
    assert np.array_equal(draw(cfg, 3, 45), draw(cfg, 3, 45))  # seeded by (seed, tick)
    with pytest.raises(ValueError, match="PerturbConfig.heading"):
        PerturbConfig(p=0.5, heading=3.0)
    with pytest.raises(ValueError, match="PerturbConfig.p"):
        PerturbConfig(p=1.5)


def _expert_from(family, variant, seed, k, delta):
    """Independent label: replay from scratch, displace the live ego at tick k, drive on 4 s (no fork)."""
    ep = Episode(family, variant, seed)
    for _ in range(k):
        ep.record()
        ep.advance()
    displace_ego(ep, delta)
    origin = np.array([*ep.ego.position, ep.ego.heading])
    poses = []
    for i in range(1, T_PLAN * STEP + 1):
        ep.advance()
        if i % STEP == 0:
            poses.append((*ep.ego.position, ep.ego.heading))
    return origin, world_to_ego_poses(np.asarray(poses), origin)


@pytest.mark.parametrize("family,variant,seed", [("highway", "braking_leader", 3), ("roundabout", "left", 2)])
def test_perturbed_scene_is_the_experts_plan_from_the_perturbed_pose(family, variant, seed):
    log = run_episode(family, variant, seed)
    cfg = PerturbConfig(p=1.0)
    scenes, _ = cut_episode_perturbed(log, CUT, "train", 0, cfg)
    cutter = SceneCutter(log, CUT, "train", 0)
    ticks = cutter.scene_ticks()
    assert len(scenes) == len(ticks) and all(s.perturbed for k, s in zip(ticks, scenes) if k > 15)
    for k, s in list(zip(ticks, scenes))[-3:]:
        delta = np.asarray(s.perturbation)
        assert np.array_equal(delta, draw(cfg, seed, k))
        assert (np.abs(delta) <= cfg.bounds).all()
        orig = cutter.scene(k)
        assert s.scene_id == orig.scene_id + "-p"
        # t0 is the perturbed pose: the (unchanged) traffic at t0, seen from the displaced ego
        p_world = ego_to_world_poses(delta[None, :3], log.pose[k, 0])[0]
        a0 = orig.agents_valid[0]
        if a0.any():
            world = ego_to_world_poses(orig.agents[0, a0, :3].astype(float), log.pose[k, 0])
            seen = world_to_ego_poses(world, p_world)
            ids_match = np.abs(s.agents[0, s.agents_valid[0], :2][:, None] - seen[None, :, :2]).sum(-1).min(1)
            assert ids_match.max() < 1e-3
        # ground truth = the expert's plan driven from the perturbed state (independent replay, no fork)
        origin, label = _expert_from(family, variant, seed, k, delta)
        np.testing.assert_allclose(origin[:2], p_world[:2], atol=1e-9)
        np.testing.assert_allclose(s.future, label, atol=1e-4)  # float32 storage
        # history moved rigidly with the t0 pose, speed-scaled; speed perturbed by the same factor
        np.testing.assert_allclose(s.history[:, :2], orig.history[:, :2] * (1 + delta[3]), atol=1e-4)
        np.testing.assert_allclose(s.history[:, 2], orig.history[:, 2], atol=1e-5)
        assert s.speed == pytest.approx(orig.speed * (1 + delta[3]), rel=1e-5)
        assert s.yaw_rate == pytest.approx(orig.yaw_rate, abs=1e-9)
        assert not np.array_equal(s.image, orig.image)  # re-rendered at the displaced pose
        assert not np.array_equal(s.future, orig.future)


def test_zero_history_mode_writes_a_still_past():
    log = run_episode("highway", "cut_in", 4)
    scenes, _ = cut_episode_perturbed(log, CUT, "train", 0, PerturbConfig(p=1.0, history_mode="zero"))
    s = [x for x in scenes if x.perturbed][-1]
    assert np.abs(s.history).max() == 0.0 and s.yaw_rate == 0.0 and s.acceleration[0] == 0.0


def _shard(tmp_path, name, **kw):
    cfg = C.CollectConfig(
        out=tmp_path / name,
        workers=0,
        filter=False,
        progress=False,
        episodes_per_shard=2,
        mix={"highway/cut_in": 1.0},
        cut=CUT,
        **kw,
    )
    entry = C.make_shard(cfg, "train", 0)
    return cfg, entry


def test_p0_shards_are_bit_identical_and_never_touch_the_perturbation_path(tmp_path, monkeypatch):
    cfg_a, a = _shard(tmp_path, "a")
    monkeypatch.setattr(C, "cut_episode_perturbed", lambda *a, **k: pytest.fail("p=0 must not perturb"))
    cfg_b, b = _shard(tmp_path, "b", perturb=PerturbConfig(p=0.0, heading=0.2))
    assert a["sha256"] == b["sha256"] and "perturbed" not in a and "perturbed" not in b
    assert (tmp_path / "a" / a["file"]).read_bytes() == (tmp_path / "b" / b["file"]).read_bytes()
    assert "perturb" not in cfg_a.fingerprint() and cfg_a.fingerprint() == cfg_b.fingerprint()
    assert all(not s.perturbed and "perturbation" not in s.scalars() for s in read_shard(tmp_path / "a" / a["file"]))


def test_perturbed_shard_stores_which_scenes_are_perturbed(tmp_path):
    cfg, e = _shard(tmp_path, "p", perturb=PerturbConfig(p=0.5))
    scenes = read_shard(tmp_path / "p" / e["file"], e["sha256"])
    flags = [s.perturbed for s in scenes]
    assert e["perturbed"] == sum(flags) and 0 < sum(flags) < len(flags)
    assert "perturb" in cfg.fingerprint()
    m = C.build_manifest(cfg, {"train": {0: e}, "val": {}, "test": {}}, complete=False)
    assert m["perturbed"] == {"train": sum(flags), "val": 0, "test": 0}
    plain = C.build_manifest(C.CollectConfig(filter=False), {"train": {0: e}, "val": {}, "test": {}}, False)
    assert "perturbed" not in plain
    # val is not perturbed by default
    assert not dataclasses.replace(cfg.perturb).applies("val")


def test_the_label_from_a_displaced_start_recovers_instead_of_copying_the_drift():
    """The point of relabelling: displaced 0.75 m right and turned 0.2 rad right of its lane, the
    expert's 4 s plan steers back towards the lane line it left (a copycat label would keep y and psi)."""
    from coworld_rl.envs.perturb import perturbed_scene, relabel_rollouts

    log = run_episode("highway", "plain", 11)
    cutter = SceneCutter(log, CUT, "train", 0)
    k = cutter.scene_ticks()[2]
    delta = np.array([0.0, 0.75, 0.2, 0.0])
    s, _ = perturbed_scene(cutter, k, delta, relabel_rollouts(log, {k: delta})[k])
    x_end, y_end, psi_end = s.future[-1]
    back_on_line = -0.75 - x_end * np.tan(0.2)  # where the old lane line lies in the displaced frame
    assert y_end < 0.5 * back_on_line and psi_end < -0.1
