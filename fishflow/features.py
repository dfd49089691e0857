"""Appearance features of fish sprites for the distance map (paper section 4.1).

Each sprite is centred on the fish centroid (see ``sprites.rgba`` in docs/design.md), so
comparing sprites pixel by pixel compares the fish's shape and shading, not its position.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sprite_features"]

_CHANNELS = ("grey", "grey_alpha")


def sprite_features(rgba, *, size=48, channels="grey", bgr=True):
    """Flattened, alpha-masked, downsampled sprites: one feature row per sprite.

    Parameters
    ----------
    rgba : ndarray of shape (n, S, S, 4), uint8
        Sprites whose centre pixel sits on the fish centroid; channel 3 is the alpha
        matte (0 = background, 255 = fish).
    size : int
        Side of the downsampled sprite (``cv2.INTER_AREA``).
    channels : {"grey", "grey_alpha"}
        ``"grey"``: alpha-weighted grey level, ``size * size`` values per sprite
        (2304 at the default size). ``"grey_alpha"`` adds the alpha matte itself as a
        second channel, which weighs the silhouette as much as the shading.
    bgr : bool
        Colour channels are in OpenCV's B, G, R order (as ``source.frames``); if False
        they are R, G, B.

    Returns
    -------
    ndarray of shape (n, size * size * C), float32
        Values in [0, 1]; C is 1 or 2. For ``"grey_alpha"`` the channels are
        interleaved per pixel (row-major over (row, col, channel)).

    Notes
    -----
    Background pixels become 0 after the alpha mask, so the distance between two
    sprites depends only on the fish (Eq. 5 compares fish images, not the tank).
    """
    rgba = np.asarray(rgba)
    if rgba.ndim != 4 or rgba.shape[-1] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"rgba must be uint8 of shape (n, S, S, 4); got {rgba.dtype} {rgba.shape}")
    if channels not in _CHANNELS:
        raise ValueError(f"channels must be one of {_CHANNELS}; got {channels!r}")
    code = cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY
    n_ch = 1 if channels == "grey" else 2
    out = np.empty((len(rgba), size, size, n_ch), np.float32)
    for k, sprite in enumerate(rgba):
        alpha = sprite[..., 3].astype(np.float32) / 255.0
        grey = cv2.cvtColor(np.ascontiguousarray(sprite[..., :3]), code).astype(np.float32) / 255.0
        out[k, ..., 0] = cv2.resize(grey * alpha, (size, size), interpolation=cv2.INTER_AREA)
        if n_ch == 2:
            out[k, ..., 1] = cv2.resize(alpha, (size, size), interpolation=cv2.INTER_AREA)
    return out.reshape(len(rgba), -1)
