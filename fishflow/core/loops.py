"""Video loops (paper section 4.1) and the video loop position table (section 4.2).

A video loop is a backward jump i -> j (j < i): after playing frame i the player shows
frame j instead of i + 1, so frames j..i repeat. Its cost is ``D'_{i+1, j}``, the filtered
distance between the frame that should come next and the frame shown (Video Textures).
Rows of the maps are feature rows; ``frames`` maps them to source frame numbers, and
the tables here speak in source frame numbers.
"""
from __future__ import annotations

import numpy as np

from .dynfilter import local_minima
from .geometry import angle_diff, quadrant

__all__ = ["find_loops", "find_loops_knn", "future_costs", "knn_cells", "loop_motion", "position_table",
           "spread_pairs", "threshold_scale"]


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


def threshold_scale(consecutive, moving, spread, *, min_moving=20, floor_fraction=0.05):
    """The typical distance between consecutive frames, of which the loop, gateway and seam thresholds
    are multiples, taken where the fish moves.

    A fish at rest gives near-identical consecutive frames, so a median over every step can be almost
    zero and every threshold with it. The scale is the median over the steps where the fish moves, and
    never below ``floor_fraction`` of ``spread`` (how far apart frames typically are).

    Parameters
    ----------
    consecutive : ndarray of shape (k,)
        Distance of each step between consecutive frames.
    moving : ndarray of shape (k,), bool
        Steps in which the fish moves.
    spread : float
        Typical distance between two frames picked at random.
    min_moving : int
        Fewer moving steps than this: the median over all steps.

    Returns
    -------
    scale : float
    how : str
        Which scale was used, for the run log.

    Examples
    --------
    >>> scale, how = threshold_scale(np.array([0.001] * 50 + [1.0] * 30), np.array([False] * 50 + [True] * 30), 10.0)
    >>> scale, how
    (1.0, 'median over the 30 steps of 80 where the fish moves')
    """
    consecutive = np.asarray(consecutive, float)
    finite = np.isfinite(consecutive)
    moving = np.asarray(moving, bool) & finite
    floor = floor_fraction * float(spread) if np.isfinite(spread) else 0.0
    if moving.sum() >= min_moving:
        scale, how = float(np.median(consecutive[moving])), (
            f"median over the {int(moving.sum())} steps of {int(finite.sum())} where the fish moves")
    elif finite.any():
        scale, how = float(np.median(consecutive[finite])), (
            f"median over all {int(finite.sum())} steps (only {int(moving.sum())} with the fish moving)")
    else:
        scale, how = float("nan"), "no consecutive frames"
    if not scale >= floor and floor > 0:
        scale, how = floor, f"the floor, {floor_fraction:g} x the typical distance between any two frames"
    return scale, how


