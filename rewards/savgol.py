"""Savitzky-Golay filters as precomputed matrices (exact copies of ``scipy.signal.savgol_filter``).

The filter is linear in its input, so for a fixed signal length ``n`` the whole operation (mode
``'interp'``, SciPy's default, which NAVSIM uses) is an ``(n, n)`` matrix ``M`` with
``savgol_filter(y, ...) == M @ y``. We build ``M`` once by filtering the identity and apply it to
batched torch signals. Even windows (NAVSIM's window 8) are passed to SciPy unchanged, so they
get SciPy's own handling (>= 1.8 accepts them).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import torch


@cache
def savgol_matrix_np(n: int, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """``(n, n)`` float64 matrix ``M`` with ``savgol_filter(y, window, poly, deriv, delta) == M @ y``."""
    from scipy.signal import savgol_filter

    window = min(window, n)
    m = savgol_filter(np.eye(n), window_length=window, polyorder=poly, deriv=deriv, delta=delta, axis=0)
    return m


_TORCH_CACHE: dict[tuple, torch.Tensor] = {}


def savgol_matrix(
    n: int, window: int, poly: int, deriv: int = 0, delta: float = 1.0, dtype=torch.float64, device="cpu"
) -> torch.Tensor:
    """Torch copy of :func:`savgol_matrix_np`, cached per dtype/device."""
    key = (n, window, poly, deriv, float(delta), dtype, str(device))
    if key not in _TORCH_CACHE:
        _TORCH_CACHE[key] = torch.as_tensor(
            savgol_matrix_np(n, window, poly, deriv, float(delta)), dtype=dtype, device=device
        )
    return _TORCH_CACHE[key]


def savgol(
    y: torch.Tensor, window: int, poly: int, deriv: int = 0, delta: float = 1.0, decimals: int | None = 8
) -> torch.Tensor:
    """Filter ``y (..., n)`` along its last axis, then round to ``decimals`` as NAVSIM does."""
    m = savgol_matrix(y.shape[-1], window, poly, deriv, delta, y.dtype, y.device)
    out = y @ m.T
    return torch.round(out, decimals=decimals) if decimals is not None else out


def savgol_many(y: torch.Tensor, *specs: tuple, decimals: int | None = 8) -> tuple[torch.Tensor, ...]:
    """Several filters ``(window, poly, deriv, delta)`` of the same signal ``y (..., n)`` as one
    matrix product (the columns side by side) and one rounding; the same values as one
    :func:`savgol` call each."""
    n = y.shape[-1]
    m = torch.cat([savgol_matrix(n, *spec, dtype=y.dtype, device=y.device).T for spec in specs], 1)  # (n, k n)
    out = y @ m
    if decimals is not None:
        out = torch.round(out, decimals=decimals)
    return tuple(out.split(n, -1))
