"""The sub-cell lane lookup of the fast path (:mod:`coworld_rl.rewards.subcells`) returns exactly
the lane bits of the exact grid lookup (:func:`~coworld_rl.rewards.geometry.lane_bits`)."""

from __future__ import annotations

import torch

from coworld_rl.rewards import ScoringContext, metric_cache
from coworld_rl.rewards.geometry import lane_bits
from coworld_rl.rewards.subcells import SUB, UNDECIDED, fine_table, lane_bits_fast, lane_bits_fine, subcell_table
from coworld_rl.testing import synthetic_scenes


def _points(ctx: ScoringContext, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, n) points over each scene's grid extent (plus a margin outside it), and points within
    a few millimetres of sub-cell corners, where a sub-cell rounding slip would show."""
    g = torch.Generator().manual_seed(seed)
    grid = ctx.lanes
    lo = grid["origin"] - 2.0
    span = torch.stack([grid["nx"], grid["ny"]], -1).to(torch.float64) + 4.0
    u = torch.rand(len(ctx), n, 2, generator=g, dtype=torch.float64)
    p = lo[:, None] + u * span[:, None]
    snapped = torch.round((p - grid["origin"][:, None]) * SUB) / SUB + grid["origin"][:, None]
    near = snapped + (torch.rand(p.shape, generator=g, dtype=torch.float64) - 0.5) * 4e-3
    p = torch.cat([p, near], 1)
    return p[..., 0].contiguous(), p[..., 1].contiguous()


def test_subcell_lookup_equals_exact_lookup():
    ctx = ScoringContext.from_scenes(metric_cache(synthetic_scenes(4, seed=5, split="test")))
    for name in ("lanes", "centerline_grid"):
        grid = getattr(ctx, name)
        sub = subcell_table(grid)
        assert (sub["sub_bits"] != UNDECIDED).float().mean() > 0.5  # the table decides most sub-cells
        px, py = _points(ctx, 20000, seed=1)
        assert torch.equal(lane_bits(grid, px, py), lane_bits_fast(grid, sub, px, py)), name


def test_fine_table_lookup_equals_exact_lookup():
    ctx = ScoringContext.from_scenes(metric_cache(synthetic_scenes(4, seed=5, split="test")))
    for name in ("lanes", "centerline_grid"):
        grid = getattr(ctx, name)
        fine = fine_table(grid, subcell_table(grid))
        assert fine is not None, name
        px, py = _points(ctx, 20000, seed=2)
        assert torch.equal(lane_bits(grid, px, py), lane_bits_fine(grid, fine, px * SUB, py * SUB)), name


def test_fine_table_declines_grids_without_an_empty_border_and_the_fast_path_falls_back():
    from coworld_rl.rewards import score
    from coworld_rl.rewards.scorer import area_flags, ego_geometry, simulate_candidates

    ctx = ScoringContext.from_scenes(metric_cache(synthetic_scenes(2, seed=5, split="test")))
    grid = dict(ctx.lanes)
    grid["inside_bits"] = grid["inside_bits"].clone()
    grid["inside_bits"][grid["cell_offset"][1]] = 1  # scene 1's corner cell: no longer an empty ring
    assert fine_table(grid, subcell_table(grid)) is None
    plans = torch.as_tensor(ctx.future[:, None].expand(2, 6, -1, -1).clone())
    plans[:, 1:, :, 1] += torch.linspace(-6.0, 6.0, 5, dtype=torch.float64)[None, :, None]  # some off the road
    geo = ego_geometry(ctx, simulate_candidates(ctx, plans), corners=False)
    fine = area_flags(ctx, geo, fast=True)
    ctx.extras[("subcells", "lanes")] = (ctx.extras[("subcells", "lanes")][0], None)  # the two-level lookup
    two_level = area_flags(ctx, geo, fast=True)
    exact = area_flags(ctx, ego_geometry(ctx, simulate_candidates(ctx, plans)))
    for k in exact:
        assert torch.equal(fine[k], exact[k]) and torch.equal(two_level[k], exact[k]), k
    assert exact["non_drivable"].any() and not exact["non_drivable"].all()
    assert score(ctx, plans, fast=True)["dac"].min() == 0
