"""The expert-token VLM: shapes, disabled groups, padding invariance, gradients, patch layout, checkpoints."""

import numpy as np
import pytest
import torch

from coworld_rl.data import collate
from coworld_rl.models.vlm import ExpertVLM, VLMConfig, batch_prompts, build_vlm, load_planner, patchify_images
from coworld_rl.testing import TINY_VLM, synthetic_scene, synthetic_scenes

TINY = TINY_VLM


def _scenes():
    """Three scenes whose prompts tokenise to different lengths (so the batch is right-padded)."""
    a = synthetic_scene(0, image_size=32)
    b = synthetic_scene(1, image_size=32, speed=11.3, lane_change=-1)
    b = b.replace(acceleration=np.array([-1.7, 0.35], np.float32), velocity=np.array([11.3, -0.4], np.float32))
    c = synthetic_scene(2, image_size=32, speed=27.0, lane_change=1)
    return [a, b, c]


def _vlm(**kw):
    scenes = _scenes()
    return build_vlm(VLMConfig(**{**TINY, **kw}), batch_prompts(collate(scenes))), scenes


def test_expert_tokens_shapes_and_disabled_groups():
    vlm, scenes = _vlm(use_geo=False, use_dyn=False)
    tok = vlm.expert_tokens(collate(scenes))
    assert tok.sem.shape == (3, 2, 32) and tok.traj.shape == (3, 2, 32)
    assert tok.geo.shape == (3, 0, 32) and tok.dyn.shape == (3, 0, 32)  # disabled groups: zero-size
    lengths = vlm.encode_inputs(collate(scenes))["lengths"]
    assert tok.ctx.shape[:2] == tok.ctx_mask.shape and tok.ctx_mask.sum(1).tolist() == (lengths - vlm.n_expert).tolist()
    assert not hasattr(vlm, "tokens_geo") and vlm.cfg.label == "EgoT+Sem"
    assert vlm.plan(collate(scenes)).shape == (3, 8, 3)


def test_right_padded_batch_matches_per_sample_runs():
    vlm, scenes = _vlm()
    vlm.eval()
    batch = collate(scenes)
    lengths = vlm.encode_inputs(batch)["lengths"]
    assert len(set(lengths.tolist())) > 1, "test needs prompts of different lengths"
    with torch.no_grad():
        full = vlm.expert_tokens(batch)
        for i, s in enumerate(scenes):
            one = vlm.expert_tokens(collate([s]))
            for g in ("sem", "geo", "dyn", "traj"):
                assert torch.allclose(full.group(g)[i], one.group(g)[0], atol=1e-5), g
            n = int(one.ctx_mask.sum())
            assert torch.allclose(full.ctx[i, :n], one.ctx[0, :n], atol=1e-5)
            assert not full.ctx_mask[i, n:].any() and (full.ctx[i, n:] == 0).all()


def test_gradients_reach_expert_tokens_and_vision():
    vlm, scenes = _vlm()
    vlm.add_projections(d_jepa=8, d_geo=8, cond_dim=8)
    tok = vlm.expert_tokens(collate(scenes))
    loss = (
        (vlm.traj_normalised(tok) ** 2).mean()
        + vlm.sem_proj(tok.sem).pow(2).mean()
        + vlm.geo_proj(tok.geo).pow(2).mean()
        + vlm.dyn_proj(tok.dyn).pow(2).mean()
    )
    loss.backward()
    for g in ("sem", "geo", "dyn", "traj"):
        grad = getattr(vlm, f"tokens_{g}").grad
        assert grad is not None and grad.abs().sum() > 0, g
    assert vlm.qwen.visual.patch_embed.proj.weight.grad.abs().sum() > 0


def test_image_changes_expert_states():
    vlm, scenes = _vlm()
    vlm.eval()
    batch = collate(scenes)
    with torch.no_grad():
        a = vlm.expert_tokens(batch).traj
        batch.tensors["history_frames"] = torch.zeros_like(batch.tensors["history_frames"])
        b = vlm.expert_tokens(batch).traj
    assert (a - b).abs().max() > 1e-4


def test_patchify_matches_qwen2vl_pil_processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    img = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (1, 3, 64, 64), dtype=np.uint8))
    proc = Qwen2VLImageProcessorPil(patch_size=8, merge_size=2, temporal_patch_size=2)
    ref = proc(images=[img[0].numpy()], do_resize=False, return_tensors="pt", input_data_format="channels_first")
    pv, grid = patchify_images(img, 64, 8, 2, 2)
    assert torch.equal(grid, ref["image_grid_thw"])
    assert torch.allclose(pv, ref["pixel_values"].float(), atol=1e-4)


def test_checkpoint_round_trip_gives_same_plan(tmp_path):
    from coworld_rl.checkpoint import save_checkpoint

    vlm, scenes = _vlm(use_dyn=False)
    vlm.add_projections(d_jepa=8, d_geo=8, cond_dim=None)
    vlm.set_traj_stats(torch.stack([torch.from_numpy(s.future) for s in synthetic_scenes(8)]))
    state = {f"vlm.{k}": v for k, v in vlm.state_dict().items()}
    save_checkpoint(tmp_path, state_dict=state, config={}, stage="stage2", step=1, extra_files=vlm.extra_files())
    planner = load_planner(tmp_path)
    batch = collate(scenes)
    assert torch.allclose(planner.plan(batch), vlm.plan(batch), atol=1e-5)
    again = ExpertVLM.from_checkpoint(tmp_path)
    assert (
        again.sem_proj is not None and again.dyn_proj is None and not any(p.requires_grad for p in again.parameters())
    )


def test_missing_full_model_is_clear(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError, match="model_id"):
        build_vlm(VLMConfig(model_id=str(tmp_path / "no-such-qwen3-vl"), patch_size=16, image_size=64))
