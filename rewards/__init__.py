"""PDMS / EPDMS scorer, reference planners and the metric cache (``coworld_rl.rewards``).

Works from :class:`~coworld_rl.types.Scene` records only (never imports envs or model code).

* :func:`score` — NAVSIM v1.1 PDMS and v2 EPDMS sub-metrics for ``(B, G, T, 3)`` plans.
* :class:`ScoringContext` — per-scene tensors prepared once; pass it to :func:`score` repeatedly.
* :func:`metric_cache`, :func:`is_challenging` — the scene filter used by ``coworld-rl collect``.
* Reference planners: :class:`LogReplayPlanner`, :class:`ConstantVelocityPlanner`,
  :class:`PDMClosedPlanner` (``plan(batch) -> (B, T, 3)``).
"""

from coworld_rl.rewards.cache import CV_MAX, EXPERT_MIN, is_challenging, metric_cache
from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.planners import (REFERENCE_PLANNERS, ConstantVelocityPlanner, LogReplayPlanner,
                                         PDMClosedPlanner, pdm_closed)
from coworld_rl.rewards.scorer import METRIC_KEYS, PDMSResult, score

__all__ = [
    "CV_MAX", "EXPERT_MIN", "METRIC_KEYS", "REFERENCE_PLANNERS", "ConstantVelocityPlanner", "LogReplayPlanner",
    "PDMClosedPlanner", "PDMSResult", "ScoringContext", "is_challenging", "metric_cache", "pdm_closed", "score",
]
