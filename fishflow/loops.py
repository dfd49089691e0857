"""Video loops (paper section 4.1) and the video loop position table (section 4.2).

A video loop is a backward jump i -> j (j < i): after playing frame i the player shows
frame j instead of i + 1, so frames j..i repeat. Its cost is ``D'_{i+1, j}``, the filtered
distance between the frame that should come next and the frame shown (Video Textures).
Rows of the maps are feature rows; ``frames`` maps them to source frame numbers, and
the tables here speak in source frame numbers.
"""
from __future__ import annotations

import numpy as np

from .geometry import angle_diff, quadrant

__all__ = ["find_loops", "future_costs", "loop_motion", "position_table"]


def _segment_spans(contiguous):
    """(start, stop) of each run of rows linked by ``contiguous`` (n - 1,)."""
    cuts = np.flatnonzero(~contiguous) + 1
    edges = np.concatenate([[0], cuts, [len(contiguous) + 1]])
    return list(zip(edges[:-1], edges[1:]))


def _play_on(J, spans, log_alpha):
    """Solve ``m_r = min(J_r, alpha * m_{r+1})`` exactly inside each run of rows.

    ``m_r = min_{k >= r} alpha^(k - r) J_k`` within the run, found as a reversed
    cumulative minimum in log space (no overflow of ``alpha^-k``). The last row of a run
    has no successor: it is a dead end unless a jump leaves it.
    """
    m = np.empty_like(J)
    with np.errstate(divide="ignore"):
        logJ = np.log(J)
    for a, b in spans:
        k = np.arange(b - a) * log_alpha
        m[a:b] = np.exp(np.minimum.accumulate((logJ[a:b] + k)[::-1])[::-1] - k)
    return m


def future_costs(src, dst, cost, contiguous, *, alpha=0.99, p=2.0, tol=1e-9, max_iter=10000):
    """Future cost ``F = cost^p + alpha * min_k F_{dst, k}`` of each jump ``src -> dst`` (rows).

    Value iteration (Video Textures, Sec. 3.2) over the graph of normal play (row r to
    r + 1 at no cost, where ``contiguous[r]``) and the given jumps. Normal play is
    solved exactly per sweep, so the sweeps only propagate through jumps. A jump whose
    destination can only play into the end of a run of rows (a dead end) costs +inf.

    Parameters
    ----------
    src, dst : ndarray of shape (k,), int
        Rows of each jump.
    cost : ndarray of shape (k,), float
        Jump cost ``D'_{src+1, dst}``.
    contiguous : ndarray of shape (n - 1,), bool
        Row r + 1 is the frame after row r.
    alpha : float
        Discount, 0 < alpha < 1.
    p : float
        Exponent on the jump cost.

    Returns
    -------
    ndarray of shape (k,), float64
    """
    contiguous = np.asarray(contiguous, bool)
    spans = _segment_spans(contiguous)
    c = np.asarray(cost, float) ** p
    m = np.zeros(len(contiguous) + 1)  # a lower bound: the sweeps rise to the fixed point
    for _ in range(max_iter):
        J = np.full_like(m, np.inf)
        np.minimum.at(J, src, c + alpha * m[dst])
        new = _play_on(J, spans, np.log(alpha))
        finite = np.isfinite(new)
        done = np.array_equal(finite, np.isfinite(m)) and np.all(
            np.abs(new[finite] - m[finite]) <= tol * max(1.0, np.abs(new[finite]).max(initial=0.0)))
        m = new
        if done:
            break
    return c + alpha * m[dst]


