"""NC and TTC (pdms_report §4.1, §4.6): ego/agent contacts with NAVSIM's first-contact rules.

The broad phase keeps the (scene, candidate, agent) triples whose swept boxes overlap
(:func:`candidate_agent_pairs`); the contact test checks the ego box at each state t, projected
k * 0.1 s ahead, against the agent at frame t + k. The reference path tests every state of every
pair (:func:`_contacts`); the default and fast paths add a per-window broad phase
(:func:`_windowed_contacts`) with the same contacts. Shapes: B scenes, G candidates, S = 41
states, N agents, P candidate/agent pairs.
"""

from __future__ import annotations

import math

import torch

from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.geometry import boxes_intersect, cos_angle_to
from coworld_rl.types import DT_SIM as DT

STOPPED_EGO_SPEED = 0.05  # NC: STOPPED_EGO
TTC_STOPPED_SPEED = 5e-3
TTC_OFFSETS = (0, 3, 6, 9)  # 0, 0.3, 0.6, 0.9 s
TTC_V2_LAST_STEP = 31
COS_AHEAD = math.cos(math.radians(30.0))
COS_BEHIND = math.cos(math.radians(150.0))


def candidate_agent_pairs(
    ctx: ScoringContext, geo: dict[str, torch.Tensor], extremes: dict[str, tuple[torch.Tensor, ...]] | None = None
) -> tuple[torch.Tensor, ...]:
    """Broad phase: the (scene, candidate, agent) triples whose swept bounding boxes overlap (the
    ego over its 41 states and their 0.9 s TTC projections, the agent over its 50 frames). Only
    these can ever touch; returns index tensors ``(tb, tg, tn)``. ``extremes``: the per-window
    extremes of :func:`_ego_swept_extremes`, whose minima / maxima over the windows are the same
    values as over the states (min and max are exact); None: one window of all the states."""
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width))[:, None]
    if extremes is None:
        extremes = _ego_swept_extremes(geo, geo["cx"].shape[-1])
    (lo_c, hi_c, lo_p, hi_p), (lo_cy, hi_cy, lo_py, hi_py) = extremes["x"], extremes["y"]
    lo_x, hi_x = torch.minimum(lo_c.amin(-1), lo_p.amin(-1)), torch.maximum(hi_c.amax(-1), hi_p.amax(-1))
    lo_y, hi_y = torch.minimum(lo_cy.amin(-1), lo_py.amin(-1)), torch.maximum(hi_cy.amax(-1), hi_py.amax(-1))
    ex0, ex1, ey0, ey1 = lo_x - r_e, hi_x + r_e, lo_y - r_e, hi_y + r_e  # (B, G)
    ax0, ax1, ay0, ay1 = _agent_bounds(ctx)  # (B, N)
    near = (
        (ex0[..., None] <= ax1[:, None])
        & (ax0[:, None] <= ex1[..., None])
        & (ey0[..., None] <= ay1[:, None])
        & (ay0[:, None] <= ey1[..., None])
    )
    return near.nonzero(as_tuple=True)


def _agent_bounds(ctx: ScoringContext) -> tuple[torch.Tensor, ...]:
    """Per-scene, cached: each agent's bounding box over its valid frames (centre +- bounding
    radius), ``x0, x1, y0, y1 (B, N)``."""
    if "agent_bounds" not in ctx.extras:
        ag, valid = ctx.agents, ctx.agents_valid  # (B, F, N, 5), (B, F, N)
        r_a = 0.5 * torch.hypot(ag[..., 3], ag[..., 4])
        big = torch.finfo(ag.dtype).max
        ctx.extras["agent_bounds"] = (
            torch.where(valid, ag[..., 0] - r_a, torch.full_like(r_a, big)).amin(1),
            torch.where(valid, ag[..., 0] + r_a, torch.full_like(r_a, -big)).amax(1),
            torch.where(valid, ag[..., 1] - r_a, torch.full_like(r_a, big)).amin(1),
            torch.where(valid, ag[..., 1] + r_a, torch.full_like(r_a, -big)).amax(1),
        )
    return ctx.extras["agent_bounds"]


