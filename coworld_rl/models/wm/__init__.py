"""Stage 1: the action-conditioned predictive world model and what its jobs need around it.

* :mod:`~coworld_rl.models.wm.model` — the Wan VAE + DiT world model, its configs and flow loss.
* :mod:`~coworld_rl.models.wm.text` — the structured condition prompt (appendix A.1) and the frozen
  MiniLM text encoder.
* :mod:`~coworld_rl.models.wm.data` — scene loading, clip frames, a synthetic data directory.
* :mod:`~coworld_rl.models.wm.metrics` — FD-VAE, PSNR and SSIM on the test split.
* :mod:`~coworld_rl.models.wm.viz` — image strips and GIFs of predictions.
"""

from coworld_rl.models.wm.data import clip_frames, load_split, write_synthetic_data
from coworld_rl.models.wm.metrics import evaluate_world_model, frechet_distance, psnr, ssim, swap_partners
from coworld_rl.models.wm.model import (
    DIT_CONFIG_FILE,
    VAE_CONFIG_FILE,
    DiTConfig,
    VAEConfig,
    WorldModel,
    WorldModelConfig,
    build_dit,
    build_vae,
    future_flow_loss,
    vae_from_checkpoint,
)
from coworld_rl.models.wm.text import (
    SCENE_PROMPTS,
    SPEED_THRESHOLDS,
    TextEncoder,
    build_prompt,
    estimate_speed,
    pad_states,
    scene_prompt,
    speed_phrase,
)
from coworld_rl.models.wm.viz import strip_image, write_gif

__all__ = [
    "DIT_CONFIG_FILE",
    "SCENE_PROMPTS",
    "SPEED_THRESHOLDS",
    "VAE_CONFIG_FILE",
    "DiTConfig",
    "TextEncoder",
    "VAEConfig",
    "WorldModel",
    "WorldModelConfig",
    "build_dit",
    "build_prompt",
    "build_vae",
    "clip_frames",
    "estimate_speed",
    "evaluate_world_model",
    "frechet_distance",
    "future_flow_loss",
    "load_split",
    "pad_states",
    "psnr",
    "scene_prompt",
    "speed_phrase",
    "ssim",
    "strip_image",
    "swap_partners",
    "vae_from_checkpoint",
    "write_gif",
    "write_synthetic_data",
]
