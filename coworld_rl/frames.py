"""World <-> ego frame transforms (the one helper for frames; DESIGN §3).

highway-env's world frame has +x along the road and **+y to the driver's right** (lane index grows
to the right). The ego frame is a rigid transform of it: origin at the ego centre, +x along the ego
heading, and the same handedness, so a left lane change has y < 0 in the ego frame too and a
positive heading change is a right turn. Nothing is mirrored anywhere in the library.

All functions accept numpy arrays or torch tensors with any leading batch dims.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def _lib(x):
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import torch

    return torch


def world_to_ego_points(points, origin):
    """(..., 2) world points -> ego frame of ``origin`` = (x, y, psi) (shape (3,) or broadcastable (..., 3))."""
    xp = _lib(points)
    dx = points[..., 0] - origin[..., 0]
    dy = points[..., 1] - origin[..., 1]
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    return xp.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def ego_to_world_points(points, origin):
    """(..., 2) ego-frame points -> world frame, inverse of :func:`world_to_ego_points`."""
    xp = _lib(points)
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    x, y = points[..., 0], points[..., 1]
    return xp.stack([c * x - s * y + origin[..., 0], s * x + c * y + origin[..., 1]], -1)


def world_to_ego_poses(poses, origin):
    """(..., 3) world poses (x, y, psi) -> ego frame of ``origin``; psi wrapped to [-pi, pi)."""
    xp = _lib(poses)
    xy = world_to_ego_points(poses[..., :2], origin)
    return xp.concatenate([xy, wrap_angle(poses[..., 2:3] - origin[..., 2:3])], -1)


def ego_to_world_poses(poses, origin):
    """(..., 3) ego-frame poses -> world frame."""
    xp = _lib(poses)
    xy = ego_to_world_points(poses[..., :2], origin)
    return xp.concatenate([xy, wrap_angle(poses[..., 2:3] + origin[..., 2:3])], -1)


def world_to_ego_vectors(vectors, heading):
    """(..., 2) world vectors (velocities) rotated into an ego frame with heading ``heading``."""
    xp = _lib(vectors)
    c, s = xp.cos(heading), xp.sin(heading)
    return xp.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], -1)


def ego_to_world_vectors(vectors, heading):
    """Inverse of :func:`world_to_ego_vectors`."""
    xp = _lib(vectors)
    c, s = xp.cos(heading), xp.sin(heading)
    return xp.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], -1)