def _ego_swept_extremes(geo: dict[str, torch.Tensor], ws: int) -> dict[str, tuple[torch.Tensor, ...]]:
    """Per window of ``ws`` states, the min and max of the ego centre and of its 0.9 s projection
    (:func:`candidate_agent_pairs`' arithmetic): ``{"x": (lo, hi, proj_lo, proj_hi), "y": ...}``,
    ``(B, G, W)`` each; shared by both broad phases."""
    reach = TTC_OFFSETS[-1] * DT * geo["speed"]
    return {
        axis: (*_window_extremes(geo[c], ws), *_window_extremes(geo[c] + reach * geo[u], ws))
        for axis, c, u in (("x", "cx", "cos"), ("y", "cy", "sin"))
    }


def _agent_frame_tables(ctx: ScoringContext, s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-scene work, done once per context: agent centre x, y and bounding radius at frame
    t + k for every state t and TTC offset k, float32 ``(B, N, S, 4)`` each (invalid frames far
    away), so the contact broad phase is one gather per candidate/agent pair."""
    key = ("ttc_tables", s)
    if key not in ctx.extras:
        f32 = torch.float32
        frame = (
            torch.arange(s, device=ctx.agents.device)[:, None]
            + torch.tensor(TTC_OFFSETS, device=ctx.agents.device)[None]
        )
        far = torch.full_like(ctx.agents[..., 0], 1e9)
        agx = torch.where(ctx.agents_valid, ctx.agents[..., 0], far).to(f32).transpose(1, 2)[:, :, frame]
        agy = torch.where(ctx.agents_valid, ctx.agents[..., 1], far).to(f32).transpose(1, 2)[:, :, frame]
        r_a = (0.5 * torch.hypot(ctx.agents[..., 3], ctx.agents[..., 4])).to(f32).transpose(1, 2)[:, :, frame]
        ctx.extras[key] = (agx.contiguous(), agy.contiguous(), r_a.contiguous())
    return ctx.extras[key]


def _agent_frame_tables_t(ctx: ScoringContext, s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_agent_frame_tables` offset-major, ``(K, B N S)`` each (cached): one gather of
    contiguous rows per (pair, state) list."""
    key = ("ttc_tables_t", s)
    if key not in ctx.extras:
        ctx.extras[key] = tuple(v.reshape(-1, len(TTC_OFFSETS)).T.contiguous() for v in _agent_frame_tables(ctx, s))
    return ctx.extras[key]


def _contacts(ctx: ScoringContext, geo: dict[str, torch.Tensor], tb, tg, tn) -> torch.Tensor:
    """``(P, S, 4)`` bool for the P candidate/agent triples: the ego box at state t shifted by
    k * speed * heading (k = 0, 0.3, 0.6, 0.9 s) intersects the agent at frame t + k.

    Broad phase by bounding circles in float32 (with a 1 cm margin, so it only ever keeps extra
    pairs), exact float64 SAT on the pairs it keeps."""
    s = geo["cx"].shape[-1]
    dev = geo["cx"].device
    f32 = torch.float32
    k_steps = torch.tensor(TTC_OFFSETS, device=dev)
    delta = k_steps.to(torch.float64) * DT
    # ego box centres at state t projected k * 0.1 s ahead, once per candidate: (B, G, S, 4)
    shift = geo["speed"].to(f32)[..., None] * delta.to(f32)
    ex = (geo["cx"].to(f32)[..., None] + shift * geo["cos"].to(f32)[..., None])[tb, tg]
    ey = (geo["cy"].to(f32)[..., None] + shift * geo["sin"].to(f32)[..., None])[tb, tg]  # (P, S, 4)
    agx, agy, r_a = (v[tb, tn] for v in _agent_frame_tables(ctx, s))  # (P, S, 4)
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width)).to(f32)[tb][:, None, None]
    dx, dy = agx - ex, agy - ey
    near = dx * dx + dy * dy <= (r_e + r_a + 0.01) ** 2
    idx = near.nonzero(as_tuple=True)
    out = torch.zeros_like(near)
    if idx[0].numel():
        ip, it, ik = idx
        bb, gg = tb[ip], tg[ip]
        sh = geo["speed"][bb, gg, it] * delta[ik]
        a = ctx.agents[bb, it + k_steps[ik], tn[ip]]
        out[idx] = boxes_intersect(
            geo["cx"][bb, gg, it] + sh * geo["cos"][bb, gg, it],
            geo["cy"][bb, gg, it] + sh * geo["sin"][bb, gg, it],
            geo["h"][bb, gg, it],
            ctx.length[bb],
            ctx.width[bb],
            a[:, 0],
            a[:, 1],
            a[:, 2],
            a[:, 3],
            a[:, 4],
        )
    return out


