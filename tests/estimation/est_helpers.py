"""Shared models for the estimation tests: unicycle pose, range/bearing to landmarks.

Each model exists twice: vectorised over (N, S, n) for diffdrive, and per point (n,) for
FilterPy, written independently (loops and math vs array expressions).
"""

from __future__ import annotations

import math

import numpy as np

LANDMARKS = np.array([[5.0, 5.0], [-3.0, 4.0], [2.0, -6.0]])
DT = 0.1


def fx_point(x: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
    """Unicycle Euler step for one pose (FilterPy style)."""
    v, w = float(u[0]), float(u[1])
    th = float(x[2])
    return np.array([x[0] + dt * v * math.cos(th), x[1] + dt * v * math.sin(th), th + dt * w])


def hx_point(x: np.ndarray) -> np.ndarray:
    """Range and bearing to each landmark for one pose (FilterPy style)."""
    out = []
    for lx, ly in LANDMARKS:
        dx, dy = lx - x[0], ly - x[1]
        out.append(math.hypot(dx, dy))
        out.append(math.atan2(dy, dx) - x[2])
    return np.array(out)


def fx_vec(s: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
    """Vectorised unicycle step: s (N, S, 3), u (N, 2)."""
    v, w = u[:, None, 0], u[:, None, 1]
    th = s[..., 2]
    return np.stack([s[..., 0] + dt * v * np.cos(th), s[..., 1] + dt * v * np.sin(th),
                     th + dt * w], axis=-1)


def hx_vec(s: np.ndarray) -> np.ndarray:
    """Vectorised range/bearing: s (N, S, 3) → (N, S, 2L)."""
    d = LANDMARKS[None, None, :, :] - s[..., None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    b = np.arctan2(d[..., 1], d[..., 0]) - s[..., None, 2]
    return np.stack([r, b], axis=-1).reshape(*s.shape[:-1], -1)


def bearing_indices() -> list[int]:
    return [2 * i + 1 for i in range(len(LANDMARKS))]


def true_path(k: int, i: int = 0) -> np.ndarray:
    """A smooth reference pose for step k (member i shifts it a little)."""
    return np.array([0.3 * k * DT + 0.2 * i, 0.1 * k * DT - 0.1 * i, 0.4 + 0.05 * k * DT + 0.3 * i])


def controls(k: int, N: int) -> np.ndarray:
    """(N, 2) controls (v, ω) for step k."""
    i = np.arange(N)
    return np.stack([1.0 + 0.1 * i, 0.3 * np.sin(0.1 * k + i)], axis=1)
