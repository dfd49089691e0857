"""Fish bodies as capsules, and whether two fish overlap (pure functions).

A capsule is the set of points within a radius of a segment; one around each sprite's mask, along the
heading it shows, is what the tank keeps apart (:mod:`fishflow.core.aquarium`). Coordinates follow
:mod:`fishflow.core.geometry`: x right, y down, px; headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import numpy as np

from .geometry import unit_vector

__all__ = ["body_capsules", "capsule_gaps", "overlap_frames"]


def body_capsules(rgba, heading_deg):
    """The capsule around each sprite's mask, in the sprite's own heading frame.

    Parameters
    ----------
    rgba : ndarray of shape (n, S, S, 4), uint8
        Sprites centred on the fish (``sprites.rgba`` or ``synth_db.rgba``); the mask is alpha > 0.
    heading_deg : ndarray of shape (n,)
        Heading each sprite shows (NaN: not a fish; its capsule is NaN).

    Returns
    -------
    ndarray of shape (n, 3), float
        ``front, back, radius`` (px): the capsule is the set of points within ``radius`` of the segment from
        ``back - radius`` behind the centre to ``front - radius`` ahead of it along the heading, and holds
        every mask pixel (each pixel counted as the disc of radius 1/sqrt(2) around its centre).

    Examples
    --------
    >>> s = np.zeros((1, 9, 9, 4), np.uint8); s[0, 4, 1:8, 3] = 255    # a bar along x, 7 px long
    >>> body_capsules(s, np.array([0.0])).round(2).tolist()
    [[3.71, 3.71, 0.71]]
    """
    rgba = np.asarray(rgba)
    n, size = rgba.shape[0], rgba.shape[1]
    out = np.full((n, 3), np.nan)
    heading = np.asarray(heading_deg, float)
    for r in range(n):
        if not np.isfinite(heading[r]):
            continue
        rows, cols = np.nonzero(rgba[r, ..., 3])
        if not len(rows):
            continue
        u = unit_vector(heading[r])
        dx, dy = cols - size // 2, rows - size // 2
        along, across = dx * u[0] + dy * u[1], np.abs(dy * u[0] - dx * u[1])
        half = np.sqrt(0.5)
        out[r] = along.max() + half, -along.min() + half, across.max() + half
    return out


def _segments(xy, heading, caps):
    """End points (..., 2) of each capsule's core segment and its radius."""
    u = unit_vector(heading)
    front = np.maximum(caps[..., 0] - caps[..., 2], 0.0)[..., None]
    back = np.maximum(caps[..., 1] - caps[..., 2], 0.0)[..., None]
    return xy + front * u, xy - back * u, caps[..., 2]


def capsule_gaps(xy_a, heading_a, caps_a, xy_b, heading_b, caps_b):
    """Clearance (px) between capsules a and b: the distance of their core segments less both radii
    (negative where they overlap). All arguments broadcast: positions (..., 2), headings (...),
    capsules (..., 3) as from :func:`body_capsules`.

    >>> caps = np.array([10.0, 10.0, 2.0])
    >>> float(capsule_gaps(np.zeros(2), 0.0, caps, np.array([30.0, 0.0]), 0.0, caps))   # nose to tail
    10.0
    >>> float(capsule_gaps(np.zeros(2), 0.0, caps, np.array([0.0, 10.0]), 0.0, caps))   # side by side
    6.0
    """
    p1, q1, r1 = _segments(np.asarray(xy_a, float), np.asarray(heading_a, float), np.asarray(caps_a, float))
    p2, q2, r2 = _segments(np.asarray(xy_b, float), np.asarray(heading_b, float), np.asarray(caps_b, float))
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = np.sum(d1 * d1, -1), np.sum(d2 * d2, -1)
    b, c, f = np.sum(d1 * d2, -1), np.sum(d1 * r, -1), np.sum(d2 * r, -1)
    tiny = 1e-12
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > tiny, np.clip((b * f - c * e) / np.where(denom > tiny, denom, 1.0), 0, 1), 0.0)
        t = np.where(e > tiny, (b * s + f) / np.where(e > tiny, e, 1.0), 0.0)
        safe_a = np.where(a > tiny, a, 1.0)
        s = np.where(t < 0, np.where(a > tiny, np.clip(-c / safe_a, 0, 1), 0.0),
                     np.where(t > 1, np.where(a > tiny, np.clip((b - c) / safe_a, 0, 1), 0.0), s))
    t = np.clip(t, 0, 1)
    gap = (p1 + s[..., None] * d1) - (p2 + t[..., None] * d2)
    return np.hypot(gap[..., 0], gap[..., 1]) - r1 - r2


def overlap_frames(poses, masks, half_lengths, reach):
    """Frames in which two fish overlap: their masks intersect, or their centroids are nearer than half a
    body length (the larger fish's).

    Parameters
    ----------
    poses : ndarray of shape (T, N, 2)
        Fish positions per frame.
    masks : callable
        ``masks(t, i) -> (mask (S, S) bool, top, left)``: fish ``i``'s mask in frame ``t``, placed with its
        top-left pixel at (top, left) of the frame.
    half_lengths : ndarray of shape (N,)
    reach : ndarray of shape (N,)
        How far each fish's mask reaches from its centroid at most (px): fish farther apart than the sum are
        not drawn.

    Returns
    -------
    ndarray of shape (T,), bool
    """
    poses = np.asarray(poses, float)
    T, N = poses.shape[:2]
    bad = np.zeros(T, bool)
    half = np.maximum.outer(half_lengths, half_lengths)
    iu = np.triu_indices(N, 1)
    for t in range(T):
        d = np.hypot(*(poses[t][:, None, :] - poses[t][None, :, :]).transpose(2, 0, 1))
        if np.any(d[iu] < half[iu]):
            bad[t] = True
            continue
        shown = {}
        for i, j in zip(*iu):
            if d[i, j] > reach[i] + reach[j] + 2:
                continue
            for k in (i, j):
                if k not in shown:
                    shown[k] = masks(t, k)
            (a, ta, la), (b, tb, lb) = shown[i], shown[j]
            r0, r1 = max(ta, tb), min(ta + a.shape[0], tb + b.shape[0])
            c0, c1 = max(la, lb), min(la + a.shape[1], lb + b.shape[1])
            if r1 > r0 and c1 > c0 and np.any(a[r0 - ta:r1 - ta, c0 - la:c1 - la] & b[r0 - tb:r1 - tb, c0 - lb:c1 - lb]):
                bad[t] = True
                break
    return bad
