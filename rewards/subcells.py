"""Lane-set lookups for the fast scorer path: the lane grid refined to sub-cells.

:func:`~coworld_rl.rewards.geometry.lane_bits` answers a point from its 1 m cell's table when a
lane covers the whole cell, and otherwise tests it exactly (float32) against every segment that
partly covers the cell; on the test split that is 1 point in 6 and most of the area-flag time.
Here each partly covered cell is cut into :data:`SUB` x :data:`SUB` sub-cells, and a sub-cell is
*decided* when, for every lane among the cell's partial segments, it lies inside one of the lane's
segment areas shrunk by :data:`SUB_MARGIN`, or outside all of them grown by it. A decided
sub-cell's lane bits are therefore what the exact float32 test returns for any point in it (the
margin is ~50x the test's float32 rounding), so :func:`lane_bits_fast` equals ``lane_bits``
exactly; only points in undecided sub-cells (the ones a lane edge crosses) are tested exactly.
The sub-cell table is built once per grid from the stacked grid tensors and cached.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from coworld_rl.rewards.geometry import GRID_CELL, _boundary_hits, _contains_np, zero_bytes

SUB = 8
"""Sub-cells per cell side (0.125 m sub-cells); a power of two, so the sub-cell index of a point
is an exact rescaling of the cell computation."""
SUB_MARGIN = 2e-3
"""Metres: a sub-cell is decided only this far from every partial segment's boundary (float32
rounding of the exact test is ~1e-5 m at the coordinates of a scene)."""
UNDECIDED = -1
"""Sub-cell table value of a sub-cell that a lane boundary may cross (bit 63 is never a lane)."""


def _subcell_classes_np(f: np.ndarray, x0: np.ndarray, y0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For segment rows ``f (E, F)`` and the lower corners ``x0, y0 (E,)`` of their cells: whether
    each of the cell's ``SUB**2`` sub-cells is surely inside / surely outside the segment's area,
    ``(E, SUB**2)`` bool each. Sub-cell ``i * SUB + j`` spans ``x0 + [i, i + 1] / SUB``, ``y0 + [j, j + 1] / SUB``."""
    step = GRID_CELL / SUB
    f = f[:, None, :]  # (E, 1, F)
    shrunk = f.copy()
    shrunk[..., 5:7] -= SUB_MARGIN
    shrunk[..., 7] += SUB_MARGIN
    shrunk[..., 8] -= SUB_MARGIN
    # inside: all four corners inside the shrunk (convex) area, tested once per lattice corner;
    # only for untapered segments, whose areas are exactly convex
    k = np.arange(SUB + 1, dtype=np.float64) * step
    corner = _contains_np(shrunk, x0[:, None] + np.repeat(k, SUB + 1)[None], y0[:, None] + np.tile(k, SUB + 1)[None])
    corner = corner.reshape(-1, SUB + 1, SUB + 1)
    inside = corner[:, :-1, :-1] & corner[:, 1:, :-1] & corner[:, :-1, 1:] & corner[:, 1:, 1:]
    inside = inside.reshape(len(x0), SUB * SUB) & (np.abs(f[..., 6] - f[..., 5]) < 1e-12)
    lo_x = x0[:, None] + np.repeat(k[:-1], SUB)[None]  # (E, SUB^2) sub-cell lower corners
    lo_y = y0[:, None] + np.tile(k[:-1], SUB)[None]
    # outside: the sub-cell's circumscribed circle clears the grown area or the flat end cuts
    half = step * math.sqrt(0.5)
    rx, ry = lo_x + step / 2 - f[..., 0], lo_y + step / 2 - f[..., 1]
    s = rx * f[..., 2] + ry * f[..., 3]
    sc = np.clip(s, 0.0, f[..., 4])
    dist = np.hypot(rx - sc * f[..., 2], ry - sc * f[..., 3])
    rmax = np.maximum(f[..., 5], f[..., 6])
    outside = (
        (dist - half > rmax + SUB_MARGIN) | (s + half < f[..., 7] - SUB_MARGIN) | (s - half > f[..., 8] + SUB_MARGIN)
    )
    return inside, outside


def _run_starts(*keys: np.ndarray) -> np.ndarray:
    """Indices where a run of equal consecutive ``keys`` tuples starts."""
    change = np.zeros(len(keys[0]), bool)
    change[0] = True
    for k in keys:
        change[1:] |= k[1:] != k[:-1]
    return np.nonzero(change)[0]


