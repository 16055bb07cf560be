"""Stage 1: the action-conditioned predictive world model (paper §3.2, appendix A.1).

A frozen Wan 2.x video VAE (diffusers ``AutoencoderKLWan``) maps frames to latents; a Wan DiT
(diffusers ``WanTransformer3DModel``) learns ``p(z_f | z_h, c)`` by flow matching on the future
segment only::

    z = [z_h, z_f]                       history latents (4 frames) + future latents (8 frames)
    z̃_f = (1 - σ) z_f + σ ε,  v = ε - z_f    σ ~ logit-normal, ε ~ N(0, I)
    DiT input [z_h, z̃_f], per-token timestep: 0 on history tokens, 1000 σ on future tokens
    L_flow = || DiT([z_h, z̃_f], c, t)_f - v ||²   (future tokens only)

**Wan's temporal packing.** Wan's causal VAE packs ``1 + 4k`` frames into ``1 + k`` latent frames
(the first frame alone, then chunks of 4). Our clips are 4 history + 8 future frames at 2 Hz, so
a 4× temporal stride would mix history and future frames into one latent frame (breaking "loss on
the future only") and leave 12 frames off the 1 + 4k grid. We therefore encode **every frame on its
own** (a T=1 clip, i.e. Wan's first-chunk path, no temporal compression): ``F`` frames give ``F``
latent frames, z_h and z_f are cleanly separated, and history / future can be encoded
separately. The DiT still models time jointly through its 3-D RoPE over (frame, h, w).

**Latent normaliser.** ``latent_mean`` / ``latent_std`` (per channel, buffers saved with the
weights) are estimated from the training frames when Stage 1 starts; every latent this module
returns or takes is normalised.

**Condition.** ``cond (B, Lc, cond_dim)`` is any token sequence: MiniLM per-token states of the
structured prompt in Stage 1, the projected ``H_dyn`` in Stage 2. ``cond_mask (B, Lc)`` (True =
real token) is honoured in cross-attention through a masked attention processor installed on
every block (diffusers' Wan block passes no mask). Gradients flow back into ``cond``.

Shapes: ``B`` batch, ``C`` latent channels, ``F`` frames (H=4 history, T=8 future), ``h', w'``
latent size = frame size / VAE spatial stride.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from coworld_rl.checkpoint import CheckpointError, find_checkpoint, load_checkpoint
from coworld_rl.types import H_HIST, T_PLAN

VAE_CONFIG_FILE = "vae_config.json"
DIT_CONFIG_FILE = "dit_config.json"


# ------------------------------------------------------------------------------------ configs
@dataclass
class VAEConfig:
    """The Wan video VAE: a tiny ``AutoencoderKLWan`` built from this config, or a pretrained one."""

    pretrained: str = ""
    """Local folder or hub id of a pretrained Wan VAE (e.g. ``Wan-AI/Wan2.2-TI2V-5B-Diffusers``); ``""`` builds from
    the fields below."""
    subfolder: str = "vae"
    """Subfolder of ``pretrained`` holding the VAE (``""`` for a bare VAE folder)."""
    base_dim: int = 8
    """Encoder base channels."""
    z_dim: int = 8
    """Latent channels C."""
    dim_mult: tuple[int, ...] = (1, 2, 2, 2)
    """Channel multipliers; the spatial stride is 2 ** (len - 1)."""
    num_res_blocks: int = 1
    """Residual blocks per level."""
    image_size: int = 64
    """Frame height = width the VAE is trained on (must be divisible by the spatial stride)."""

    def __post_init__(self) -> None:
        self.dim_mult = tuple(int(d) for d in self.dim_mult)
        if not self.pretrained:
            if min(self.base_dim, self.z_dim, self.num_res_blocks) < 1 or len(self.dim_mult) < 2:
                raise ValueError(
                    f"VAEConfig: base_dim, z_dim, num_res_blocks must be >= 1 and dim_mult have >= 2 levels, got {self}"
                )
            if self.image_size % self.spatial_stride:
                raise ValueError(
                    f"VAEConfig.image_size {self.image_size} is not divisible by the spatial stride "
                    f"{self.spatial_stride}"
                )

    @property
    def spatial_stride(self) -> int:
        return 2 ** (len(self.dim_mult) - 1)


@dataclass
class DiTConfig:
    """The Wan DiT (``WanTransformer3DModel``) size; in/out channels follow the VAE."""

    pretrained: str = ""
    """Local folder or hub id of a pretrained Wan DiT (``transformer`` subfolder); ``""`` builds from the fields
    below."""
    num_heads: int = 4
    """Attention heads."""
    head_dim: int = 32
    """Channels per head (hidden = heads * head_dim)."""
    ffn_dim: int = 256
    """Feed-forward width."""
    num_layers: int = 3
    """Transformer blocks."""
    patch: tuple[int, int] = (2, 2)
    """Spatial patch (h, w) of the latent; the temporal patch is 1 (one token frame per latent frame)."""
    freq_dim: int = 64
    """Sinusoidal timestep embedding width."""

    def __post_init__(self) -> None:
        self.patch = tuple(int(p) for p in self.patch)
        if len(self.patch) != 2 or min(self.patch) < 1:
            raise ValueError(f"DiTConfig.patch must be two positive ints, got {self.patch}")
        if min(self.num_heads, self.head_dim, self.ffn_dim, self.num_layers) < 1:
            raise ValueError(f"DiTConfig sizes must be >= 1, got {self}")
        if self.head_dim % 2:
            raise ValueError(f"DiTConfig.head_dim must be even (RoPE), got {self.head_dim}")


@dataclass
class WorldModelConfig:
    """The whole world model: VAE, DiT, condition width and the flow-matching settings."""

    vae: VAEConfig = field(default_factory=VAEConfig)
    """The frozen video VAE."""
    dit: DiTConfig = field(default_factory=DiTConfig)
    """The flow-matching DiT."""
    cond_dim: int = 384
    """Width of the condition tokens (MiniLM hidden size in Stage 1)."""
    n_hist: int = H_HIST
    """History frames (context, noise-free)."""
    n_fut: int = T_PLAN
    """Future frames (predicted)."""
    sigma_logit_mean: float = 0.0
    """Training σ = sigmoid(N(mean, std)) (logit-normal, as SD3)."""
    sigma_logit_std: float = 1.0
    """Std of the logit-normal σ."""
    sample_steps: int = 20
    """Euler steps of :meth:`WorldModel.sample` by default."""
    cond_drop: float = 0.1
    """Training probability of replacing a sample's condition by the null condition (one zero token), for CFG."""
    guidance: float = 3.0
    """Classifier-free guidance scale of :meth:`WorldModel.sample` (1 = plain conditional sampling)."""
    sample_shift: float = 1.0
    """Time shift of the sampling schedule σ' = sσ / (1 + (s - 1)σ) (1 = linear)."""

    def __post_init__(self) -> None:
        if isinstance(self.vae, dict):
            self.vae = VAEConfig(**self.vae)
        if isinstance(self.dit, dict):
            self.dit = DiTConfig(**self.dit)
        if self.cond_dim < 1 or self.n_hist < 1 or self.n_fut < 1 or self.sample_steps < 1:
            raise ValueError(f"WorldModelConfig: cond_dim, n_hist, n_fut, sample_steps must be >= 1, got {self}")
        if not 0 <= self.cond_drop < 1 or self.guidance < 0:
            raise ValueError(
                f"WorldModelConfig: cond_drop must be in [0, 1) and guidance >= 0, got {self.cond_drop}, "
                f"{self.guidance}"
            )
        if self.sigma_logit_std <= 0 or self.sample_shift <= 0:
            raise ValueError("WorldModelConfig: sigma_logit_std and sample_shift must be > 0")


