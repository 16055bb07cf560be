"""A planner's Observation owns its data and carries an opaque id (issue 31, part 1)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from coworld_rl.data import read_shard, write_shard
from coworld_rl.eval.evaluate import planner_batch, score_planner
from coworld_rl.rewards import REFERENCE_PLANNERS, metric_cache
from coworld_rl.sealed import noise_key, public_id
from coworld_rl.testing import synthetic_scenes
from coworld_rl.types import Observation


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Scenes read back from one shard: their arrays are views of the shard's stacked arrays."""
    path = tmp_path_factory.mktemp("store") / "test-00000.npz"
    write_shard(path, [s.replace(split="test") for s in synthetic_scenes(6, seed=4)], compress=False)
    return metric_cache(read_shard(path))


def _base_chain(a: np.ndarray) -> list:
    out, b = [], a.base
    while b is not None:
        out.append(b)
        b = getattr(b, "base", None)
    return out


def test_every_observation_field_is_an_own_read_only_copy(store):
    arrays = [getattr(s, n) for s in store for n in s.ARRAY_FIELDS]
    for obs in (s.observation() for s in store):
        for name in Observation.ARRAY_FIELDS:
            a = getattr(obs, name)
            assert not any(np.shares_memory(a, b) for b in arrays), name
            chain = _base_chain(a)
            assert chain and all(isinstance(b, (bytes, np.ndarray)) for b in chain), name
            assert all(len(b) == a.nbytes if isinstance(b, bytes) else b.nbytes == a.nbytes for b in chain), name
            assert not a.flags.writeable
            with pytest.raises(ValueError):
                a.flags.writeable = True


class _Honest:
    def plan(self, batch):
        return REFERENCE_PLANNERS["constant-velocity"]().plan(batch)


class _Vandal:
    """Tries to make every array writeable, then overwrites everything it can reach before planning."""

    def plan(self, batch):
        out = REFERENCE_PLANNERS["constant-velocity"]().plan(batch)
        for obs in batch.scenes:
            for name in Observation.ARRAY_FIELDS:
                a = getattr(obs, name)
                try:
                    a.flags.writeable = True
                    a[...] = 0  # pragma: no cover - numpy refuses the flag
                except ValueError:
                    pass
                for b in _base_chain(a):  # nothing behind the view is writable either
                    if isinstance(b, np.ndarray):
                        with pytest.raises(ValueError):
                            b.flags.writeable = True
        for t in batch.tensors.values():  # the batch's tensors are the planner's own to scribble on
            t.zero_() if t.dtype != torch.bool else t.fill_(False)
        return out


def test_a_planner_editing_every_array_gets_the_same_score(store):
    honest = score_planner(_Honest(), store, batch_size=3, progress=False)
    vandal = score_planner(_Vandal(), store, batch_size=3, progress=False)
    assert honest == vandal
    again = score_planner(_Honest(), store, batch_size=3, progress=False)
    assert honest == again  # and the store itself was not touched


def test_the_id_is_opaque_stable_and_seeds_noise_as_the_scene_id(store):
    for s in store:
        obs = s.observation()
        assert obs.scene_id == public_id(s.scene_id) and re.fullmatch(r"obs-[0-9a-f]{24}", obs.scene_id)
        for part in (str(s.seed), s.variant, s.scenario, f"e{s.episode}"):
            assert part not in obs.scene_id
        assert noise_key(obs.scene_id) == s.scene_id
    import hashlib
    import hmac

    sid = store[0].scene_id  # stable across runs: a keyed hash of the id, nothing process-local
    want = "obs-" + hmac.new(b"coworld-rl/observation-id/v1", sid.encode(), hashlib.sha256).hexdigest()[:24]
    assert public_id(sid) == want
    from coworld_rl.models.hmef import scene_noise

    assert torch.equal(scene_noise([public_id(sid)], 3, (8, 3)), scene_noise([sid], 3, (8, 3)))
    batch = planner_batch(_Honest(), store[:2])
    assert [o.scene_id for o in batch.scenes] == [public_id(s.scene_id) for s in store[:2]]


def test_replay_env_observations_are_fresh_and_opaque(store):
    from coworld_rl.envs.replay import SceneReplayGymEnv

    env = SceneReplayGymEnv(scenes=store)
    a, info = env.reset(seed=0, options={"scene": 1})
    b, _ = env.reset(seed=0, options={"scene": 1})
    for k in ("history", "velocity", "acceleration", "image"):
        assert a[k].flags.writeable and not np.shares_memory(a[k], b[k])
        assert not any(np.shares_memory(a[k], getattr(s, n)) for s in store for n in s.ARRAY_FIELDS)
    assert info["observation"].scene_id == public_id(store[1].scene_id)
    *_, step_info = env.step(np.zeros((8, 3), np.float32))
    assert step_info["scene_id"] == public_id(store[1].scene_id)


def test_closed_loop_observation_owns_its_arrays():
    from coworld_rl.envs.planning import PlanningEnv, to_observation
    from coworld_rl.envs.scenarios import HighwayConfig, ScenarioConfig

    sc = ScenarioConfig(highway=HighwayConfig(lanes=(2,), gap_range=(55.0, 65.0), warmup_s=1.5))
    env = PlanningEnv(family="highway", variant="plain", scenario=sc, horizon_s=1.5)
    obs, _ = env.reset(seed=10_000_003)
    o = to_observation(obs, env.observation_id())
    for name in Observation.ARRAY_FIELDS:
        a = getattr(o, name)
        assert not a.flags.writeable and not any(
            np.shares_memory(a, v) for v in obs.values() if isinstance(v, np.ndarray)
        )
    assert re.fullmatch(r"obs-[0-9a-f]{24}", o.scene_id) and "10000003" not in o.scene_id
    assert noise_key(o.scene_id).startswith("highway-plain-s10000003-t")  # the scorer side keeps the mapping
    env.close()


def test_score_takes_the_ids_planners_saw_and_the_scenes_ids(tmp_path):
    import json

    from coworld_rl.data import write_manifest
    from coworld_rl.eval.score import ScoreConfig, run

    scenes = [s.replace(split="test") for s in synthetic_scenes(3, seed=6)]
    sha = write_shard(tmp_path / "data" / "test-00000.npz", scenes)
    write_manifest(
        tmp_path / "data", {"shards": [{"file": "test-00000.npz", "split": "test", "count": 3, "sha256": sha}]}
    )
    traj = np.zeros((3, 8, 3))
    traj[:, :, 0] = np.arange(1, 9) * 2.0
    out = {}
    for kind, ids in (("internal", [s.scene_id for s in scenes]), ("opaque", [public_id(s.scene_id) for s in scenes])):
        np.savez(tmp_path / f"{kind}.npz", scene_ids=np.array(ids), trajectories=traj)
        cfg = ScoreConfig(
            data=str(tmp_path / "data"), trajectories=str(tmp_path / f"{kind}.npz"), out=str(tmp_path / kind)
        )
        run(cfg)
        out[kind] = json.loads((tmp_path / kind / "summary.json").read_text())["overall"]
    assert out["internal"] == out["opaque"]
    mixed = [scenes[0].scene_id, public_id(scenes[0].scene_id), scenes[1].scene_id]
    np.savez(tmp_path / "mixed.npz", scene_ids=np.array(mixed), trajectories=traj)
    with pytest.raises(SystemExit, match="scenes listed twice"):
        run(ScoreConfig(data=str(tmp_path / "data"), trajectories=str(tmp_path / "mixed.npz"), out=str(tmp_path / "m")))
