"""Appearance features of fish sprites for the distance map (paper section 4.1).

Each sprite is centred on the fish centroid (see ``sprites.rgba`` in docs/design.md), so
comparing sprites pixel by pixel compares the fish's shape and shading, not its position.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sprite_features"]

_CHANNELS = ("grey", "grey_alpha")


def sprite_features(rgba, *, size=48, channels="grey", bgr=True, heading_deg=None):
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
    heading_deg : ndarray of shape (n,), optional
        The fish's heading in each sprite. Each sprite is first turned about its centre pixel
        so that the fish faces +x (the canonical heading): two images of one posture at
        different headings then give the same features (rotation-invariant transitions).

    Returns
    -------
    ndarray of shape (n, size * size * C), float32
        Values in [0, 1]; C is 1 or 2. For ``"grey_alpha"`` the channels are
        interleaved per pixel (row-major over (row, col, channel)).

    Notes
    -----
    Background pixels become 0 after the alpha mask, so the distance between two
    sprites depends only on the fish (Eq. 5 compares fish images, not the tank).
    The turn is done at full resolution (bilinear) before the area-averaging resize, so
    canonical and plain features have the same resolution.

    Examples
    --------
    A sprite and the same sprite turned by 90 degrees give the same canonical features:

    >>> rgba = np.zeros((1, 33, 33, 4), np.uint8)
    >>> rgba[0, 15:18, 6:29] = 200                     # a bar along x, longer toward +x
    >>> turned = np.ascontiguousarray(np.rot90(rgba, 1, axes=(1, 2)))  # turned to point up (90 deg)
    >>> a = sprite_features(rgba, size=11, heading_deg=np.array([0.0]))
    >>> b = sprite_features(turned, size=11, heading_deg=np.array([90.0]))
    >>> float(np.abs(a - b).max())
    0.0
    """
    rgba = np.asarray(rgba)
    if rgba.ndim != 4 or rgba.shape[-1] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"rgba must be uint8 of shape (n, S, S, 4); got {rgba.dtype} {rgba.shape}")
    if channels not in _CHANNELS:
        raise ValueError(f"channels must be one of {_CHANNELS}; got {channels!r}")
    code = cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY
    n_ch = 1 if channels == "grey" else 2
    out = np.empty((len(rgba), size, size, n_ch), np.float32)
    if heading_deg is not None and len(heading_deg) != len(rgba):
        raise ValueError(f"heading_deg has {len(heading_deg)} values for {len(rgba)} sprites")
    side = rgba.shape[2], rgba.shape[1]
    centre = (float(rgba.shape[2] // 2), float(rgba.shape[1] // 2))
    for k, sprite in enumerate(rgba):
        alpha = sprite[..., 3].astype(np.float32) / 255.0
        grey = cv2.cvtColor(np.ascontiguousarray(sprite[..., :3]), code).astype(np.float32) / 255.0
        planes = [grey * alpha, alpha][:n_ch]
        if heading_deg is not None:
            # cv2's positive angle turns counter-clockwise on screen: -heading brings the fish to 0 deg
            M = cv2.getRotationMatrix2D(centre, -float(heading_deg[k]), 1.0)
            planes = [cv2.warpAffine(p, M, side, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                      for p in planes]
        for c, plane in enumerate(planes):
            out[k, ..., c] = cv2.resize(plane, (size, size), interpolation=cv2.INTER_AREA)
    return out.reshape(len(rgba), -1)
