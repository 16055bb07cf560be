"""``coworld-rl pretrain vae``: train the Wan video VAE on scene frames (Stage 1a), then it is frozen.

Every frame of the training scenes (4 history + 8 future per scene, uint8 ``(3, h, w)``) is one
sample: frames are encoded one by one, without temporal compression (see
:mod:`coworld_rl.models.wm.model` on Wan's 1 + 4k packing). Loss: L1 + MSE reconstruction of
a posterior sample, plus a small KL to N(0, I) that keeps the latent space smooth for the DiT.

Run folder ``OUT/vae/``: config.json, metrics.jsonl, checkpoint/ (stage ``vae``; weights under
``vae.*`` plus ``vae_config.json``). The full preset starts from the pretrained Wan2.2 VAE
(``Wan-AI/Wan2.2-TI2V-5B-Diffusers``, local path or hub id) and fine-tunes it briefly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from coworld_rl.config import cli, seed_everything
from coworld_rl.data import load_scenes
from coworld_rl.models.wm import VAE_CONFIG_FILE, VAEConfig, build_vae, load_split
from coworld_rl.trainer import OptimConfig, Trainer, finished_run


@dataclass
class VAEStageConfig:
    """``coworld-rl pretrain vae``."""

    data: str = "data/tiny"
    """Data directory (manifest + shards)."""
    out: str = "runs/tiny"
    """Run folder; this job writes ``OUT/vae``."""
    vae: VAEConfig = field(default_factory=VAEConfig)
    """The VAE architecture (or pretrained source)."""
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            steps=250, batch_size=16, lr=2e-3, warmup_steps=20, log_every=10, ckpt_every=100
        )
    )
    """Optimisation (batch = frames)."""
    kl_weight: float = 1e-4
    """Weight of the KL term."""
    subset: str = "auto"
    """Training scenes: ``auto`` (challenging when listed, else all), ``all`` or ``challenging``."""
    max_scenes: int = 0
    """Use at most this many training scenes (0 = all)."""
    eval_frames: int = 128
    """Test frames for the reconstruction PSNR logged at the end."""
    threads: int = 0
    """torch threads (0 keeps torch's default)."""
    device: str = "cpu"
    """Torch device."""

    def __post_init__(self) -> None:
        if isinstance(self.vae, dict):
            self.vae = VAEConfig(**self.vae)
        if self.kl_weight < 0 or self.max_scenes < 0 or self.eval_frames < 1:
            raise ValueError(f"VAEStageConfig: kl_weight, max_scenes must be >= 0 and eval_frames >= 1, got {self}")
        if self.subset not in ("auto", "all", "challenging"):
            raise ValueError(f"VAEStageConfig.subset must be auto|all|challenging, got {self.subset!r}")


def tiny() -> VAEStageConfig:
    return VAEStageConfig()


def full() -> VAEStageConfig:
    return VAEStageConfig(
        data="data/full",
        out="runs/full",
        vae=VAEConfig(pretrained="Wan-AI/Wan2.2-TI2V-5B-Diffusers", subfolder="vae", image_size=256),
        optim=OptimConfig(steps=2000, batch_size=16, lr=2e-5, warmup_steps=100, log_every=20, ckpt_every=500),
        kl_weight=1e-6,
        device="cuda",
    )


PRESETS = {"tiny": tiny, "full": full}


class VAEModule(nn.Module):
    """Holds the VAE so its weights are saved under ``vae.*``."""

    def __init__(self, vae):
        super().__init__()
        self.vae = vae

    def loss(self, frames_u8: torch.Tensor, kl_weight: float) -> dict[str, torch.Tensor]:
        """``frames_u8 (B, 3, h, w)`` -> reconstruction + KL losses."""
        x = frames_u8.float()[:, :, None] / 127.5 - 1.0  # (B, 3, 1, h, w): one-frame clips
        post = self.vae.encode(x).latent_dist
        rec = decode_unclamped(self.vae, post.sample())
        err = rec - x
        kl = 0.5 * (post.mean**2 + post.var - 1.0 - post.logvar).mean()
        mse = (err**2).mean()
        return {
            "loss_l1": err.abs().mean(),
            "loss_mse": mse,
            "loss_kl": kl_weight * kl,
            "kl": kl,
            "psnr": 10 * torch.log10(4.0 / mse.detach().clamp_min(1e-10)),
        }


def decode_unclamped(vae, z: torch.Tensor) -> torch.Tensor:
    """``vae.decode`` of one-frame latents ``(B, C, 1, h', w')`` without its final clamp to [-1, 1].

    Training through the clamp dies on frames with saturated pixels (black off-road is exactly -1):
    once the decoder overshoots, the clamp passes no gradient. This is ``AutoencoderKLWan._decode``
    for T = 1 minus the clamp.
    """
    from diffusers.models.autoencoders.autoencoder_kl_wan import unpatchify

    if z.shape[2] != 1:
        raise ValueError(f"decode_unclamped: one-frame latents expected, got {tuple(z.shape)}")
    vae.clear_cache()
    vae._conv_idx = [0]
    out = vae.decoder(vae.post_quant_conv(z), feat_cache=vae._feat_map, feat_idx=vae._conv_idx, first_chunk=True)
    if vae.config.patch_size is not None:
        out = unpatchify(out, patch_size=vae.config.patch_size)
    vae.clear_cache()
    return out


def frames_of(scenes) -> np.ndarray:
    """``(N * (H + T), 3, h, w)`` uint8: every frame of the scenes."""
    return np.concatenate([np.concatenate([s.history_frames, s.future_frames]) for s in scenes])


def main(argv: list[str] | None = None) -> int:
    run(cli(PRESETS, argv, prog="coworld-rl pretrain vae", description=__doc__.splitlines()[0]))
    return 0


def run(cfg: VAEStageConfig) -> Path:
    """Train the VAE (or find it finished with this config); returns the run folder ``OUT/vae``."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.optim.seed)
    run_dir = Path(cfg.out) / "vae"
    if finished_run(run_dir, "vae", cfg, cfg.optim.steps):
        print(f"vae: {run_dir} is finished with this config ({cfg.optim.steps} steps); nothing to do")
        return run_dir
    train = torch.from_numpy(frames_of(load_split(cfg.data, "train", cfg.subset, cfg.max_scenes)))
    # held-out metrics on val, never test (data collected before the val split has none: no eval)
    held = load_scenes(cfg.data, "val", "all", limit=max(1, cfg.eval_frames // 12 + 1))
    val = torch.from_numpy(frames_of(held)) if held else None
    stride = 2 ** (len(cfg.vae.dim_mult) - 1) if not cfg.vae.pretrained else 1
    if train.shape[-1] % stride or train.shape[-2] % stride:
        raise ValueError(f"{cfg.data}: frames are {tuple(train.shape[-2:])}, not divisible by the VAE stride {stride}")
    module = VAEModule(build_vae(cfg.vae)).to(cfg.device)

    def batches(epoch: int):
        order = torch.randperm(len(train), generator=torch.Generator().manual_seed(cfg.optim.seed * 7 + epoch))
        for k in range(0, len(order) - cfg.optim.batch_size + 1, cfg.optim.batch_size):
            yield train[order[k : k + cfg.optim.batch_size]].to(cfg.device)

    def eval_fn() -> dict[str, float]:
        out = [module.loss(c.to(cfg.device), cfg.kl_weight) for c in val[: cfg.eval_frames].split(32)]
        return {
            "val_psnr": float(torch.stack([o["psnr"] for o in out]).mean()),
            "val_l1": float(torch.stack([o["loss_l1"] for o in out]).mean()),
        }

    trainer = Trainer(
        module,
        cfg.optim,
        run_dir,
        stage="vae",
        config=cfg,
        extra_files=lambda: {VAE_CONFIG_FILE: _vae_config_json(module.vae)},
    )
    metrics = trainer.fit(
        lambda b: module.loss(b, cfg.kl_weight),
        batches,
        eval_fn=eval_fn if val is not None else None,
        desc="pretrain vae",
    )
    print(
        f"vae: {run_dir / 'checkpoint'}  train psnr {metrics.get('psnr', float('nan')):.2f} dB, "
        f"val psnr {metrics.get('eval/val_psnr', float('nan')):.2f} dB"
    )
    return run_dir


def _vae_config_json(vae) -> bytes:
    import json

    return json.dumps(dict(vae.config), indent=2, default=list).encode()


if __name__ == "__main__":
    raise SystemExit(main())
