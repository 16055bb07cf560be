"""The metric cache and the challenging-scene filter (NAVSIM navtrain / navtest style).

``metric_cache(scenes)`` runs once per scene, inside ``coworld-rl collect``: it runs the
PDM-Closed-style planner (EP's reference progress), then scores constant velocity and the logged
expert against that reference, and returns copies of the scenes with ``reference_progress``,
``cv_pdms`` and ``expert_pdms`` filled. ``is_challenging(scene)`` is NAVSIM's filter: keep scenes
that constant velocity does not already solve and that the expert does not fail.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.planners import ConstantVelocityPlanner, pdm_closed
from coworld_rl.rewards.scorer import score
from coworld_rl.types import Scene

CV_MAX = 0.8
"""A scene is challenging only if constant velocity scores *below* this PDMS."""
EXPERT_MIN = 0.8
"""... and the logged expert scores *at least* this PDMS."""


def metric_cache(
    scenes: Sequence[Scene], batch_size: int = 64, device: str = "cpu", progress: Callable[[int], None] | None = None
) -> list[Scene]:
    """Copies of ``scenes`` with ``reference_progress``, ``cv_pdms`` and ``expert_pdms`` filled.

    Works in chunks of ``batch_size`` scenes; ``progress(n_done)`` is called after each chunk.
    """
    if batch_size < 1:
        raise ValueError(f"metric_cache: batch_size must be >= 1, got {batch_size}")
    out: list[Scene] = []
    cv = ConstantVelocityPlanner()
    for start in range(0, len(scenes), batch_size):
        chunk = list(scenes[start : start + batch_size])
        ctx = ScoringContext.from_scenes(chunk, device=device)
        ref = pdm_closed(ctx)["reference_progress"]
        ctx = ctx.with_reference_progress(ref)
        cv_pdms = score(ctx, cv.plan(chunk)[:, None].to(torch.float64), human_filter=False)["pdms"][:, 0]
        ex_pdms = score(ctx, ctx.future[:, None], human_filter=False)["pdms"][:, 0]
        for s, r, c, e in zip(chunk, ref.tolist(), cv_pdms.tolist(), ex_pdms.tolist()):
            out.append(s.replace(reference_progress=float(r), cv_pdms=float(c), expert_pdms=float(e)))
        if progress is not None:
            progress(len(out))
    return out


def is_challenging(scene: Scene, cv_max: float = CV_MAX, expert_min: float = EXPERT_MIN) -> bool:
    """NAVSIM's filter: constant velocity scores below ``cv_max`` and the expert at least
    ``expert_min``. Raises if :func:`metric_cache` has not filled the scene."""
    if math.isnan(scene.cv_pdms) or math.isnan(scene.expert_pdms):
        raise ValueError(
            f"scene {scene.scene_id!r}: cv_pdms / expert_pdms are NaN; run coworld_rl.rewards.metric_cache first"
        )
    return scene.cv_pdms < cv_max and scene.expert_pdms >= expert_min