def _minimum_once_filled(Dp, r, c, size, fill):
    """Which candidates ``(r, c)`` stay the minimum of their window once its +inf cells are filled.

    The window is ``minimum_filter``'s of side ``size`` (offsets ``-(size // 2)`` to
    ``size - size // 2 - 1``); ``fill(rows, cols)`` gives the values of its +inf cells (each asked for
    once, however many windows hold it); the comparison is the filter's (``<=``)."""
    n = len(Dp)
    lo, hi = -(size // 2), size - size // 2 - 1
    a, b = np.mgrid[lo:hi + 1, lo:hi + 1]
    rr, cc = r[:, None] + a.ravel(), c[:, None] + b.ravel()  # (candidates, window cells)
    inside = (rr >= 0) & (rr < n) & (cc >= 0) & (cc < n)
    rr, cc = np.where(inside, rr, 0), np.where(inside, cc, 0)
    empty = inside & np.isinf(Dp[rr, cc])
    if not empty.any():
        return np.ones(len(r), bool)
    cell = rr[empty].astype(np.int64) * n + cc[empty]
    unique, back = np.unique(cell, return_inverse=True)
    values = np.asarray(fill(unique // n, unique % n), float)
    lowest = np.full(len(r), np.inf)
    np.minimum.at(lowest, np.nonzero(empty)[0], values[back])
    return Dp[r, c] <= lowest


def find_loops(Dp, frames, *, min_length, threshold_factor, neighbourhood=5, typical=None,
               alpha=0.99, p=2.0, fill=None):
    """Primitive video loops: cheap backward jumps that are local minima of the jump cost.

    Parameters
    ----------
    Dp : ndarray of shape (n, n), float
        Filtered distance map (``filter_dynamics``) in feature-row order; +inf marks
        cells that cannot be jumps (window off the clip, gated by Eq. 6).
    frames : ndarray of shape (n,), int
        Source frame of each row (``features.frames``), increasing.
    min_length : int
        Fewest frames a loop plays, ``length = i - j + 1``.
    threshold_factor : float
        A jump is kept if its cost is below ``threshold_factor * typical``.
    neighbourhood : int
        Side of the square window in which a kept cost must be the minimum (3 or 5).
    typical : float, optional
        Typical distance between consecutive frames; default the median of the finite
        ``D'_{r+1, r}`` over contiguous rows. Pass the full map's value when ``Dp`` is
        gated, whose consecutive cells are mostly +inf.
    alpha, p : float
        Discount and cost exponent of the future cost (``future_costs``).
    fill : callable, optional
        For a gated ``Dp``: ``fill(rows, cols)`` returns the ungated filtered cost of cells
        (``distance.filtered_cells``). A kept cost must then also be the minimum of its
        window once the window's +inf cells are filled with those values, so the loops of
        the gated map are exactly the loops of the full map whose cost passes the gate (up to
        float32 rounding of near-ties: the two maps' tiles and the filled cells round apart),
        while only the few cells around candidates are computed.

    Returns
    -------
    dict of str to ndarray
        Table, one row per loop sorted by (start, end): ``id``; ``start`` (j) and
        ``end`` (i), source frames, the jump being end -> start; ``cost``
        (``D'_{i+1,j}``); ``future_cost``; ``length`` (frames per repetition).
        Loops span only contiguous rows (no missing frames inside j..i+1).

    Raises
    ------
    ValueError
        If ``typical`` is not given and no consecutive cell is finite.
    """
    Dp = np.asarray(Dp)
    frames = np.asarray(frames)
    n = len(Dp)
    contiguous = np.diff(frames) == 1
    if typical is None:
        r = np.arange(1, n)
        consecutive = Dp[r, r - 1][contiguous & np.isfinite(Dp[r, r - 1])]
        if consecutive.size == 0:
            raise ValueError("no finite consecutive-frame distance in Dp; pass typical=")
        typical = float(np.median(consecutive))
    threshold = threshold_factor * typical
    from scipy.ndimage import minimum_filter  # here: scipy is slow to import, and every command imports this

    local_min = minimum_filter(Dp, size=neighbourhood, mode="constant", cval=np.inf)
    r, j = np.nonzero((Dp <= local_min) & (Dp < threshold))  # r = i + 1
    i = r - 1
    breaks = np.concatenate([[0], np.cumsum(~contiguous)])
    keep = (i - j + 1 >= min_length) & (breaks[r] == breaks[j])
    i, j = i[keep], j[keep]
    if fill is not None and len(i):
        keep = _minimum_once_filled(Dp, i + 1, j, neighbourhood, fill)
        i, j = i[keep], j[keep]
    cost = Dp[i + 1, j].astype(float)
    future = future_costs(i, j, cost, contiguous, alpha=alpha, p=p)
    order = np.lexsort((i, j))
    i, j, cost, future = i[order], j[order], cost[order], future[order]
    return {"id": np.arange(len(i)), "start": frames[j], "end": frames[i], "cost": cost,
            "future_cost": future, "length": i - j + 1}


def loop_motion(loops, x, y, heading_deg):
    """Net fish displacement and heading change over each loop, from frame j to frame i.

    Parameters
    ----------
    loops : dict of str to ndarray
        Table with ``start`` and ``end`` source frames (``find_loops``).
    x, y, heading_deg : ndarray of shape (T,)
        Per source frame (``posture.motion`` columns, indexed by frame number).

    Returns
    -------
    dx, dy : ndarray of shape (k,)
        ``x[i] - x[j]``, ``y[i] - y[j]`` (pixels, y down).
    turn_deg : ndarray of shape (k,)
        ``heading[i] - heading[j]`` wrapped to (-180, 180], counter-clockwise positive.
    """
    j, i = np.asarray(loops["start"]), np.asarray(loops["end"])
    x, y = np.asarray(x, float), np.asarray(y, float)
    return x[i] - x[j], y[i] - y[j], angle_diff(np.asarray(heading_deg)[i], np.asarray(heading_deg)[j])


def position_table(loops, x, y, *, valid=None, max_frames=None):
    """Video loop position table (section 4.2, Fig. 7): where the fish goes between loop endpoints.

    The nodes are the loop endpoints (every start and end frame). Playing on from a node
    reaches every later node of the same uninterrupted run of valid frames, so each such
    ordered pair is a row; its quadrant is that of the later fish position relative to
    the earlier one (Fig. 7(b): 1 right/up, 2 left/up, 3 left/down, 4 right/down). Jumps
    keep the fish where it is, so these displacements chain.

    Parameters
    ----------
    loops : dict of str to ndarray
        Table with ``start`` and ``end`` source frames.
    x, y : ndarray of shape (T,)
        Fish centroid per source frame.
    valid : ndarray of shape (T,), bool, optional
        Frames that can be played; a pair is listed only if every frame between its
        nodes is valid. Default: all frames.
    max_frames : int, optional
        List only pairs at most this many frames apart.

    Returns
    -------
    dict of str to ndarray
        Table: ``from``, ``to`` (source frames, from < to), ``quadrant`` (1..4),
        ``dx``, ``dy`` (``position[to] - position[from]``).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    nodes = np.unique(np.concatenate([np.asarray(loops["start"]), np.asarray(loops["end"])]))
    a, b = np.triu_indices(len(nodes), 1)
    a, b = nodes[a], nodes[b]
    keep = np.ones(len(a), bool)
    if valid is not None:
        bad = np.concatenate([[0], np.cumsum(~np.asarray(valid, bool))])
        keep &= bad[b + 1] == bad[a]
    if max_frames is not None:
        keep &= b - a <= max_frames
    a, b = a[keep], b[keep]
    dx, dy = x[b] - x[a], y[b] - y[a]
    return {"from": a, "to": b, "quadrant": quadrant(dx, dy), "dx": dx, "dy": dy}
