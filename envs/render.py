"""Cheap ego-centred top-down RGB frames drawn with numpy (no pygame).

The view is rotated with the ego: the ego sits at the image centre pointing **up**; image right is
the ego's +y (the driver's right, highway-env handedness). One pixel is ``meters_per_pixel``.

Road surface comes from a k-d tree over lane-centre samples (every 0.5 m): a pixel is road when it
lies within half a lane width of the nearest sample, and a lane marking when it lies near that
half-width (boundaries between lanes and road edges). Agents are filled boxes.

Per-episode cache (the frames stay bit-identical, ``tests/test_render.py``): the map is static, so
a 0.5 m world grid of the cells that can hold a road or marking pixel (lane samples dilated by the
largest half-width + marking tolerance) is built once per map, and each frame queries the k-d tree
only for its pixels in those cells (the others are off-road by construction: farther than any
threshold from every sample). Each box is tested only on the pixel window around it (all windows
in one pass). The k-d
query of a pixel does not depend on the other pixels queried, so the subset gives the same
distances and indices. ``TopDownRenderer.cache_road = False`` renders without it (``bench/env.py
--no-cache`` measures both).

Colours (RGB): off-road black; road grey, lanes on the route lighter and blue-tinted (when
``route_tint``); markings white; other vehicles blue; static obstacles red; the ego green.

The route tint is a stated choice of the observation, on by default: the route is navigation
information a benchmark may give its planners (NAVSIM gives its route, and the command comes
from it), and it is already in the Observation as ``lane_on_route``. ``eval`` records the choice in
every ``summary.json`` (``observation.route_tint``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree

OFFROAD = np.array([0, 0, 0], np.uint8)
ROAD = np.array([70, 70, 70], np.uint8)
ROUTE = np.array([95, 95, 120], np.uint8)
MARKING = np.array([220, 220, 220], np.uint8)
VEHICLE = np.array([40, 110, 255], np.uint8)
OBSTACLE = np.array([255, 60, 30], np.uint8)
EGO = np.array([30, 230, 60], np.uint8)
BOX_COLOURS = np.stack([VEHICLE, OBSTACLE, EGO])
"""Colours of the box kinds 0 vehicle, 1 obstacle, 2 ego."""
PALETTE = np.stack([OFFROAD, ROAD, ROUTE, MARKING])
"""Colours of the road codes 0 off-road, 1 road, 2 route, 3 marking (:meth:`TopDownRenderer._road`)."""


@dataclass
class RenderConfig:
    """Top-down frame geometry."""

    image_size: int = 64
    """Frames are ``image_size`` x ``image_size`` pixels."""
    meters_per_pixel: float = 1.0
    """Ground resolution (the view spans image_size * meters_per_pixel metres)."""
    route_tint: bool = True
    """Tint the route's roads (navigation information, like NAVSIM's route); False draws every road alike."""

    def __post_init__(self) -> None:
        if not 8 <= self.image_size <= 1024:
            raise ValueError(f"RenderConfig.image_size must be in [8, 1024], got {self.image_size}")
        if not 0.05 <= self.meters_per_pixel <= 5:
            raise ValueError(f"RenderConfig.meters_per_pixel must be in [0.05, 5], got {self.meters_per_pixel}")


class NearRoadGrid:
    """World cells (``cell`` metres) that may hold a point within ``reach`` of a sample: the cells
    of the samples dilated by ``ceil(reach / cell) + 1`` cells (a point within ``reach`` of a
    sample lies at most that many cells away in x and in y; the +1 absorbs rounding at cell edges).
    Built once per map (a few ms); :meth:`near` is one floor and one gather per point."""

    def __init__(self, points: np.ndarray, reach: float, cell: float = 2.0):
        r = int(math.ceil(reach / cell)) + 1
        self.cell = float(cell)
        self.origin = points.min(0) - (r + 1) * cell
        ij = np.floor((points - self.origin) / cell).astype(np.int64)
        shape = tuple(ij.max(0) + r + 2)
        occ = np.zeros(shape, bool)
        occ[ij[:, 0], ij[:, 1]] = True
        # the square dilation as a row pass then a column pass (the same mask: a square is the
        # Minkowski sum of the two segments), each a running maximum (linear in the grid's size)
        rows = maximum_filter1d(occ.view(np.uint8), 2 * r + 1, axis=0, mode="constant", cval=0)
        self.mask = maximum_filter1d(rows, 2 * r + 1, axis=1, mode="constant", cval=0).view(bool)

    def near(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``(P,)`` bool for world points ``x, y (P,)``: False means farther than ``reach`` from every sample."""
        i = np.floor((x - self.origin[0]) / self.cell).astype(np.int64)
        j = np.floor((y - self.origin[1]) / self.cell).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < self.mask.shape[0]) & (j < self.mask.shape[1])
        out = np.zeros(len(x), bool)
        out[inside] = self.mask[i[inside], j[inside]]
        return out


