"""Fish sprites (paper section 3.3): fixed-size RGBA crops centred on each fish, its feathered mask as alpha."""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sprite_size", "crop_sprites"]


def sprite_size(extent_px: float) -> int:
    """Sprite side for a fish whose blob extent is ``extent_px``: 1.3x, rounded up to a multiple of 8."""
    return int(max(16, 8 * np.ceil(1.3 * extent_px / 8)))


def crop_sprites(frames, masks, cx, cy, valid, *, size, feather=1.0, label=None, index=None):
    """Fixed-size RGBA crops centred on each fish's centroid, the feathered mask as alpha.

    Parameters
    ----------
    frames : ndarray (t, row, col, 3) uint8
    masks : ndarray (t, row, col) bool, or a label image (t, row, col) with ``label``
        The fish in each frame: a mask, or the blob labels of which fish ``k`` is ``label[k]``.
    cx, cy : ndarray (k,)
        Centroids; the sprite's centre pixel (size//2, size//2) sits on the rounded centroid.
    valid : ndarray (k,) bool
        Invalid rows give an empty (all-zero) sprite.
    label : ndarray (k,) int, optional
        Blob label of each fish in ``masks`` (a label image); other blobs in its window stay out.
    index : ndarray (k,) int, optional
        Frame (of ``frames``) each fish is in; default fish ``k`` is in frame ``k``.

    Returns
    -------
    rgba : ndarray (k, size, size, 4) uint8
    x0, y0 : ndarray (k,) int
        World position of each crop's top-left pixel.
    """
    h, w = masks.shape[1:3]
    t = len(cx)
    out = np.zeros((t, size, size, 4), np.uint8)
    x0 = np.zeros(t, np.int64)
    y0 = np.zeros(t, np.int64)
    half = size // 2
    for i in range(t):
        if not valid[i] or not np.isfinite(cx[i]):
            continue
        f = i if index is None else int(index[i])
        x0[i], y0[i] = int(round(cx[i])) - half, int(round(cy[i])) - half
        xa, ya = max(0, x0[i]), max(0, y0[i])
        xb, yb = min(w, x0[i] + size), min(h, y0[i] + size)
        if xa >= xb or ya >= yb:
            continue
        sx, sy = xa - x0[i], ya - y0[i]
        out[i, sy:sy + yb - ya, sx:sx + xb - xa, :3] = frames[f, ya:yb, xa:xb]
        mask = masks[f, ya:yb, xa:xb]
        mask = mask == label[i] if label is not None else mask.astype(bool)
        alpha = mask.astype(np.float32)
        if feather > 0:
            alpha = cv2.GaussianBlur(alpha, (0, 0), feather)
            alpha = np.maximum(alpha, mask * 0.5)
        out[i, sy:sy + yb - ya, sx:sx + xb - xa, 3] = np.clip(alpha * 255 + 0.5, 0, 255).astype(np.uint8)
    return out, x0, y0
