"""Shared geometric conventions.

Pixel coordinates: x right, y down, origin top-left. Angles are in degrees,
counter-clockwise as seen on screen, 0 = +x, computed as ``atan2(-dy, dx)`` and
reported in [0, 360). Every module takes these helpers rather than re-deriving
the conventions.
"""
from __future__ import annotations

import numpy as np

__all__ = ["screen_angle", "orientation_bin", "angle_diff", "quadrant", "unit_vector", "N_BINS"]

N_BINS = 24
BIN_WIDTH = 360.0 / N_BINS


def screen_angle(dx, dy):
    """Angle in degrees of the displacement ``(dx, dy)`` in [0, 360).

    >>> float(screen_angle(1.0, -1.0))
    45.0
    """
    return np.mod(np.degrees(np.arctan2(-np.asarray(dy, float), np.asarray(dx, float))), 360.0)


def orientation_bin(angle):
    """The 24-bin index ``floor(((angle + 7.5) mod 360) / 15)``.

    >>> int(orientation_bin(352.6)), int(orientation_bin(7.4)), int(orientation_bin(7.5))
    (0, 0, 1)
    """
    a = np.mod(np.asarray(angle, float) + BIN_WIDTH / 2, 360.0)
    return np.minimum((a // BIN_WIDTH).astype(np.int64), N_BINS - 1)


def angle_diff(a, b):
    """Signed difference ``a - b`` wrapped to (-180, 180]; positive is counter-clockwise.

    >>> float(angle_diff(10, 350))
    20.0
    """
    d = np.mod(np.asarray(a, float) - np.asarray(b, float) + 180.0, 360.0) - 180.0
    return np.where(d == -180.0, 180.0, d)


def quadrant(dx, dy):
    """Quadrant (1..4) of a displacement, by its on-screen angle: 1 right/up, 2 left/up,
    3 left/down, 4 right/down.

    >>> [int(quadrant(*d)) for d in [(1, -1), (-1, -1), (-1, 1), (1, 1)]]
    [1, 2, 3, 4]
    """
    return (screen_angle(dx, dy) // 90.0).astype(np.int64) % 4 + 1


def unit_vector(angle):
    """``(dx, dy)`` in pixel coordinates of unit length pointing at ``angle`` degrees."""
    r = np.radians(np.asarray(angle, float))
    return np.stack([np.cos(r), -np.sin(r)], axis=-1)
