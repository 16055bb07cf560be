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
GRID_CELL = 1.0
"""Metres: cell size of the per-scene lane lookup grid."""
MAX_BIT_LANES = 62
"""Scenes with at most this many lanes get int64 lane bitmasks (the fast path of area_flags)."""


def nonzero_sparse(mask: torch.Tensor) -> torch.Tensor:
    """``mask.reshape(-1).nonzero()[:, 0]`` (the same indices, ascending) for a mask with few
    True values: the bytes are scanned eight at a time as int64 words, and only the words that
    hold a True are expanded (torch's CPU nonzero costs ~1.2 ns a byte; a word scan ~1/8 of that)."""
    flat = mask.reshape(-1)
    n = flat.numel()
    if n < 4096 or n % 8 or not flat.is_contiguous() or flat.device.type != "cpu":
        return flat.nonzero(as_tuple=True)[0]
    cand = _word_bytes(torch.nonzero(flat.view(torch.uint8).view(torch.int64), as_tuple=True)[0])
    return cand[flat.index_select(0, cand)]


def _word_bytes(words: torch.Tensor) -> torch.Tensor:
    """Byte indices ``(8 W,)`` of int64 word indices ``words (W,)`` (ascending stays ascending)."""
    return words.mul_(8)[:, None].add(torch.arange(8, device=words.device)).reshape(-1)


_BYTE_LO, _BYTE_HI = 0x0101010101010101, 0x8080808080808080 - (1 << 64)  # as int64


def zero_bytes(x: torch.Tensor) -> torch.Tensor:
    """``nonzero_sparse(x == 0)`` for a uint8 tensor with few zeros, without the byte-wise compare:
    the classic word test ``(w - 0x01..01) & ~w & 0x80..80 != 0`` (exactly: w holds a zero byte)
    finds the int64 words with a zero, and only their eight bytes are compared."""
    flat = x.reshape(-1)
    n = flat.numel()
    if flat.dtype != torch.uint8 or n < 4096 or n % 8 or not flat.is_contiguous() or flat.device.type != "cpu":
        return nonzero_sparse(flat == 0)
    w = flat.view(torch.int64)
    has = torch.sub(w, _BYTE_LO).bitwise_and_(torch.bitwise_not(w)).bitwise_and_(_BYTE_HI)  # int64 wraps
    cand = _word_bytes(torch.nonzero(has, as_tuple=True)[0])
    return cand[flat.index_select(0, cand) == 0]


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


def sat_axes(dx, dy, ca, sa, cb, sb, al, aw, bl, bw) -> tuple:
    """The separating-axis test's four ``(|projection|, bound)`` pairs for box A at the origin and
    box B at ``(dx, dy)``; ``ca, sa`` / ``cb, sb`` the cos and sin of their headings, ``*l, *w`` full
    length / width. Array-agnostic (torch for the scorer, numpy for the env's ttc test,
    :func:`coworld_rl.rewards.step._sat_gap`): the same expressions either way. The boxes touch
    or overlap when every projection is ``<=`` its bound."""
    c = abs(ca * cb + sa * sb)  # |cos(bh - ah)|
    s = abs(sa * cb - ca * sb)  # |sin(bh - ah)|
    a1, a2, b1, b2 = al / 2, aw / 2, bl / 2, bw / 2
    eps = 1e-9
    return (
        (abs(dx * ca + dy * sa), a1 + b1 * c + b2 * s + eps),  # axes of box A
        (abs(-dx * sa + dy * ca), a2 + b1 * s + b2 * c + eps),
        (abs(dx * cb + dy * sb), b1 + a1 * c + a2 * s + eps),  # axes of box B
        (abs(-dx * sb + dy * cb), b2 + a1 * s + a2 * c + eps),
    )


def boxes_intersect(ax, ay, ah, al, aw, bx, by, bh, bl, bw, a_trig=None, b_trig=None):
    """Exact intersection test of two oriented rectangles by the separating-axis theorem.

    All arguments broadcast to a common shape; ``*l, *w`` are full length/width. Touching counts as
    intersecting (shapely's ``intersects``). A zero length gives a segment (used for the bumper).
    ``a_trig``, ``b_trig``: ``(cos, sin)`` of ``ah`` / ``bh`` where the caller has them (the same
    values as computing them here). Returns a bool tensor.
    """
    ca, sa = a_trig if a_trig is not None else (torch.cos(ah), torch.sin(ah))
    cb, sb = b_trig if b_trig is not None else (torch.cos(bh), torch.sin(bh))
    (p0, q0), *rest = sat_axes(bx - ax, by - ay, ca, sa, cb, sb, al, aw, bl, bw)
    ok = p0 <= q0
    for p, q in rest:
        ok &= p <= q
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
SEG_FEATURES = ("sx", "sy", "ux", "uy", "length", "radius0", "radius1", "s_min", "s_max", "owner")
"""Columns of a segment feature row (see :class:`LaneGrid`)."""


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
        idx = np.nonzero(ln > 1e-6)[0]
        if not len(idx):
            continue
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


