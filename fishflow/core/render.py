"""Render a play table: fish sprites alpha-blended over the background plate.

A sprite's centre pixel ``(S // 2, S // 2)`` sits on the fish's world position (x right,
y down), as ``sprites.rgba`` puts it on the centroid. Blending touches only the sprite's
window of the frame, so a frame costs one plate copy plus an S x S blend.
"""
from __future__ import annotations

import numpy as np

__all__ = ["composite", "render_play", "render_tank", "seam_differences", "turn_sprite", "consecutive_differences"]


def _windows(shape, sprite_shape, x, y):
    """Frame and sprite slices of the overlap of a sprite centred at (x, y), or None."""
    H, W = shape[:2]
    sh, sw = sprite_shape[:2]
    left = int(np.floor(x + 0.5)) - sw // 2
    top = int(np.floor(y + 0.5)) - sh // 2
    c0, r0, c1, r1 = max(0, left), max(0, top), min(W, left + sw), min(H, top + sh)
    if c1 <= c0 or r1 <= r0:
        return None
    return (slice(r0, r1), slice(c0, c1)), (slice(r0 - top, r1 - top), slice(c0 - left, c1 - left))


def _blend_into(frame, sprite, x, y):
    win = _windows(frame.shape, sprite.shape, x, y)
    if win is None:
        return
    dst, src = frame[win[0]], sprite[win[1]]
    a = src[..., 3:4].astype(np.uint16)
    dst[...] = (src[..., :3] * a + dst * (255 - a) + 127) // 255


