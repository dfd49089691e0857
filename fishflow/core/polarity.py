"""Whether the fish is darker or lighter than its tank, decided from the clip (``segment.polarity: auto``).

Pure functions of arrays: frames uint8 (t, row, col, 3) BGR and the plate (row, col, 3).
"""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

__all__ = ["PolarityChoice", "polarity_evidence", "choose_polarity", "auto_polarity"]


class PolarityChoice(NamedTuple):
    """Which side of the plate the fish lies on, and the evidence (:func:`choose_polarity`)."""

    polarity: str  #: 'dark' (fish darker than the tank) or 'light'
    dark_frames: int  #: sampled frames whose fish-sized contrast is mostly darker than the plate
    light_frames: int  #: ... mostly lighter
    frames: int  #: frames sampled
    dark_px: float  #: median over the sampled frames of the pixels darker than the plate by the threshold
    light_px: float  #: ... lighter

    def explain(self, tank_grey, threshold):
        """One line for the run log, e.g. ``light (pale fish on a dark tank: ...)``; ``tank_grey`` is the
        plate's mean grey level (0-255), ``threshold`` the grey-level difference the pixels were counted at."""
        fish = "pale fish" if self.polarity == "light" else "dark fish"
        tank = "dark" if tank_grey < 128 else "light"
        if self.dark_frames + self.light_frames == 0:
            return (f"{self.polarity} (no fish-sized contrast either way in the {self.frames} sampled frames, so "
                    f"the fish is taken to be darker than the tank, mean grey {tank_grey:.0f})")
        return (f"{self.polarity} ({fish} on a {tank} tank, mean grey {tank_grey:.0f}: lighter than the plate in "
                f"{self.light_frames} and darker in {self.dark_frames} of {self.frames} sampled frames; a median of "
                f"{self.light_px:g} px lighter and {self.dark_px:g} px darker by {threshold} grey levels or more)")


def polarity_evidence(frames, plate, *, threshold=25, roi=None):
    """Per frame, how many pixels are darker and how many lighter than the plate by ``threshold`` or
    more in some colour channel, once the frame's own lighting shift is taken off.

    Parameters
    ----------
    frames : ndarray of shape (k, row, col, 3), uint8
        A few frames of the clip, such as those the plate was made of.
    plate : ndarray of shape (row, col, 3), uint8
    threshold : int
        The grey-level difference that marks a fish pixel (``segment_frames``' threshold).
    roi : [x0, y0, x1, y1] or None
        Pixels outside are not counted.

    Returns
    -------
    ndarray of shape (k, 2), int64
        Pixels darker, pixels lighter, per frame.

    Notes
    -----
    The lighting shift of a frame is the median, per channel, of its difference from the plate (on
    every fourth row and column): the fish covers a small part of the tank, so the median is the
    tank's, and a frame that flickers brighter or darker as a whole does not count as a pale or a dark
    fish everywhere. Segmentation itself keeps the plain difference; only the decision discounts it.
    """
    f = np.asarray(frames)
    h, w = f.shape[1:3]
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else [int(v) for v in roi]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    out = np.zeros((len(f), 2), np.int64)
    if x1 <= x0 or y1 <= y0:
        return out
    base = np.ascontiguousarray(plate[y0:y1, x0:x1])
    coarse = base[::4, ::4].reshape(-1, 3).astype(np.int16)
    darker, lighter = np.empty_like(base), np.empty_like(base)
    n_px = base.shape[0] * base.shape[1]
    for i in range(len(f)):
        frame = np.ascontiguousarray(f[i, y0:y1, x0:x1])
        shift = np.round(np.median(frame[::4, ::4].reshape(-1, 3) - coarse, axis=0)).astype(int)
        cv2.subtract(base, frame, dst=darker)
        cv2.subtract(frame, base, dst=lighter)
        # frame - plate - shift = lighter - darker - shift (one of the two is 0); a pixel is darker by the
        # threshold if in some channel darker >= threshold - shift: not so where every channel is below
        for side, (own, k) in enumerate(((darker, threshold - shift), (lighter, threshold + shift))):
            if k.min() >= 1:
                below = cv2.inRange(own, (0, 0, 0), tuple(int(v) - 1 for v in k))
                out[i, side] = n_px - cv2.countNonZero(below)
            else:  # a lighting change beyond the threshold: the plain integer test
                d = frame.astype(np.int16) - base - shift.astype(np.int16)
                out[i, side] = np.count_nonzero(d.min(axis=2) <= -threshold if side == 0 else
                                                d.max(axis=2) >= threshold)
    return out


