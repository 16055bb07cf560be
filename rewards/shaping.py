"""PDMS-shaped rewards for RL, built from the scorer's named sub-metrics.

The default reward is PDMS itself, NAVSIM's structure kept::

    r = NC · DAC · (w_EP·EP + w_TTC·TTC + w_C·C) / (w_EP + w_TTC + w_C)

with NAVSIM's weights 5 / 5 / 2. Every part can be switched or re-weighted for reward-ablation
sweeps (drop a multiplier, zero a weighted term), or the reward can be EPDMS. EP is always the
pairwise, reference-normalised progress of the scorer (never normalised over the group).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch

REWARD_METRICS = ("pdms", "epdms", "shaped")


@dataclass
class RewardConfig:
    """Which reward RL optimises. ``metric="shaped"`` uses the weights and switches below."""

    metric: str = "pdms"
    """``pdms`` (NAVSIM v1.1), ``epdms`` (NAVSIM v2) or ``shaped`` (the formula above with these settings)."""
    use_nc: bool = True
    """Multiply by no-at-fault-collision."""
    use_dac: bool = True
    """Multiply by drivable-area compliance."""
    w_ep: float = 5.0
    """Weight of ego progress."""
    w_ttc: float = 5.0
    """Weight of time-to-collision."""
    w_comfort: float = 2.0
    """Weight of comfort."""

    def __post_init__(self) -> None:
        if self.metric not in REWARD_METRICS:
            raise ValueError(f"RewardConfig.metric must be one of {REWARD_METRICS}, got {self.metric!r}")
        if min(self.w_ep, self.w_ttc, self.w_comfort) < 0 or self.w_ep + self.w_ttc + self.w_comfort <= 0:
            raise ValueError("RewardConfig weights must be >= 0 with a positive sum, got "
                             f"w_ep={self.w_ep}, w_ttc={self.w_ttc}, w_comfort={self.w_comfort}")


def reward_parts(result: Mapping[str, torch.Tensor], cfg: RewardConfig) -> dict[str, torch.Tensor]:
    """``{"reward": (B, G), parts...}`` from a scorer result (each entry (B, G))."""
    parts = {k: result[k].float() for k in ("nc", "dac", "ttc", "ep", "comfort", "pdms", "epdms")}
    if cfg.metric in ("pdms", "epdms"):
        reward = parts[cfg.metric]
    else:
        mult = torch.ones_like(parts["pdms"])
        if cfg.use_nc:
            mult = mult * parts["nc"]
        if cfg.use_dac:
            mult = mult * parts["dac"]
        total = cfg.w_ep + cfg.w_ttc + cfg.w_comfort
        reward = mult * (cfg.w_ep * parts["ep"] + cfg.w_ttc * parts["ttc"] + cfg.w_comfort * parts["comfort"]) / total
    return {"reward": reward, **parts}