def turn_sprite(sprite, deg):
    """``sprite`` turned by ``deg`` degrees counter-clockwise on screen about its centre pixel, on a canvas
    large enough for its corners (the centre pixel stays the canvas's centre pixel).

    Colour is turned premultiplied by alpha (so the transparent surround does not darken the edge),
    in 8 bits with OpenCV: a frame's turn costs well under a millisecond."""
    if abs(deg) < 1e-3:
        return sprite
    import cv2

    s = sprite.shape[0]
    pad = int(np.ceil(s * (np.sqrt(2.0) - 1.0) / 2.0))
    big = cv2.copyMakeBorder(cv2.cvtColor(np.ascontiguousarray(sprite), cv2.COLOR_RGBA2mRGBA), pad, pad, pad, pad,
                             cv2.BORDER_CONSTANT, value=0)
    c = float(s // 2 + pad)
    M = cv2.getRotationMatrix2D((c, c), float(deg), 1.0)  # cv2: positive angles turn counter-clockwise on screen
    out = cv2.warpAffine(big, M, big.shape[1::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.cvtColor(out, cv2.COLOR_mRGBA2RGBA)


def composite(plate, sprite, x, y):
    """Alpha-blend ``sprite`` centred at world position ``(x, y)`` onto a copy of ``plate``.

    Parameters
    ----------
    plate : ndarray of shape (H, W, 3), uint8
    sprite : ndarray of shape (S, S, 4), uint8
        Colour in the plate's channel order, alpha in channel 3.
    x, y : float
        Position of the sprite centre pixel; rounded half up. Parts of the sprite outside
        the frame are clipped.

    Returns
    -------
    ndarray of shape (H, W, 3), uint8
        ``round((a * sprite + (255 - a) * plate) / 255)`` inside the sprite window, the
        plate elsewhere.
    """
    frame = np.array(plate, np.uint8, copy=True)
    _blend_into(frame, np.asarray(sprite, np.uint8), x, y)
    return frame


class _Layer:
    """One fish's sprite on the frames, crossfading into the new image for ``crossfade`` frames at a seam."""

    def __init__(self, crossfade):
        self.crossfade, self.shown, self.fading, self.t = crossfade, None, None, 0

    def draw(self, frame, plate, sprite, x, y, seam):
        if seam and self.shown is not None and self.crossfade > 0:
            self.fading, self.t = self.shown, 0
        if self.fading is None:
            _blend_into(frame, sprite, x, y)
        else:
            wins = [w for w in (_windows(plate.shape, s.shape, x, y) for s in (self.fading, sprite)) if w]
            if wins:
                rows = slice(min(w[0][0].start for w in wins), max(w[0][0].stop for w in wins))
                cols = slice(min(w[0][1].start for w in wins), max(w[0][1].stop for w in wins))
                # both images over what is already drawn there (fish below this one), then mixed
                a, b = frame[rows, cols].copy(), frame[rows, cols].copy()
                _blend_into(a, self.fading, x - cols.start, y - rows.start)
                _blend_into(b, sprite, x - cols.start, y - rows.start)
                w = (self.t + 1) / (self.crossfade + 1)
                frame[rows, cols] = np.rint((1 - w) * a + w * b).astype(np.uint8)
            self.t += 1
            if self.t >= self.crossfade:
                self.fading = None
        self.shown = sprite


def _sprite(play, k, get_sprite):
    sprite = np.asarray(get_sprite(str(play["node"][k])), np.uint8)
    if "rotation_deg" in play:
        sprite = turn_sprite(sprite, float(play["rotation_deg"][k]))
    return sprite


def render_play(plate, play, get_sprite, *, crossfade=3):
    """Frames of a play table, with a short crossfade at every seam.

    Parameters
    ----------
    plate : ndarray of shape (H, W, 3), uint8
    play : table
        ``plan.play`` (node, x, y, seam, and ``rotation_deg``: the turn each sprite is drawn with).
    get_sprite : callable
        ``get_sprite(node) -> (S, S, 4) uint8`` for a node name ("v:<frame>" or "d:<image>").
    crossfade : int
        Frames over which the sprite shown before a seam fades into the new ones; the
        incoming weight is ``(t + 1) / (crossfade + 1)`` on the t-th frame from the seam.

    Yields
    ------
    ndarray of shape (H, W, 3), uint8
        One frame per play row.

    Notes
    -----
    Both sprites are placed at the current fish position, so the crossfade hides the
    change of image (Video Textures) without smearing the position.
    """
    plate = np.asarray(plate, np.uint8)
    layer = _Layer(crossfade)
    for k in range(len(play["node"])):
        frame = plate.copy()
        layer.draw(frame, plate, _sprite(play, k, get_sprite), float(play["x"][k]), float(play["y"][k]),
                   bool(play["seam"][k]))
        yield frame


def render_tank(plate, play, get_sprite, *, crossfade=3):
    """Frames of a tank's play table: every fish drawn on each frame, in a stable depth order (fish 0 at the
    bottom, each later fish over the ones before it), each with its own crossfades at its own seams.

    Parameters
    ----------
    plate : ndarray of shape (H, W, 3), uint8
    play : table
        ``aquarium.play``: the columns of ``plan.play`` plus ``fish``, frame by frame and, in each frame,
        fish by fish.
    get_sprite : callable
        ``get_sprite(fish, node) -> (S, S, 4) uint8``.
    crossfade : int
        As for :func:`render_play`.

    Yields
    ------
    ndarray of shape (H, W, 3), uint8
    """
    plate = np.asarray(plate, np.uint8)
    fish = np.asarray(play["fish"], np.int64)
    frames = np.asarray(play["frame"], np.int64)
    layers = {}
    starts = np.flatnonzero(np.r_[True, frames[1:] != frames[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(frames)]):
        frame = plate.copy()
        for k in sorted(range(a, b), key=lambda r: fish[r]):
            i = int(fish[k])
            layer = layers.setdefault(i, _Layer(crossfade))
            sprite = np.asarray(get_sprite(i, str(play["node"][k])), np.uint8)
            if "rotation_deg" in play:
                sprite = turn_sprite(sprite, float(play["rotation_deg"][k]))
            layer.draw(frame, plate, sprite, float(play["x"][k]), float(play["y"][k]), bool(play["seam"][k]))
        yield frame


def seam_differences(frames, seams):
    """Mean absolute difference between each seam frame and the frame before it.

    Parameters
    ----------
    frames : ndarray of shape (T, H, W, 3), uint8 (or a sequence of frames)
    seams : ndarray of shape (T,), bool

    Returns
    -------
    ndarray of shape (n_seams,), float64
        One value per seam at index k >= 1, in grey levels.
    """
    seams = np.asarray(seams, bool)
    idx = np.flatnonzero(seams[1:]) + 1
    return np.array([np.mean(np.abs(np.asarray(frames[k], np.int16) - np.asarray(frames[k - 1], np.int16)))
                     for k in idx], float)


def consecutive_differences(plate, get_sprite, x, y, rows):
    """Mean absolute difference between the composites of source rows ``r`` and ``r + 1``, each at its
    own source position: what playing on the video looks like, the scale seams are judged against.

    Parameters
    ----------
    plate : ndarray of shape (H, W, 3), uint8
    get_sprite : callable
        ``get_sprite(row) -> (S, S, 4) uint8``.
    x, y : ndarray
        Source positions, indexed by row.
    rows : ndarray of int
        Rows ``r`` (each with a consecutive ``r + 1``).

    Returns
    -------
    ndarray of shape (len(rows),), float64
        In grey levels, over the whole frame (as the render's own frame differences).
    """
    out = []
    for r in np.asarray(rows, np.int64):
        a = composite(plate, get_sprite(r), float(x[r]), float(y[r]))
        b = composite(plate, get_sprite(r + 1), float(x[r + 1]), float(y[r + 1]))
        out.append(float(np.mean(np.abs(a.astype(np.int16) - b))))
    return np.array(out, float)
