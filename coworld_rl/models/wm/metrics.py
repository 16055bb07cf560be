"""Test-split metrics of the world model: FD-VAE, PSNR and SSIM per future step, with true and
swapped prompts.

* **FD-VAE** - a Fréchet distance between the distributions of predicted and ground-truth clips,
  on features of *our own frozen Wan VAE encoder*. As in video-prediction FVD practice, a clip is
  the whole sequence, context included: the 4 ground-truth history frames followed by the 8 future
  frames (predicted or ground truth), so the metric sees whether a future fits its past. The
  frames are re-encoded, the normalised latents ``(C, 12, h', w')`` are average-pooled to
  ``(C, 3, 2, 2)`` (history / +0.5–2 s / +2.5–4 s × image quadrants, so lateral motion shows) and
  flattened. ``fd_vae_future`` is the same on the 8 future frames alone, pooled to ``(C, 2, 2, 2)``.
  It is **not I3D-FVD** (no I3D weights here); compare values only within one VAE.
* **PSNR / SSIM** - per future step, frames in [0, 1]; SSIM with an 11×11 Gaussian window (σ 1.5).
* **Swapped** - the same with each scene's command and trajectory taken from another test scene
  (one with a different command where possible), same noise: shows the condition matters.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from coworld_rl.models.wm.data import clip_frames
from coworld_rl.models.wm.text import TextEncoder, scene_prompt
from coworld_rl.types import Scene

FD_POOL = (3, 2, 2)
"""(time, height, width) pooling of the FD-VAE features of a 12-frame clip (history + future)."""
FD_POOL_FUTURE = (2, 2, 2)
"""The same for the 8 future frames alone."""


def psnr(pred: Tensor, target: Tensor) -> Tensor:
    """Per-image PSNR (dB) over the last three dims; images in [0, 1]."""
    mse = ((pred - target) ** 2).flatten(-3).mean(-1).clamp_min(1e-10)
    return 10 * torch.log10(1.0 / mse)


def ssim(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-image SSIM of ``(..., 3, h, w)`` images in [0, 1] (Gaussian window, mean over channels)."""
    lead = pred.shape[:-3]
    c = pred.shape[-3]
    x = pred.reshape(-1, c, *pred.shape[-2:]).float()
    y = target.reshape(-1, c, *target.shape[-2:]).float()
    g = torch.exp(-((torch.arange(window) - window // 2) ** 2) / (2 * sigma**2))
    g = g / g.sum()
    k = (g[:, None] * g[None, :]).expand(c, 1, window, window).to(x)
    blur = lambda a: F.conv2d(a, k, groups=c)  # noqa: E731 - valid-mode local means
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return s.flatten(1).mean(1).reshape(lead)


def frechet_distance(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> float:
    """Fréchet distance between Gaussians fitted to feature rows ``a (N, d)`` and ``b (M, d)``."""
    from scipy import linalg

    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all():
        off = np.eye(s1.shape[0]) * eps
        covmean = linalg.sqrtm((s1 + off) @ (s2 + off))
    covmean = np.real(covmean)
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def fd_features(wm, frames01: Tensor, pool: tuple[int, int, int] = FD_POOL, batch_size: int = 32) -> np.ndarray:
    """``(B, F, 3, h, w)`` frames in [0, 1] -> ``(B, C * prod(pool))`` frozen-VAE features."""
    u8 = (frames01 * 255).round().clamp(0, 255).to(torch.uint8)
    z = torch.cat([wm.encode_frames(u8[k : k + batch_size]).cpu() for k in range(0, len(u8), batch_size)])
    return F.adaptive_avg_pool3d(z, pool).flatten(1).double().numpy()


def swap_partners(scenes: Sequence[Scene]) -> list[int]:
    """For scene i, the next scene (cyclically) whose command differs; the next scene if none does."""
    n = len(scenes)
    out = []
    for i in range(n):
        j = next((k % n for k in range(i + 1, i + n) if scenes[k % n].command != scenes[i].command), (i + 1) % n)
        out.append(j)
    return out


@torch.no_grad()
def predict(
    wm,
    scenes: Sequence[Scene],
    text: TextEncoder,
    swapped: bool = False,
    steps: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
) -> tuple[Tensor, Tensor]:
    """``(pred (B, T, 3, h, w), gt (B, T, 3, h, w))`` frames in [0, 1] for ``scenes``.

    The noise comes from ``seed`` per batch, so true and swapped runs share it.
    """
    partners = swap_partners(scenes) if swapped else None
    preds, gts = [], []
    for k in range(0, len(scenes), batch_size):
        part = scenes[k : k + batch_size]
        prompts = [scene_prompt(s, scenes[partners[k + i]] if swapped else None) for i, s in enumerate(part)]
        cond, mask = text.encode(prompts)
        frames = torch.from_numpy(clip_frames(part))
        z_hist = wm.encode_frames(frames[:, : wm.cfg.n_hist])
        dev = z_hist.device
        z = wm.sample(
            z_hist, cond.to(dev), mask.to(dev), steps=steps, generator=torch.Generator(dev).manual_seed(seed + k)
        )
        preds.append(wm.decode_latents(z).cpu())
        gts.append(frames[:, wm.cfg.n_hist :].float() / 255.0)
    return torch.cat(preds), torch.cat(gts)


def frame_metrics(pred: Tensor, gt: Tensor) -> dict[str, list[float] | float]:
    p, s = psnr(pred, gt), ssim(pred, gt)  # (B, T)
    return {
        "psnr": float(p.mean()),
        "ssim": float(s.mean()),
        "psnr_per_step": [round(float(v), 4) for v in p.mean(0)],
        "ssim_per_step": [round(float(v), 4) for v in s.mean(0)],
    }


@torch.no_grad()
def evaluate_world_model(
    wm, scenes: Sequence[Scene], text: TextEncoder, steps: int | None = None, batch_size: int = 32, seed: int = 0
) -> dict:
    """The full metric set of the module doc on ``scenes`` (a test split)."""
    wm.eval()
    pred, gt = predict(wm, scenes, text, False, steps, batch_size, seed)
    pred_sw, _ = predict(wm, scenes, text, True, steps, batch_size, seed)
    hist = torch.from_numpy(np.stack([s.history_frames for s in scenes])).float() / 255.0

    ref_clip, ref_fut = fd_features(wm, torch.cat([hist, gt], 1)), fd_features(wm, gt, FD_POOL_FUTURE)

    def fd(fut: Tensor) -> tuple[float, float]:
        """(clip FD, future-only FD) of predicted futures ``fut (B, T, 3, h, w)`` against the GT."""
        return (
            frechet_distance(fd_features(wm, torch.cat([hist, fut], 1)), ref_clip),
            frechet_distance(fd_features(wm, fut, FD_POOL_FUTURE), ref_fut),
        )

    # references: the VAE's own reconstruction (upper bound) and "the last history frame forever"
    recon = torch.cat(
        [
            wm.decode_latents(wm.encode_frames((gt[k : k + batch_size] * 255).round().to(torch.uint8)))
            for k in range(0, len(gt), batch_size)
        ]
    )
    last = torch.from_numpy(np.stack([s.history_frames[-1] for s in scenes])).float() / 255.0
    copy_last = last[:, None].expand_as(gt)
    fds = {
        name: fd(x) for name, x in (("", pred), ("_swapped", pred_sw), ("_vae_recon", recon), ("_copy_last", copy_last))
    }
    out = {
        "n_scenes": len(scenes),
        "sample_steps": steps or wm.cfg.sample_steps,
        "guidance": wm.cfg.guidance,
        **{f"fd_vae{name}": v[0] for name, v in fds.items()},
        **{f"fd_vae_future{name}": v[1] for name, v in fds.items()},
        "true": frame_metrics(pred, gt),
        "swapped": frame_metrics(pred_sw, gt),
        "vae_recon": frame_metrics(recon, gt),
        "copy_last": frame_metrics(copy_last, gt),
        "fd_features": f"frozen Wan VAE encoder (ours); clip = 4 GT history + 8 future frames, latents pooled to "
        f"(C,{FD_POOL[0]},{FD_POOL[1]},{FD_POOL[2]}); fd_vae_future: future frames only, "
        f"(C,{FD_POOL_FUTURE[0]},{FD_POOL_FUTURE[1]},{FD_POOL_FUTURE[2]}); not I3D-FVD",
    }
    return out
