"""Core contracts: scene validation, frames, shards, batching, checkpoints, CLI."""

import json
import math

import numpy as np
import pytest
import torch

from coworld_rl import frames
from coworld_rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from coworld_rl.data import collate, load_scenes, read_shard, write_manifest, write_shard
from coworld_rl.testing import synthetic_scene, synthetic_scenes
from coworld_rl.types import SceneValidationError


def test_scene_validation_names_field():
    s = synthetic_scene(0)
    with pytest.raises(SceneValidationError, match="'future'"):
        s.replace(future=np.zeros((7, 3), np.float32))
    with pytest.raises(SceneValidationError, match="'agents_valid'.*N="):
        s.replace(agents_valid=np.ones((41, s.num_agents + 1), bool))
    bad = s.history.copy()
    bad[0, 0] = np.nan
    with pytest.raises(SceneValidationError, match="'history' holds NaN"):
        s.replace(history=bad)
    with pytest.raises(SceneValidationError, match="'scenario'"):
        s.replace(scenario="parking")


def test_left_lane_change_has_negative_y():
    # highway-env: y grows to the right, lane 0 is the leftmost. Ego in lane 1 heading +x.
    origin = np.array([100.0, 4.0, 0.0])
    left_lane_point = np.array([[130.0, 0.0]])  # lane 0 centre, ahead
    ego = frames.world_to_ego_points(left_lane_point, origin)
    assert ego[0, 0] == pytest.approx(30.0) and ego[0, 1] == pytest.approx(-4.0)
    # the synthetic expert's left lane change ends at negative y and starts with a negative heading
    s = synthetic_scene(0, ego_lane=1, lane_change=-1)
    assert s.future[-1, 1] == pytest.approx(-4.0) and s.future[1, 2] < 0


def test_frame_round_trip_torch_and_numpy():
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(5, 7, 3)) * [50, 50, 3]
    origin = np.array([3.0, -2.0, 2.5])
    back = frames.ego_to_world_poses(frames.world_to_ego_poses(poses, origin), origin)
    assert np.allclose(back[..., :2], poses[..., :2])
    assert np.allclose(np.cos(back[..., 2]), np.cos(poses[..., 2]))
    t = frames.world_to_ego_poses(torch.tensor(poses), torch.tensor(origin))
    assert np.allclose(t.numpy(), frames.world_to_ego_poses(poses, origin))
    v = frames.world_to_ego_vectors(np.array([0.0, 1.0]), math.pi / 2)
    assert np.allclose(v, [1.0, 0.0])


def test_shard_round_trip_and_corruption(tmp_path):
    scenes = synthetic_scenes(6)
    sha = write_shard(tmp_path / "train-00000.npz", scenes)
    write_manifest(tmp_path, {"shards": [{"file": "train-00000.npz", "split": "train", "count": 6, "sha256": sha}]})
    back = load_scenes(tmp_path, "train")
    assert [s.scene_id for s in back] == [s.scene_id for s in scenes]
    for a, b in zip(scenes, back):
        assert a.agents.shape == b.agents.shape and np.array_equal(a.agents, b.agents)
        assert np.array_equal(a.lanes, b.lanes) and a.events == b.events
    assert load_scenes(tmp_path, "test") == []
    with pytest.raises(SceneValidationError, match="challenging"):
        load_scenes(tmp_path, "train", subset="challenging")
    data = (tmp_path / "train-00000.npz").read_bytes()
    (tmp_path / "train-00000.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneValidationError, match="train-00000.npz.*sha256"):
        load_scenes(tmp_path, "train")
    with pytest.raises(SceneValidationError, match="train-00000.npz: unreadable"):
        read_shard(tmp_path / "train-00000.npz")


def test_shard_missing_field(tmp_path):
    from coworld_rl.data import encode_shard

    arrays = encode_shard(synthetic_scenes(2))
    del arrays["lane_widths"]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(SceneValidationError, match="bad.npz.*lane_widths"):
        read_shard(tmp_path / "bad.npz")


def test_collate_pads_agents_and_lanes():
    a = synthetic_scene(0, n_agents=1, n_lanes=2, ego_lane=0)
    b = synthetic_scene(1, n_agents=4, n_lanes=4)
    batch = collate([a, b])
    assert batch.agents.shape == (2, 41, 4, 5)
    assert batch.agents_valid[0, :, 1:].sum() == 0 and batch.agents_valid[1].all()
    assert batch.lanes.shape[:2] == (2, 4) and not batch.lane_on_route[0, 2:].any()
    assert batch.image.shape == (2, 3, 32, 32) and batch.image.dtype == torch.uint8


def test_checkpoint_round_trip_and_errors(tmp_path):
    from dataclasses import dataclass

    @dataclass
    class Cfg:
        width: int = 4

    state = {"w": torch.arange(6.0).reshape(2, 3)}
    save_checkpoint(
        tmp_path / "ck",
        state_dict=state,
        config=Cfg(),
        stage="stage1",
        step=3,
        metrics={"loss": 0.5},
        trainer_state={"step": torch.tensor(3)},
    )
    ck = load_checkpoint(tmp_path / "ck", stage="stage1")
    assert torch.equal(ck.state_dict["w"], state["w"]) and ck.config == {"width": 4} and ck.meta["step"] == 3
    assert int(ck.trainer_state()["step"]) == 3
    # overwrite keeps a single complete folder
    save_checkpoint(tmp_path / "ck", state_dict=state, config=Cfg(), stage="stage1", step=4)
    assert json.loads((tmp_path / "ck" / "meta.json").read_text())["step"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    with pytest.raises(CheckpointError, match="expected one of"):
        load_checkpoint(tmp_path / "ck", stage="stage2")
    (tmp_path / "ck" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors is missing"):
        load_checkpoint(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")


def test_cli_lists_commands(capsys):
    from coworld_rl.cli import main

    assert main([]) == 0
    assert "pretrain stage3" in capsys.readouterr().out
    assert main(["no-such-command"]) == 2
