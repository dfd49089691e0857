"""Transitions by tiled k-nearest-neighbour search (paper section 4.1, for libraries too big for a map).

The same GEMM tiles as the distance map, but each tile of the filtered map keeps only the k cheapest
transition candidates of each of its rows and columns (:func:`knn_tile`), merged across tiles
(:func:`merge_knn`), so memory is O(n k) and nothing of size n x n is held or stored. A candidate is
a cell far enough from the diagonal (:func:`knn_eligible`), the minimum of its local-minimum window of
the ungated filtered map, and, with the gate, one whose whole filter window passes Eq. 6: every tile
is computed with the halo both windows need (``dynfilter.halo``), so the tests are exact.
:func:`knn_table` builds the table in memory as ``fishflow.runtime.tiling.tiled_knn`` does on dask,
and :func:`knn_reference` by brute force over a dense map.
"""
from __future__ import annotations

import numpy as np

from .distance import BAND, MAX, column_mean, distance_tile, sq_norms
from .dynfilter import binomial, halo, run_ids, window_min, window_ok
from .tileplan import tile_spans

__all__ = ["again_tiles", "filter_block", "gather_probes", "knn_eligible", "knn_plan", "knn_reference", "knn_table",
           "knn_tile", "rows_at_k", "widen",
           "merge_knn", "probe_plan"]

def knn_eligible(rows, cols, run, min_length):
    """Cells ``(rows, cols)`` that can be candidates: rows of different runs, or of one run at least
    ``min_length`` rows apart (symmetric, so a map tile serves its rows and its columns alike). Inside a
    run only backward jumps of ``min_length`` frames or more are loops (``loops.find_loops``); nearer
    cells are the fish's own neighbouring frames, which would fill every row's k best."""
    run = np.asarray(run)
    rows, cols = np.asarray(rows), np.asarray(cols)
    return (run[rows] != run[cols]) | (np.abs(rows - cols) >= min_length)


def filter_block(T, origin, rows, cols, *, m, ok, out=None):
    """The dynamics filter (``filter_dynamics``) of the cells ``rows x cols`` of a map, from a tile ``T``
    of it whose cell ``[0, 0]`` is the map's ``origin`` and which holds the block's halo (:func:`halo`).

    The sum runs in ``filter_dynamics``'s order (one weighted cell at a time, in float32), so a cell
    equals the dense filter's wherever the two maps' cells are equal. ``ok`` (n,) bool: ``window_ok``.

    Returns
    -------
    ndarray of shape (i1 - i0, j1 - j0), float32
        +inf where the window of the row or of the column is not ``ok``; ``out`` where given.
    """
    (a0, b0), (i0, i1), (j0, j1) = origin, rows, cols
    if out is None:
        out = np.empty((i1 - i0, j1 - j0), np.float32)
    if m == 0:
        out[...] = T[i0 - a0:i1 - a0, j0 - b0:j1 - b0]
        return out
    w, ks = binomial(m), range(-m, m)
    a1, b1 = a0 + T.shape[0], b0 + T.shape[1]
    r_lo, r_hi = max(i0, a0 + m), min(i1, a1 - m + 1)
    c_lo, c_hi = max(j0, b0 + m), min(j1, b1 - m + 1)
    out[:max(0, r_lo - i0)] = MAX
    out[max(0, r_hi - i0):] = MAX
    out[:, :max(0, c_lo - j0)] = MAX
    out[:, max(0, c_hi - j0):] = MAX
    if r_hi > r_lo and c_hi > c_lo:
        tmp = np.empty((min(BAND, r_hi - r_lo), c_hi - c_lo), np.float32)
        for r0 in range(r_lo, r_hi, BAND):
            r1 = min(r_hi, r0 + BAND)
            view, t = out[r0 - i0:r1 - i0, c_lo - j0:c_hi - j0], tmp[:r1 - r0]
            for x, (k, wk) in enumerate(zip(ks, w)):
                cell = T[r0 + k - a0:r1 + k - a0, c_lo + k - b0:c_hi + k - b0]
                if x == 0:
                    np.multiply(cell, wk, out=view)
                else:
                    np.multiply(cell, wk, out=t)
                    np.add(view, t, out=view)
    ok = np.asarray(ok, bool)
    out[~ok[i0:i1], :] = MAX
    out[:, ~ok[j0:j1]] = MAX
    return out