# ------------------------------------------------------------------------------------ builders
def build_vae(cfg: VAEConfig):
    """A fresh tiny ``AutoencoderKLWan``, or the pretrained one (clear error when unavailable)."""
    from diffusers import AutoencoderKLWan

    if cfg.pretrained:
        try:
            return AutoencoderKLWan.from_pretrained(cfg.pretrained, subfolder=cfg.subfolder or None)
        except (OSError, ValueError) as e:
            raise FileNotFoundError(
                f"VAEConfig.pretrained={cfg.pretrained!r} (subfolder {cfg.subfolder!r}): cannot load a Wan VAE there "
                f"(give a local folder, or a hub id that is cached / reachable): {e}"
            ) from e
    n = len(cfg.dim_mult) - 1
    return AutoencoderKLWan(
        base_dim=cfg.base_dim,
        z_dim=cfg.z_dim,
        dim_mult=list(cfg.dim_mult),
        num_res_blocks=cfg.num_res_blocks,
        temperal_downsample=[False] * n,  # frames are encoded one by one (module doc)
        latents_mean=[0.0] * cfg.z_dim,
        latents_std=[1.0] * cfg.z_dim,
    )


def build_dit(cfg: DiTConfig, channels: int, cond_dim: int):
    """A fresh tiny ``WanTransformer3DModel`` (or the pretrained one) for ``channels`` latent channels."""
    from diffusers import WanTransformer3DModel

    if cfg.pretrained:
        try:
            dit = WanTransformer3DModel.from_pretrained(cfg.pretrained, subfolder="transformer")
        except (OSError, ValueError) as e:
            raise FileNotFoundError(f"DiTConfig.pretrained={cfg.pretrained!r}: cannot load a Wan DiT there: {e}") from e
        if dit.config.in_channels != channels or dit.config.text_dim != cond_dim:
            raise ValueError(
                f"pretrained DiT takes {dit.config.in_channels} channels / text_dim {dit.config.text_dim}, "
                f"the world model needs {channels} / {cond_dim}"
            )
        return dit
    return WanTransformer3DModel(
        patch_size=(1, *cfg.patch),
        num_attention_heads=cfg.num_heads,
        attention_head_dim=cfg.head_dim,
        in_channels=channels,
        out_channels=channels,
        text_dim=cond_dim,
        freq_dim=cfg.freq_dim,
        ffn_dim=cfg.ffn_dim,
        num_layers=cfg.num_layers,
        rope_max_seq_len=256,
    )