def choose_polarity(evidence, *, min_area=60):
    """The fish's polarity from :func:`polarity_evidence`: each sampled frame whose larger count reaches
    ``min_area`` (a fish's worth of contrast) votes for the side with more pixels, and the majority wins.

    A vote per frame, not a sum over frames, so a few frames that a reflection, a glint or a lighting
    change fills with contrast on one side are a few votes, and frames without a fish (or with one
    that the plate already holds) do not vote. Without any vote, or a tie, the fish is taken to be
    ``dark`` (darker than the tank, the usual setting).

    Returns
    -------
    PolarityChoice
    """
    e = np.asarray(evidence, np.int64).reshape(-1, 2)
    dark, light = e[:, 0], e[:, 1]
    votes = np.maximum(dark, light) >= min_area
    n_light = int(np.count_nonzero(votes & (light > dark)))
    n_dark = int(np.count_nonzero(votes & (dark > light)))
    dark_px, light_px = (float(np.median(dark)), float(np.median(light))) if len(e) else (0.0, 0.0)
    return PolarityChoice("light" if n_light > n_dark else "dark", n_dark, n_light, len(e), dark_px, light_px)


def auto_polarity(frames, plate, *, threshold=25, min_area=60, roi=None):
    """Is the fish darker or lighter than the tank? Decided from a few frames and the plate.

    :func:`choose_polarity` of :func:`polarity_evidence` (see both). The tasks compute the evidence
    where the frames are (a worker per part of the samples) and decide from the counts.

    Examples
    --------
    A pale fish on a dark tank, sensor noise, and a lamp that dims by 30 grey levels in three of the
    five frames (the whole tank is then darker than the plate):

    >>> rng = np.random.default_rng(0)
    >>> plate = np.full((60, 80, 3), 50, np.uint8)
    >>> frames = np.repeat(plate[None], 5, axis=0)
    >>> for i in range(5):
    ...     frames[i, 20:30, 10 + 8 * i:40 + 8 * i] = 200  # 300 px, moving right
    >>> frames = np.clip(frames + rng.normal(0, 3, frames.shape), 0, 255).astype(np.uint8)
    >>> frames[1:4] -= np.minimum(frames[1:4], 30)
    >>> c = auto_polarity(frames, plate)
    >>> c.polarity, c.light_frames, c.dark_frames
    ('light', 5, 0)

    The same fish drawn dark on a light tank, and a glint larger than the fish in one frame:

    >>> frames = 255 - frames
    >>> frames[4, 0:20, 0:40] = 255
    >>> c = auto_polarity(frames, 255 - plate)
    >>> c.polarity, c.light_frames, c.dark_frames
    ('dark', 1, 4)
    >>> print(c.explain(205, 25))  # doctest: +NORMALIZE_WHITESPACE
    dark (dark fish on a light tank, mean grey 205: lighter than the plate in 1 and darker in 4 of 5
    sampled frames; a median of 0 px lighter and 300 px darker by 25 grey levels or more)

    An empty tank gives no vote, and the usual setting:

    >>> auto_polarity(np.repeat(plate[None], 3, axis=0), plate).polarity
    'dark'
    """
    return choose_polarity(polarity_evidence(frames, plate, threshold=threshold, roi=roi), min_area=min_area)
