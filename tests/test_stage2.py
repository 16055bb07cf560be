"""Stage 2: every enabled loss falls, the dyn branch trains the world model through H_dyn, the target
cache round-trips, and the CLI trains, checkpoints, resumes and yields a planner."""

import json

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from coworld_rl.data import collate, write_manifest, write_shard
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.models.teachers import Teachers
from coworld_rl.models.vlm import Stage2LossConfig, Stage2Model, TargetCache, VLMConfig, batch_prompts, build_vlm
from coworld_rl.testing import synthetic_scenes
from tests.test_teachers import SMALL
from tests.test_vlm import TINY


class FakeWorldModel(nn.Module):
    """The Stage 1 interface (cond_dim, encode_frames, flow_loss) at toy size."""

    cond_dim = 8

    def __init__(self):
        super().__init__()
        self.head = nn.Linear(8, 3 * 8)

    @torch.no_grad()
    def encode_frames(self, frames_u8):
        b, f = frames_u8.shape[:2]
        z = F.adaptive_avg_pool2d(frames_u8.flatten(0, 1).float() / 255, 1).view(b, f, 3)
        return z.transpose(1, 2)  # (B, C=3, F)

    def flow_loss(self, z_hist, z_fut, cond, cond_mask=None):
        pred = self.head(cond.mean(1)).view(-1, 3, 8)
        return {"loss_flow": F.mse_loss(pred, z_fut - z_fut.mean())}


def _setup(n=6, **vlm_kw):
    scenes = synthetic_scenes(n, image_size=32)
    vlm = build_vlm(VLMConfig(**{**TINY, **vlm_kw}), batch_prompts(collate(scenes)))
    vlm.set_traj_stats(torch.stack([torch.from_numpy(s.future) for s in scenes]))
    teachers = Teachers(SMALL).eval().requires_grad_(False)
    cache = TargetCache(teachers, vlm.cfg.n_tokens("sem"), vlm.cfg.n_tokens("geo"), {"t": "test"}).fill(scenes)
    wm = FakeWorldModel() if vlm.cfg.use_dyn else None
    vlm.add_projections(teachers.d_jepa, teachers.d_geo, wm.cond_dim if wm else None)
    return scenes, Stage2Model(vlm, Stage2LossConfig(), cache, wm)