def segment_features(seg, end_tol: float) -> np.ndarray:
    """``(M, F)`` float64 rows in :data:`SEG_FEATURES` order from :func:`polyline_segments` output."""
    start, direc, length, r0, r1, owner, cs, ce, _ = seg
    f = np.zeros((len(start), len(SEG_FEATURES)))
    if len(start):
        f[:, 0:2], f[:, 2:4], f[:, 4], f[:, 5], f[:, 6] = start, direc, length, r0, r1
        f[:, 7] = np.where(cs, -end_tol, -np.inf)
        f[:, 8] = np.where(ce, length + end_tol, np.inf)
        f[:, 9] = owner
    return f


def _contains_np(f: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """numpy twin of :func:`_contains` (features ``f (..., F)``)."""
    rx, ry = px - f[..., 0], py - f[..., 1]
    s = rx * f[..., 2] + ry * f[..., 3]
    sc = np.minimum(np.maximum(s, 0.0), f[..., 4])
    dx, dy = rx - sc * f[..., 2], ry - sc * f[..., 3]
    rad = f[..., 5] + (f[..., 6] - f[..., 5]) * (sc / f[..., 4])
    return (dx * dx + dy * dy <= rad * rad) & (s >= f[..., 7]) & (s <= f[..., 8])


def _contains(f: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Point ``(px, py)`` inside the lane area of segment rows ``f (..., F)`` (capsule of linearly
    varying radius, flat cuts at the lane's ends)."""
    sx, sy, ux, uy, ln, r0, r1, smin, smax, _ = f.unbind(-1)
    rx, ry = px - sx, py - sy
    s = rx * ux + ry * uy
    sc = torch.minimum(s.clamp_min(0.0), ln)
    dx, dy = rx - sc * ux, ry - sc * uy
    rad = r0 + (r1 - r0) * (sc / ln)
    return (dx * dx + dy * dy <= rad * rad) & (s >= smin) & (s <= smax)


@dataclass
class LaneGrid:
    """Lane areas of one scene on a uniform grid (numpy, built once per scene).

    ``features (M, F)``: the segments (:data:`SEG_FEATURES`). Grid of ``shape = (nx, ny)`` cells of
    :data:`GRID_CELL` m from ``origin``; ``inside (nx*ny, L) bool``: lanes whose area contains the
    whole cell; ``starts, counts (nx*ny,)`` + ``segments (K,)``: a CSR list of the segments that
    only partly cover the cell (their lane does not contain it whole), to be tested exactly.
    """

    features: np.ndarray
    origin: np.ndarray
    shape: tuple[int, int]
    inside: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    segments: np.ndarray
    n_lanes: int


def build_lane_grid(
    points: np.ndarray, valid: np.ndarray, radius: np.ndarray, end_tol: float, cell: float = GRID_CELL
) -> LaneGrid:
    """The :class:`LaneGrid` of padded polylines ``points (L, P, 2)`` with capsule ``radius (L, P)``."""
    n_lanes = points.shape[0]
    seg = polyline_segments(points, valid, radius)
    feats = segment_features(seg, end_tol)
    start, direc, length = seg[0], seg[1], seg[2]
    if len(start) == 0:
        return LaneGrid(
            feats,
            np.zeros(2),
            (1, 1),
            np.zeros((1, n_lanes), bool),
            np.zeros(1, np.int64),
            np.zeros(1, np.int64),
            np.zeros(0, np.int64),
            n_lanes,
        )
    end = start + direc * length[:, None]
    rmax = np.maximum(seg[3], seg[4])
    lo = np.minimum(start, end) - rmax[:, None]
    hi = np.maximum(start, end) + rmax[:, None]
    origin = lo.min(0) - cell
    nx, ny = (np.ceil((hi.max(0) - origin) / cell).astype(int) + 2).tolist()
    i0 = np.floor((lo - origin) / cell).astype(int)
    i1 = np.floor((hi - origin) / cell).astype(int)
    nxs, nys = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
    counts = nxs * nys
    sid = np.repeat(np.arange(len(start)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = i0[sid, 0] + local % nxs[sid]
    cy = i0[sid, 1] + local // nxs[sid]
    # touching: the cell's circumcircle reaches the capsule (conservative)
    ccx, ccy = origin[0] + (cx + 0.5) * cell, origin[1] + (cy + 0.5) * cell
    rel = np.stack([ccx, ccy], -1) - start[sid]
    sc = np.clip((rel * direc[sid]).sum(-1), 0, length[sid])
    dist = np.hypot(*(rel - sc[:, None] * direc[sid]).T)
    near = dist <= rmax[sid] + cell * 0.70711 + 1e-9
    sid, cx, cy = sid[near], cx[near], cy[near]
    flat = cx * ny + cy
    # whole cell inside one segment's (convex) area: all four cell corners inside
    f = feats[sid]
    whole = np.ones(len(sid), bool)
    for ox in (0.0, 1.0):
        for oy in (0.0, 1.0):
            whole &= _contains_np(f, origin[0] + (cx + ox) * cell, origin[1] + (cy + oy) * cell)
    owner = feats[sid, 9].astype(np.int64)
    inside = np.zeros((nx * ny, n_lanes), bool)
    inside[flat[whole], owner[whole]] = True
    partial = ~inside[flat, owner]
    flat_p, sid_p = flat[partial], sid[partial]
    order = np.lexsort((owner[partial], flat_p))  # by cell, then lane: a lane's segments are adjacent
    flat_p, sid_p = flat_p[order], sid_p[order]
    cnt = np.bincount(flat_p, minlength=nx * ny).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]]).astype(np.int64)
    return LaneGrid(feats, origin, (nx, ny), inside, starts, cnt, sid_p.astype(np.int64), n_lanes)


def stack_lane_grids(grids: list[LaneGrid], n_lanes: int, device="cpu") -> dict[str, torch.Tensor]:
    """Concatenate per-scene grids into flat batch tensors with global indices (no padding of the
    per-cell lists): ``features (M_tot, F)``, ``inside (C_tot + 1, n_lanes) bool`` (last row: the
    empty "outside" cell), ``starts, counts (C_tot + 1,)``, ``segments (K_tot,)``, and per scene
    ``origin (B, 2)``, ``nx, ny, cell_offset (B,)``."""
    feats, inside, starts, counts, segs = [], [], [], [], []
    seg_off = cell_off = k_off = 0
    offsets = []
    for g in grids:
        feats.append(g.features)
        ins = np.zeros((g.inside.shape[0], n_lanes), bool)
        ins[:, : g.inside.shape[1]] = g.inside
        inside.append(ins)
        starts.append(g.starts + k_off)
        counts.append(g.counts)
        segs.append(g.segments + seg_off)
        offsets.append(cell_off)
        seg_off += len(g.features)
        cell_off += g.inside.shape[0]
        k_off += len(g.segments)
    inside.append(np.zeros((1, n_lanes), bool))
    starts.append(np.zeros(1, np.int64))
    counts.append(np.zeros(1, np.int64))
    f64 = torch.float64
    bits = None
    if n_lanes <= MAX_BIT_LANES:  # lane sets as int64 bitmasks (cheap set algebra in area_flags)
        table = np.concatenate(inside)
        bits = (
            (table.astype(np.int64) << np.arange(n_lanes, dtype=np.int64)).sum(-1)
            if n_lanes
            else np.zeros(len(table), np.int64)
        )
    # float32 features: lane tests resolve ~1e-5 m at 150 m, far below LANE_TOLERANCE, at half the memory traffic
    features = np.concatenate(feats) if seg_off else np.zeros((1, len(SEG_FEATURES)))
    entries = np.concatenate(segs) if k_off else np.zeros(0, np.int64)
    return {
        "features": torch.as_tensor(features, dtype=torch.float32, device=device),
        # the features of every per-cell list entry, in list order: one gather per tested pair
        "entry_features": torch.as_tensor(features[entries], dtype=torch.float32, device=device),
        "inside": torch.as_tensor(np.concatenate(inside), device=device),
        "starts": torch.as_tensor(np.concatenate(starts), device=device),
        "counts": torch.as_tensor(np.concatenate(counts), device=device),
        "segments": torch.as_tensor(np.concatenate(segs) if k_off else np.zeros(0, np.int64), device=device),
        "origin": torch.as_tensor(np.stack([g.origin for g in grids]), dtype=f64, device=device),
        "nx": torch.as_tensor([g.shape[0] for g in grids], dtype=torch.int64, device=device),
        "ny": torch.as_tensor([g.shape[1] for g in grids], dtype=torch.int64, device=device),
        "cell_offset": torch.as_tensor(offsets, dtype=torch.int64, device=device),
        **({"inside_bits": torch.as_tensor(bits, device=device)} if bits is not None else {}),
    }


def _cells_of(grid: dict[str, torch.Tensor], px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Flat global cell index of every point ``(B, Q)`` -> ``(B*Q,)`` (the empty row when outside)."""
    ix = torch.sub(px, grid["origin"][:, None, 0]).div_(GRID_CELL).floor_().long()
    iy = torch.sub(py, grid["origin"][:, None, 1]).div_(GRID_CELL).floor_().long()
    nx, ny = grid["nx"][:, None], grid["ny"][:, None]
    outside = (ix < 0) | (iy < 0) | (ix >= nx) | (iy >= ny)
    flat = ix.mul_(ny).add_(iy).add_(grid["cell_offset"][:, None])
    return flat.masked_fill_(outside, grid["inside"].shape[0] - 1).reshape(-1)  # outside: the empty row


def _boundary_hits(grid: dict[str, torch.Tensor], cell: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """Exact tests of each point against its cell's partly-covering segments.

    Returns ``(point, lane)`` index tensors of the hits (duplicates possible), in point order and,
    within a point, in lane order."""
    cnt = grid["counts"].index_select(0, cell)
    sel = torch.nonzero(cnt, as_tuple=True)[0]
    if not sel.numel():
        empty = torch.zeros(0, dtype=torch.int64, device=cell.device)
        return empty, empty
    c_sel = cnt.index_select(0, sel)
    pair_pt = torch.repeat_interleave(sel, c_sel)
    # position in the flat segment list: the cell's start + rank within the cell
    shift = grid["starts"].index_select(0, cell.index_select(0, sel)) - (torch.cumsum(c_sel, 0) - c_sel)
    pos = torch.repeat_interleave(shift, c_sel) + torch.arange(pair_pt.numel(), device=cell.device)
    f = (
        grid["entry_features"].index_select(0, pos)
        if "entry_features" in grid
        else grid["features"].index_select(0, grid["segments"].index_select(0, pos))
    )
    hit = torch.nonzero(
        _contains(
            f, px.reshape(-1).index_select(0, pair_pt).to(f.dtype), py.reshape(-1).index_select(0, pair_pt).to(f.dtype)
        ),
        as_tuple=True,
    )[0]
    return pair_pt.index_select(0, hit), f[:, 9].index_select(0, hit).long()


def lane_bits(grid: dict[str, torch.Tensor], px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Like :func:`lane_membership` but as int64 bitmasks ``(B, Q)`` (bit l = lane l); needs
    ``grid["inside_bits"]`` (scenes with at most :data:`MAX_BIT_LANES` lanes)."""
    b, q = px.shape
    cell = _cells_of(grid, px, py)
    out = grid["inside_bits"].index_select(0, cell).clone()
    pt, lane = _boundary_hits(grid, cell, px, py)
    if pt.numel():
        key = pt * 64 + lane
        first = torch.ones_like(key, dtype=torch.bool)
        first[1:] = key[1:] != key[:-1]  # a lane's segments are adjacent: keep one hit per lane
        out.index_add_(0, pt[first], torch.ones_like(lane[first]) << lane[first])
    return out.reshape(b, q)


def lane_membership(grid: dict[str, torch.Tensor], px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Which lanes' areas contain each point: ``px, py (B, Q)`` -> ``(B, Q, L)`` bool.

    Cells wholly inside a lane answer from the table; only the segments that partly cover a
    point's cell are tested exactly (one flat list of (point, segment) pairs for the batch).
    """
    b, q = px.shape
    cell = _cells_of(grid, px, py)
    out = grid["inside"].index_select(0, cell)  # (B*Q, L)
    pt, lane = _boundary_hits(grid, cell, px, py)
    if pt.numel():
        out[pt, lane] = True
    return out.reshape(b, q, -1)
