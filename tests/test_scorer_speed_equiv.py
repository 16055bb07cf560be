"""The fast scorer path equals the float64 reference path (``score(..., reference=True)``).

Reduced CI version of ``bench/scorer.py``'s comparison (which runs on the tiny test split): every
pass/fail sub-metric identical, EP / PDMS / EPDMS / progress within 1e-9, on synthetic scenes with
candidates that do collide, leave the road and stop."""

from __future__ import annotations

import math

import numpy as np
import torch

from coworld_rl.rewards import ScoringContext, metric_cache, score
from coworld_rl.rewards import scorer as S
from coworld_rl.rewards import simulate as sim
from coworld_rl.testing import synthetic_scenes
from coworld_rl.types import T_PLAN

PASS_FAIL = ("nc", "dac", "ddc", "ttc", "ttc_v2", "comfort", "lk", "hc", "ec")


def _candidates(scenes, g: int, seed: int) -> torch.Tensor:
    """(B, G, T, 3): the expert future scaled in speed (0 = stop ... 1.6 = rear-end), perturbed."""
    rng = np.random.default_rng(seed)
    fut = np.stack([s.future for s in scenes]).astype(np.float64)[:, None]
    scale = rng.uniform(0.0, 1.6, (len(scenes), g, 1, 1))
    noise = rng.normal(0, 0.6, (len(scenes), g, T_PLAN, 3)) * np.linspace(0.1, 1.0, T_PLAN)[:, None] * [1.0, 1.0, 0.05]
    return torch.as_tensor(fut * np.concatenate([scale, scale, np.ones_like(scale)], -1) + noise)