class _MaskedCrossAttn:
    """Wan attention processor that applies the world model's current ``cond_mask`` (cross-attention)."""

    def __init__(self, holder: dict):
        from diffusers.models.transformers.transformer_wan import WanAttnProcessor

        self.inner, self.holder = WanAttnProcessor(), holder

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, rotary_emb=None):
        mask = self.holder.get("mask")
        if mask is not None:
            attention_mask = mask[:, None, None, :]  # (B, 1, 1, Lc): broadcast over heads and queries
        return self.inner(attn, hidden_states, encoder_hidden_states, attention_mask, rotary_emb)


# ------------------------------------------------------------------------------------ the model
class WorldModel(nn.Module):
    """Frozen Wan VAE + flow-matching Wan DiT. The Stage-2 interface:

    * ``cond_dim`` - width of the condition tokens,
    * ``encode_frames(frames_u8 (B, F, 3, h, w) uint8) -> (B, C, F, h', w')`` normalised latents,
    * ``flow_loss(z_hist (B, C, H, h', w'), z_fut (B, C, T, h', w'), cond (B, Lc, cond_dim), cond_mask (B, Lc))``
      ``-> {"loss_flow", diagnostics}``,
    * ``sample(z_hist, cond, cond_mask, steps=20, generator) -> z_fut (B, C, T, h', w')``,
    * ``decode_latents(z (B, C, F, h', w')) -> frames (B, F, 3, h, w)`` float in [0, 1],
    * ``WorldModel.from_checkpoint(path)``.
    """

    def __init__(self, cfg: WorldModelConfig, vae=None, dit=None):
        super().__init__()
        self.cfg = cfg
        self.vae = vae if vae is not None else build_vae(cfg.vae)
        self.vae.requires_grad_(False).eval()
        self.latent_channels = int(self.vae.config.z_dim)
        self.cond_dim = int(cfg.cond_dim)
        self.dit = dit if dit is not None else build_dit(cfg.dit, self.latent_channels, self.cond_dim)
        self.register_buffer("latent_mean", torch.zeros(self.latent_channels))
        self.register_buffer("latent_std", torch.ones(self.latent_channels))
        self._attn_state: dict[str, Tensor | None] = {"mask": None}
        for block in self.dit.blocks:
            block.attn2.set_processor(_MaskedCrossAttn(self._attn_state))

    def train(self, mode: bool = True) -> WorldModel:
        super().train(mode)
        self.vae.eval()  # frozen, always in eval mode
        return self

    # ---------------------------------------------------------------- VAE side (frozen, no grad)
    @property
    def patch(self) -> tuple[int, int]:
        return tuple(self.dit.config.patch_size[1:])

    @torch.no_grad()
    def encode_frames(self, frames_u8: Tensor, chunk: int = 64, normalise: bool = True) -> Tensor:
        """``(B, F, 3, h, w)`` uint8 -> latents ``(B, C, F, h', w')`` (normalised unless ``normalise=False``);
        frames encoded one by one."""
        if frames_u8.ndim != 5 or frames_u8.shape[2] != 3 or frames_u8.dtype != torch.uint8:
            raise ValueError(
                f"encode_frames: expected (B, F, 3, h, w) uint8 frames, got {tuple(frames_u8.shape)} {frames_u8.dtype}"
            )
        b, f = frames_u8.shape[:2]
        x = frames_u8.reshape(b * f, 3, 1, *frames_u8.shape[-2:]).to(self.latent_mean.device).float() / 127.5 - 1.0
        # channels-last: the VAE's RMS norms reduce over contiguous channels (1.7x faster on CPU; the same
        # bits on an Intel AVX-512 CPU, float32 rounding apart on an AMD EPYC; the decoder's outputs move
        # more in that layout, so decode_latents keeps the default one)
        z = torch.cat(
            [
                self.vae.encode(c.contiguous(memory_format=torch.channels_last_3d)).latent_dist.mode()
                for c in x.split(chunk)
            ]
        ).contiguous()  # (B*F, C, 1, h', w')
        z = z.reshape(b, f, *z.shape[1:2], *z.shape[-2:]).transpose(1, 2)
        return self.normalise(z) if normalise else z

    @torch.no_grad()
    def decode_latents(self, z: Tensor, chunk: int = 64) -> Tensor:
        """Normalised latents ``(B, C, F, h', w')`` -> frames ``(B, F, 3, h, w)`` float in [0, 1]."""
        b, c, f = z.shape[:3]
        x = self.denormalise(z).transpose(1, 2).reshape(b * f, c, 1, *z.shape[-2:])
        out = torch.cat([self.vae.decode(k).sample for k in x.split(chunk)])  # (B*F, 3, 1, h, w)
        return ((out[:, :, 0] + 1.0) / 2.0).clamp(0, 1).reshape(b, f, 3, *out.shape[-2:])

    def normalise(self, z: Tensor) -> Tensor:
        return (z - self.latent_mean.view(1, -1, 1, 1, 1)) / self.latent_std.view(1, -1, 1, 1, 1)

    def denormalise(self, z: Tensor) -> Tensor:
        return z * self.latent_std.view(1, -1, 1, 1, 1) + self.latent_mean.view(1, -1, 1, 1, 1)

    @torch.no_grad()
    def set_normaliser(self, raw_latents: Tensor) -> None:
        """Per-channel mean / std from raw (un-normalised) latents ``(N, C, F, h', w')``."""
        flat = raw_latents.transpose(0, 1).reshape(self.latent_channels, -1)
        self.latent_mean.copy_(flat.mean(1))
        self.latent_std.copy_(flat.std(1).clamp_min(1e-4))

    # ---------------------------------------------------------------- DiT side
    def tokens_per_frame(self, z: Tensor) -> int:
        ph, pw = self.patch
        return (z.shape[-2] // ph) * (z.shape[-1] // pw)

    def timesteps(self, z_hist: Tensor, z_fut: Tensor, sigma: Tensor) -> Tensor:
        """Per-token timesteps ``(B, seq)``: 0 on history tokens, 1000 σ on future tokens (frame-major order)."""
        tpf = self.tokens_per_frame(z_hist)
        b = z_hist.shape[0]
        hist = torch.zeros(b, z_hist.shape[2] * tpf, device=z_hist.device)
        fut = (sigma.view(b, 1) * 1000.0).expand(b, z_fut.shape[2] * tpf)
        return torch.cat([hist, fut], 1)

    def velocity(
        self, z_hist: Tensor, z_noisy: Tensor, sigma: Tensor, cond: Tensor, cond_mask: Tensor | None = None
    ) -> Tensor:
        """DiT output over the whole clip ``(B, C, H + T, h', w')``; only ``[:, :, H:]`` is used."""
        if cond.shape[-1] != self.cond_dim:
            raise ValueError(f"cond has width {cond.shape[-1]}, the world model takes cond_dim={self.cond_dim}")
        if cond_mask is not None:
            cond_mask = cond_mask.to(device=cond.device, dtype=torch.bool).clone()
            cond_mask[:, 0] |= ~cond_mask.any(1)  # an all-padding row would give NaN attention
        x = torch.cat([z_hist, z_noisy], 2)
        self._attn_state["mask"] = cond_mask
        try:
            return self.dit(x, self.timesteps(z_hist, z_noisy, sigma), cond).sample
        finally:
            self._attn_state["mask"] = None

    def sample_sigma(self, n: int, device, generator: torch.Generator | None = None) -> Tensor:
        u = torch.randn(n, generator=generator, device=device)
        return torch.sigmoid(self.cfg.sigma_logit_mean + self.cfg.sigma_logit_std * u)

    def flow_loss(
        self,
        z_hist: Tensor,
        z_fut: Tensor,
        cond: Tensor,
        cond_mask: Tensor | None = None,
        sigma: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Flow matching on the future segment only.

        ``z_hist (B, C, H, h', w')``, ``z_fut (B, C, T, h', w')`` normalised latents (see
        :meth:`encode_frames`), ``cond (B, Lc, cond_dim)``, ``cond_mask (B, Lc)`` bool.
        Returns ``loss_flow`` (mean over future tokens) and diagnostics.
        """
        b = z_fut.shape[0]
        if self.training and self.cfg.cond_drop > 0:
            cond, cond_mask = self.drop_cond(cond, cond_mask, torch.rand(b, device=cond.device) < self.cfg.cond_drop)
        sigma = self.sample_sigma(b, z_fut.device) if sigma is None else sigma
        noise = torch.randn_like(z_fut) if noise is None else noise
        s = sigma.view(b, 1, 1, 1, 1)
        z_noisy = (1 - s) * z_fut + s * noise
        target = noise - z_fut
        pred = self.velocity(z_hist, z_noisy, sigma, cond, cond_mask)
        return future_flow_loss(pred, target, z_hist.shape[2], sigma)

    @staticmethod
    def drop_cond(cond: Tensor, cond_mask: Tensor | None, drop: Tensor) -> tuple[Tensor, Tensor]:
        """Replace the rows ``drop (B,)`` of ``cond`` by the null condition: one zero token, the rest masked.

        Multiplying (not overwriting) keeps the graph, so kept rows still pass gradients to ``cond``.
        """
        keep = (~drop).to(cond.dtype).view(-1, 1, 1)
        mask = (
            torch.ones(cond.shape[:2], dtype=torch.bool, device=cond.device) if cond_mask is None else cond_mask.bool()
        )
        mask = torch.where(drop[:, None], torch.zeros_like(mask), mask)
        mask[:, 0] |= drop
        return cond * keep, mask

    def sigmas(self, steps: int, device=None) -> Tensor:
        """Sampling schedule ``(steps + 1,)`` from 1 to 0 (shifted by ``sample_shift``)."""
        s = torch.linspace(1.0, 0.0, steps + 1, device=device)
        k = self.cfg.sample_shift
        return k * s / (1 + (k - 1) * s)

    @torch.no_grad()
    def sample(
        self,
        z_hist: Tensor,
        cond: Tensor,
        cond_mask: Tensor | None = None,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        n_fut: int | None = None,
        guidance: float | None = None,
    ) -> Tensor:
        """Euler ODE from noise (σ=1) to data (σ=0): predicted ``z_fut (B, C, T, h', w')``.

        ``guidance`` (default ``cfg.guidance``) > 1 applies classifier-free guidance against the null
        condition of :meth:`drop_cond`: ``v = v_null + w (v_cond - v_null)``.
        """
        steps = steps or self.cfg.sample_steps
        scale = float(self.cfg.guidance if guidance is None else guidance)
        b, c, _, h, w = z_hist.shape
        n_fut = n_fut or self.cfg.n_fut
        x = (
            torch.randn(b, c, n_fut, h, w, generator=generator, device=z_hist.device)
            if generator is not None
            else torch.randn(b, c, n_fut, h, w, device=z_hist.device)
        )
        sig = self.sigmas(steps, z_hist.device)
        nh = z_hist.shape[2]
        if scale != 1.0:  # one batched pass: conditional rows, then null rows
            null, null_mask = self.drop_cond(cond, cond_mask, torch.ones(b, dtype=torch.bool, device=cond.device))
            cond2 = torch.cat([cond, null])
            mask2 = torch.cat(
                [
                    torch.ones(cond.shape[:2], dtype=torch.bool, device=cond.device)
                    if cond_mask is None
                    else cond_mask.bool(),
                    null_mask,
                ]
            )
        for i in range(steps):
            t = sig[i].expand(b)
            if scale != 1.0:
                v2 = self.velocity(z_hist.repeat(2, 1, 1, 1, 1), x.repeat(2, 1, 1, 1, 1), t.repeat(2), cond2, mask2)[
                    :, :, nh:
                ]
                v = v2[b:] + scale * (v2[:b] - v2[b:])
            else:
                v = self.velocity(z_hist, x, t, cond, cond_mask)[:, :, nh:]
            x = x + (sig[i + 1] - sig[i]) * v
        return x

    # ---------------------------------------------------------------- checkpoints
    def extra_files(self) -> dict[str, bytes]:
        """The diffusers configs of the VAE and DiT, stored beside the weights (rebuild without the hub)."""
        return {
            VAE_CONFIG_FILE: json.dumps(dict(self.vae.config), indent=2, default=list).encode(),
            DIT_CONFIG_FILE: json.dumps(dict(self.dit.config), indent=2, default=list).encode(),
        }

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> WorldModel:
        """Load a Stage-1 checkpoint (a checkpoint folder or a ``runs/NAME/stage1`` run folder).

        Raises :class:`~coworld_rl.checkpoint.CheckpointError` naming the folder and the problem.
        """
        ckpt = load_checkpoint(_find(path, "Stage-1 world model"), stage="stage1")
        try:
            cfg = WorldModelConfig(**ckpt.config["model"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{ckpt.path}/config.json: no valid 'model' world-model config: {e}") from e
        model = cls._from_saved_configs(cfg, ckpt.path)
        _load_strict(model, ckpt.state_dict, ckpt.path)
        return model.to(device).eval()

    @classmethod
    def _from_saved_configs(cls, cfg: WorldModelConfig, folder: Path) -> WorldModel:
        from diffusers import AutoencoderKLWan, WanTransformer3DModel

        configs = {}
        for name in (VAE_CONFIG_FILE, DIT_CONFIG_FILE):
            f = folder / name
            if not f.is_file():
                raise CheckpointError(f"{folder}: checkpoint is incomplete, {name} is missing")
            try:
                configs[name] = json.loads(f.read_text())
            except json.JSONDecodeError as e:
                raise CheckpointError(f"{f}: not valid JSON: {e}") from e
        vae = AutoencoderKLWan.from_config(configs[VAE_CONFIG_FILE])
        dit = WanTransformer3DModel.from_config(configs[DIT_CONFIG_FILE])
        return cls(cfg, vae=vae, dit=dit)


def future_flow_loss(pred: Tensor, target: Tensor, n_hist: int, sigma: Tensor) -> dict[str, Tensor]:
    """MSE between the DiT's future-token outputs ``pred[:, :, n_hist:]`` and ``target (B, C, T, h', w')``.

    History-token outputs carry no loss (they are sliced away before the error).
    """
    err = (pred[:, :, n_hist:].float() - target.float()) ** 2
    per_sample = err.flatten(1).mean(1)
    return {
        "loss_flow": per_sample.mean(),
        "flow_lo_sigma": per_sample[sigma < 0.5].mean() if (sigma < 0.5).any() else per_sample.new_tensor(math.nan),
        "flow_hi_sigma": per_sample[sigma >= 0.5].mean() if (sigma >= 0.5).any() else per_sample.new_tensor(math.nan),
        "sigma_mean": sigma.mean(),
    }


def _find(path: str | Path, what: str) -> Path:
    if not Path(path).exists():
        raise CheckpointError(f"{path}: {what} checkpoint folder does not exist")
    return find_checkpoint(path)


def _load_strict(module: nn.Module, state: dict[str, Tensor], where: Path) -> None:
    missing, unexpected = module.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{where}/model.safetensors does not fit the model: missing {missing[:5]} "
            f"(of {len(missing)}), unexpected {unexpected[:5]} (of {len(unexpected)})"
        )
    for k, v in state.items():
        if not torch.isfinite(v).all():
            raise CheckpointError(f"{where}/model.safetensors: tensor {k!r} holds NaN or inf")


def vae_from_checkpoint(path: str | Path) -> tuple[Any, VAEConfig, Path]:
    """The trained VAE of a ``pretrain vae`` run (a run folder or its checkpoint folder)."""
    from diffusers import AutoencoderKLWan

    ckpt = load_checkpoint(_find(path, "VAE (run `coworld-rl pretrain vae` first)"), stage="vae")
    try:
        cfg = VAEConfig(**ckpt.config["vae"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ckpt.path}/config.json: no valid 'vae' config: {e}") from e
    f = ckpt.path / VAE_CONFIG_FILE
    if not f.is_file():
        raise CheckpointError(f"{ckpt.path}: checkpoint is incomplete, {VAE_CONFIG_FILE} is missing")
    vae = AutoencoderKLWan.from_config(json.loads(f.read_text()))
    state = {k[len("vae.") :]: v for k, v in ckpt.state_dict.items() if k.startswith("vae.")}
    _load_strict(vae, state, ckpt.path)
    return vae, cfg, ckpt.path
