"""Cheap ego-centred top-down RGB frames drawn with numpy (no pygame).

The view is rotated with the ego: the ego sits at the image centre pointing **up**; image right is
the ego's +y (the driver's right, highway-env handedness). One pixel is ``meters_per_pixel``.

Road surface comes from a k-d tree over lane-centre samples (every 0.5 m): a pixel is road when it
lies within half a lane width of the nearest sample, and a lane marking when it lies near that
half-width (boundaries between lanes and road edges). Agents are filled boxes.

Colours (RGB): off-road black; road grey, lanes on the route lighter and blue-tinted (when
``route_tint``); markings white; other vehicles blue; static obstacles red; the ego green.

The route tint is a stated choice of the observation, on by default: the route is navigation
information a benchmark may give its planners (NAVSIM gives its route, and the command comes
from it), and it is already in the Observation as ``lane_on_route``. ``eval`` records the choice in
every ``summary.json`` (``observation.route_tint``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

OFFROAD = np.array([0, 0, 0], np.uint8)
ROAD = np.array([70, 70, 70], np.uint8)
ROUTE = np.array([95, 95, 120], np.uint8)
MARKING = np.array([220, 220, 220], np.uint8)
VEHICLE = np.array([40, 110, 255], np.uint8)
OBSTACLE = np.array([255, 60, 30], np.uint8)
EGO = np.array([30, 230, 60], np.uint8)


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


class TopDownRenderer:
    """Renders frames of one episode's map.

    ``centre_points (M, 2)`` world lane-centre samples, ``half_width (M,)``, ``on_route (M,)`` bool.
    """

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
        dist, idx = self.tree.query(pts, k=1, distance_upper_bound=8.0)
        ok = np.isfinite(dist)
        idx = np.where(ok, idx, 0)
        hw = self.half_width[idx]
        road = ok & (dist <= hw)
        mark = ok & (np.abs(dist - hw) <= self.mark_tol)
        img = np.empty((n * n, 3), np.uint8)
        img[:] = OFFROAD
        img[road] = ROAD
        if self.cfg.route_tint:
            img[road & self.on_route[idx]] = ROUTE
        img[mark] = MARKING
        if len(boxes):
            self._boxes(img, pts, boxes, kinds, ego_pose)
        return img.reshape(n, n, 3).transpose(2, 0, 1)

    def _boxes(self, img: np.ndarray, pts: np.ndarray, boxes: np.ndarray, kinds: np.ndarray, ego_pose) -> None:
        reach = self.cfg.image_size * self.cfg.meters_per_pixel * 0.75 + 5
        near = np.hypot(boxes[:, 0] - ego_pose[0], boxes[:, 1] - ego_pose[1]) < reach
        order = np.argsort(kinds == 2, kind="stable")  # ego last, on top
        for i in order:
            if not near[i]:
                continue
            x, y, psi, length, width = boxes[i]
            dx, dy = pts[:, 0] - x, pts[:, 1] - y
            cs, sn = np.cos(psi), np.sin(psi)
            lon = cs * dx + sn * dy
            lat = -sn * dx + cs * dy
            inside = (np.abs(lon) <= length / 2) & (np.abs(lat) <= width / 2)
            img[inside] = (VEHICLE, OBSTACLE, EGO)[int(kinds[i])]