CONTACT_WINDOW = 8
"""States per time window of the windowed contact broad phase (:func:`_windowed_contacts`)."""
WINDOW_MARGIN = 0.05
"""Metres added to the window bounding boxes: more than the 1 cm circle margin plus float32
rounding, so the window test only ever keeps extra pairs (the contacts equal the full test's)."""


def _window_reduce(x: torch.Tensor, s: int, ws: int, reduce: str) -> torch.Tensor:
    """``x (..., S, K)`` -> ``(..., W)``: min or max over the states of each window of ``ws``
    states (and over K); the last window is padded with the last state."""
    w = -(-s // ws)
    pad = w * ws - s
    if pad:
        x = torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], pad, x.shape[-1])], -2)
    x = x.reshape(*x.shape[:-2], w, ws * x.shape[-1])
    return x.amin(-1) if reduce == "min" else x.amax(-1)


def _agent_window_bounds(ctx: ScoringContext, s: int, ws: int) -> torch.Tensor:
    """Per-scene, cached: the agents' bounding box (centre +- bounding radius) over the frames
    ``t + k`` of each window's states t and TTC offsets k, ``(4, B, N, W)`` float64 (x0, x1, y0,
    y1; empty windows inverted)."""
    key = ("agent_windows", s, ws)
    if key not in ctx.extras:
        dev = ctx.agents.device
        frame = torch.arange(s, device=dev)[:, None] + torch.tensor(TTC_OFFSETS, device=dev)[None]  # (S, 4)
        ag = ctx.agents.transpose(1, 2)[:, :, frame]  # (B, N, S, 4, 5)
        valid = ctx.agents_valid.transpose(1, 2)[:, :, frame]
        r_a = 0.5 * torch.hypot(ag[..., 3], ag[..., 4])
        big = torch.finfo(torch.float64).max
        out = []
        for col in (0, 1):
            lo = torch.where(valid, ag[..., col] - r_a, big)
            hi = torch.where(valid, ag[..., col] + r_a, -big)
            out += [_window_reduce(lo, s, ws, "min"), _window_reduce(hi, s, ws, "max")]
        ctx.extras[key] = torch.stack(out)
    return ctx.extras[key]


