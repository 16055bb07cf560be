"""PDMS / EPDMS scorer, reference planners and the metric cache (``coworld_rl.rewards``).

Works from :class:`~coworld_rl.types.Scene` records or from plain arrays, and never imports envs
or model code: the package is usable on its own. Example (runs in the tests)::

    import numpy as np, torch
    from coworld_rl.rewards import context_from_arrays, score, with_pdm_reference

    x = np.arange(-50.0, 151.0, 2.0)                                   # two straight lanes, 4 m apart
    lanes = np.stack([np.stack([x, np.full_like(x, y)], -1) for y in (0.0, 4.0)])[None]   # (B=1, L=2, P, 2)
    car = np.array([30.0, 0.0, 0.0, 5.0, 2.0]) + np.arange(41)[:, None] * [1.2, 0, 0, 0, 0]  # 12 m/s, 30 m ahead
    ctx = with_pdm_reference(context_from_arrays(lanes=lanes, lane_widths=4.0, speed=[20.0],
                                                 agents=car[None, :, None]))
    plans = torch.zeros(1, 2, 8, 3, dtype=torch.float64)              # (B, G, T, 3): x, y, heading at 2 Hz
    plans[0, :, :, 0] = torch.tensor([20.0, 13.0])[:, None] * torch.arange(1, 9) * 0.5
    result = score(ctx, plans)
    print(result["nc"], result["pdms"])                               # (1, 2): the 20 m/s plan hits the car

Frames: each scene's ego frame (origin at the ego centre, +x along its heading, centre poses).

* :func:`score` — NAVSIM v1.1 PDMS and v2 EPDMS sub-metrics for ``(B, G, T, 3)`` plans.
* :class:`ScoringContext` — per-scene tensors prepared once (``from_scenes``, or :func:`context_from_arrays`,
  :mod:`~coworld_rl.rewards.standalone`); pass it to :func:`score` repeatedly.
* :func:`~coworld_rl.rewards.centerline.check_centerline` — the centreline sanity check.
* :func:`metric_cache`, :func:`is_challenging` — the scene filter used by ``coworld-rl collect``.
* Reference planners: :class:`LogReplayPlanner`, :class:`ConstantVelocityPlanner`,
  :class:`PDMClosedPlanner` (``plan(batch) -> (B, T, 3)``).
* :mod:`~coworld_rl.rewards.step` — the closed-loop env's step reward and its parts (on-road,
  at-fault, progress, TTC, comfort), with the one-plan tracker :mod:`~coworld_rl.rewards.tracking`.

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
from coworld_rl.rewards.planners import (
    REFERENCE_PLANNERS,
    ConstantVelocityPlanner,
    LogReplayPlanner,
    PDMClosedPlanner,
    pdm_closed,
    with_pdm_reference,
)
from coworld_rl.rewards.scorer import METRIC_KEYS, PDMSResult, score
from coworld_rl.rewards.standalone import context_from_arrays

__all__ = [
    "CV_MAX",
    "EXPERT_MIN",
    "METRIC_KEYS",
    "REFERENCE_PLANNERS",
    "ConstantVelocityPlanner",
    "LogReplayPlanner",
    "PDMClosedPlanner",
    "PDMSResult",
    "ScoringContext",
    "context_from_arrays",
    "is_challenging",
    "metric_cache",
    "pdm_closed",
    "score",
    "with_pdm_reference",
]
