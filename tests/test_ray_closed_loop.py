"""``eval --closed-loop --ray-address local``: the episodes run as Ray tasks (batched there) and the
rows equal the in-process ones. Ray is in the dev extras; without it this test skips."""

from __future__ import annotations

import dataclasses

import pytest

ray = pytest.importorskip("ray")


def test_closed_loop_eval_on_ray_gives_the_in_process_rows():
    from coworld_rl.eval import closed_loop as cl

    cfg = cl.ClosedLoopConfig(
        episodes=2, families=("highway", "merge"), horizon_s=1.5, progress=False, workers=2, batch=2
    )
    for spec in ("constant-velocity", "log-replay"):
        refs: dict = {}
        here = cl.evaluate(spec, dataclasses.replace(cfg, workers=1), refs)
        on_ray = cl.evaluate(spec, dataclasses.replace(cfg, ray_address="local"), dict(refs))
        assert on_ray["episodes"] == here["episodes"] and len(here["episodes"]) == 4, spec
    assert not ray.is_initialized()  # the local instance was shut down