class TopDownRenderer:
    """Renders frames of one episode's map.

    ``centre_points (M, 2)`` world lane-centre samples, ``half_width (M,)``, ``on_route (M,)`` bool.
    """

    cache_road = True
    """Build the per-map :class:`NearRoadGrid` and query only near-road pixels (bit-identical frames)."""
    near_cell = 0.5
    """Cell of the near-road grid (m): a finer grid leaves fewer far pixels to the k-d query (a 2 m
    grid queried ~1.6x the pixels a 0.5 m one does on a highway) and costs a few ms per map."""

    def __init__(self, cfg: RenderConfig, centre_points: np.ndarray, half_width: np.ndarray, on_route: np.ndarray):
        self.cfg = cfg
        self.tree = cKDTree(centre_points)
        self.half_width = half_width
        self.on_route = on_route
        n, m = cfg.image_size, cfg.meters_per_pixel
        c = (np.arange(n) - n / 2 + 0.5) * m
        # pixel (row r, col c): ego x = -(row offset) (up is forward), ego y = col offset (right)
        ex = -c[:, None].repeat(n, 1)
        ey = c[None, :].repeat(n, 0)
        self.grid = np.stack([ex.ravel(), ey.ravel()], -1)  # (n*n, 2) ego frame
        self.mark_tol = max(0.3, 0.5 * m)
        # every pixel farther than this from all samples is off-road (road: <= hw, marking: <= hw + tol)
        self.reach = float(np.max(half_width)) + self.mark_tol if len(half_width) else 0.0
        self.cached = bool(self.cache_road)
        self.near = (
            NearRoadGrid(np.asarray(centre_points, float), self.reach, self.near_cell)
            if self.cached and len(half_width)
            else None
        )

    def frame(self, ego_pose: np.ndarray, boxes: np.ndarray, kinds: np.ndarray) -> np.ndarray:
        """One frame (3, n, n) uint8.

        ``ego_pose (3,)`` world (x, y, psi) of the camera (the ego centre); ``boxes (A, 5)`` world
        (x, y, psi, length, width) of other objects, ``kinds (A,)`` 0 vehicle / 1 obstacle; the ego
        box is drawn last from ``boxes[0]`` when ``kinds[0] == 2``.
        """
        n = self.cfg.image_size
        c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
        g = self.grid
        wx = ego_pose[0] + c * g[:, 0] - s * g[:, 1]
        wy = ego_pose[1] + s * g[:, 0] + c * g[:, 1]
        pts = np.stack([wx, wy], -1)
        code = np.zeros(n * n, np.uint8)  # road codes, 0 = off-road (see PALETTE)
        if self.near is not None:  # only pixels that can be road or marking (same result, fewer queries)
            sub = np.nonzero(self.near.near(wx, wy))[0]
            code[sub] = self._road(pts[sub])
        else:
            code[:] = self._road(pts)
        img = PALETTE.take(
            code, axis=0
        )  # one gather instead of painting each class in turn (the same pixels; take: 3x faster than [code])
        if len(boxes):
            self._boxes(img, pts, boxes, kinds, ego_pose)
        return img.reshape(n, n, 3).transpose(2, 0, 1)

    def _road(self, pts: np.ndarray) -> np.ndarray:
        """``(P,)`` uint8 road codes (:data:`PALETTE`) of world points ``pts (P, 2)``: road, then the
        route's tint over road, then markings over both (the painting order of the classes)."""
        if not len(pts):
            return np.zeros(0, np.uint8)
        # farther than ``reach`` is off-road whatever the distance: with the cache, the k-d search stops there
        bound = min(8.0, self.reach * (1 + 1e-9) + 1e-9) if self.cached else 8.0
        dist, idx = self.tree.query(pts, k=1, distance_upper_bound=bound)
        ok = np.isfinite(dist)
        idx = np.where(ok, idx, 0)
        hw = self.half_width[idx]
        road = ok & (dist <= hw)
        mark = ok & (np.abs(dist - hw) <= self.mark_tol)
        code = road.astype(np.uint8)
        if self.cfg.route_tint:
            code[road & self.on_route[idx]] = 2
        code[mark] = 3
        return code

    def _boxes(self, img: np.ndarray, pts: np.ndarray, boxes: np.ndarray, kinds: np.ndarray, ego_pose) -> None:
        n, m = self.cfg.image_size, self.cfg.meters_per_pixel
        reach = n * m * 0.75 + 5
        near = np.hypot(boxes[:, 0] - ego_pose[0], boxes[:, 1] - ego_pose[1]) < reach
        order = np.argsort(kinds == 2, kind="stable")  # ego last, on top
        if self.cached:
            self._boxes_windowed(img, pts, boxes, kinds, ego_pose, near, order)
            return
        for i in order:
            if not near[i]:
                continue
            x, y, psi, length, width = boxes[i]
            dx, dy = pts[:, 0] - x, pts[:, 1] - y
            cs, sn = np.cos(psi), np.sin(psi)
            lon = cs * dx + sn * dy
            lat = -sn * dx + cs * dy
            inside = (np.abs(lon) <= length / 2) & (np.abs(lat) <= width / 2)
            img[inside] = BOX_COLOURS[int(kinds[i])]

    def _boxes_windowed(self, img, pts, boxes, kinds, ego_pose, near, order) -> None:
        """The boxes of :meth:`_boxes`, each tested only on the pixel window around it, all windows
        at once: the same per-pixel arithmetic (per-box scalars repeated over the box's pixels),
        and a pixel takes the colour of the last box in painting order that holds it."""
        n, m = self.cfg.image_size, self.cfg.meters_per_pixel
        c, s = math.cos(ego_pose[2]), math.sin(ego_pose[2])
        dx0, dy0 = boxes[:, 0] - ego_pose[0], boxes[:, 1] - ego_pose[1]
        bx, by = (c * dx0 + s * dy0).tolist(), (-s * dx0 + c * dy0).tolist()  # box centres, ego frame
        rad = (0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + m).tolist()  # circumradius + one pixel
        half = n * m / 2
        near &= (np.abs(bx) <= half + np.array(rad)) & (np.abs(by) <= half + np.array(rad))
        flats, owners = [], []
        for i in order.tolist():
            if not near[i]:
                continue
            r = rad[i]
            rows = _span(n / 2 - 0.5 - (bx[i] + r) / m, n / 2 - 0.5 - (bx[i] - r) / m, n)
            cols = _span(n / 2 - 0.5 + (by[i] - r) / m, n / 2 - 0.5 + (by[i] + r) / m, n)
            if len(rows) and len(cols):
                flats.append((rows[:, None] * n + cols[None, :]).ravel())
                owners.append(i)
        if not owners:
            return
        sizes = [len(f) for f in flats]
        flat = np.concatenate(flats)
        own = np.repeat(owners, sizes)
        b = boxes[own]
        # np.cos / np.sin of each box's heading as a scalar, as the one-box-at-a-time loop takes them
        cs = np.repeat([np.cos(boxes[i, 2]) for i in owners], sizes)
        sn = np.repeat([np.sin(boxes[i, 2]) for i in owners], sizes)
        p = pts[flat]
        dx, dy = p[:, 0] - b[:, 0], p[:, 1] - b[:, 1]
        lon = cs * dx + sn * dy
        lat = -sn * dx + cs * dy
        inside = (np.abs(lon) <= b[:, 3] / 2) & (np.abs(lat) <= b[:, 4] / 2)
        hit, who = flat[inside], own[inside]
        # the entries run in painting order: keep each pixel's last one (the box drawn on top)
        _, first_rev = np.unique(hit[::-1], return_index=True)
        top = len(hit) - 1 - first_rev
        img[hit[top]] = BOX_COLOURS[kinds[who[top]].astype(np.int64)]


def _span(lo: float, hi: float, n: int) -> np.ndarray:
    """Integer indices in ``[floor(lo), ceil(hi)]`` clipped to ``[0, n)``."""
    return np.arange(max(0, math.floor(lo)), min(n, math.ceil(hi) + 1))
