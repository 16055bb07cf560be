"""Frozen teachers: geometry rasters in the right place, pooling, JEPA/geometry losses fall, round trip."""

import numpy as np
import pytest
import torch

from coworld_rl.checkpoint import save_checkpoint
from coworld_rl.data import collate
from coworld_rl.models.teachers import (
    GeoConfig,
    JEPAConfig,
    Teachers,
    TeachersConfig,
    build_vjepa2,
    geometry_targets,
    pool_tokens,
    rasterize_geometry,
)
from coworld_rl.testing import synthetic_scene, synthetic_scenes

SMALL = TeachersConfig(
    jepa=JEPAConfig(image_size=32, patch_size=8, hidden_size=32, num_layers=1, pred_hidden_size=32, pred_num_layers=1),
    geo=GeoConfig(image_size=32, width=8, feature_dim=16, raster_size=8, view_metres=64.0),
)


def test_raster_places_lane_and_agent_in_ego_view():
    cfg = GeoConfig(image_size=64, raster_size=16, view_metres=64.0)
    xs = torch.arange(-50.0, 150.0, 2.0)
    lanes = torch.stack([torch.stack([xs, torch.full_like(xs, y)], -1) for y in (0.0, 4.0)])[
        None
    ]  # ego lane + right lane
    valid = torch.ones(lanes.shape[:3], dtype=torch.bool)
    widths = torch.full(lanes.shape[:3], 4.0)
    agents = torch.tensor([[[[12.0, 4.0, 0.0, 5.0, 2.0]]]])  # 12 m ahead, one lane to the right (+y)
    poses = torch.zeros(1, 1, 3)
    r = rasterize_geometry(lanes, valid, widths, agents, torch.ones(1, 1, 1, dtype=torch.bool), poses, cfg)[0, 0]
    row_agent, col_agent = int(16 / 2 - 12 / 4), int(16 / 2 + 4 / 4)  # +x up the image, +y right
    assert r[2, row_agent, col_agent] == 1 and r[2].sum() <= 6
    assert r[0, 8, 8] == 1 and r[0, 8, 0] == 0  # ego position is drivable, 28 m to the left is not
    assert r[4, row_agent, col_agent] < 0.2 and r[4, 15, 0] == 1  # distance to the agent, clipped far away
    # a frame seen from a pose 12 m ahead puts the agent at the image centre row
    r2 = rasterize_geometry(
        lanes, valid, widths, agents, torch.ones(1, 1, 1, dtype=torch.bool), torch.tensor([[[12.0, 0.0, 0.0]]]), cfg
    )[0, 0]
    assert r2[2, 7:9, col_agent].max() == 1