def _ego_projection_tables(geo: dict[str, torch.Tensor], rows: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Ego box centres at the states ``rows`` (flat ``(b G + g) S + t`` indices) projected k * 0.1 s
    ahead (k in :data:`TTC_OFFSETS`) in float32: ``x, y (K, R)``, and the heading's ``cos, sin (R,)``
    (conservative filters only: the 1 cm margins cover the float32 rounding). Gathered before the
    arithmetic (elementwise: the same values as computing every state and gathering after)."""
    f32 = torch.float32
    delta = (torch.tensor(TTC_OFFSETS, device=geo["cx"].device, dtype=torch.float64) * DT).to(f32)
    # converted, then gathered (the same values; ~3x faster than gathering float64 first on CPU)
    cx, cy, speed, cos, sin = (
        geo[k].reshape(-1).to(f32).index_select(0, rows) for k in ("cx", "cy", "speed", "cos", "sin")
    )
    shift = delta[:, None] * speed  # (K, R): rows along the fast axis
    return torch.addcmul(cx, shift, cos), torch.addcmul(cy, shift, sin), cos, sin


def _window_extremes(x: torch.Tensor, ws: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``x (..., S)`` -> min and max over each window of ``ws`` states, ``(..., W)`` each (the
    last window holds the remaining states; the same windows as :func:`_window_reduce`'s).
    Reduced time-major, ``(W, ws, rows)`` over the middle axis (vectorised along the rows; 8-wide
    reductions along the last axis cost ~2.5x), after one blocked 2-D transpose."""
    s = x.shape[-1]
    full = s // ws
    xt = x.reshape(-1, s).T.contiguous()  # (S, rows)
    v = xt[: full * ws].view(full, ws, xt.shape[1])
    lo, hi = v.amin(1), v.amax(1)
    if full * ws < s:
        lo = torch.cat([lo, xt[full * ws :].amin(0, keepdim=True)])
        hi = torch.cat([hi, xt[full * ws :].amax(0, keepdim=True)])
    w = lo.shape[0]
    return lo.T.reshape(*x.shape[:-1], w), hi.T.reshape(*x.shape[:-1], w)


def _ego_window_bounds(ctx: ScoringContext, extremes: dict[str, tuple[torch.Tensor, ...]]) -> torch.Tensor:
    """The ego's bounding box (centre and its 0.9 s projection, +- bounding radius + margin) over
    each window, ``(4, B, G, W)`` float64 (x0, x1, y0, y1), from :func:`_ego_swept_extremes`."""
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width))[:, None, None] + WINDOW_MARGIN
    out = []
    for lo, hi, p_lo, p_hi in (extremes["x"], extremes["y"]):
        out += [torch.minimum(lo, p_lo).sub_(r_e), torch.maximum(hi, p_hi).add_(r_e)]
    return torch.stack(out)