_IDX_BITS = 13  # a tile's local row or column index in a candidate's sort key: tiles of at most 8192 rows


def _topk_groups(group, idx, value, n_groups, k):
    """The ``k`` smallest ``(value, idx)`` of each group (0 .. n_groups - 1), ``idx`` < 2**13 and values
    >= 0: one sort of 64-bit keys (group, the value's bits, which order as the values do for floats
    >= 0, idx). Returns ``(n_groups, k)`` idx (-1 where a group has fewer) and values (+inf there)."""
    out_idx = np.full((n_groups, k), -1, np.int64)
    out_val = np.full((n_groups, k), MAX, np.float32)
    if not len(group):
        return out_idx, out_val
    bits = (np.asarray(value, np.float32) + np.float32(0)).view(np.uint32).astype(np.uint64)  # -0 -> +0
    key = (np.asarray(group, np.uint64) << np.uint64(32 + _IDX_BITS)) | (bits << np.uint64(_IDX_BITS)) \
        | np.asarray(idx, np.uint64)
    key.sort()
    g = (key >> np.uint64(32 + _IDX_BITS)).astype(np.int64)
    rank = np.arange(len(g)) - np.searchsorted(g, g, side="left")
    keep = rank < k
    key, g, rank = key[keep], g[keep], rank[keep]
    out_idx[g, rank] = (key & np.uint64((1 << _IDX_BITS) - 1)).astype(np.int64)
    out_val[g, rank] = ((key >> np.uint64(_IDX_BITS)) & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.float32)
    return out_idx, out_val


def _window_pass(gate, rows, cols, area_threshold, m):
    """Whether the whole filter window of each cell ``(rows[k], cols[k])`` (map rows) passes Eq. 6, as
    ``gate_pass`` decides each of its cells (float64 areas); ``gate``: ``(bin, mode, area)`` of every row."""
    b, md, a = gate
    top = len(b) - 1
    out = np.ones(len(rows), bool)
    for k in range(-m, m) if m else (0,):
        ri, ci = np.clip(rows + k, 0, top), np.clip(cols + k, 0, top)  # off the map: +inf anyway
        out &= (b[ri] == b[ci]) & (md[ri] == md[ci])
        out &= np.abs(np.asarray(a[ri], float) - np.asarray(a[ci], float)) <= area_threshold
    return out