def find_loops(Dp, frames, *, min_length, threshold_factor, neighbourhood=5, typical=None,
               alpha=0.99, p=2.0, fill=None, heading=None, max_rotation_deg=0.0, between_runs=True, future=True):
    """Transitions: cheap jumps that are local minima of the jump cost (video loops and jumps between runs).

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
        (``dynfilter.filtered_cells``). A kept cost must then also be the minimum of its
        window once the window's +inf cells are filled with those values, so the loops of
        the gated map are exactly the loops of the full map whose cost passes the gate (up to
        float32 rounding of near-ties: the two maps' tiles and the filled cells round apart),
        while only the few cells around candidates are computed.
    heading : ndarray of shape (n,), optional
        Heading of each row (deg); needed when ``max_rotation_deg > 0``.
    max_rotation_deg : float
        0: a jump shows frame j as it is (the paper). Otherwise ``Dp`` compares canonical features
        (every fish turned to face +x) and a jump turns what follows by ``rotation_deg =
        heading[i + 1] - heading[j]`` (wrapped), so j is shown as i + 1 would be; jumps that turn by
        more than this are left out.
    future : bool
        Compute the future costs (False: NaN, for a table only counted).
    between_runs : bool
        Also jumps from a row to a row of another run (another fish, or the same fish across a gap):
        the pooled library's transitions. Inside a run only backward jumps of at least
        ``min_length`` frames count (loops).

    Returns
    -------
    dict of str to ndarray
        Table, one row per loop sorted by (start, end): ``id``; ``start`` (j) and
        ``end`` (i), source frames, the jump being end -> start; ``cost``
        (``D'_{i+1,j}``); ``future_cost``; ``length`` (frames per repetition of a loop, 0 for a
        jump between runs); ``rotation_deg`` (turn applied to what follows the jump).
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
    r, j = np.nonzero(local_minima(Dp, neighbourhood) & (Dp < threshold))  # r = i + 1
    keep = _jumps(r, j, contiguous, min_length=min_length, heading=heading, max_rotation_deg=max_rotation_deg,
                  between_runs=between_runs)
    r, j = r[keep], j[keep]
    if fill is not None and len(r):
        keep = _minimum_once_filled(Dp, r, j, neighbourhood, fill)
        r, j = r[keep], j[keep]
    return _transitions(r - 1, j, Dp[r, j].astype(float), frames, contiguous, heading=heading,
                        max_rotation_deg=max_rotation_deg, alpha=alpha, p=p, future=future)


def _jumps(r, j, contiguous, *, min_length, heading, max_rotation_deg, between_runs):
    """Which cells ``(r, j)`` of the filtered map (r = i + 1) are transitions ``i -> j``: backward loops
    of at least ``min_length`` frames inside a run, jumps between runs (``between_runs``), turning by
    at most ``max_rotation_deg`` where that is > 0; row 0 (no frame i before it) is none."""
    breaks = np.concatenate([[0], np.cumsum(~np.asarray(contiguous, bool))])
    same = breaks[r] == breaks[j]
    keep = ((same & (r - j >= min_length)) | (~same if between_runs else False)) & (r >= 1)
    if max_rotation_deg > 0:
        if heading is None:
            raise ValueError("find_loops: max_rotation_deg > 0 needs the heading of each row")
        keep &= np.abs(angle_diff(np.asarray(heading)[r], np.asarray(heading)[j])) <= max_rotation_deg
    return keep


def _transitions(i, j, cost, frames, contiguous, *, heading, max_rotation_deg, alpha, p, future):
    """The transitions table of jumps ``i -> j`` (rows) of the given costs (:func:`find_loops`' Returns)."""
    i, j = np.asarray(i, np.int64), np.asarray(j, np.int64)
    cost = np.asarray(cost, float)
    future = future_costs(i, j, cost, contiguous, alpha=alpha, p=p) if future else np.full(len(i), np.nan)
    order = np.lexsort((i, j))
    i, j, cost, future = i[order], j[order], cost[order], future[order]
    rot = (angle_diff(np.asarray(heading, float)[i + 1], np.asarray(heading, float)[j]) if max_rotation_deg > 0
           else np.zeros(len(i)))
    breaks = np.concatenate([[0], np.cumsum(~np.asarray(contiguous, bool))])
    length = np.where(breaks[i + 1] == breaks[j], i - j + 1, 0)
    return {"id": np.arange(len(i)), "start": frames[j], "end": frames[i], "cost": cost,
            "future_cost": future, "length": length, "rotation_deg": np.asarray(rot, float)}


def knn_cells(index, cost):
    """The cells of a kNN table (``knn.knn_table``) in both orientations, the map being symmetric.

    Returns
    -------
    rows, cols : ndarray of shape (c,), int64
        Each distinct cell, sorted by (row, col).
    cost : ndarray of shape (c,), float32
        Its cost.
    """
    index, cost = np.asarray(index, np.int64), np.asarray(cost, np.float32)
    n, k = index.shape
    r = np.repeat(np.arange(n, dtype=np.int64), k)
    c, v = index.ravel(), cost.ravel()
    keep = c >= 0
    r, c, v = r[keep], c[keep], v[keep]
    key, first = np.unique(np.concatenate([r * n + c, c * n + r]), return_index=True)
    return key // max(n, 1), key % max(n, 1), np.concatenate([v, v])[first]


def find_loops_knn(index, cost, frames, *, min_length, threshold, alpha=0.99, p=2.0, heading=None,
                   max_rotation_deg=0.0, between_runs=True, future=True, stats=None):
    """:func:`find_loops` on a kNN table of transition candidates instead of the map.

    The table's cells (``knn.knn_table`` with ``size = neighbourhood``) are already the local minima
    of the filtered map (gated where the table is), so the transitions are its cells, in either
    orientation (:func:`knn_cells`), under ``threshold`` that :func:`find_loops`' rules make jumps
    (backward loops of ``min_length`` frames inside a run, jumps between runs, the rotation limit).
    They are exactly :func:`find_loops`' wherever no row has more candidates under the threshold than
    its table holds.

    Parameters
    ----------
    index, cost : ndarray of shape (n, k)
        The kNN table, rows and columns feature rows.
    frames : ndarray of shape (n,), int
        Library row of each feature row.
    threshold : float
        A transition's cost is below it.
    min_length, alpha, p, heading, max_rotation_deg, between_runs, future
        As for :func:`find_loops`.
    stats : dict, optional
        Filled with ``rows_at_k``: rows whose k candidates all cost less than the threshold (their table
        may leave out transitions).

    Returns
    -------
    dict of str to ndarray
        As :func:`find_loops`.
    """
    frames = np.asarray(frames)
    contiguous = np.diff(frames) == 1
    r, c, v = knn_cells(index, cost)
    keep = v < threshold
    r, c, v = r[keep], c[keep], v[keep]
    keep = _jumps(r, c, contiguous, min_length=min_length, heading=heading, max_rotation_deg=max_rotation_deg,
                  between_runs=between_runs)
    if stats is not None:
        kth = np.asarray(cost, np.float32).max(axis=1) if np.asarray(cost).shape[1] else np.zeros(0)
        stats["rows_at_k"] = int(np.sum(np.isfinite(kth) & (kth < threshold)))
    return _transitions(r[keep] - 1, c[keep], v[keep].astype(float), frames, contiguous, heading=heading,
                        max_rotation_deg=max_rotation_deg, alpha=alpha, p=p, future=future)


def spread_pairs(n, samples=4000, seed=0):
    """The random row pairs whose median distance is the typical distance between any two frames
    (the floor of :func:`threshold_scale`)."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, n, samples), rng.integers(0, n, samples)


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


def position_table(loops, x, y, *, valid=None, max_frames=None, heading=None):
    """Video loop position table (section 4.2, Fig. 7): where the fish goes between loop endpoints.

    The nodes are the transition endpoints (every start and end row). Playing on from a node reaches
    the later nodes of the same uninterrupted run of valid rows; each listed pair is a row, with the
    quadrant of the later fish position relative to the earlier one (Fig. 7(b): 1 right/up, 2 left/up,
    3 left/down, 4 right/down). A jump stands in for the next frame, so these displacements chain.

    Parameters
    ----------
    loops : dict of str to ndarray
        Table with ``start`` and ``end`` rows.
    x, y : ndarray of shape (T,)
        Fish centroid per row.
    valid : ndarray of shape (T,), bool, optional
        Rows that can be played; a pair is listed only if every row between its nodes is valid.
        Default: all rows.
    max_frames : int, optional
        List every pair at most this many frames apart. Default: each node and the next node of its
        run only (the segments between endpoints, of which every longer pair is a chain), so the table
        grows with the number of endpoints, not its square.
    heading : ndarray of shape (T,), optional
        Heading per row (deg): adds the displacement in the fish's own frame at the pair's start.

    Returns
    -------
    dict of str to ndarray
        Table: ``from``, ``to`` (rows, from < to), ``quadrant`` (1..4), ``dx``, ``dy``
        (``position[to] - position[from]``); with ``heading`` also ``dx_fish``, ``dy_fish`` (the
        displacement turned so the fish faces +x at ``from``) and ``quadrant_fish``.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    nodes = np.unique(np.concatenate([np.asarray(loops["start"]), np.asarray(loops["end"])])).astype(np.int64)
    if max_frames is None:
        a, b = nodes[:-1], nodes[1:]
    else:
        a, b = np.triu_indices(len(nodes), 1)
        a, b = nodes[a], nodes[b]
        keep = b - a <= max_frames
        a, b = a[keep], b[keep]
    if valid is not None:
        bad = np.concatenate([[0], np.cumsum(~np.asarray(valid, bool))])
        keep = bad[b + 1] == bad[a]
        a, b = a[keep], b[keep]
    dx, dy = x[b] - x[a], y[b] - y[a]
    out = {"from": a, "to": b, "quadrant": quadrant(dx, dy), "dx": dx, "dy": dy}
    if heading is not None:
        r = np.radians(-np.asarray(heading, float)[a])
        fx, fy = dx * np.cos(r) + dy * np.sin(r), -dx * np.sin(r) + dy * np.cos(r)
        out.update(dx_fish=fx, dy_fish=fy, quadrant_fish=quadrant(fx, fy))
    return out