def test_every_enabled_loss_falls_and_dyn_trains_world_model():
    scenes, model = _setup()
    batch = collate(scenes)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    w0 = model.world_model.head.weight.detach().clone()
    hist = []
    for _ in range(30):
        out = model.loss(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        if not hist:
            assert model.vlm.tokens_dyn.grad.abs().sum() > 0  # L_dyn reaches the dynamic tokens
            assert model.vlm.tokens_sem.grad.abs().sum() > 0 and model.vlm.tokens_geo.grad.abs().sum() > 0
        opt.step()
        hist.append({k: float(v.detach()) for k, v in out.items() if k.startswith("loss_")})
    assert set(hist[0]) == {"loss_traj", "loss_sem", "loss_geo", "loss_dyn"}
    for k in hist[0]:
        first = sum(h[k] for h in hist[:3]) / 3
        last = sum(h[k] for h in hist[-3:]) / 3
        assert last < 0.9 * first, (k, first, last)
    assert not torch.equal(w0, model.world_model.head.weight)  # the world model trains with L_dyn


def test_disabled_groups_give_no_loss_and_need_no_inputs():
    scenes = synthetic_scenes(4, image_size=32)
    vlm = build_vlm(VLMConfig(**TINY, use_sem=False, use_geo=False, use_dyn=False), batch_prompts(collate(scenes)))
    out = Stage2Model(vlm, Stage2LossConfig()).loss(collate(scenes))
    assert [k for k in out if k.startswith("loss_")] == ["loss_traj"]
    with pytest.raises(ValueError, match="teacher targets"):
        Stage2Model(build_vlm(VLMConfig(**TINY, use_dyn=False), []), Stage2LossConfig())


def test_target_cache_on_disk_round_trip(tmp_path):
    scenes = synthetic_scenes(5, image_size=32)
    teachers = Teachers(SMALL).eval()
    path = tmp_path / "targets.safetensors"
    a = TargetCache(teachers, 4, 2, {"teachers": "x"}).fill(scenes, chunk=2, path=path)
    assert path.is_file()
    b = TargetCache(None, 4, 2, {"teachers": "x"}).fill(scenes, path=path)  # loads, computes nothing
    batch = collate(scenes[:3])
    for x, y in zip(a.lookup(batch), b.lookup(batch)):
        assert x.shape[1] in (4, 2) and torch.allclose(x, y)
    sem = a.lookup(batch)[0]
    assert sem.shape == (3, 4, teachers.d_jepa)
    with pytest.raises(AttributeError):  # other meta -> not reused (recomputed, here with no teachers)
        TargetCache(None, 4, 2, {"teachers": "y"}).fill(scenes, path=path)


def _data_dir(tmp_path):
    shards = []
    for split, n, seed in (("train", 8, 1), ("val", 4, 3), ("test", 4, 2)):
        f = f"{split}-00000.npz"
        sha = write_shard(tmp_path / f, synthetic_scenes(n, seed=seed, image_size=32, split=split))
        shards.append({"file": f, "split": split, "count": n, "sha256": sha})
    write_manifest(tmp_path, {"shards": shards})
    return tmp_path


def test_cli_trains_resumes_and_gives_a_planner(tmp_path):
    from coworld_rl.pretrain.stage2 import main

    data = _data_dir(tmp_path / "data")
    out = tmp_path / "run"
    flags = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--experts",
        "EgoT",
        "--vlm.hidden-size",
        "32",
        "--vlm.num-heads",
        "2",
        "--vlm.num-kv-heads",
        "1",
        "--vlm.image-size",
        "32",
        "--vlm.n-traj",
        "2",
        "--optim.batch-size",
        "4",
        "--optim.log-every",
        "1",
        "--optim.ckpt-every",
        "2",
        "--eval-scenes",
        "4",
        "--subset",
        "all",
    ]
    assert main(flags + ["--optim.steps", "3"]) == 0
    meta = json.loads((out / "stage2" / "checkpoint" / "meta.json").read_text())
    assert meta["stage"] == "stage2" and meta["step"] == 3
    main(flags + ["--optim.steps", "5"])  # resumes from step 3
    rows = [json.loads(line) for line in (out / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss_traj" in r] == [1, 2, 3, 4, 5]
    assert any("eval/val_ade_m" in r for r in rows) and not any("test" in k for r in rows for k in r)  # held-out = val
    planner = planner_from_checkpoint(out / "stage2")
    batch = collate(synthetic_scenes(2, seed=9, image_size=32))
    assert planner.plan(batch).shape == (2, 8, 3)


def test_missing_teachers_is_a_clear_error(tmp_path):
    from coworld_rl.pretrain.stage2 import main

    with pytest.raises(SystemExit, match="needs --teachers"):
        main(["--data", str(tmp_path), "--out", str(tmp_path / "r"), "--experts", "EgoT+Geo"])


def test_table4_configurations_map_to_groups():
    from coworld_rl.pretrain.stage2 import TABLE4, Stage2Config

    labels = {name: Stage2Config(experts=name).vlm.label for name in TABLE4}
    assert labels == {
        "EgoT": "EgoT",
        "EgoT+Geo": "EgoT+Geo",
        "EgoT+Sem": "EgoT+Sem",
        "EgoT+Sem+Dyn": "EgoT+Sem+Dyn",
        "EgoT+Geo+Sem": "EgoT+Geo+Sem",
        "all": "EgoT+Geo+Sem+Dyn",
    }
    with pytest.raises(ValueError, match="experts"):
        Stage2Config(experts="EgoT+Lidar")