def knn_tile(A, B, a_sq, b_sq, *, rows, cols, halo_rows, halo_cols, n, k, m, ok, run, min_length, size=1,
             gate=None, area_threshold=None, bound_rows=None, bound_cols=None, probes=None, T=None):
    """The k cheapest transition candidates of each row and column of one block of the filtered map.

    A candidate is a cell of the block that is :func:`knn_eligible`, the minimum of its ``size`` x
    ``size`` window of the (ungated) filtered map (``loops.find_loops``' local minimum), and, with a
    gate, a cell whose whole filter window passes Eq. 6. The tile is computed with the halo both
    windows need (:func:`halo`), so all three tests are exact.

    Parameters
    ----------
    A, B : ndarray, float32
        Centred feature rows of the halo spans ``halo_rows`` and ``halo_cols``; for a diagonal block
        (``rows == cols``) ``B`` is ``A``.
    a_sq, b_sq : ndarray
        Their squared norms.
    rows, cols : (int, int)
        The block's map rows and columns.
    n, k, m : int
        Map rows, candidates kept per row, the filter's half window.
    ok : ndarray of shape (n,), bool
        ``window_ok`` of every map row.
    run : ndarray of shape (n,), int
        ``run_ids`` of every map row; with ``min_length``, which cells are :func:`knn_eligible`.
    size : int
        Side of the local-minimum window (``loops.neighbourhood``; 1: every cell).
    gate : (bin, mode, area) of every map row, optional
        The Eq. 6 gate (``Gate.take``), with ``area_threshold``.
    bound_rows, bound_cols : ndarray of shape (i1 - i0,) and (j1 - j0,), optional
        Upper bounds of each row's (column's) final k-th cost, from tiles computed before (a row's
        k-th within its own diagonal block bounds its k-th over the whole map): only candidates no
        larger are looked at (all of them where a bound is missing or +inf).
    probes : (ndarray, ndarray), optional
        Map cells ``(r, c)`` inside the block whose distance and ungated filtered cost are wanted
        (the threshold's scale: consecutive frames, random pairs).
    T : ndarray, optional
        The distances of the halo spans, computed already (``A`` and ``B`` are then not read).

    Returns
    -------
    dict
        ``rows``: (idx, cost) of shape (i1 - i0, k), global column indices (-1 where a row has fewer
        than k candidates, cost +inf there); ``cols``: the same per column (None for a diagonal
        block, which is symmetric); ``probes``: (D, D') at the probes, or None.

    Notes
    -----
    After the GEMM, the block is filtered once, then tested against the bounds 128 rows at a time (so
    each band stays in cache); the gate is checked on the few cells left, and the k best of each line
    are found among those with one sort.
    """
    diagonal = rows == cols
    if max(rows[1] - rows[0], cols[1] - cols[0]) > 1 << _IDX_BITS:
        raise ValueError(f"a kNN tile has at most {1 << _IDX_BITS} rows and columns; got {rows}, {cols}")
    if T is None:
        T = distance_tile(A, B, a_sq, b_sq, diagonal=diagonal)  # a diagonal tile mirrored: every cell
    (a0, _), (b0, _) = halo_rows, halo_cols
    out = {"probes": None, "cols": None}
    if probes is not None:
        out["probes"] = _probe_values(T, (a0, b0), *probes, m=m, ok=ok)
    (i0, i1), (j0, j1) = rows, cols
    p, q = i1 - i0, j1 - j0
    lo = size // 2
    # the filtered map over the block and its local-minimum window, +inf off the map
    w0, v0 = i0 - lo, j0 - lo
    W = np.empty((p + size - 1, q + size - 1), np.float32)
    r_in, c_in = (max(0, w0), min(n, i1 + size - lo - 1)), (max(0, v0), min(n, j1 + size - lo - 1))
    W[:r_in[0] - w0], W[r_in[1] - w0:], W[:, :c_in[0] - v0], W[:, c_in[1] - v0:] = MAX, MAX, MAX, MAX
    filter_block(T, (a0, b0), r_in, c_in, m=m, ok=ok, out=W[r_in[0] - w0:r_in[1] - w0, c_in[0] - v0:c_in[1] - v0])
    T = None
    finite_max = np.float32(np.finfo(np.float32).max)  # +inf cells are never candidates
    br = np.full(p, finite_max, np.float32) if bound_rows is None else np.minimum(bound_rows, finite_max)
    bc = None if diagonal else (np.full(q, finite_max, np.float32) if bound_cols is None
                                else np.minimum(bound_cols, finite_max))
    rr, cc, vv = [], [], []
    for r0 in range(0, p, BAND):
        r1 = min(p, r0 + BAND)
        Wb = W[r0:r1 + size - 1]
        V = Wb[lo:lo + r1 - r0, lo:lo + q]
        keep = V <= br[r0:r1, None]
        if bc is not None:
            keep |= V <= bc[None, :]
        if size > 1:
            keep &= window_min(Wb, size)
        flat = np.flatnonzero(keep)  # a fifth of the time of a 2-D nonzero
        r, c = np.divmod(flat, q)
        rr.append(r + r0)
        cc.append(c)
        vv.append(V[r, c])
    W = None
    r, c, v = np.concatenate(rr), np.concatenate(cc), np.concatenate(vv)
    good = knn_eligible(r + i0, c + j0, run, min_length)
    if gate is not None:
        good[good] = _window_pass(gate, r[good] + i0, c[good] + j0, area_threshold, m)
    r, c, v = r[good], c[good], v[good]
    on = v <= br[r]
    ri, rv = _topk_groups(r[on], c[on], v[on], p, k)
    out["rows"] = (np.where(ri >= 0, ri + j0, -1), rv)
    if bc is not None:
        on = v <= bc[c]
        ci, cv = _topk_groups(c[on], r[on], v[on], q, k)
        out["cols"] = (np.where(ci >= 0, ci + i0, -1), cv)
    return out


def _probe_values(T, origin, r, c, *, m, ok):
    """``(D, D')`` at map cells ``(r, c)`` from a halo tile (:func:`filter_block`'s sum, cell by cell)."""
    (a0, b0) = origin
    r, c = np.asarray(r, np.int64), np.asarray(c, np.int64)
    D = T[r - a0, c - b0].astype(np.float32)
    if m == 0:
        return D, D.copy()
    good = np.asarray(ok, bool)[r] & np.asarray(ok, bool)[c]
    Dp = np.full(len(r), MAX, np.float32)
    acc = np.zeros(int(good.sum()), np.float32)
    for k, wk in zip(range(-m, m), binomial(m)):
        acc += wk * T[r[good] + k - a0, c[good] + k - b0]
    Dp[good] = acc
    return D, Dp