def test_raster_skips_far_lanes_without_changing_a_pixel():
    """The rasteriser keeps only the segments near a frame's view; lanes hundreds of metres away, a
    curved lane crossing the view and two scenes of different lane counts in one batch give the
    rasters of the views alone (each scene rasterised with its near lanes only)."""
    cfg = GeoConfig(image_size=64, raster_size=16, view_metres=64.0)
    xs = torch.arange(-60.0, 60.0, 2.0)
    ang = torch.linspace(0, 3.14, xs.numel())
    near = [
        torch.stack([xs, torch.full_like(xs, 0.0)], -1),
        torch.stack([30 * ang.cos(), 30 * ang.sin() - 10], -1),
        torch.stack([xs - 30, xs + 30], -1),
    ]  # y = x + 60: 42 m from the first centre, through its corner pixel
    far = [torch.stack([xs + 400.0, torch.full_like(xs, y)], -1) for y in (0.0, 4.0, 8.0)]
    agents = torch.tensor([[[12.0, 4.0, 0.0, 5.0, 2.0]]]).expand(1, 3, 1, 5)
    poses = torch.tensor([[[0.0, 0.0, 0.0], [20.0, 2.0, 0.3], [40.0, -3.0, -0.2]]])
    ok = torch.ones(1, 3, 1, dtype=torch.bool)

    def raster(lanes):
        lanes = torch.stack(lanes)[None]
        widths = torch.full(lanes.shape[:3], 3.5)
        return rasterize_geometry(lanes, torch.ones(lanes.shape[:3], dtype=torch.bool), widths, agents, ok, poses, cfg)

    alone = raster(near)
    assert alone[0, :, 0].sum() > 0 and alone[0, :, 1].sum() > 0  # drivable and boundary pixels in every frame
    assert alone[0, 0, 0, 15, 15] == 1 and alone[0, 0, 3, 15, 15] < 0.1  # the corner pixel (x -30, y 30 m) is on a lane
    assert torch.equal(raster(near + far), alone)
    assert torch.equal(raster(far)[0, :, 3], torch.ones(3, 16, 16))  # nothing in view: the lane distance is clipped
    assert raster(far)[0, :, :2].sum() == 0
    # a batch whose scenes keep different counts: each scene as if alone
    lanes = torch.stack([torch.stack(near + far), torch.stack(far + far)])
    widths = torch.full(lanes.shape[:3], 3.5)
    both = rasterize_geometry(
        lanes,
        torch.ones(lanes.shape[:3], dtype=torch.bool),
        widths,
        agents.expand(2, 3, 1, 5),
        ok.expand(2, 3, 1),
        poses.expand(2, 3, 3),
        cfg,
    )
    assert torch.equal(both[:1], alone) and torch.equal(both[1:], raster(far))


def test_pool_tokens_time_ordered_and_zero_size():
    feats = torch.arange(2 * 4 * 3 * 1, dtype=torch.float32).reshape(2, 4, 3, 1)
    pooled = pool_tokens(feats, 4)
    assert pooled.shape == (2, 4, 1)
    assert torch.allclose(pooled[:, :, 0], feats.mean(2)[:, :, 0])  # n = F -> per-frame means
    assert pool_tokens(feats, 2).shape == (2, 2, 1) and pool_tokens(feats, 0).shape == (2, 0, 1)


def test_teacher_losses_fall_and_checkpoint_round_trip(tmp_path):
    scenes = synthetic_scenes(4, image_size=32)
    batch = collate(scenes)
    model = Teachers(SMALL)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    _, rasters = geometry_targets(batch, SMALL.geo)
    first = last = None
    for _ in range(25):
        out = model.loss(batch, generator=gen, rasters=rasters)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        opt.step()
        vals = {k: float(v.detach()) for k, v in out.items() if k.startswith("loss_")}
        first = first or vals
        last = vals
    for k in first:
        assert last[k] < first[k], (k, first[k], last[k])
    # the EMA target moved away from its initial copy
    assert any(
        not torch.equal(a, b) for a, b in zip(model.jepa.target.parameters(), model.jepa.model.encoder.parameters())
    )
    save_checkpoint(tmp_path, state_dict=model.state_dict(), config={"teachers": SMALL}, stage="teachers", step=1)
    loaded = Teachers.from_checkpoint(tmp_path)
    frames = batch.future_frames
    j, g = loaded.jepa_tokens(frames), loaded.geo_tokens(frames)
    assert j.shape == (4, 8, 16, 32) and g.shape == (4, 8, 16, 16) and not j.requires_grad
    model.eval()
    assert torch.allclose(j, model.jepa_tokens(frames), atol=1e-6) and torch.allclose(
        g, model.geo_tokens(frames), atol=1e-6
    )


def test_geometry_targets_cover_current_and_future_frames():
    batch = collate([synthetic_scene(3, image_size=32, lane_change=1)])
    frames, r = geometry_targets(batch, SMALL.geo)
    assert frames.shape == (1, 9, 3, 32, 32) and r.shape == (1, 9, 5, 8, 8)
    assert np.isfinite(r.numpy()).all() and 0 <= r.min() and r.max() <= 1


def test_full_preset_missing_weights_is_clear(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError, match="jepa_model"):
        build_vjepa2(JEPAConfig(jepa_model=str(tmp_path / "no-such-vjepa2")))