def subcell_table(grid: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``sub_base (C + 1,)`` int64: row of a partly covered cell's first sub-cell (-1 for other
    cells), and ``sub_bits (R * SUB**2,)`` int64 sub-cell lane bits (:data:`UNDECIDED` where a
    boundary may pass), for a stacked lane grid (:func:`~coworld_rl.rewards.geometry.stack_lane_grids`).

    A lane decides a sub-cell when one of its partial segments surely contains it (bit set) or all
    surely miss it; the sub-cell is decided when every lane of the cell's list decides it."""
    counts = grid["counts"].cpu().numpy()
    feats = grid["features"].cpu().numpy().astype(np.float64)
    offsets, ny = grid["cell_offset"].cpu().numpy(), grid["ny"].cpu().numpy()
    origin = grid["origin"].cpu().numpy()
    dev = grid["counts"].device
    partial = np.nonzero(counts)[0]
    base = np.full(len(counts), -1, np.int64)
    base[partial] = np.arange(len(partial)) * SUB * SUB
    if not len(partial):
        return {
            "sub_base": torch.as_tensor(base, device=dev),
            "sub_bits": torch.zeros(0, dtype=torch.int64, device=dev),
        }
    # one row per (cell, partial segment) list entry, in list order (by cell, then lane)
    cell = np.repeat(partial, counts[partial])
    pos = grid["starts"].cpu().numpy()[cell] + (
        np.arange(len(cell)) - np.repeat(np.cumsum(counts[partial]) - counts[partial], counts[partial])
    )
    f = feats[grid["segments"].cpu().numpy()[pos]]
    scene = np.searchsorted(offsets, cell, side="right") - 1
    local = cell - offsets[scene]
    x0 = origin[scene, 0] + (local // ny[scene]) * GRID_CELL
    y0 = origin[scene, 1] + (local % ny[scene]) * GRID_CELL
    inside, outside = _subcell_classes_np(f, x0, y0)
    owner = f[:, 9].astype(np.int64)
    lane_runs = _run_starts(cell, owner)  # one run per (cell, lane)
    lane_in = np.logical_or.reduceat(inside, lane_runs, axis=0)
    lane_ok = lane_in | np.logical_and.reduceat(outside, lane_runs, axis=0)
    lane_bit = np.where(lane_in, np.int64(1) << owner[lane_runs][:, None], np.int64(0))
    cell_runs = _run_starts(cell[lane_runs])  # one run per cell
    bits = np.bitwise_or.reduceat(lane_bit, cell_runs, axis=0)
    decided = np.logical_and.reduceat(lane_ok, cell_runs, axis=0)
    table = np.where(decided, bits, UNDECIDED)  # (R, SUB^2), rows in cell order
    return {"sub_base": torch.as_tensor(base, device=dev), "sub_bits": torch.as_tensor(table.reshape(-1), device=dev)}


def _add_hit_lanes(out: torch.Tensor, rows: torch.Tensor, pt: torch.Tensor, lane: torch.Tensor) -> None:
    """Add lane ``lane[i]``'s bit to ``out[rows[pt[i]]]`` once per (point, lane): the exact test's
    hits (:func:`_boundary_hits`) list a lane's segments next to each other."""
    if not pt.numel():
        return
    key = pt * 64 + lane
    first = torch.ones_like(key, dtype=torch.bool)
    first[1:] = key[1:] != key[:-1]
    first = torch.nonzero(first, as_tuple=True)[0]  # one nonzero for the three selections
    lane = lane.index_select(0, first)
    out.index_add_(0, rows.index_select(0, pt.index_select(0, first)), torch.ones_like(lane) << lane)


def lane_bits_fast(
    grid: dict[str, torch.Tensor], sub: dict[str, torch.Tensor], px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """:func:`~coworld_rl.rewards.geometry.lane_bits` (same values) through the sub-cell table
    ``sub`` (:func:`subcell_table`): ``px, py (B, Q)`` float64 -> int64 bitmasks ``(B, Q)``."""
    b, q = px.shape
    fx = torch.sub(px, grid["origin"][:, None, 0]).mul_(SUB / GRID_CELL).floor_().long()  # fine index: exact rescale
    fy = torch.sub(py, grid["origin"][:, None, 1]).mul_(SUB / GRID_CELL).floor_().long()
    ix, iy = fx >> int(math.log2(SUB)), fy >> int(math.log2(SUB))  # = floor((p - origin) / cell)
    nx, ny = grid["nx"][:, None], grid["ny"][:, None]
    outside = (ix < 0) | (iy < 0) | (ix >= nx) | (iy >= ny)
    cell = (
        ix.mul_(ny)
        .add_(iy)
        .add_(grid["cell_offset"][:, None])
        .masked_fill_(outside, grid["counts"].shape[0] - 1)
        .reshape(-1)
    )
    out = grid["inside_bits"].index_select(0, cell)
    base = sub["sub_base"].index_select(0, cell)
    part = torch.nonzero(base >= 0, as_tuple=True)[0]
    if not part.numel():
        return out.reshape(b, q)
    fine = (
        (fx.reshape(-1).index_select(0, part) & (SUB - 1))
        .mul_(SUB)
        .add_(fy.reshape(-1).index_select(0, part) & (SUB - 1))
    )
    bits = sub["sub_bits"].index_select(0, base.index_select(0, part).add_(fine))
    undecided = bits == UNDECIDED
    out.index_add_(
        0, part, bits.masked_fill_(undecided, 0)
    )  # the cell's whole-lane bits and its sub-cell's are disjoint
    hard = part[undecided]
    if hard.numel():
        pt, lane = _boundary_hits(
            grid,
            cell.index_select(0, hard),
            px.reshape(-1).index_select(0, hard)[None],
            py.reshape(-1).index_select(0, hard)[None],
        )
        _add_hit_lanes(out, hard, pt, lane)
    return out.reshape(b, q)


# ------------------------------------------------------------------------- the flat fine table
FINE_MAX_ENTRIES = 1 << 26
"""Largest fine table (sub-cells over all scenes of a context, 1-2 bytes each) :func:`fine_table`
builds; larger grids keep the two-level lookup (:func:`lane_bits_fast`)."""


def _border_empty(grid: dict[str, torch.Tensor]) -> bool:
    """Whether every scene's outermost ring of cells is empty (no lane, no partial segment), so a
    point clamped onto the ring gets the lane bits of a point outside the grid (none).
    :func:`~coworld_rl.rewards.geometry.build_lane_grid` leaves such a ring by construction."""
    counts, bits = grid["counts"].cpu().numpy(), grid["inside_bits"].cpu().numpy()
    for off, nx, ny in zip(*(grid[k].cpu().numpy() for k in ("cell_offset", "nx", "ny"))):
        cells = np.arange(nx * ny).reshape(nx, ny) + off
        ring = np.concatenate([cells[0], cells[-1], cells[:, 0], cells[:, -1]])
        if counts[ring].any() or bits[ring].any():
            return False
    return True


def fine_table(grid: dict[str, torch.Tensor], sub: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
    """The sub-cell lane bits of *every* cell as one flat per-scene raster, for a single-gather
    lookup (:func:`lane_bits_fine`), or None where it does not apply (over :data:`FINE_MAX_ENTRIES`
    sub-cells, more than 32767 distinct lane sets, or a grid without an empty border ring).

    Scene b's raster is ``(8 nx, 8 ny)`` sub-cells (x-major) from ``fine_offset[b]``; each entry
    indexes ``palette`` (int64 lane bits; entry 0 is :data:`UNDECIDED`, the sub-cells a lane edge
    may cross). Whole cells repeat their bits over their 64 sub-cells; a partly covered cell's
    decided sub-cells hold the cell's whole-lane bits plus the sub-cell's (disjoint sets)."""
    nx, ny, offsets = (grid[k].cpu().numpy() for k in ("nx", "ny", "cell_offset"))
    if int((nx * ny).sum()) * SUB * SUB > FINE_MAX_ENTRIES or "inside_bits" not in grid or not _border_empty(grid):
        return None
    bits = grid["inside_bits"].cpu().numpy()
    base = sub["sub_base"].cpu().numpy()
    sub_bits = sub["sub_bits"].cpu().numpy().reshape(-1, SUB * SUB)
    rasters, fine_off, total = [], [], 0
    for off, x, y in zip(offsets, nx, ny):
        cells = np.arange(x * y) + off
        vals = np.repeat(bits[cells][:, None], SUB * SUB, 1)  # (x y, SUB^2)
        part = base[cells] >= 0
        rows = sub_bits[base[cells][part] // (SUB * SUB)]
        vals[part] = np.where(rows == UNDECIDED, UNDECIDED, rows | bits[cells][part][:, None])
        rasters.append(vals.reshape(x, y, SUB, SUB).transpose(0, 2, 1, 3).reshape(-1))  # (SUB x, SUB y) x-major
        fine_off.append(total)
        total += len(rasters[-1])
    values = np.concatenate(rasters)
    palette, index = np.unique(values, return_inverse=True)
    if palette[0] != UNDECIDED:  # entry 0 is UNDECIDED
        palette, index = np.concatenate([[UNDECIDED], palette]), index + 1
    if len(palette) > np.iinfo(np.int16).max:
        return None
    dev = grid["counts"].device
    f64 = lambda v: torch.as_tensor(np.asarray(v, np.float64)[:, None], device=dev)  # noqa: E731  (B, 1) columns
    origin = grid["origin"].cpu().numpy() * SUB
    return {
        "index": torch.as_tensor(index.astype(np.uint8 if len(palette) <= 255 else np.int16), device=dev),
        "palette": torch.as_tensor(palette.astype(np.int64), device=dev),
        "origin_x": f64(origin[:, 0]),
        "origin_y": f64(origin[:, 1]),
        "max_x": f64(nx * SUB - 1),
        "max_y": f64(ny * SUB - 1),
        "fine_offset": f64(fine_off),
        "fine_ny": f64(ny * SUB),
    }


def lane_bits_fine(
    grid: dict[str, torch.Tensor], fine: dict[str, torch.Tensor], px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """:func:`~coworld_rl.rewards.geometry.lane_bits` (same values) through the flat fine table
    (:func:`fine_table`): points ``px, py (B, Q)`` float64 given **times** :data:`SUB` (an exact
    rescaling: ``SUB px - SUB origin == SUB (px - origin)``) -> int64 bitmasks ``(B, Q)``.

    Points off the grid are clamped onto its empty border ring (no lane), so the sub-cell index
    is a handful of float64 ops and one gather; only the points in undecided sub-cells (~1.5%
    on the test split) are tested exactly against their cell's segments."""
    b, q = px.shape
    # clamp_min_ then clamp_max_: clamp_'s value; a tensor pair of bounds runs ~3x slower on CPU
    fx = torch.sub(px, fine["origin_x"]).floor_().clamp_min_(0.0).clamp_max_(fine["max_x"])
    fy = torch.sub(py, fine["origin_y"]).floor_().clamp_min_(0.0).clamp_max_(fine["max_y"])
    pos = fy.add_(fine["fine_offset"]).addcmul_(fx, fine["fine_ny"]).reshape(-1)  # exact integers in float64
    pos = pos.to(torch.int32 if fine["index"].numel() < 2**31 else torch.int64)
    entry = fine["index"].index_select(0, pos)
    out = fine["palette"].index_select(0, entry.to(torch.int32))
    hard = zero_bytes(entry)
    if not hard.numel():
        return out.reshape(b, q)
    # undecided sub-cells: the cell's whole-lane bits plus the exact test of its partial segments
    scene = torch.div(hard, q, rounding_mode="floor")
    local = pos.index_select(0, hard).long() - fine["fine_offset"][:, 0].long().index_select(0, scene)
    ny_f = fine["fine_ny"][:, 0].long().index_select(0, scene)
    shift = int(math.log2(SUB))
    cell = (
        (torch.div(local, ny_f, rounding_mode="floor") >> shift) * grid["ny"].index_select(0, scene)
        + (torch.remainder(local, ny_f) >> shift)
        + grid["cell_offset"].index_select(0, scene)
    )
    out.index_copy_(0, hard, grid["inside_bits"].index_select(0, cell))
    pt, lane = _boundary_hits(
        grid, cell, px.reshape(-1).index_select(0, hard)[None] / SUB, py.reshape(-1).index_select(0, hard)[None] / SUB
    )
    _add_hit_lanes(out, hard, pt, lane)
    return out.reshape(b, q)