def merge_knn(parts, k):
    """Merge candidate lists of the same rows: each part ``(idx, cost)`` of shape (p, k_part); the k
    cheapest per row by (cost, idx), padded with -1 / +inf. The result does not depend on the order of
    the parts."""
    idx = np.concatenate([np.asarray(p[0], np.int64) for p in parts], axis=1)
    cost = np.concatenate([np.asarray(p[1], np.float32) for p in parts], axis=1)
    key_idx = np.where(idx >= 0, idx, np.iinfo(np.int64).max)  # padding last, whatever its cost
    order = np.lexsort((key_idx, cost), axis=1)[:, :k]
    idx, cost = np.take_along_axis(idx, order, 1), np.take_along_axis(cost, order, 1)
    if idx.shape[1] < k:
        pad = k - idx.shape[1]
        idx = np.pad(idx, ((0, 0), (0, pad)), constant_values=-1)
        cost = np.pad(cost, ((0, 0), (0, pad)), constant_values=np.inf)
    return idx, cost


def knn_plan(n, tile):
    """Tasks of a kNN table: the diagonal tiles first, one per task (every off-diagonal tile waits for
    the two of its blocks, so they must run side by side), then the off-diagonal ones. Returns
    ``(diagonal tasks, off-diagonal tiles)``: lists of ``[(I, I)]`` and of ``(I, J)``, block indices."""
    nb = len(tile_spans(n, tile))
    return [[(I, I)] for I in range(nb)], [(I, J) for I in range(nb) for J in range(I + 1, nb)]


def knn_table(X, *, k, m=2, contiguous=None, min_length=1, size=1, gate=None, tile=1024, centre=None, probes=None,
              threshold=None, k_max=0):
    """The kNN table of the filtered map of features ``X``, in memory, tile by tile as the flow's tasks
    compute it (``fishflow.runtime.tiling.tiled_knn``).

    Parameters
    ----------
    X : ndarray of shape (n, F)
        Feature rows in time order.
    k : int
        Candidates kept per row.
    m, contiguous
        As for ``filter_dynamics``.
    min_length : int
        Cells of one run nearer than this are not candidates (:func:`knn_eligible`).
    size : int
        A candidate is the minimum of its ``size`` x ``size`` window of the ungated filtered map
        (``loops.neighbourhood``); 1 keeps every cell.
    gate : Gate, optional
        Eq. 6 over the rows: a candidate's whole filter window passes it.
    tile : int
        Block side; the table does not depend on it beyond float32 rounding of near-ties.
    centre : ndarray of shape (F,), optional
        What every tile subtracts (default the column mean).
    probes : (ndarray, ndarray), optional
        Cells whose distance and ungated filtered cost are returned too.
    threshold, k_max : float, int
        With ``k_max > k``: the rows whose k candidates all cost less than ``threshold``
        (:func:`rows_at_k`) are searched again (:func:`again_tiles`) for every candidate under it, up to
        ``k_max`` of them, so the table holds all of each row's candidates under the threshold unless
        a row has more than ``k_max``.

    Returns
    -------
    index : ndarray of shape (n, K), int64
        Each row's k cheapest eligible columns by (cost, index), -1 where it has fewer finite ones;
        K = k, or the most candidates of a row searched again (:func:`widen`).
    cost : ndarray of shape (n, K), float32
        Their filtered costs, +inf where ``index`` is -1.
    probed : (D, D') ndarrays, or None
        At ``probes``.

    Notes
    -----
    ``filter_dynamics`` with binomial weights ``w`` is ``D'_ij = sum_k w_k ||x_{i+k} - x_{j+k}||``: a
    weighted sum of norms, not the norm of stacked features (that would be ``sqrt(sum_k w_k D_k^2)``,
    which is at least ``D'_ij`` and at most ``D'_ij / sqrt(min w)``: a bound, not the cost). Each tile
    therefore computes the plain distances of its block's rows and columns with the window's halo, and
    filters them exactly.
    """
    X = np.asarray(X, np.float32)
    n = len(X)
    centre = column_mean(X) if centre is None else np.asarray(centre, np.float32)
    Xc = np.ascontiguousarray(X - centre)
    sq = sq_norms(Xc)
    tile = max(1, min(int(tile), n))
    ok, run = window_ok(n, m, contiguous), run_ids(contiguous, n)
    spans = tile_spans(n, tile)
    plan = probe_plan(n, tile, probes)
    diag, off = knn_plan(n, tile)
    g = None if gate is None else gate.take(slice(None))
    rows = {I: [] for I in range(len(spans))}
    probed = []

    def one(I, J, bound_rows=None, bound_cols=None):
        hr, hc = halo(spans[I], n, m, size), halo(spans[J], n, m, size)
        res = knn_tile(Xc[slice(*hr)], Xc[slice(*hc)], sq[slice(*hr)], sq[slice(*hc)], rows=spans[I], cols=spans[J],
                       halo_rows=hr, halo_cols=hc, n=n, k=k, m=m, ok=ok, run=run, min_length=min_length, size=size,
                       gate=g, area_threshold=None if gate is None else gate.area_threshold,
                       bound_rows=bound_rows, bound_cols=bound_cols,
                       probes=plan[(I, J)][:2] if (I, J) in plan else None)
        rows[I].append(res["rows"])
        if res["cols"] is not None:
            rows[J].append(res["cols"])
        if res["probes"] is not None:
            probed.append((plan[(I, J)][2], res["probes"]))
        return res

    bound = {}
    for task in diag:
        for I, _ in task:
            bound[I] = one(I, I)["rows"][1].max(axis=1)  # +inf where a row has fewer than k
    for I, J in off:
        one(I, J, bound[I], bound[J])
    parts = [merge_knn(rows[I], k) for I in range(len(spans))]
    index = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, k), np.int64)
    cost = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, k), np.float32)
    full = rows_at_k(cost, threshold) if threshold is not None and k_max > k else np.zeros(n, bool)
    if full.any():
        halos = lambda span: (Xc[slice(*span)], sq[slice(*span)])
        again = [again_tiles(halos, I, spans, n=n, k=k_max, m=m, ok=ok, run=run, min_length=min_length, size=size,
                             gate=g, area_threshold=None if gate is None else gate.area_threshold, full=full,
                             threshold=threshold) for I in range(len(spans)) if full[slice(*spans[I])].any()]
        index, cost = widen(index, cost, again)
    return index, cost, gather_probes(probed, probes)