def test_fast_path_equals_reference_path():
    scenes = metric_cache(synthetic_scenes(4, seed=7, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    traj = _candidates(scenes, 48, seed=1)
    ref = score(ctx, traj, reference=True)
    for new in (score(ctx, traj), score(ctx, traj, fast=True)):
        for k in PASS_FAIL:
            assert torch.equal(ref[k], new[k]), k
        for k in ("ep", "ep_v2", "pdms", "epdms", "epdms_star", "progress"):
            assert torch.allclose(ref[k], new[k], rtol=0, atol=1e-9), k
    # the comparison has teeth: collisions, TTC failures, off-road and varied scores occur
    assert float(ref["nc"].mean()) < 0.98 and float(ref["ttc"].mean()) < 0.98
    assert float(ref["pdms"].std()) > 0.1


def test_fused_simulation_equals_step_by_step():
    rng = np.random.default_rng(3)
    m = 64
    v = rng.uniform(0.0, 25.0, m)
    t = np.arange(1, T_PLAN + 1) * 0.5
    plan = np.stack(
        [
            v[:, None] * t + rng.normal(0, 1, (m, T_PLAN)).cumsum(1),
            rng.normal(0, 0.5, (m, T_PLAN)).cumsum(1),
            rng.normal(0, 0.05, (m, T_PLAN)).cumsum(1),
        ],
        -1,
    )
    plan[:8] *= 0.01  # near-standstill plans: the stopping branch
    ref = sim.reference_poses(torch.as_tensor(plan), torch.full((m,), 2.5, dtype=torch.float64))
    init = {k: torch.as_tensor(rng.normal(0, 0.05, m)) for k in sim.STATE_KEYS}
    init.update(
        x=torch.full((m,), -2.5, dtype=torch.float64),
        vx=torch.as_tensor(v * (np.arange(m) >= 8)),
        y=torch.zeros(m, dtype=torch.float64),
        heading=torch.zeros(m, dtype=torch.float64),
    )
    wheelbase = torch.full((m,), 5.0, dtype=torch.float64)
    a, b = sim.simulate_reference(ref, init, wheelbase), sim.simulate(ref, init, wheelbase)
    for k in sim.STATE_KEYS:
        assert a[k].shape == b[k].shape == (m, ref.shape[1]), k
        assert torch.allclose(a[k], b[k], rtol=0, atol=1e-9), (k, float((a[k] - b[k]).abs().max()))


def test_windowed_contacts_equal_full_contacts():
    scenes = metric_cache(synthetic_scenes(3, seed=11, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    geo = S.ego_geometry(ctx, S.simulate_candidates(ctx, _candidates(scenes, 32, seed=2)))
    tb, tg, tn = S.candidate_agent_pairs(ctx, geo)
    from coworld_rl.rewards.collisions import _ego_swept_extremes

    # the broad phase from the per-window extremes (the default path's) keeps the same pairs
    same = S.candidate_agent_pairs(ctx, geo, _ego_swept_extremes(geo, S.CONTACT_WINDOW))
    assert all(torch.equal(u, v) for u, v in zip(same, (tb, tg, tn)))
    full = S._contacts(ctx, geo, tb, tg, tn)
    kb, kg, kn, win = S._windowed_contacts(ctx, geo, tb, tg, tn)
    touching = full.flatten(1).any(1)
    assert int(touching.sum()) == len(kb) > 0
    assert torch.equal(torch.stack([tb, tg, tn])[:, touching], torch.stack([kb, kg, kn]))
    assert torch.equal(full[touching], win)


def test_fast_path_runs_on_fast_threads_and_restores_the_setting():
    scenes = metric_cache(synthetic_scenes(1, seed=3, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    before = torch.get_num_threads()
    seen = []
    real = S._chunked_raw
    try:
        torch.set_num_threads(2)
        S._chunked_raw = lambda *a, **k: (seen.append(torch.get_num_threads()), real(*a, **k))[1]
        score(ctx, _candidates(scenes, 2, seed=0), fast=True)
        assert seen == [S.FAST["threads"]] and torch.get_num_threads() == 2
    finally:
        S._chunked_raw = real
        torch.set_num_threads(before)


def test_worker_processes_give_the_same_scores():
    """FAST["workers"] = 2 splits a fast call's candidates with a spawned process (coworld_rl.rewards.pool):
    the same sub-metrics and states as one process, the context sent once, small calls kept local."""
    from coworld_rl.rewards import pool

    scenes = metric_cache(synthetic_scenes(3, seed=7, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    traj = _candidates(scenes, 40, seed=4)
    prev = score(ctx, _candidates(scenes, 40, seed=5), fast=True, return_states=True).states
    one = score(ctx, traj, fast=True, return_states=True, previous_states=prev)
    saved = dict(S.FAST)
    try:
        S.FAST.update(workers=2, min_parallel=16)
        for _ in range(2):  # the second call reuses the worker's cached context
            two = score(ctx, traj, fast=True, return_states=True, previous_states=prev)
            for k in one:
                assert torch.equal(two[k], one[k]), k
            for k in one.states:
                assert torch.equal(two.states[k], one.states[k]), k
        assert len(pool._pool) == 1 and list(pool._pool[0][2]) == [ctx.extras["_pool_token"]]
        pool.shutdown()
        S.FAST.update(min_parallel=10**9)  # below the threshold: scored in the caller, no worker started
        assert (
            torch.equal(score(ctx, traj, fast=True, previous_states=prev)["pdms"], one["pdms"]) and pool._pool is None
        )
    finally:
        S.FAST.clear()
        S.FAST.update(saved)
        pool.shutdown()


def test_reference_rows_equal_reference_poses():
    rng = np.random.default_rng(5)
    plan = torch.as_tensor(rng.normal(0, 1, (32, T_PLAN, 3)).cumsum(1) * [4.0, 1.0, 1.5])  # headings past +-pi
    offset = torch.as_tensor(rng.uniform(2.0, 3.0, 32))
    rows = sim.reference_rows(plan, offset)
    assert torch.allclose(rows.permute(2, 1, 0), sim.reference_poses(plan, offset), rtol=0, atol=1e-12)


def test_time_major_comfort_equals_candidate_major():
    """comfort_rows (the fast path's v1 comfort and HC on the simulation's time-major rows, lateral
    checks once per scene) gives comfort_v1's and history_comfort's values, on plans noisy enough
    that both pass and fail often; the fused simulation's scored keys match its full output."""
    from coworld_rl.rewards.comfort import comfort_v1, history_comfort
    from coworld_rl.rewards.comfort_rows import comfort_v1_rows, history_comfort_rows

    scenes = metric_cache(synthetic_scenes(3, seed=5, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    traj = _candidates(scenes, 64, seed=6)
    noise = torch.randn(traj.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    traj = traj + noise * 0.15 * torch.linspace(0, 1, T_PLAN, dtype=torch.float64)[:, None]
    rows: dict = {}
    full = S.simulate_candidates(ctx, traj, rows_out=rows)
    part = S.simulate_candidates(ctx, traj, keys=S.GEOMETRY_KEYS)
    assert set(part) == set(S.GEOMETRY_KEYS) and all(torch.equal(part[k], full[k]) for k in part)
    v1, hc = comfort_v1(full["ax"], full["ay"], full["heading"]), history_comfort(ctx, full)
    assert 0.1 < float(v1.mean()) < 0.97 and 0.1 < float(hc.mean()) < 0.97, (float(v1.mean()), float(hc.mean()))
    assert torch.equal(comfort_v1_rows(rows, len(scenes)), v1)
    assert torch.equal(history_comfort_rows(ctx, rows, len(scenes)), hc)


def test_hypot_head_shared_rows_and_nonzero_sparse_are_exact():
    from coworld_rl.rewards.comfort import hypot_head, shared_rows
    from coworld_rl.rewards.geometry import nonzero_sparse

    gen = torch.Generator().manual_seed(1)
    x = torch.randn(4, 9, 41, dtype=torch.float64, generator=gen)
    y = torch.zeros_like(x)
    y[..., :3] = torch.randn(4, 9, 3, dtype=torch.float64, generator=gen)
    assert torch.equal(hypot_head(x, y, 3), torch.hypot(x, y))
    y[0, 0, 20] = 1.0  # not zero past the head: the plain hypot
    assert torch.equal(hypot_head(x, y, 3), torch.hypot(x, y))
    same = x[:, :1].expand(4, 9, 41)
    assert shared_rows(same).shape == (4, 1, 41) and shared_rows(x) is x
    for p in (0.0, 0.01, 0.5):
        mask = torch.rand(6 * 41 * 64, generator=gen) < p
        assert torch.equal(nonzero_sparse(mask), mask.nonzero()[:, 0])
    from coworld_rl.rewards.geometry import zero_bytes

    for p in (0.0, 0.01, 0.5):
        code = torch.randint(1, 256, (6 * 41 * 64,), dtype=torch.uint8, generator=gen)
        code[torch.rand(code.shape, generator=gen) < p] = 0
        assert torch.equal(zero_bytes(code), (code == 0).nonzero()[:, 0])
    from coworld_rl.rewards.comfort import phase_unwrap

    smooth = torch.cumsum(torch.randn(41, 50, dtype=torch.float64, generator=gen) * 0.05, 0)
    for h in (smooth, torch.remainder(smooth * 40 + 3.0, 2 * torch.pi) - torch.pi):  # without and with wraps
        literal = h - 2 * math.pi * torch.cat(
            [torch.zeros_like(h[:1]), torch.cumsum(torch.round(torch.diff(h, dim=0) / (2 * math.pi)), 0)]
        )
        assert torch.equal(phase_unwrap(h, dim=0), literal)  # the time-major rows' call
        assert torch.equal(phase_unwrap(h.T).T, literal)  # the candidate-major call


def test_driving_direction_on_counted_rows_equals_dense_formula():
    scenes = metric_cache(synthetic_scenes(2, seed=9, split="test"))
    ctx = ScoringContext.from_scenes(scenes)
    geo = S.ego_geometry(ctx, S.simulate_candidates(ctx, _candidates(scenes, 32, seed=3)))
    flags = S.area_flags(ctx, geo)
    gen = torch.Generator().manual_seed(2)
    for p in (0.0, 0.05, 0.6):
        f = dict(flags, oncoming=torch.rand(flags["oncoming"].shape, generator=gen) < p)
        step = torch.hypot(torch.diff(geo["cx"], dim=-1), torch.diff(geo["cy"], dim=-1))
        step = torch.cat([torch.zeros_like(step[..., :1]), step], -1) * (f["oncoming"] & ~f["centre_junction"])
        csum = torch.cumsum(step, -1)
        worst = (
            csum - torch.cat([torch.zeros_like(csum[..., : S.DDC_HORIZON + 1]), csum[..., : -(S.DDC_HORIZON + 1)]], -1)
        ).amax(-1)
        dense = torch.where(worst < S.DDC_COMPLIANCE, 1.0, torch.where(worst < S.DDC_VIOLATION, 0.5, 0.0)).double()
        assert torch.equal(S.driving_direction(geo, f), dense), p