def _windowed_contacts(
    ctx: ScoringContext, geo: dict[str, torch.Tensor], tb, tg, tn, extremes: dict | None = None
) -> tuple[torch.Tensor, ...]:
    """:func:`_contacts` with a second broad phase per time window, keeping only the touching pairs.

    For each candidate/agent pair and window of :data:`CONTACT_WINDOW` states, the ego's box
    centres (and their 0.9 s projections) and the agent's frames get a bounding box; only the
    states of overlapping (pair, window) cells go to the per-state bounding-circle test (float32,
    1 cm margin), the (state, offset) cells that pass it to the test of the agent's circle
    against the ego box's own axes, and those to the exact float64 SAT of :func:`_contacts`.
    Every filter only ever keeps extra cells, so the contacts are equal. Returns ``(tb, tg, tn,
    contact (P', S, 4))`` for the P' pairs that touch at least once (the others never count for
    NC or TTC)."""
    b, g, s = geo["cx"].shape
    dev = geo["cx"].device
    ws, n_k = CONTACT_WINDOW, len(TTC_OFFSETS)
    n_ag = ctx.agents.shape[2]
    extremes = _ego_swept_extremes(geo, ws) if extremes is None else extremes
    e = _ego_window_bounds(ctx, extremes).flatten(1, 2).index_select(1, tb * g + tg)  # (4, P, W)
    a = _agent_window_bounds(ctx, s, ws).flatten(1, 2).index_select(1, tb * n_ag + tn)
    overlap = (e[0] <= a[1]) & (a[0] <= e[1]) & (e[2] <= a[3]) & (a[2] <= e[3])  # (P, W)
    # the states of the overlapping windows (those past the last state left out): (pair, state)
    # rows, in (pair, state) order; found per window, then expanded to its states
    ip, iw = overlap.nonzero(as_tuple=True)
    t = (iw[:, None] * ws + torch.arange(ws, device=dev)).reshape(-1)
    ip = ip[:, None].expand(-1, ws).reshape(-1)
    if s % ws:  # the last window's states past the last one
        inside = torch.nonzero(t < s, as_tuple=True)[0]
        ip, t = ip.index_select(0, inside), t.index_select(0, inside)
    empty = torch.zeros(0, dtype=torch.int64, device=dev)
    if not ip.numel():
        return empty, empty, empty, torch.zeros(0, s, n_k, dtype=torch.bool, device=dev)
    qb = tb.index_select(0, ip)
    ego_rows = (qb * g + tg.index_select(0, ip)) * s + t
    agent_rows = (qb * n_ag + tn.index_select(0, ip)) * s + t
    # offset-major (K, R) float32 cells: the rows run along the vectorised axis
    ex, ey, e_cos, e_sin = _ego_projection_tables(geo, ego_rows)  # (K, R), (R,)
    agx, agy, r_a = (v.index_select(1, agent_rows) for v in _agent_frame_tables_t(ctx, s))
    size = torch.stack([ctx.length, ctx.width, 0.5 * torch.hypot(ctx.length, ctx.width)], -1).to(torch.float32)
    r_c = size[:, 2].index_select(0, qb)
    dx, dy = agx.sub_(ex), agy.sub_(ey)  # (K, R) float32
    r_a.add_(0.01)
    # necessary for the SAT to pass (1 cm margin over float32 rounding): bounding circles apart ...
    ik, iq = ((dx * dx).addcmul_(dy, dy) <= (r_a + r_c).square_()).nonzero(as_tuple=True)
    # ... or, for the few (state, offset) cells left, the agent's circle past the ego box along its axes
    cell = ik * len(ego_rows) + iq
    cdx, cdy, cr = (
        dx.view(-1).index_select(0, cell),
        dy.view(-1).index_select(0, cell),
        r_a.view(-1).index_select(0, cell),
    )
    rows_q = ego_rows.index_select(0, iq)
    c_cos, c_sin = e_cos.index_select(0, iq), e_sin.index_select(0, iq)
    half_l, half_w = (0.5 * size[:, :2]).index_select(0, qb.index_select(0, iq)).unbind(-1)
    near = (cdx * c_cos).addcmul_(cdy, c_sin).abs_() <= half_l + cr
    near &= (cdy * c_cos).addcmul_(cdx, c_sin, value=-1.0).abs_() <= half_w + cr
    keep = near.nonzero(as_tuple=True)[0]
    iq, ik = iq.index_select(0, keep), ik.index_select(0, keep)
    pp, st = ip.index_select(0, iq), t.index_select(0, iq)
    bb = tb[pp]
    rows = rows_q.index_select(0, keep)
    cx, cy, hh, sp, cs, sn = (
        geo[k].reshape(-1).index_select(0, rows) for k in ("cx", "cy", "h", "speed", "cos", "sin")
    )
    delta = torch.tensor(TTC_OFFSETS, device=dev, dtype=torch.float64) * DT
    k_steps = torch.tensor(TTC_OFFSETS, device=dev)
    sh = sp * delta[ik]
    ag = ctx.agents[bb, st + k_steps[ik], tn[pp]]
    hit = boxes_intersect(
        cx + sh * cs,
        cy + sh * sn,
        hh,
        ctx.length[bb],
        ctx.width[bb],
        ag[:, 0],
        ag[:, 1],
        ag[:, 2],
        ag[:, 3],
        ag[:, 4],
        a_trig=(cs, sn),
    )  # geo's cos, sin of hh
    # the contact table only for the pairs that touch (few): pair index -> row of the table
    hit = torch.nonzero(hit, as_tuple=True)[0]  # one nonzero for the three selections
    kept, row = torch.unique(pp.index_select(0, hit), sorted=True, return_inverse=True)
    contact = torch.zeros(len(kept), s, n_k, dtype=torch.bool, device=dev)
    contact[row, st.index_select(0, hit), ik.index_select(0, hit)] = True
    return tb[kept], tg[kept], tn[kept], contact


