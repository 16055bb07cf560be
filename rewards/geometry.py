"""Geometry for the scorer: oriented boxes, separating-axis intersection, lane areas on a grid.

Everything here is batched torch (any leading dims) except :func:`build_segment_grid`, which runs
once per scene in numpy when a :class:`~coworld_rl.rewards.context.ScoringContext` is prepared.

Lane areas. highway-env has no road polygons, only lanes (polyline + width). A lane's area is the
union, over its polyline segments, of the *capsule* of radius ``width/2`` around the segment,
except that the lane's first and last points are cut flat (a point before the first point or past
the last one is outside). Capsules rather than rectangles close the wedge gaps a polyline leaves on
the outside of a bend (roundabout rings). The drivable area is the union of all lanes.

Boundary rule (NAVSIM pitfall): shapely's ``contains`` excludes boundary points, which on a lane
tiling means a point on the line between two adjacent lanes is in neither, and a 2 m car offset
1 m inside a 4 m outer lane touches the road edge exactly, so DAC would turn on float noise. We
instead count a point as inside a lane if it lies within ``width/2 + LANE_TOLERANCE`` of the lane
(and within ``LANE_TOLERANCE`` of its ends): boundary points and float noise are *inside*; a
point 2 cm outside is outside. Tests pin both sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

LANE_TOLERANCE = 0.01
"""Metres: a point this close outside a lane's edge still counts as inside (see module doc)."""
GRID_CELL = 2.0
"""Metres: cell size of the per-scene segment lookup grid."""


# ----------------------------------------------------------------------------------------- boxes
def box_corners(x, y, h, length, width):
    """Corners of oriented boxes, in NAVSIM's ring order FL, RL, RR, FR.

    ``x, y, h (...)``, ``length, width`` broadcastable to ``(...)``. Returns ``(..., 4, 2)``.
    "Left" is the +90 degree side of the heading in the frame's own axes, which in highway-env's
    handedness (+y = driver's right) is the driver's right; only the front pair (indices 0, 3:
    the bumper) matters to the metrics, and it is symmetric.
    """
    c, s = torch.cos(h)[..., None], torch.sin(h)[..., None]
    sign_l = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=x.dtype, device=x.device)
    sign_w = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=x.dtype, device=x.device)
    dl = sign_l * (torch.as_tensor(length, dtype=x.dtype, device=x.device) / 2)[..., None]
    dw = sign_w * (torch.as_tensor(width, dtype=x.dtype, device=x.device) / 2)[..., None]
    cx = x[..., None] + dl * c - dw * s
    cy = y[..., None] + dl * s + dw * c
    return torch.stack([cx, cy], -1)


def boxes_intersect(ax, ay, ah, al, aw, bx, by, bh, bl, bw):
    """Exact intersection test of two oriented rectangles by the separating-axis theorem.

    All arguments broadcast to a common shape; ``*l, *w`` are full length/width. Touching counts as
    intersecting (shapely's ``intersects``). A zero length gives a segment (used for the bumper).
    Returns a bool tensor.
    """
    dx, dy = bx - ax, by - ay
    ca, sa = torch.cos(ah), torch.sin(ah)
    cb, sb = torch.cos(bh), torch.sin(bh)
    c = (ca * cb + sa * sb).abs()  # |cos(bh - ah)|
    s = (sa * cb - ca * sb).abs()  # |sin(bh - ah)|
    a1, a2, b1, b2 = al / 2, aw / 2, bl / 2, bw / 2
    eps = 1e-9
    # axes of box A
    ok = (dx * ca + dy * sa).abs() <= a1 + b1 * c + b2 * s + eps
    ok &= (-dx * sa + dy * ca).abs() <= a2 + b1 * s + b2 * c + eps
    # axes of box B
    ok &= (dx * cb + dy * sb).abs() <= b1 + a1 * c + a2 * s + eps
    ok &= (-dx * sb + dy * cb).abs() <= b2 + a1 * s + a2 * c + eps
    return ok