def rows_at_k(cost, threshold):
    """The rows (bool, (n,)) whose every candidate in the table (of shape (n, k), each row sorted) costs
    less than ``threshold``: they may have more transitions than the table holds."""
    cost = np.asarray(cost, np.float32)
    if not cost.shape[1]:
        return np.zeros(len(cost), bool)
    return np.isfinite(cost[:, -1]) & (cost[:, -1] < threshold)


def again_tiles(halos, I, spans, *, n, k, m, ok, run, min_length, size, gate, area_threshold, full, threshold):
    """The second search of the rows ``full`` of row block ``I``: every candidate not above ``threshold``
    (at most ``k``), by :func:`knn_tile` with the threshold as those rows' bound (nothing kept for the
    other rows or the columns), over the spans of consecutive ``full`` rows of the block (gaps shorter
    than a halo joined) against every column block: one GEMM per column block covers those spans' rows
    (with their halos), not the whole block. ``halos(span)``: the centred features and squared norms
    of a halo span. Returns ``(rows, index, cost)``: the map rows searched and their lists, (len(rows), k)."""
    i0, i1 = spans[I]
    sel = np.flatnonzero(full[i0:i1]) + i0
    if not len(sel):
        return sel, np.zeros((0, k), np.int64), np.zeros((0, k), np.float32)
    top = np.float32(threshold)
    if top > threshold:  # the largest float32 cost not above the threshold
        top = np.nextafter(top, np.float32(-np.inf))
    cut = np.flatnonzero(np.diff(sel) > 2 * m + size) + 1
    pieces = [(int(a[0]), int(a[-1]) + 1) for a in np.split(sel, cut)]
    hr = [halo(piece, n, m, size) for piece in pieces]
    A, a_sq = (np.concatenate(v) for v in zip(*(halos(h) for h in hr)))
    at = np.concatenate([[0], np.cumsum([b - a for a, b in hr])])
    parts = [[] for _ in pieces]
    for span in spans:
        hc = halo(span, n, m, size)
        B, b_sq = halos(hc)
        T = distance_tile(A, B, a_sq, b_sq)
        none = np.full(span[1] - span[0], -1, np.float32)
        for x, (piece, out) in enumerate(zip(pieces, parts)):
            bound = np.where(full[piece[0]:piece[1]], top, np.float32(-1))
            res = knn_tile(None, None, None, None, rows=piece, cols=span, halo_rows=hr[x], halo_cols=hc, n=n, k=k,
                           m=m, ok=ok, run=run, min_length=min_length, size=size, gate=gate,
                           area_threshold=area_threshold, bound_rows=bound, bound_cols=none, T=T[at[x]:at[x + 1]])
            out.append(res["rows"])
    index, cost = (np.concatenate(v) for v in zip(*(merge_knn(out, k) for out in parts)))
    mine = np.concatenate([np.arange(*piece) for piece in pieces])
    keep = full[mine]
    return mine[keep], index[keep], cost[keep]


