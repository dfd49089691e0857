"""Fish posture from its backbones: head/tail, control points, motion area, heading, mode (paper 2.2-2.3).

Coordinates follow ``docs/design.md``: points are ``(x, y)`` with x right and y down; angles are
degrees counter-clockwise as seen on screen (:func:`fishflow.core.geometry.screen_angle`).

The backbones of a sequence (``backbone.crop_backbones``) are measured by :func:`orient_sequence`
(head vs tail over the whole sequence), then :func:`measure_sequence` (control points, B-spline,
motion area, heading, swimming mode, Eq. (3) controls); :func:`measure_library` does so run by run
over a library, and :func:`run_blocks` cuts it into blocks of whole runs measured side by side.
"""
from __future__ import annotations

import functools

import numpy as np

from fishflow.core.backbone import along, arclength
from fishflow.core.geometry import angle_diff, orientation_bin, screen_angle

__all__ = ["CTRL_FRACTIONS", "bspline", "control_points", "controls", "heading", "heading_gate", "join_library",
           "measure_library", "measure_sequence", "motion_area", "orient_sequence", "run_blocks", "run_spans",
           "swim_mode"]

#: Arc-length fractions of the six control points of section 2.2 (head ... tail).
CTRL_FRACTIONS = np.array([0.0, 1 / 6, 1 / 3, 1 / 2, 5 / 6, 1.0])


# ----------------------------------------------------------------------------- head vs tail


def _velocity(centroid, valid):
    """Centred (or one-sided) finite-difference velocity between valid neighbouring frames."""
    t = len(centroid)
    v = np.full((t, 2), np.nan)
    for i in np.flatnonzero(valid):
        lo = i - 1 if i > 0 and valid[i - 1] else i
        hi = i + 1 if i + 1 < t and valid[i + 1] else i
        if hi > lo:
            v[i] = (centroid[hi] - centroid[lo]) / (hi - lo)
    return v