def cos_angle_to(hx, hy, px, py, qx, qy):
    """Cosine of the angle between heading ``(hx, hy)`` (unit) and the vector p -> q, clipped to
    [-1, 1]. nuPlan's ``is_agent_ahead/behind`` take ``arccos`` of this; a literal arccos returns
    NaN when rounding pushes the cosine of a dead-ahead agent past 1, so we clip (equivalently,
    compare cosines against cos(30 deg) / cos(150 deg)). A zero vector gives 0 (90 degrees)."""
    vx, vy = qx - px, qy - py
    n = torch.sqrt(vx * vx + vy * vy)
    cosv = (hx * vx + hy * vy) / n.clamp_min(1e-12)
    return torch.where(n > 1e-12, cosv, torch.zeros_like(cosv)).clamp(-1.0, 1.0)


# ----------------------------------------------------------------------------------------- lanes
@dataclass
class SegmentGrid:
    """Polyline segments of one scene plus a uniform grid mapping each cell to the segments whose
    (capsule) area can reach it. numpy, built once per scene.

    ``start (M, 2)``, ``direction (M, 2)`` unit, ``length (M,)``, ``radius0/radius1 (M,)`` capsule
    radius at either end (half width + tolerance), ``owner (M,)`` lane index, ``cut_start/cut_end
    (M,)`` the lane's first/last segment (flat cut), ``cumlen (M,)`` arclength of the segment start
    along its polyline. Grid: ``origin (2,)``, ``shape (nx, ny)``, ``cells (nx*ny, K)`` segment ids,
    -1 padded.
    """

    start: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    radius0: np.ndarray
    radius1: np.ndarray
    owner: np.ndarray
    cut_start: np.ndarray
    cut_end: np.ndarray
    cumlen: np.ndarray
    origin: np.ndarray
    shape: tuple[int, int]
    cells: np.ndarray


def polyline_segments(points: np.ndarray, valid: np.ndarray, radius: np.ndarray):
    """Segments of padded polylines ``points (L, P, 2)``, ``valid (L, P)``, ``radius (L, P)``.

    Returns ``(start, direction, length, r0, r1, owner, cut_start, cut_end, cumlen)`` over all
    non-degenerate segments. Zero-length steps (repeated points) are dropped.
    """
    out = [[] for _ in range(9)]
    for lane in range(points.shape[0]):
        p = points[lane][valid[lane]].astype(np.float64)
        r = radius[lane][valid[lane]].astype(np.float64)
        if len(p) < 2:
            continue
        d = np.diff(p, axis=0)
        ln = np.hypot(d[:, 0], d[:, 1])
        keep = ln > 1e-6
        if not keep.any():
            continue
        idx = np.nonzero(keep)[0]
        cum = np.concatenate([[0.0], np.cumsum(ln)])[:-1]
        out[0].append(p[idx])
        out[1].append(d[idx] / ln[idx, None])
        out[2].append(ln[idx])
        out[3].append(r[idx])
        out[4].append(r[idx + 1])
        out[5].append(np.full(len(idx), lane))
        cs = np.zeros(len(idx), bool)
        ce = np.zeros(len(idx), bool)
        cs[0] = True
        ce[-1] = True
        out[6].append(cs)
        out[7].append(ce)
        out[8].append(cum[idx])
    if not out[0]:
        z = np.zeros((0,))
        return np.zeros((0, 2)), np.zeros((0, 2)), z, z, z, np.zeros(0, int), np.zeros(0, bool), np.zeros(0, bool), z
    return tuple(np.concatenate(o) for o in out)


