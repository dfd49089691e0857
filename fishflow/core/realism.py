"""How much an animation moves like the source fish (pure functions).

An animation is realistic in motion when its per-frame speed and its per-frame turn rate are
distributed as the source fish's are over consecutive measured frames. Both are compared by the
two-sample Kolmogorov-Smirnov statistic (0 = the same distribution, 1 = disjoint). Angles follow
:mod:`fishflow.geometry` (degrees, counter-clockwise on screen).
"""
from __future__ import annotations

import numpy as np

from .geometry import angle_diff

__all__ = ["step_motion", "source_steps", "ks_statistic", "realism", "still_runs"]


def step_motion(x, y, heading_deg, linked=None):
    """Speed (px/frame) and absolute turn rate (deg/frame) of each step between consecutive rows.

    Parameters
    ----------
    x, y, heading_deg : ndarray of shape (n,)
    linked : ndarray of shape (n - 1,), bool, optional
        Which steps ``r -> r + 1`` count (default all).

    Returns
    -------
    speed, turn : ndarray of shape (k,)
        One value per counted step with finite values.

    Examples
    --------
    >>> s, t = step_motion(np.array([0., 3., 3.]), np.array([0., 4., 4.]), np.array([10., 20., 350.]))
    >>> s.tolist(), t.tolist()
    ([5.0, 0.0], [10.0, 30.0])
    """
    x, y, h = (np.asarray(v, float) for v in (x, y, heading_deg))
    speed = np.hypot(np.diff(x), np.diff(y))
    turn = np.abs(angle_diff(h[1:], h[:-1]))
    keep = np.isfinite(speed) & np.isfinite(turn)
    if linked is not None:
        keep &= np.asarray(linked, bool)
    return speed[keep], turn[keep]


def source_steps(motion):
    """Speed and turn of the source fish over consecutive valid rows of ``posture.motion``.

    Rows ``r`` and ``r + 1`` are consecutive when both are valid and their ``frame`` values differ
    by one (library rows of different tracks never do).
    """
    return step_motion(motion["x"], motion["y"], motion["heading_deg"], _linked(motion))


def _linked(motion):
    """Which steps ``r -> r + 1`` of ``posture.motion`` join consecutive valid rows."""
    frame = np.asarray(motion["frame"], np.int64)
    valid = np.asarray(motion["valid"], bool)
    return valid[1:] & valid[:-1] & (np.diff(frame) == 1)


def ks_statistic(a, b):
    """Two-sample Kolmogorov-Smirnov statistic of samples ``a`` and ``b``; 1.0 if either is empty.

    >>> ks_statistic([1, 2, 3], [1, 2, 3]), ks_statistic([0, 0], [5, 6])
    (0.0, 1.0)
    """
    a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
    if not len(a) or not len(b):
        return 1.0
    grid = np.concatenate([a, b])
    cdf_a = np.searchsorted(a, grid, side="right") / len(a)
    cdf_b = np.searchsorted(b, grid, side="right") / len(b)
    return float(np.max(np.abs(cdf_a - cdf_b)))


def realism(play, motion):
    """Video share and the KS statistics of speed and |turn rate| of a play list against the source.

    Parameters
    ----------
    play : table
        ``plan.play`` or ``nn_play.play``: x, y, heading_deg (the fish's heading in the world),
        and ``mode`` ("video"/"nn") where there is one.
    motion : table
        ``posture.motion`` of the source.

    Returns
    -------
    dict
        ``video_share`` (fraction of frames played from the source video; 0 without a mode
        column), ``ks_speed``, ``ks_turn``, and the medians ``speed_median``, ``turn_median``,
        ``source_speed_median``, ``source_turn_median`` (px/frame, deg/frame).
    """
    speed, turn = step_motion(play["x"], play["y"], play["heading_deg"])
    s_speed, s_turn = source_steps(motion)
    mode = np.asarray(play.get("mode", np.zeros(0)))
    med = lambda v: float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    return {"video_share": float(np.mean(mode == "video")) if len(mode) else 0.0,
            "ks_speed": ks_statistic(speed, s_speed), "ks_turn": ks_statistic(turn, s_turn),
            "speed_median": med(speed), "turn_median": med(turn),
            "source_speed_median": med(s_speed), "source_turn_median": med(s_turn)}


REST_SPEED = 0.25  # a fish rests while it swims slower than this share of its source's median speed
REST_SECONDS = 0.25  # for at least this long


