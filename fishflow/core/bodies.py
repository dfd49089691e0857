"""Fish bodies as chains of discs, the clearance between two fish, and whether two fish overlap (pure functions).

A body is ``k`` discs along the fish, fitted to each sprite's mask in the heading frame it shows: every mask
pixel lies inside one of them, and a bent or finned fish keeps a tight outline (one capsule around a bent fish
is as wide as the bend). The tank (:mod:`fishflow.core.aquarium`) keeps the discs of two fish apart, and their
centroids at least half a body length apart. Coordinates follow :mod:`fishflow.core.geometry`: x right, y down,
px; headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import numpy as np

from .geometry import unit_vector

__all__ = ["body_discs", "disc_centres", "disc_gaps", "body_gaps", "slack", "body_reach", "overlap_frames"]

_HALF_PIXEL = np.sqrt(0.5)  # a mask pixel counts as the disc of this radius around its centre


def body_discs(rgba, heading_deg, k=6):
    """The ``k`` discs covering each sprite's mask, in the sprite's own heading frame.

    The mask's extent along the heading is cut into ``k`` equal slices; each slice's disc is centred on the
    middle of the slice's bounding box and reaches its farthest pixel.

    Parameters
    ----------
    rgba : ndarray of shape (n, S, S, 4), uint8
        Sprites centred on the fish (``sprites.rgba`` or ``synth_db.rgba``); the mask is alpha > 0.
    heading_deg : ndarray of shape (n,)
        Heading each sprite shows (NaN: not a fish; its discs are NaN).
    k : int
        Discs per body.

    Returns
    -------
    ndarray of shape (n, k, 3), float
        ``along, across, radius`` (px): disc centres ahead of the sprite's centre along the heading and to its
        left (counter-clockwise on screen), and radii. Every mask pixel lies within the discs.

    Examples
    --------
    >>> s = np.zeros((1, 9, 9, 4), np.uint8); s[0, 4, 1:7, 3] = 255    # a bar along x, 6 px long
    >>> body_discs(s, np.array([0.0]), k=2).round(2).tolist()
    [[[-2.0, 0.0, 1.71], [1.0, -0.0, 1.71]]]
    """
    rgba = np.asarray(rgba)
    n, size = rgba.shape[0], rgba.shape[1]
    out = np.full((n, int(k), 3), np.nan)
    heading = np.asarray(heading_deg, float)
    for r in range(n):
        if not np.isfinite(heading[r]):
            continue
        rows, cols = np.nonzero(rgba[r, ..., 3])
        if not len(rows):
            continue
        u = unit_vector(heading[r])
        dx, dy = cols - size // 2, rows - size // 2
        along, across = dx * u[0] + dy * u[1], dx * u[1] - dy * u[0]
        lo, hi = along.min(), along.max()
        cut = np.minimum(((along - lo) / max(hi - lo, 1e-9) * k).astype(np.int64), k - 1)
        for b in range(k):
            sel = cut == b
            if not sel.any():  # a slice with no pixel (a gap in the mask): the slice before covers nothing more
                out[r, b] = out[r, b - 1] if b else (lo, 0.0, 0.0)
                continue
            a, c = along[sel], across[sel]
            ca, cc = (a.min() + a.max()) / 2, (c.min() + c.max()) / 2
            out[r, b] = ca, cc, np.sqrt(np.max((a - ca) ** 2 + (c - cc) ** 2)) + _HALF_PIXEL
    return out


def disc_centres(xy, heading, discs):
    """World centres (..., k, 2) of bodies ``discs`` (..., k, 3) at positions ``xy`` (..., 2) and headings
    ``heading`` (...), deg."""
    r = np.radians(np.asarray(heading, float))
    c, s = np.cos(r)[..., None], np.sin(r)[..., None]
    discs, xy = np.asarray(discs, float), np.asarray(xy, float)
    a, b = discs[..., 0], discs[..., 1]
    # along the heading (cos, -sin), and to its left, the heading turned 90 deg counter-clockwise on screen (-sin, -cos)
    out = np.empty(np.broadcast_shapes(xy.shape[:-1] + (1,), c.shape, a.shape) + (2,))
    out[..., 0] = xy[..., None, 0] + a * c - b * s
    out[..., 1] = xy[..., None, 1] - a * s - b * c
    return out


def disc_gaps(ca, ra, cb, rb):
    """Clearance (px) between two bodies given as world disc centres ``ca`` (..., k, 2), ``cb`` (..., m, 2) and
    radii ``ra`` (..., k), ``rb`` (..., m): the least distance of two discs less their radii (negative where they
    overlap)."""
    # x and y apart and in place: every pair of fish near each other is measured here, every frame
    g = ca[..., :, None, 0] - cb[..., None, :, 0]
    dy = ca[..., :, None, 1] - cb[..., None, :, 1]
    g *= g
    dy *= dy
    g += dy
    np.sqrt(g, out=g)
    g -= ra[..., :, None]
    g -= rb[..., None, :]
    return g.min(axis=(-1, -2))


def body_gaps(xy_a, heading_a, discs_a, xy_b, heading_b, discs_b):
    """Clearance (px) between bodies a and b placed at positions (..., 2) and headings (...): see
    :func:`disc_gaps`. Everything broadcasts.

    >>> body = np.array([[-5.0, 0.0, 2.0], [5.0, 0.0, 2.0]])
    >>> float(body_gaps(np.zeros(2), 0.0, body, np.array([30.0, 0.0]), 0.0, body))   # nose to tail
    16.0
    >>> float(body_gaps(np.zeros(2), 0.0, body, np.array([5.0, 10.0]), 90.0, body))  # a T
    1.0
    """
    discs_a, discs_b = np.asarray(discs_a, float), np.asarray(discs_b, float)
    return disc_gaps(disc_centres(xy_a, heading_a, discs_a), discs_a[..., 2],
                     disc_centres(xy_b, heading_b, discs_b), discs_b[..., 2])


def slack(xy_a, heading_a, body_a, xy_b, heading_b, body_b, half, margin):
    """How much room (px) two fish have beyond ``margin``: the least of their bodies' clearance and of their
    centroids' distance beyond ``half`` (half the larger body length); negative where they are too close.
    Everything broadcasts as for :func:`body_gaps`."""
    d = np.hypot(*np.moveaxis(np.asarray(xy_a, float) - np.asarray(xy_b, float), -1, 0))
    return np.minimum(body_gaps(xy_a, heading_a, body_a, xy_b, heading_b, body_b), d - half) - margin


def body_reach(discs):
    """How far each body (..., k, 3) reaches from its centroid at most (...), px."""
    discs = np.asarray(discs, float)
    return np.max(np.hypot(discs[..., 0], discs[..., 1]) + discs[..., 2], axis=-1)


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