def widen(index, cost, again):
    """The table ``(index, cost)`` with the rows of the second searches ``again`` (``(rows, index,
    cost)`` each, :func:`again_tiles`) replaced by their lists, padded with -1 / +inf: one column wider
    than the longest of those (at least the table's k, at most the searches' k), so that only a row
    that filled the second search ends on a finite cost (:func:`rows_at_k`)."""
    index, cost = np.asarray(index), np.asarray(cost, np.float32)
    width = max([index.shape[1]] + [min(c.shape[1], int(np.isfinite(c).sum(axis=1).max(initial=0)) + 1)
                                    for _, _, c in again])
    out_i = np.full((len(index), width), -1, index.dtype)
    out_c = np.full((len(index), width), np.inf, np.float32)
    out_i[:, :index.shape[1]], out_c[:, :index.shape[1]] = index, cost
    for rows, i, c in again:
        w = min(width, i.shape[1])
        out_i[rows], out_c[rows] = -1, np.inf
        out_i[rows, :w], out_c[rows, :w] = i[:, :w], c[:, :w]
    return out_i, out_c


def probe_plan(n, tile, probes):
    """Which tile (I <= J) holds each probe cell ``(r, c)`` (taken as ``(min, max)``, the map being
    symmetric): ``{(I, J): (rows, cols, positions)}``."""
    if probes is None:
        return {}
    r, c = (np.asarray(v, np.int64) for v in probes)
    lo, hi = np.minimum(r, c), np.maximum(r, c)
    I, J = lo // tile, hi // tile
    out = {}
    key = I * (n // max(tile, 1) + 2) + J
    for kk in np.unique(key):
        pos = np.flatnonzero(key == kk)
        out[(int(I[pos[0]]), int(J[pos[0]]))] = (lo[pos], hi[pos], pos)
    return out


def gather_probes(probed, probes):
    """The ``(D, D')`` of every probe, from the tiles' ``(positions, (D, D'))``, or None without probes."""
    if probes is None:
        return None
    size = len(np.asarray(probes[0]))
    D, Dp = np.full(size, MAX, np.float32), np.full(size, MAX, np.float32)
    for pos, (d, dp) in probed:
        D[pos], Dp[pos] = d, dp
    return D, Dp


def knn_reference(Dp, k, *, eligible=None, size=1, gated=None):
    """The kNN table of a dense filtered map by brute force, for tests and benchmarks: each row's k
    smallest candidates by (cost, index), a candidate being an ``eligible`` cell ((n, n) bool) that is
    the minimum of its ``size`` x ``size`` window of ``Dp`` (the ungated filtered map) and finite in
    ``gated`` (the filtered gated map) where that is given."""
    from scipy.ndimage import minimum_filter

    Dp = np.asarray(Dp, np.float32)
    C = Dp.copy()
    if size > 1:
        C[Dp > minimum_filter(Dp, size=size, mode="constant", cval=np.inf)] = MAX
    if gated is not None:
        C[~np.isfinite(gated)] = MAX
    if eligible is not None:
        C[~eligible] = MAX
    n = len(C)
    order = np.lexsort((np.broadcast_to(np.arange(n), C.shape), C), axis=1)[:, :k]
    cost = np.take_along_axis(C, order, 1)
    index = np.where(np.isfinite(cost), order, -1)
    if index.shape[1] < k:
        pad = k - index.shape[1]
        index = np.pad(index, ((0, 0), (0, pad)), constant_values=-1)
        cost = np.pad(cost, ((0, 0), (0, pad)), constant_values=np.inf)
    return index.astype(np.int64), cost