def orient_sequence(points, thickness, centroid, valid, *, fps_motion_px=1.5, darkness=None,
                    w_thick=1.0, w_dark=0.5, w_motion=2.0, w_cont=3.0, thick_scale=0.15,
                    dark_scale=10.0):
    """Decide head vs tail on every frame, consistently over time (Viterbi over two states).

    Parameters
    ----------
    points : ndarray of shape (T, n, 2)
        Backbones from end A (``points[:, 0]``) to end B, world coordinates.
    thickness : ndarray of shape (T, 2)
        Mean half-width at ends A and B (``backbone.skeleton_backbone``).
    centroid : ndarray of shape (T, 2)
        Blob centroid (x, y) per frame.
    valid : ndarray of shape (T,), bool
        Frames with a backbone.
    fps_motion_px : float
        Speed (pixels per frame) above which the head is expected to point along the motion.
    darkness : ndarray of shape (T, 2), optional
        Mean grey at ends A and B; the darker end (eyes) is favoured as head.
    w_thick, w_dark, w_motion, w_cont : float
        Weights of the thickness, darkness, motion and temporal-continuity terms.
    thick_scale : float
        Relative thickness difference ``(a - b) / (a + b)`` that counts as fully convincing.
    dark_scale : float
        Grey-level difference that counts as fully convincing.

    Returns
    -------
    flip : ndarray of shape (T,), bool
        True where end B is the head (reverse ``points[t]`` to get head -> tail). False on
        invalid frames.

    Notes
    -----
    Each valid frame has two states (head = A or head = B). The unary cost of a state is
    ``-w * clip(evidence / scale, -1, 1)`` for thickness (head thicker, as for adult fish and
    juvenile zebrafish) and darkness, plus ``-w_motion * cos`` of the angle between the
    head direction (mid-point to head) and the centroid velocity when the fish moves faster than
    ``fps_motion_px``. The pairwise cost between consecutive valid frames is
    ``w_cont * (|head_t - head_s| + |tail_t - tail_s|) / length / gap``: a swap moves both ends by
    about a body length, so it needs several frames of contrary evidence. The minimum-cost labelling
    of the whole sequence is found by dynamic programming (Viterbi), not greedily.
    """
    points = np.asarray(points, float)
    valid = np.asarray(valid, bool) & np.isfinite(points).all(axis=(1, 2))
    t_all = np.flatnonzero(valid)
    flip = np.zeros(len(points), bool)
    if t_all.size == 0:
        return flip
    ends = np.stack([points[:, 0], points[:, -1]], 1)  # (T, 2 ends, 2)

    def evidence(pair, scale, relative):
        a, b = pair[:, 0], pair[:, 1]
        e = (a - b) / (a + b + 1e-12) if relative else (a - b)
        e = np.clip(np.nan_to_num(e / scale), -1.0, 1.0)
        return np.stack([-e, e], 1)  # cost for head = A, head = B

    unary = w_thick * evidence(np.asarray(thickness, float), thick_scale, True)
    if darkness is not None:
        unary += w_dark * evidence(-np.asarray(darkness, float), dark_scale, False)
    vel = _velocity(np.asarray(centroid, float), valid)
    speed = np.linalg.norm(vel, axis=1)
    fast = np.nan_to_num(speed) > fps_motion_px
    mid = points[:, points.shape[1] // 2]
    for k in range(2):
        hd = ends[:, k] - mid
        cos = (hd * vel).sum(1) / (np.linalg.norm(hd, axis=1) * speed + 1e-12)
        unary[:, k] -= np.where(fast, w_motion * np.nan_to_num(cos), 0.0)

    length = np.linalg.norm(np.diff(points, axis=1), axis=2).sum(1)
    cost = unary[t_all[0]].copy()
    back = np.zeros((t_all.size, 2), np.int64)
    for j in range(1, t_all.size):
        s, t = t_all[j - 1], t_all[j]
        scale = w_cont / (max(length[s], length[t], 1e-9) * (t - s))
        pair = np.empty((2, 2))  # pair[prev, cur]
        for p in range(2):
            for c in range(2):
                pair[p, c] = scale * (np.linalg.norm(ends[t, c] - ends[s, p])
                                      + np.linalg.norm(ends[t, 1 - c] - ends[s, 1 - p]))
        total = cost[:, None] + pair
        back[j] = np.argmin(total, axis=0)
        cost = total[back[j], [0, 1]] + unary[t]
    state = int(np.argmin(cost))
    for j in range(t_all.size - 1, -1, -1):
        flip[t_all[j]] = state == 1
        state = back[j, state]
    return flip


# ----------------------------------------------------------------------------- shape measures


def control_points(points):
    """The six control points of section 2.2: head, 1/6, 1/3, 1/2, 5/6 of the arc length, tail.

    Parameters
    ----------
    points : ndarray of shape (n, 2) or (T, n, 2)
        Backbone(s) head -> tail.

    Returns
    -------
    ctrl : ndarray of shape (6, 2) or (T, 6, 2)
    """
    points = np.asarray(points, float)
    return along(points, CTRL_FRACTIONS) if points.ndim == 2 else _along_rows(points, CTRL_FRACTIONS)


def _along_rows(points, fractions):
    """``backbone.along`` of each polyline of ``points`` (T, n, 2), the same values, in array passes."""
    s = arclength(points)
    target = np.asarray(fractions, float)[None, :] * s[:, -1:]
    return np.stack([_interp_rows(target, s, points[..., 0]), _interp_rows(target, s, points[..., 1])], -1)


def _interp_rows(x, xp, fp):
    """``np.interp(x[r], xp[r], fp[r])`` for every row r, bit for bit (numpy's rules: a point on a knot
    takes its value, a NaN from a zero-length step falls back on the step's other end)."""
    n = xp.shape[1]
    j = np.stack([np.searchsorted(a, b, side="right") for a, b in zip(xp, x)]).reshape(x.shape) - 1
    j = np.clip(j, 0, n - 1)
    jn = np.minimum(j + 1, n - 1)
    xj, xjn = np.take_along_axis(xp, j, 1), np.take_along_axis(xp, jn, 1)
    yj, yjn = np.take_along_axis(fp, j, 1), np.take_along_axis(fp, jn, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (yjn - yj) / (xjn - xj)
        res = slope * (x - xj) + yj
        alt = slope * (x - xjn) + yjn
    res = np.where(np.isnan(res), np.where(np.isnan(alt) & (yj == yjn), yj, alt), res)
    res = np.where((j == n - 1) | (xj == x), yj, res)
    return np.where(x < xp[:, :1], fp[:, :1], np.where(x > xp[:, -1:], fp[:, -1:], res))


def _bspline_basis(t, x, k=3):
    """The degree-``k`` B-spline basis on the knots ``t`` (T, m) at ``x`` (T, P): (T, P, m - k - 1), by
    de Boor's triangle; a point at the last knot counts in the last non-empty interval."""
    n_coef = t.shape[1] - k - 1
    mu = np.full(x.shape, k, np.int64)  # t[mu] <= x < t[mu + 1]
    for j in range(k + 1, n_coef):
        mu = np.where(x >= t[:, j, None], j, mu)
    knot = functools.partial(np.take_along_axis, t, axis=1)
    N = np.zeros((*x.shape, k + 1))
    N[..., 0] = 1.0
    left, right = np.zeros_like(N), np.zeros_like(N)
    for j in range(1, k + 1):
        left[..., j], right[..., j] = x - knot(mu + 1 - j), knot(mu + j) - x
        saved = np.zeros(x.shape)
        for r in range(j):
            temp = N[..., r] / (right[..., r + 1] + left[..., j - r])
            N[..., r] = saved + right[..., r + 1] * temp
            saved = left[..., j - r] * temp
        N[..., j] = saved
    out = np.zeros((*x.shape, n_coef))
    for r in range(k + 1):
        np.put_along_axis(out, (mu - k + r)[..., None], N[..., r, None], 2)
    return out


def bspline(ctrl, n=64):
    """Cubic B-spline interpolating the control points, sampled at ``n`` points.

    Parameters
    ----------
    ctrl : ndarray of shape (m, 2) or (T, m, 2)
        Control points head -> tail (m >= 4).
    n : int
        Number of samples, evenly spaced in the chord-length parameter.

    Returns
    -------
    curve : ndarray of shape (n, 2) or (T, n, 2)
        From the head (``curve[0] == ctrl[0]``) to the tail.

    Notes
    -----
    The not-a-knot interpolating spline of ``scipy.interpolate.make_interp_spline(u, ctrl, k=3)`` at the
    chord-length parameters ``u`` (the same curve to float rounding, 1e-13 px), solved for every
    backbone of a sequence at once rather than one scipy object per frame.
    """
    ctrl = np.asarray(ctrl, float)
    if ctrl.ndim == 2:
        return bspline(ctrl[None], n)[0]
    u = arclength(ctrl)
    u = u / u[:, -1:]
    t = np.concatenate([np.repeat(u[:, :1], 4, 1), u[:, 2:-2], np.repeat(u[:, -1:], 4, 1)], axis=1)  # not-a-knot
    coef = np.linalg.solve(_bspline_basis(t, u), ctrl)
    return _bspline_basis(t, np.broadcast_to(np.linspace(0.0, 1.0, n), (len(ctrl), n))) @ coef


def motion_area(ctrl, n=64):
    """Signed area between the B-spline of the control points and the head-tail chord.

    Parameters
    ----------
    ctrl : ndarray of shape (6, 2) or (T, 6, 2)
        Control points head -> tail, pixel coordinates (x right, y down).
    n : int
        Spline samples.

    Returns
    -------
    area : float or ndarray of shape (T,)
        Area divided by the squared spline length. Positive when the body is bent like a left
        turn: the head direction is rotated counter-clockwise on screen relative to the tail.

    Notes
    -----
    Shoelace formula on the spline closed by the chord. Walked head -> tail, a body bent to the
    fish's left bulges to its right, so the closed polygon runs clockwise on screen, which is
    positive in pixel coordinates (y down): no sign change is needed. For a circular arc of turning
    angle theta the value is ``(theta - sin theta) / (2 theta**2)``.
    """
    ctrl = np.asarray(ctrl, float)
    if ctrl.ndim == 2:
        return float(motion_area(ctrl[None], n)[0])
    curve = bspline(ctrl, n)
    x, y = curve[..., 0], curve[..., 1]
    area = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    length = arclength(curve)[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, area / length**2, np.nan)


def heading(points):
    """Head direction in degrees: from the point 1/6 along the backbone to the head, of one backbone
    ``points`` (n, 2), head first, as a float, or of T of them (T, n, 2) as an array (T,); screen angles
    in [0, 360), NaN for NaN backbones."""
    points = np.asarray(points, float)
    if points.ndim == 2:
        return float(heading(points[None])[0])
    out = np.full(len(points), np.nan)
    good = np.flatnonzero(np.isfinite(points).all(axis=(1, 2)))
    if len(good):
        p = points[good]
        q = _along_rows(p, [1 / 6])[:, 0]
        out[good] = screen_angle(p[:, 0, 0] - q[:, 0], p[:, 0, 1] - q[:, 1])
    return out


# ----------------------------------------------------------------------------- time series


def _window(n, delta, centred):
    """Indices (a, b) of the frames compared for each t, and a mask of those inside the clip."""
    t = np.arange(n)
    if centred:
        a, b = t - delta // 2, t + (delta - delta // 2)
    else:
        a, b = t, t + delta
    inside = (a >= 0) & (b < n)
    return np.clip(a, 0, n - 1), np.clip(b, 0, n - 1), inside


def swim_mode(heading_deg, valid, *, delta=5, threshold_deg=10.0, centred=True, return_valid=False):
    """Swimming mode per frame (Fig. 4b): +1 turning left, -1 turning right, 0 straight.

    Parameters
    ----------
    heading_deg : ndarray of shape (T,)
        Head direction per frame.
    valid : ndarray of shape (T,), bool
    delta : int
        Window in frames over which the heading change is measured.
    threshold_deg : float
        Heading change over the window above which the fish is turning.
    centred : bool
        Compare frames ``t - delta//2`` and ``t + delta - delta//2`` (default) rather than
        ``t`` and ``t + delta``. The centred window puts the mode on the frames where the turn
        happens; the forward one anticipates the turn by ``delta/2`` frames.
    return_valid : bool
        Also return whether the mode could be measured.

    Returns
    -------
    mode : ndarray of shape (T,), int
        0 where the frame or either window end is invalid or outside the clip.
    measured : ndarray of shape (T,), bool
        Only with ``return_valid``: False where ``mode`` was forced to 0.
    """
    h = np.asarray(heading_deg, float)
    v = np.asarray(valid, bool) & np.isfinite(h)
    a, b, inside = _window(len(h), delta, centred)
    ok = inside & v & v[a] & v[b]
    d = np.where(ok, angle_diff(h[b], h[a]), 0.0)
    mode = np.where(d > threshold_deg, 1, np.where(d < -threshold_deg, -1, 0)).astype(np.int64)
    return (mode, ok) if return_valid else mode


def controls(x, y, heading_deg, valid, *, delta=5):
    """Control values of Eq. (3): displacement and included heading angle over ``delta`` frames.

    Parameters
    ----------
    x, y : ndarray of shape (T,)
        Fish position.
    heading_deg : ndarray of shape (T,)
    valid : ndarray of shape (T,), bool
    delta : int

    Returns
    -------
    displacement : ndarray of shape (T,)
        ``|p(t + delta) - p(t)|``.
    turn_deg : ndarray of shape (T,)
        ``angle_diff(heading(t + delta), heading(t))``, positive counter-clockwise (left).
        Both NaN where frame t or t + delta is invalid or past the end.
    """
    x, y, h = (np.asarray(v, float) for v in (x, y, heading_deg))
    v = np.asarray(valid, bool)
    a, b, inside = _window(len(x), delta, centred=False)
    ok = inside & v[a] & v[b]
    disp = np.where(ok, np.hypot(x[b] - x[a], y[b] - y[a]), np.nan)
    turn = np.where(ok, angle_diff(h[b], h[a]), np.nan)
    return disp, turn


def heading_gate(heading_deg, valid, *, max_jump_deg=90.0):
    """Frames whose heading turned more than ``max_jump_deg`` since the frame before (both measured).

    A turn that fast between two frames cannot be followed at the clip's frame rate (a C-start, or a
    head/tail error), so, as stytra's tracking gate does, the later frame is not used.

    >>> heading_gate(np.array([10.0, 20.0, 140.0, 150.0]), np.ones(4, bool)).tolist()
    [False, False, True, False]
    """
    h = np.asarray(heading_deg, float)
    valid = np.asarray(valid, bool)
    out = np.zeros(len(h), bool)
    if len(h) > 1:
        both = valid[1:] & valid[:-1]
        out[1:] = both & (np.abs(angle_diff(h[1:], h[:-1])) > max_jump_deg)
    return out


def measure_sequence(points, thickness, centroid, valid, *, darkness=None, frame=None, delta=5,
                     threshold_deg=10.0, centred=True, fps_motion_px=1.5, max_jump_deg=90.0):
    """The motion table of a sequence of backbones (``posture.motion`` of docs/design.md).

    Parameters
    ----------
    points : ndarray of shape (T, n, 2)
        Backbones end A -> end B in world coordinates (``backbone.crop_backbones``).
    thickness : ndarray of shape (T, 2)
    centroid : ndarray of shape (T, 2)
        Blob centroids (x, y); they are the table's x, y and the positions of Eq. (3).
    valid : ndarray of shape (T,), bool
        Frames with a measured backbone.
    darkness : ndarray of shape (T, 2), optional
    frame : ndarray of shape (T,), int, optional
        Frame numbers (default ``arange(T)``).
    delta, threshold_deg, centred
        See :func:`swim_mode` and :func:`controls`.
    fps_motion_px : float
        See :func:`orient_sequence`.

    Returns
    -------
    result : dict
        ``motion``: table with frame, valid, x, y, head_x, head_y, tail_x, tail_y, heading_deg,
        orientation_bin (-1 invalid), motion_area, mode, displacement, turn_deg, length;
        ``backbone``: float32 (T, n, 2) head -> tail; ``ctrl``: float32 (T, 6, 2). Invalid frames
        hold NaN (mode 0).
    """
    points = np.asarray(points, float)
    centroid = np.asarray(centroid, float)
    t = len(points)
    valid = (np.asarray(valid, bool) & np.isfinite(points).all(axis=(1, 2))
             & np.isfinite(centroid).all(axis=1))
    flip = orient_sequence(points, thickness, centroid, valid, fps_motion_px=fps_motion_px,
                           darkness=darkness)
    backbone = np.where(flip[:, None, None], points[:, ::-1], points)
    backbone[~valid] = np.nan
    ctrl = np.full((t, 6, 2), np.nan)
    area = np.full(t, np.nan)
    length = np.full(t, np.nan)
    good = np.flatnonzero(valid)
    if len(good):
        ctrl[good] = control_points(backbone[good])
        area[good] = motion_area(ctrl[good])
        length[good] = arclength(backbone[good])[:, -1]
    head = heading(backbone)
    jumped = heading_gate(head, valid, max_jump_deg=max_jump_deg)
    if jumped.any():
        valid = valid & ~jumped
        backbone[jumped], ctrl[jumped] = np.nan, np.nan
        area[jumped] = length[jumped] = head[jumped] = np.nan
    mode = swim_mode(head, valid, delta=delta, threshold_deg=threshold_deg, centred=centred)
    disp, turn = controls(centroid[:, 0], centroid[:, 1], head, valid, delta=delta)
    motion = dict(
        frame=np.arange(t) if frame is None else np.asarray(frame),
        valid=valid,
        x=np.where(valid, centroid[:, 0], np.nan), y=np.where(valid, centroid[:, 1], np.nan),
        head_x=backbone[:, 0, 0], head_y=backbone[:, 0, 1],
        tail_x=backbone[:, -1, 0], tail_y=backbone[:, -1, 1],
        heading_deg=head,
        orientation_bin=np.where(valid, orientation_bin(np.nan_to_num(head)), -1),
        motion_area=area, mode=mode, displacement=disp, turn_deg=turn, length=length,
    )
    return dict(motion=motion, backbone=backbone.astype(np.float32), ctrl=ctrl.astype(np.float32))


def run_spans(run):
    """(start, stop) of each block of equal values of ``run`` (a library's runs and separator rows)."""
    run = np.asarray(run)
    cuts = np.flatnonzero(run[1:] != run[:-1]) + 1
    edges = np.concatenate([[0], cuts, [len(run)]])
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def run_blocks(run, blocks):
    """Spans ``(start, stop)`` of about ``len(run) / blocks`` rows each that cut between runs only: the
    library measured block by block (:func:`measure_library` on each, joined) is measured whole."""
    spans = run_spans(run)
    if not spans:
        return []
    size = max(1, -(-len(run) // max(1, int(blocks))))
    out, a = [], spans[0][0]
    for _, b in spans:
        if b - a >= size:
            out.append((a, b))
            a = b
    if a < spans[-1][1]:
        out.append((a, spans[-1][1]))
    return out


def join_library(parts):
    """The results of :func:`measure_library` on consecutive blocks of rows (:func:`run_blocks`), as one."""
    motion = {k: np.concatenate([p["motion"][k] for p in parts]) for k in parts[0]["motion"]}
    return dict(motion=motion, backbone=np.concatenate([p["backbone"] for p in parts]),
                ctrl=np.concatenate([p["ctrl"] for p in parts]))


def measure_library(points, thickness, centroid, valid, run, *, darkness=None, frame=None, **kwargs):
    """:func:`measure_sequence` on each run of a library (``track.fish``), one fish's frames at a time.

    Head/tail decisions, the swimming mode's window and the controls over ``delta`` frames never reach
    across two runs, which are different fish (or one fish before and after a gap).

    Parameters
    ----------
    points, thickness, centroid, valid, darkness, frame
        As for :func:`measure_sequence`, one row per library row.
    run : ndarray of shape (T,), int
        Run of each row (``track.fish`` column ``run``).
    **kwargs
        Passed on to :func:`measure_sequence`.

    Returns
    -------
    dict
        As :func:`measure_sequence`, over all rows.
    """
    t = len(points)
    frame = np.arange(t) if frame is None else np.asarray(frame)
    parts = []
    for a, b in run_spans(run):
        parts.append(measure_sequence(points[a:b], thickness[a:b], centroid[a:b], valid[a:b],
                                      darkness=None if darkness is None else darkness[a:b],
                                      frame=frame[a:b], **kwargs))
    if not parts:
        return measure_sequence(points, thickness, centroid, valid, darkness=darkness, frame=frame, **kwargs)
    return join_library(parts)
