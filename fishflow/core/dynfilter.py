"""The dynamics filter of a distance map and the windows around a cell (paper section 4.1).

A transition i -> j should also match the frames around i and j (Video Textures, Schödl et al.
2000): the filtered cost ``D'_ij`` is a binomially weighted sum of ``D_{i+k, j+k}`` over a window of
2m frames, defined only where the window lies inside one run of contiguous rows. Here: the filter
over a whole map (:func:`filter_dynamics`) or at chosen cells (:func:`filtered_cells`), which rows
have a whole window (:func:`window_ok`, :func:`run_ids`), the rows a block needs around it
(:func:`halo`), and the local minimum of a cell's window (:func:`local_minima`), the test every
transition passes.
"""
from __future__ import annotations

from math import comb

import numpy as np

from .distance import column_mean, sq_norms

__all__ = ["binomial", "filter_dynamics", "filtered_cells", "halo", "local_minima", "pair_distances", "run_ids",
           "take_rows", "window_gate", "window_min", "window_ok"]

def filter_dynamics(D, *, m=2, contiguous=None, chunk=1024):
    """Dynamics-preserving filter: ``D'_ij = sum_{k=-m}^{m-1} w_k D_{i+k, j+k}``.

    Parameters
    ----------
    D : ndarray of shape (n, n)
        Distance map in feature-row (time) order.
    m : int
        Half window; the 2m binomial weights are ``C(2m-1, k) / 2^(2m-1)``
        (m=2: [1, 3, 3, 1] / 8); 0 returns a copy of the map.
    contiguous : ndarray of shape (n - 1,), bool, optional
        ``contiguous[r]`` is True when row r + 1 is the source frame right after row r
        (``np.diff(frames) == 1``). Default: all rows contiguous.
    chunk : int
        Rows filtered at a time (bounds the temporary memory).

    Returns
    -------
    ndarray of shape (n, n), float32
        ``+inf`` where the window of row i or column j leaves the matrix or spans a
        non-contiguous pair of rows; gated (infinite) cells stay infinite.
    """
    D = np.asarray(D, np.float32)
    n = len(D)
    _check_contiguous(n, contiguous)
    if m == 0:  # no window: the map itself
        return D.copy()
    w = binomial(m)
    lo, hi = m, n - m + 1  # rows i with i - m >= 0 and i + m - 1 <= n - 1
    ok = _window_ok(n, m, contiguous)
    out = np.full((n, n), np.inf, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for r0 in range(lo, hi, chunk):
            r1 = min(r0 + chunk, hi)
            view = out[r0:r1, lo:hi]
            view[...] = 0.0
            for k, wk in zip(range(-m, m), w):
                view += wk * D[r0 + k:r1 + k, lo + k:hi + k]
    out[~ok, :] = np.inf
    out[:, ~ok] = np.inf
    return out


def binomial(m):
    """The dynamics filter's 2m weights ``C(2m-1, k) / 2^(2m-1)``, float32."""
    return np.array([comb(2 * m - 1, k) for k in range(2 * m)], np.float32) / 2 ** (2 * m - 1)


def _check_contiguous(n, contiguous):
    if contiguous is not None and len(contiguous) != n - 1:
        raise ValueError(f"contiguous must have n - 1 = {n - 1} entries; got {len(contiguous)}")


def _window_ok(n, m, contiguous):
    """Rows whose filter window ``i - m .. i + m - 1`` lies inside the map and inside one run of
    contiguous rows (``filter_dynamics``)."""
    ok = np.zeros(n, bool)
    lo, hi = m, n - m + 1
    ok[lo:hi] = True
    if contiguous is not None and hi > lo:
        breaks = np.concatenate([[0], np.cumsum(~np.asarray(contiguous, bool))])
        i = np.arange(lo, hi)
        ok[lo:hi] = breaks[i + m - 1] == breaks[i - m]
    return ok


def take_rows(X, rows):
    """Rows ``rows`` (sorted, distinct) of ``X``, an ndarray or a zarr array (only those rows read), as
    float32."""
    if isinstance(X, np.ndarray):
        return np.asarray(X[rows], np.float32)
    return np.asarray(X.get_orthogonal_selection((np.asarray(rows, np.int64), slice(None))), np.float32)


def window_gate(gate, rows, cols, m):
    """Which cells ``(rows, cols)`` have a whole filter window (``r + k, c + k`` for k = -m .. m - 1, or
    the cell itself for m = 0) that passes Eq. 6: where the filtered gated map can be finite."""
    b, md, a = (np.asarray(v) for v in (gate.orientation_bin, gate.mode, gate.motion_area))
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    top = len(b) - 1
    out = np.ones(len(rows), bool)
    for k in range(-m, m) if m else (0,):
        ri, ci = np.clip(rows + k, 0, top), np.clip(cols + k, 0, top)
        out &= (b[ri] == b[ci]) & (md[ri] == md[ci])
        out &= np.abs(np.asarray(a[ri], float) - np.asarray(a[ci], float)) <= gate.area_threshold
    return out


def pair_distances(X, a, b, *, centre=None, batch=4096):
    """``D_ab`` for the row pairs ``(a[k], b[k])`` of the features ``X`` (n, F), without a map.

    The rows are centred on ``centre`` (default: their column mean) and the distance takes the
    tiles' form, ``sqrt(max(|a|^2 + |b|^2 - 2 a.b, 0))`` with the norms of ``sq_norms``, so it
    agrees with the map's cell to float32 rounding; a row's distance to itself is 0.
    """
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    if centre is None:
        X = np.asarray(X, np.float32)
        centre = column_mean(X)
    centre = np.asarray(centre, np.float32)
    rows, back = np.unique(np.concatenate([a, b]), return_inverse=True)  # each row centred, normed once
    Xc = take_rows(X, rows) - centre
    norm = sq_norms(Xc)
    ia, ib = back[:len(a)], back[len(a):]
    out = np.empty(len(a), np.float32)
    for k0 in range(0, len(a), batch):
        pa, pb = ia[k0:k0 + batch], ib[k0:k0 + batch]
        dot = np.einsum("ij,ij->i", Xc[pa], Xc[pb], dtype=np.float64).astype(np.float32)
        out[k0:k0 + batch] = np.sqrt(np.maximum((norm[pa] + norm[pb]) - np.float32(2) * dot, 0))
    out[a == b] = 0
    return out


def filtered_cells(X, rows, cols, *, m=2, contiguous=None, centre=None, stats=None):
    """Cells of the full map's ``filter_dynamics`` (``m = 0``: of the map itself), from the features.

    For a gated map's failing cells, whose ungated value the map never computed: each cell takes
    its 2m pair distances (``pair_distances``) and sums them with the filter's weights in the
    filter's order, in float32, so it equals ``filter_dynamics(D)`` at that cell to float32
    rounding of the distances. Cells whose window leaves the map or a run of contiguous rows
    are +inf, as there.

    Parameters
    ----------
    X : ndarray or zarr array of shape (n, F)
        Feature rows, in map (time) order; only the rows the cells need are read.
    rows, cols : ndarray of shape (k,), int
        The cells.
    m, contiguous
        As for ``filter_dynamics``.
    centre : ndarray of shape (F,), optional
        What the map's tiles subtracted (``features.mean``).
    stats : dict, optional
        Incremented with the work done: ``cells`` computed (not +inf by the window rules) and
        ``pairs``, the distinct pair distances they took.

    Returns
    -------
    ndarray of shape (k,), float32
    """
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    n = X.shape[0]
    _check_contiguous(n, contiguous)
    stats = {} if stats is None else stats
    # m = 0 is a window of one tap, weight 1, that never leaves the map
    w, ks = (binomial(m), np.arange(-m, m)) if m else (np.ones(1, np.float32), np.zeros(1, np.int64))
    ok = _window_ok(n, m, contiguous) if m else np.ones(n, bool)
    good = ok[rows] & ok[cols]
    r, c = rows[good], cols[good]
    pa, pb = (r[:, None] + ks).ravel(), (c[:, None] + ks).ravel()
    lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
    pairs, back = np.unique(lo * n + hi, return_inverse=True)
    stats["cells"] = stats.get("cells", 0) + len(r)
    stats["pairs"] = stats.get("pairs", 0) + len(pairs)
    d = pair_distances(X, pairs // n, pairs % n, centre=centre)[back].reshape(len(r), len(ks))
    acc = np.zeros(len(r), np.float32)
    for k in range(len(ks)):
        acc += w[k] * d[:, k]
    out = np.full(len(rows), np.inf, np.float32)
    out[good] = acc
    return out


# ---------------------------------------------------------------- k nearest neighbours (no N x N map)
#
# For libraries too big for a map (36,000 rows are 5.2 GB of float32, 108,000 are 47 GB), each tile of
# the map is computed as above but with a halo of the filter's window: rows i0 - m .. i1 + m - 2 around
# the block's rows i0 .. i1 - 1 (and so for the columns). The dynamics filter of every cell of the block
# is then exact inside the tile (its 2m shifted cells are all there), the tile keeps only the k cheapest
# cells of each row and of each column (the map is symmetric), and the tiles' candidates are merged per
# row: memory O(n k), whatever n.


def run_ids(contiguous, n):
    """Run number of each of ``n`` rows: rows r and r + 1 share a run where ``contiguous[r]``."""
    if contiguous is None:
        return np.zeros(n, np.int64)
    _check_contiguous(n, contiguous)
    return np.concatenate([[0], np.cumsum(~np.asarray(contiguous, bool))]).astype(np.int64)


def window_ok(n, m, contiguous=None):
    """Rows whose filter window ``r - m .. r + m - 1`` lies inside the map and inside one run (all rows
    for ``m = 0``): the rows and columns where ``filter_dynamics`` is finite."""
    _check_contiguous(n, contiguous)
    return _window_ok(n, m, contiguous) if m else np.ones(n, bool)


def halo(span, n, m, size=1):
    """The rows a kNN tile reads for the block ``span = (i0, i1)``: the block, the local-minimum window
    of side ``size`` around it (``size // 2`` rows before, ``size - size // 2 - 1`` after) and the
    filter's window around those (``m`` rows before, ``m - 1`` after), inside the map."""
    i0, i1 = span
    before = m + size // 2
    after = max(m - 1, 0) + size - size // 2 - 1
    return max(0, i0 - before), min(n, i1 + after)


def _running_min(W, size, axis):
    """Minimum over ``size`` consecutive cells along ``axis`` (output ``size - 1`` shorter there): minima
    over 1, 2, 4 ... cells, then two overlapping ones (3 passes for a side of 5, instead of 4)."""
    take = (lambda a, x, y: a[:, x:y]) if axis == 1 else (lambda a, x, y: a[x:y])
    length = W.shape[axis]
    M, width = W, 1
    while 2 * width <= size:
        L = M.shape[axis]
        M = np.minimum(take(M, 0, L - width), take(M, width, L))
        width *= 2
    out_len = length - size + 1
    if width == size:
        return take(M, 0, out_len)
    return np.minimum(take(M, 0, out_len), take(M, size - width, size - width + out_len))


def window_min(W, size):
    """Whether each cell of ``W`` less its ``size - 1`` border (``size // 2`` cells before, the rest after)
    is the minimum of its ``size`` x ``size`` window, as ``W <= scipy.ndimage.minimum_filter(W, size)``
    there (a twentieth of the time of scipy's filter on a 2240-row tile). ``W`` holds +inf off the map."""
    lo, hi = size // 2, size - size // 2 - 1
    C = _running_min(_running_min(W, size, 1), size, 0)
    return W[lo:W.shape[0] - hi, lo:W.shape[1] - hi] <= C


def local_minima(D, size):
    """Which cells of ``D`` are the minimum of their ``size`` x ``size`` window, cells off the map counting
    as +inf: ``D <= scipy.ndimage.minimum_filter(D, size, mode="constant", cval=inf)``, the same cells
    (:func:`window_min`), in a tenth of the time."""
    D = np.asarray(D, np.float32)
    if size <= 1:
        return np.ones(D.shape, bool)
    lo, hi = size // 2, size - size // 2 - 1
    return window_min(np.pad(D, ((lo, hi), (lo, hi)), constant_values=np.inf), size)