def rest_limits(speed, fps):
    """What counts as rest for a source fish whose steps have ``speed`` (px/frame): slower than ``REST_SPEED`` of
    its median speed (px/frame), for at least ``REST_SECONDS`` (frames at ``fps``, 2 or more)."""
    speed = np.asarray(speed, float)
    speed = speed[np.isfinite(speed)]
    return REST_SPEED * (float(np.median(speed)) if len(speed) else 0.0), max(2, int(round(REST_SECONDS * float(fps))))


def slow_runs(speed, slow, min_frames, ends=None):
    """Runs of at least ``min_frames`` steps slower than ``slow`` px/frame: their first steps and lengths. A NaN
    step (where the fish was not seen) is no part of a run, and a run ends at a step where ``ends`` is True.

    >>> starts, lengths = slow_runs(np.array([3, 0, 0, 0, 3, 0, np.nan, 0, 0, 0, 0]), 1.0, 3)
    >>> starts.tolist(), lengths.tolist()
    ([1, 7], [3, 4])
    >>> slow_runs(np.zeros(6), 1.0, 3, ends=np.array([0, 1, 0, 0, 0, 0], bool))[1].tolist()
    [4]
    """
    speed = np.asarray(speed, float)
    m = np.isfinite(speed) & (speed < slow)
    go_on = m[:-1] & m[1:] & (True if ends is None else ~np.asarray(ends, bool)[:-1])  # step k's run takes k + 1
    starts = np.flatnonzero(m & ~np.r_[False, go_on])
    stops = np.flatnonzero(m & ~np.r_[go_on, False]) + 1
    keep = stops - starts >= int(min_frames)
    return starts[keep], (stops - starts)[keep]


def rest_bouts(speed, slow, min_frames):
    """Bouts of rest in a fish's steps (:func:`slow_runs`): the share of the finite steps that lie in a bout, and
    the bouts' lengths.

    >>> share, bouts = rest_bouts(np.array([3, 0, 0, 0, 3, 0, np.nan, 0, 0, 0, 0]), 1.0, 3)
    >>> round(share, 2), bouts.tolist()
    (0.7, [3, 4])
    """
    bouts = slow_runs(speed, slow, min_frames)[1]
    finite = int(np.isfinite(np.asarray(speed, float)).sum())
    return (float(bouts.sum()) / finite if finite else 0.0), bouts


def rest(play, motion, fps):
    """How much of its time a play list's fish rests, against the source fish: :func:`rest_bouts` as
    :func:`rest_limits` has them for the source. Returns ``rest_share`` and ``source_rest_share`` (of the
    steps), ``rest_bout_median`` and ``source_rest_bout_median`` (frames; 0 with no bout)."""
    s_speed = np.where(_linked(motion), np.hypot(np.diff(np.asarray(motion["x"], float)),
                                                 np.diff(np.asarray(motion["y"], float))), np.nan)
    speed = np.hypot(np.diff(np.asarray(play["x"], float)), np.diff(np.asarray(play["y"], float)))
    slow, frames = rest_limits(s_speed, fps)
    out = {}
    for name, v in (("rest", speed), ("source_rest", s_speed)):
        share, bouts = rest_bouts(v, slow, frames)
        out[f"{name}_share"], out[f"{name}_bout_median"] = share, float(np.median(bouts)) if len(bouts) else 0.0
    return out


def still_runs(xy, tol=0.0):
    """Frames in which each of N fish did not move, and each fish's longest run of them.

    Parameters
    ----------
    xy : ndarray of shape (T, N, 2)
        Positions per frame.
    tol : float
        A move of at most this many px counts as none.

    Returns
    -------
    still : ndarray of bool, shape (T - 1, N)
    longest : ndarray of int, shape (N,)

    >>> xy = np.array([[[0, 0]], [[0, 0]], [[0, 0]], [[1, 0]]], float)
    >>> still, longest = still_runs(xy)
    >>> still[:, 0].tolist(), longest.tolist()
    ([True, True, False], [2])
    """
    still = np.hypot(*np.diff(np.asarray(xy, float), axis=0).transpose(2, 0, 1)) <= tol
    run, longest = np.zeros(still.shape[1], np.int64), np.zeros(still.shape[1], np.int64)
    for row in still:
        run = np.where(row, run + 1, 0)
        longest = np.maximum(longest, run)
    return still, longest