def _first_true(mask: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(any, index of the first True) along ``dim``."""
    return mask.any(dim), mask.to(torch.uint8).argmax(dim)


def collision_metrics(
    ctx: ScoringContext, geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor], reference: bool = False
) -> dict[str, torch.Tensor]:
    """NC (§4.1) and TTC v1/v2 (§4.6) with NAVSIM's first-contact rules, ``(B, G)`` each.

    Per (candidate, agent): NC counts the agent iff its *first* contact is at fault; TTC fails iff
    its first non-skipped projected contact, in (t, k) order, is ahead (or not behind while the
    ego straddles lanes / is off road / has its rear axle in a junction). Equivalent to NAVSIM's
    sequential loops with ignore lists (the loop reference keeps those). ``reference``: test
    every state of every broad-phase pair (:func:`_contacts`) instead of the windowed test."""
    b, g, s = geo["cx"].shape
    dev = geo["cx"].device
    extremes = None if reference else _ego_swept_extremes(geo, CONTACT_WINDOW)  # both broad phases' min / max
    tb, tg, tn = candidate_agent_pairs(ctx, geo, extremes)
    ones = torch.ones(b, g, dtype=torch.float64, device=dev)
    if tb.numel() and not reference:
        tb, tg, tn, contact = _windowed_contacts(ctx, geo, tb, tg, tn, extremes)
    elif tb.numel():
        contact = _contacts(ctx, geo, tb, tg, tn)  # (P, S, 4)
    if tb.numel() == 0:
        return {"nc": ones, "ttc": ones.clone(), "ttc_v2": ones.clone()}
    lateral_fault = flags["multiple_lanes"] | flags["non_drivable"]
    # --- NC: classify each agent's first contact ---
    has, tf = _first_true(contact[..., 0], 1)  # (P,)
    agent = ctx.agents[tb, tf, tn]  # (P, 5)
    h = geo["h"][tb, tg, tf]
    cos_h, sin_h = torch.cos(h), torch.sin(h)
    behind = (
        cos_angle_to(cos_h, sin_h, geo["rx"][tb, tg, tf], geo["ry"][tb, tg, tf], agent[:, 0], agent[:, 1]) < COS_BEHIND
    )
    half = ctx.length[tb] / 2
    bx, by = geo["cx"][tb, tg, tf] + half * cos_h, geo["cy"][tb, tg, tf] + half * sin_h
    front = boxes_intersect(
        bx, by, h, torch.zeros_like(bx), ctx.width[tb], agent[:, 0], agent[:, 1], agent[:, 2], agent[:, 3], agent[:, 4]
    )
    stopped_ego = geo["speed"][tb, tg, tf] <= STOPPED_EGO_SPEED
    at_fault = has & ~stopped_ego & (ctx.agent_stopped[tb, tn] | (~behind & (front | lateral_fault[tb, tg, tf])))

    def to_score(fail: torch.Tensor) -> torch.Tensor:
        count = torch.zeros(b, g, dtype=torch.float64, device=dev).index_put_(
            (tb, tg), fail.to(torch.float64), accumulate=True
        )
        return torch.where(count > 0, 0.0, 1.0).to(torch.float64)

    # --- TTC: each agent's first non-skipped event in (t, k) order ---
    moving = (geo["speed"][tb, tg] >= TTC_STOPPED_SPEED)[..., None]  # (P, S, 1)
    events = contact & moving
    ttc_flag = lateral_fault | flags["rear_junction"]
    offsets = torch.tensor(TTC_OFFSETS, device=dev)

    def ttc(last_step: int) -> torch.Tensor:
        has_e, e = _first_true(events[:, : last_step + 1].reshape(len(tb), -1), 1)
        t_e, k_e = e // len(TTC_OFFSETS), e % len(TTC_OFFSETS)
        ag = ctx.agents[tb, t_e + offsets[k_e], tn]
        he = geo["h"][tb, tg, t_e]
        cosv = cos_angle_to(
            torch.cos(he), torch.sin(he), geo["rx"][tb, tg, t_e], geo["ry"][tb, tg, t_e], ag[:, 0], ag[:, 1]
        )
        return to_score(has_e & ((cosv > COS_AHEAD) | (ttc_flag[tb, tg, t_e] & (cosv >= COS_BEHIND))))

    return {"nc": to_score(at_fault), "ttc": ttc(s - 1), "ttc_v2": ttc(min(TTC_V2_LAST_STEP, s - 1))}
