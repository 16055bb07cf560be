"""PDMS / EPDMS scorer, reference planners and the metric cache (``coworld_rl.rewards``).

Works from :class:`~coworld_rl.types.Scene` records only (never imports envs or model code).

* :func:`score` — NAVSIM v1.1 PDMS and v2 EPDMS sub-metrics for ``(B, G, T, 3)`` plans.
* :class:`ScoringContext` — per-scene tensors prepared once; pass it to :func:`score` repeatedly.
* :func:`metric_cache`, :func:`is_challenging` — the scene filter used by ``coworld-rl collect``.
* Reference planners: :class:`LogReplayPlanner`, :class:`ConstantVelocityPlanner`,
  :class:`PDMClosedPlanner` (``plan(batch) -> (B, T, 3)``).

Choices where highway-env and NAVSIM differ (details in the modules):

* Reference point: scenes hold centre poses; tracking and propagation run on the rear axle
  (``L/2`` behind the centre, wheelbase ``L`` = ego length, exact for highway-env's bicycle),
  boxes are built back at the centre (:mod:`~coworld_rl.rewards.simulate`).
* Lane areas: capsules around the lane polylines, union = drivable area; a point within
  ``LANE_TOLERANCE`` (1 cm) outside an edge is still inside (:mod:`~coworld_rl.rewards.geometry`).
* Not expressible in highway-env: traffic lights (TLC = 1), object types (static objects' 0.5
  NC penalty never occurs).
* EC needs the previous frame: ``previous_plan=(previous_scenes, previous_trajectories)`` or its
  simulated ``previous_states``; without either EC = 1 (and keeps its weight 2 of 16).
* HC's past states are derived from the 2 Hz history poses (:func:`~coworld_rl.rewards.context._past_states`).
* The per-candidate numpy reference (:mod:`~coworld_rl.rewards.loop_reference`) checks the
  batched code in the tests and the benchmark.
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