def build_segment_grid(points: np.ndarray, valid: np.ndarray, radius: np.ndarray,
                       cell: float = GRID_CELL) -> SegmentGrid:
    """Segments of the polylines and the cell -> segment lookup (see :class:`SegmentGrid`)."""
    start, direc, length, r0, r1, owner, cs, ce, cum = polyline_segments(points, valid, radius)
    end = start + direc * length[:, None]
    if len(start) == 0:
        return SegmentGrid(start, direc, length, r0, r1, owner, cs, ce, cum, np.zeros(2), (1, 1),
                           np.full((1, 1), -1, np.int64))
    rmax = np.maximum(r0, r1)
    lo = np.minimum(start, end) - rmax[:, None]
    hi = np.maximum(start, end) + rmax[:, None]
    origin = lo.min(0) - cell
    nx, ny = (np.ceil((hi.max(0) - origin) / cell).astype(int) + 2).tolist()
    i0 = np.floor((lo - origin) / cell).astype(int)
    i1 = np.floor((hi - origin) / cell).astype(int)
    # candidate (segment, cell) pairs from each capsule's bounding box, then an exact distance cut
    nxs, nys = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
    counts = nxs * nys
    seg = np.repeat(np.arange(len(start)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = i0[seg, 0] + local % nxs[seg]
    cy = i0[seg, 1] + local // nxs[seg]
    centre = origin + (np.stack([cx, cy], -1) + 0.5) * cell
    rel = centre - start[seg]
    s = np.clip((rel * direc[seg]).sum(-1), 0, length[seg])
    dist = np.hypot(*(rel - s[:, None] * direc[seg]).T)
    near = dist <= rmax[seg] + cell * 0.7072 + 1e-6
    seg, flat = seg[near], (cx * ny + cy)[near]
    order = np.lexsort((seg, flat))
    seg, flat = seg[order], flat[order]
    first = np.searchsorted(flat, flat, side="left")
    rank = np.arange(len(flat)) - first
    k = int(rank.max()) + 1 if len(rank) else 1
    cells = np.full((nx * ny, k), -1, np.int64)
    cells[flat, rank] = seg
    return SegmentGrid(start, direc, length, r0, r1, owner, cs, ce, cum, origin, (nx, ny), cells)


CELL_FEATURES = ("sx", "sy", "ux", "uy", "length", "radius0", "radius1", "s_min", "s_max", "owner")
"""Per (cell, slot) segment features stored in a grid's ``cell_data``; empty slots have radius -1."""


def cell_table(grid: SegmentGrid, end_tol: float) -> np.ndarray:
    """``(C + 1, K, F)`` float64: the features of every cell's candidate segments (row C and
    unused slots empty), so a point query is one gather. ``s_min/s_max`` bound the along-segment
    coordinate (flat cuts at the lane's ends, ``end_tol`` past them)."""
    feats = np.zeros((len(grid.start) + 1, len(CELL_FEATURES)))
    feats[-1, CELL_FEATURES.index("radius0")] = feats[-1, CELL_FEATURES.index("radius1")] = -1.0
    feats[-1, CELL_FEATURES.index("length")] = 1.0
    if len(grid.start):
        feats[:-1, 0:2] = grid.start
        feats[:-1, 2:4] = grid.direction
        feats[:-1, 4] = grid.length
        feats[:-1, 5] = grid.radius0
        feats[:-1, 6] = grid.radius1
        feats[:-1, 7] = np.where(grid.cut_start, -end_tol, -np.inf)
        feats[:-1, 8] = np.where(grid.cut_end, grid.length + end_tol, np.inf)
        feats[:-1, 9] = grid.owner
    cells = np.concatenate([grid.cells, np.full((1, grid.cells.shape[1]), -1)], 0)
    return feats[cells]  # -1 picks the empty last row


def points_in_grid(px, py, origin, nx, ny, cell_data):
    """Lane-area membership of points against each point's cell's candidate segments.

    ``px, py (B, Q)`` points per scene; ``origin (B, 2)``, ``nx, ny (B,)`` int64, ``cell_data
    (B, C+1, K, F)`` (:func:`cell_table`, padded; row C is empty). Returns ``(hit (B, Q, K) bool,
    owner (B, Q, K) int64)``.
    """
    ix = torch.floor((px - origin[:, None, 0]) / GRID_CELL).long()
    iy = torch.floor((py - origin[:, None, 1]) / GRID_CELL).long()
    inside = (ix >= 0) & (iy >= 0) & (ix < nx[:, None]) & (iy < ny[:, None])
    flat = torch.where(inside, ix * ny[:, None] + iy, torch.full_like(ix, cell_data.shape[1] - 1))
    b = torch.arange(px.shape[0], device=px.device)[:, None]
    f = cell_data[b, flat]  # (B, Q, K, F)
    sx, sy, ux, uy, ln, r0, r1, smin, smax, owner = f.unbind(-1)
    rx, ry = px[..., None] - sx, py[..., None] - sy
    s = rx * ux + ry * uy
    sc = torch.minimum(s.clamp_min(0.0), ln)
    dx, dy = rx - sc * ux, ry - sc * uy
    rad = r0 + (r1 - r0) * (sc / ln)
    hit = (dx * dx + dy * dy <= rad * rad) & (rad >= 0) & (s >= smin) & (s <= smax)
    return hit, owner.long()
