"""Distance map between fish images (paper section 4.1, Eqs. 5-6) and its dynamics filter.

Pure numpy kernels. The map is built tile by tile from a BLAS GEMM,
``D_ij = sqrt(max(|a_i|^2 + |b_j|^2 - 2 a_i . b_j, 0))``, on mean-centred float32
features (Video Textures, Schödl et al. 2000). ``fishflow.runtime.tiling`` runs the same tiles as
dask tasks over zarr arrays.

Gating (Eq. 6): a pair (i, j) is compared only if both frames have the same orientation
bin and swimming mode (6-b) and their motion areas differ by at most a threshold (6-c).
Every other cell holds ``MAX``, which is ``+inf`` here rather than the float32 maximum,
so a gated cell can never pass a threshold or a minimum, and the dynamics filter keeps it
infinite without overflow. Sorting the rows by ``gate_order`` groups equal
(bin, mode) frames together, so whole tiles fail and are never computed.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from math import comb

import numpy as np

__all__ = [
    "MAX",
    "Gate",
    "center",
    "column_mean",
    "sq_norms",
    "centred_sq_norms",
    "norms_sum",
    "clamp_root",
    "mirror_lower",
    "distance_tile",
    "tile_distances",
    "distance_matrix",
    "gate_order",
    "gate_pass",
    "gated_tiles",
    "tile_plan",
    "tile_spans",
    "from_gate_order",
    "tile_tasks",
    "gated_tasks",
    "filter_dynamics",
    "filtered_cells",
    "pair_distances",
    "take_rows",
    "window_gate",
    "run_ids",
    "window_ok",
    "halo",
    "knn_eligible",
    "filter_block",
    "knn_tile",
    "merge_knn",
    "knn_plan",
    "knn_table",
    "probe_plan",
    "gather_probes",
    "knn_reference",
    "choose_method",
    "local_minima",
]

MAX = np.float32(np.inf)


@dataclass(frozen=True, eq=False)
class Gate:
    """Per-row motion parameters for Eq. 6, in feature-row order.

    Parameters
    ----------
    orientation_bin, mode : ndarray of shape (n,), int
        Head orientation bin (0..23) and swimming mode (-1, 0, +1) of each row.
    motion_area : ndarray of shape (n,), float
        Motion area of each row (``posture.motion_area``: signed, divided by the squared body
        length, so dimensionless).
    area_threshold : float
        Largest allowed ``|MA(i) - MA(j)|`` (Eq. 6-c), in the same units.
    """

    orientation_bin: np.ndarray
    mode: np.ndarray
    motion_area: np.ndarray
    area_threshold: float

    def order(self):
        """``gate_order`` of these rows."""
        return gate_order(self.orientation_bin, self.mode, self.motion_area)

    def take(self, rows):
        """``(orientation_bin, mode, motion_area)`` of ``rows``."""
        return (np.asarray(self.orientation_bin)[rows], np.asarray(self.mode)[rows],
                np.asarray(self.motion_area)[rows])


def center(X):
    """Mean-centred float32 copy of ``X`` (n, F), C order.

    Centring leaves distances unchanged but shrinks ``|a|^2`` so the float32 GEMM form
    loses less precision to cancellation.
    """
    X = np.asarray(X, np.float32)
    return np.ascontiguousarray(X - column_mean(X))


def column_mean(X):
    """The float32 column mean of ``X`` (n, F), accumulated in float64: the one vector every tile of
    a map subtracts (the features task stores it as ``features.mean``)."""
    return np.asarray(X, np.float32).mean(axis=0, dtype=np.float64).astype(np.float32)


def sq_norms(X, *, chunk=256):
    """Squared row norms of ``X`` (n, F), returned as float32.

    Float32 dot products over ``chunk`` columns at a time, added in float64: 0.43 ms for
    1120 x 2304 against 1.8 ms for a float64 ``einsum``, with a largest relative error of
    1.0e-7 at F = 2304 and 1.8e-7 at F = 257, against up to 8.2e-7 for a float32 sum over all
    columns at once and 5.9e-8 (the final rounding) for float64 (measured, normal rows).
    The GEMM form cancels most for near-duplicate frames, so the norms must stay close to
    exact; up to ``chunk`` columns the sum runs in float64 throughout.
    """
    X = np.asarray(X, np.float32)
    if X.ndim != 2 or X.shape[1] <= chunk:
        return np.einsum("ij,ij->i", X, X, dtype=np.float64).astype(np.float32)
    total = np.zeros(len(X), np.float64)
    for k in range(0, X.shape[1], chunk):
        part = X[:, k:k + chunk]
        total += np.vecdot(part, part)
    return total.astype(np.float32)


def centred_sq_norms(X, centre, *, rows=1024):
    """``sq_norms(X - centre)``, ``rows`` rows at a time (no centred copy of all of ``X``): the values a
    tile takes of its own rows, row by row (the ``features`` task stores them as ``features.sq_norms``)."""
    X = np.asarray(X, np.float32)
    centre = np.asarray(centre, np.float32)
    out = np.empty(len(X), np.float32)
    for r0 in range(0, len(X), rows):
        out[r0:r0 + rows] = sq_norms(X[r0:r0 + rows] - centre)
    return out


def _blas():
    """scipy's BLAS wrappers (``ssyrk``, ``sgemm``), imported on first use: commands that build no map
    do not load scipy.linalg."""
    from scipy.linalg import blas
    return blas


_BAND = 128  # rows per band of the passes after the GEMM, so each band's cells stay in cache


def norms_sum(a_sq, b_sq, *, lower=False):
    """The (p, q) float32 array ``a_sq[i] + b_sq[j]``, band by band (no (p, q) temporary): the ``C`` a
    tile's GEMM adds ``-2 A B^T`` to (:func:`distance_tile`). ``lower`` (a square diagonal tile): only
    the lower triangle, diagonal included, and ``MAX`` above it."""
    a_sq, b_sq = np.asarray(a_sq, np.float32), np.asarray(b_sq, np.float32)
    G = np.empty((len(a_sq), len(b_sq)), np.float32)
    for r0 in range(0, len(G), _BAND):
        r1 = min(len(G), r0 + _BAND)
        if not lower:
            np.add(a_sq[r0:r1, None], b_sq[None, :], out=G[r0:r1])
            continue
        np.add(a_sq[r0:r1, None], b_sq[None, :r1], out=G[r0:r1, :r1])
        G[r0:r1, r1:] = MAX
        G[r0:r1, r0:r1][_strict_upper(r1 - r0)] = MAX
    return G


def clamp_root(G, *, lower=False):
    """``G = sqrt(max(G, 0))`` in place, band by band; ``lower``: only the lower triangle, diagonal
    included (a diagonal tile, whose other triangle is mirrored or left ``MAX``).

    A float32 array of contiguous rows goes through OpenCV's max and sqrt, in place on each band's
    view (the same values: IEEE square roots): 0.56-0.58 against 1.25 ms a 1000-row diagonal tile.
    ``G`` must hold no NaN: OpenCV's max turns it into 0 (:func:`distance_tile` checks its rows' norms).
    """
    fast = G.ndim == 2 and G.dtype == np.float32 and G.strides[1] == G.itemsize and G.strides[0] > 0
    if fast:
        import cv2
    for r0 in range(0, len(G), _BAND):
        g = G[r0:r0 + _BAND, :r0 + _BAND] if lower else G[r0:r0 + _BAND]
        if fast and g.shape[1] >= 8:  # OpenCV reads an array of up to 4 values as a scalar
            cv2.max(g, 0.0, dst=g)  # rows of float32 in forward order: OpenCV writes into g itself
            cv2.sqrt(g, dst=g)
        else:
            np.maximum(g, 0.0, out=g)
            np.sqrt(g, out=g)
    return G


def distance_tile(A, B, a_sq, b_sq, *, diagonal=False, mirror=True):
    """Euclidean distances between the rows of ``A`` (p, F) and ``B`` (q, F).

    Parameters
    ----------
    A, B : ndarray, float32, C order
        Feature rows; for a diagonal tile, ``B`` is ``A`` (only ``A`` is read).
    a_sq, b_sq : ndarray of shape (p,) and (q,)
        Squared row norms (``sq_norms``).
    diagonal : bool
        The tile lies on the map's diagonal (``B`` is ``A``): BLAS then runs a symmetric rank-k
        update, half the work of a GEMM, the other triangle is mirrored (``mirror``), so the tile
        is exactly symmetric, and its diagonal is set to exactly 0, which float32 rounding would otherwise
        leave as noise.
    mirror : bool
        For a diagonal tile: fill the upper triangle from the lower one. ``False`` leaves ``MAX``
        above the diagonal, the form a ``symmetric`` store output keeps (a reader mirrors it,
        :func:`fishflow.store.read_symmetric`), which saves the mirror's pass over the tile
        (1.0-1.3 ms of a 1000-row tile) where the map is written.

    Returns
    -------
    ndarray of shape (p, q), float32
        ``sqrt(max(a_sq + b_sq - 2 A B^T, 0))``.

    Notes
    -----
    The norms' sum ``a_sq[i] + b_sq[j]`` is formed first and handed to BLAS as ``C`` with
    ``beta = 1``, ``alpha = -2``, so the GEMM adds ``-2 a.b`` to it in the same pass that writes
    it (``-2`` scales exactly, so a fused multiply-add rounds as a multiply and an add do): the
    additions round alike in whichever tile a pair falls (full or gated map, any tile side);
    the GEMM's own rounding can still differ with the BLAS kernel a row meets (1.8e-5 relative
    measured with numpy 2.4's OpenBLAS 0.3.30). A C-order (p, q) tile is the Fortran-order
    (q, p) array BLAS fills, so no copy is made on the way in or out.
    """
    blas = _blas()
    A = np.ascontiguousarray(A, np.float32)
    B = A if diagonal else np.ascontiguousarray(B, np.float32)
    p, q = len(A), len(B)
    if not (np.isfinite(a_sq).all() and np.isfinite(b_sq).all()):
        raise ValueError("feature rows with NaN or infinite values (their squared norms are not finite): "
                         "their distances are undefined")
    G = norms_sum(a_sq, b_sq, lower=diagonal)
    if p and q and A.shape[1]:
        if diagonal:
            # G.T (Fortran order) is G's transpose; ssyrk fills its upper triangle with A A^T, that
            # is G's lower triangle, diagonal included
            out = blas.ssyrk(-2.0, A.T, beta=1.0, c=G.T, trans=1, overwrite_c=1)
        else:
            # G.T = -2 B A^T + G.T: a = B.T read transposed gives B, b = A.T
            out = blas.sgemm(-2.0, B.T, A.T, beta=1.0, c=G.T, trans_a=1, overwrite_c=1)
        if not np.shares_memory(out, G):  # f2py copied C instead of filling it: take its result
            G[...] = out.T
    clamp_root(G, lower=diagonal)
    if diagonal:
        if mirror:
            mirror_lower(G)
        np.fill_diagonal(G, 0.0)
    return G


@functools.cache
def _strict_upper(k):
    return np.triu(np.ones((k, k), bool), 1)


def mirror_lower(G):
    """Copy the lower triangle of the square ``G`` onto its upper one, in place, band by band: the
    panel right of each band's diagonal block as one transposed copy, the block's own upper triangle
    through a mask (2.8-3.5 ms for 1000 x 1000 by index arrays, 1.0-1.3 ms so, on the 2-core VM)."""
    p = len(G)
    for r0 in range(0, p, _BAND):
        r1 = min(p, r0 + _BAND)
        G[r0:r1, r1:] = G[r1:, r0:r1].T
        blk = G[r0:r1, r0:r1]
        np.copyto(blk, blk.T.copy(), where=_strict_upper(r1 - r0))
    return G


def tile_distances(A, B=None, *, passing=None):
    """One tile of the map from centred features; ``B=None`` means the diagonal tile of ``A``.

    ``passing`` (p, q) bool marks the pairs that pass the gate; the others are set to ``MAX``.
    """
    diagonal = B is None
    B = A if diagonal else B
    a_sq = sq_norms(A)
    D = distance_tile(A, B, a_sq, a_sq if diagonal else sq_norms(B), diagonal=diagonal)
    if passing is not None:
        D[~passing] = MAX
    return D


def gate_order(orientation_bin, mode, motion_area):
    """Permutation of the rows sorted by (orientation bin, mode, motion area).

    Equal (bin, mode) rows become contiguous and, inside a group, similar motion areas
    sit together, so the pairs that pass Eq. 6 cluster in a few tiles near the diagonal.

    Returns
    -------
    ndarray of shape (n,), int64
        ``rows[order]`` is the gate order; the sort is stable.
    """
    return np.lexsort((np.asarray(motion_area), np.asarray(mode), np.asarray(orientation_bin)))


def gate_pass(bin_i, mode_i, area_i, bin_j, mode_j, area_j, *, area_threshold):
    """Which pairs pass Eq. 6: same bin and mode (6-b) and close motion areas (6-c).

    Returns
    -------
    ndarray of shape (len(bin_i), len(bin_j)), bool
    """
    same = np.equal.outer(np.asarray(bin_i), np.asarray(bin_j))
    same &= np.equal.outer(np.asarray(mode_i), np.asarray(mode_j))
    same &= np.abs(np.subtract.outer(np.asarray(area_i, float), np.asarray(area_j, float))) <= area_threshold
    return same


def tile_spans(n, tile):
    """Row spans ``(start, stop)`` of the tiles of an n-row map."""
    return [(a, min(a + tile, n)) for a in range(0, n, tile)]


def gated_tiles(orientation_bin, mode, motion_area, *, tile, area_threshold):
    """Tiles (on or above the diagonal) that contain at least one pair passing Eq. 6.

    The rows are taken in the order given; pass them in ``gate_order`` to make whole
    tiles fail.

    Returns
    -------
    tiles : ndarray of shape (k, 2), int
        Block indices ``(I, J)``, ``I <= J``, of the tiles to compute.
    work_saved : float
        Fraction of the n x n pair distances that need not be computed.
    """
    b, m, a = (np.asarray(v) for v in (orientation_bin, mode, motion_area))
    blocks = tile_spans(len(b), tile)
    passing = _passing_blocks(b, m, np.asarray(a, float), tile, len(blocks), area_threshold)
    if passing is None:  # rows far from gate order: every (bin, mode) group spans most blocks
        passing = np.zeros((len(blocks), len(blocks)), bool)
        for I, (i0, i1) in enumerate(blocks):
            for J in range(I, len(blocks)):
                j0, j1 = blocks[J]
                passing[I, J] = gate_pass(b[i0:i1], m[i0:i1], a[i0:i1], b[j0:j1], m[j0:j1], a[j0:j1],
                                          area_threshold=area_threshold).any()
    keep, done = [], 0
    for I, J in zip(*np.nonzero(np.triu(passing))):
        (i0, i1), (j0, j1) = blocks[I], blocks[J]
        keep.append((I, J))
        done += (i1 - i0) * (j1 - j0) * (1 if I == J else 2)
    return np.array(keep, dtype=np.int64).reshape(-1, 2), 1.0 - done / max(len(b) ** 2, 1)


def _passing_blocks(b, m, a, tile, nb, area_threshold):
    """(nb, nb) bool, upper triangle: which block pairs hold a pair of rows passing Eq. 6, found group
    by group. Rows of one (bin, mode) group pass when their motion areas are within the threshold,
    so for two blocks holding rows of a group it is enough to compare each row's area with the
    nearest of the other block's (sorted) areas. Exactly what ``gate_pass`` over the block pair
    says (a NaN area passes with nothing), at a cost that follows the blocks each group spans: None
    when the groups span so many blocks that trying every block pair is cheaper."""
    ok = ~np.isnan(a)
    rows = np.flatnonzero(ok)
    if not len(rows):
        return np.zeros((nb, nb), bool)
    _, group = np.unique(np.stack([np.asarray(b)[rows], np.asarray(m)[rows]]), axis=1, return_inverse=True)
    group = np.asarray(group).ravel()
    order = np.lexsort((a[rows], group))  # by group, then area
    rows, group = rows[order], group[order]
    groups = np.split(rows, np.flatnonzero(np.diff(group)) + 1)
    spans = [np.unique(g // tile) for g in groups]
    if sum(len(s) * (len(s) + 1) // 2 for s in spans) > nb * (nb + 1) // 2:
        return None
    passing = np.zeros((nb, nb), bool)
    for g_rows, blocks in zip(groups, spans):
        blk = g_rows // tile
        areas = {int(B): a[g_rows[blk == B]] for B in blocks}  # sorted: rows are by area
        keys = sorted(areas)
        for x, I in enumerate(keys):
            passing[I, I] = True  # a row with itself
            for J in keys[x + 1:]:
                if passing[I, J]:
                    continue
                A, Bv = areas[I], areas[J]
                k = np.searchsorted(Bv, A)
                near = np.minimum(np.abs(A - Bv[np.clip(k - 1, 0, len(Bv) - 1)]),
                                  np.abs(A - Bv[np.clip(k, 0, len(Bv) - 1)]))
                passing[I, J] = bool((near <= area_threshold).any())
    return passing


def tile_tasks(tiles):
    """Group the tiles of a plan into tasks of about equal work.

    A diagonal tile is a symmetric rank-k update, half the work of an off-diagonal tile,
    so diagonal tiles go two to a task: every task then costs about one GEMM tile (one
    diagonal tile is left alone when their number is odd), and equal tasks balance over
    the workers without a tail. Each task reads two row blocks, as an off-diagonal tile does.

    Returns
    -------
    list of list of (I, J)
        Off-diagonal tiles first, one per task, then the paired diagonal tiles.
    """
    tiles = [(int(I), int(J)) for I, J in np.asarray(tiles).reshape(-1, 2)]
    off = [[t] for t in tiles if t[0] != t[1]]
    diag = [t for t in tiles if t[0] == t[1]]
    return off + [diag[k:k + 2] for k in range(0, len(diag), 2)]


def gated_tasks(tiles, spans, *, workers=2, per_worker=4, smallest_pairs=512 ** 2, largest_pairs=1536 ** 2,
                largest_rows=3072):
    """Group the (small) tiles of a gated map into tasks that share row blocks.

    A gated map's tiles are small (so whole tiles fail the gate) and cluster near the diagonal
    in gate order; one task per tile would pay a task's fixed costs and two block reads for a
    GEMM of a few milliseconds. Tiles are taken in (I, J) order and added to a task while its
    work stays under a share of the whole (``per_worker`` tasks per worker, at least
    ``smallest_pairs`` and at most ``largest_pairs`` pair distances) and the rows it reads under
    ``largest_rows``, which bounds its memory. A task reads each of its row blocks once.
    ``smallest_pairs`` keeps a task's fixed costs (opening the arrays, scheduling: a few ms) small
    beside its work: with 64-row tiles over 2304 features, on 2 workers (best of 3), the gated map
    took 0.068 s instead of 0.146 s at N = 1000 (one task instead of ten) and 0.083 s instead of
    0.109 s at N = 2000; at N = 4480 and 9000, 0.203 and 0.544 s against 0.210 and 0.609 s.

    Returns
    -------
    list of list of (I, J)
    """
    tiles = [(int(I), int(J)) for I, J in np.asarray(tiles).reshape(-1, 2)]
    size = lambda b: spans[b][1] - spans[b][0]
    cost = lambda t: size(t[0]) * size(t[1]) / (2 if t[0] == t[1] else 1)
    total = sum(map(cost, tiles))
    budget = min(largest_pairs, max(total / max(1, per_worker * workers), max(map(cost, tiles), default=0),
                                    smallest_pairs))
    groups, group, work, blocks = [], [], 0.0, set()
    for t in sorted(tiles):
        rows = sum(size(b) for b in blocks | set(t))
        if group and (work + cost(t) > budget or rows > largest_rows):
            groups.append(group)
            group, work, blocks = [], 0.0, set()
        group.append(t)
        work += cost(t)
        blocks |= set(t)
    return groups + ([group] if group else [])


def _balance(k, workers):
    """Makespan of the tasks of a k-block map over ``workers``, as a multiple of a perfect split
    (largest task first to the least loaded worker)."""
    costs = sorted([1.0] * (k * (k - 1) // 2) + [1.0] * (k // 2) + [0.5] * (k % 2), reverse=True)
    loads = [0.0] * workers
    for c in costs:
        loads[loads.index(min(loads))] += c
    return max(loads) / (sum(costs) / workers)


def auto_tile(n, workers=2, *, smallest=1024, largest=2240, slack=1.05):
    """Tile side for an n x n map on ``workers`` parallel workers.

    The fewest row blocks k (at least 2 on several workers) such that the side is at most
    ``largest`` and the ``tile_tasks`` of the map keep every worker busy to within ``slack``
    of a perfect split, or, when that takes a side under ``smallest``, the blocks just before
    the side would drop under it. Fewer blocks
    mean bigger GEMMs and fewer reads (each feature row is read about k times); ``largest``
    bounds the memory of a task, about ``2 * side * F + side**2`` floats whatever n (61 MB at
    side 2240, F = 2304). Measured on 2 workers, F = 2304, best of 7: at n = 4480, side 2240
    (two equal tasks) took 0.345 s against 0.394 s for side 1120; at n = 9000 the sides 1500,
    1800 (this rule's) and 2250 took 1.29-1.31, 1.37 and 1.35 s (median 1.45, 1.47, 1.56), and
    bigger tiles need more memory. A map of ``n <= smallest`` rows is one tile of side n
    (splitting it would only add fixed costs).

    The side depends on ``workers``, so the same features give the same map on another
    cluster only to float32 rounding (which pairs sit on diagonal tiles differs).
    """
    n, workers = max(1, int(n)), max(1, int(workers))
    if n <= smallest or (workers == 1 and n <= largest):
        return n
    k = max(2 if workers > 1 else 1, -(-n // largest))
    while -(-n // (k + 1)) >= smallest and _balance(k, workers) > slack:
        k += 1
    return -(-n // k)


def tile_plan(n, *, tile, gate=None):
    """Which tiles of an n x n map to compute, and in which row order.

    Returns
    -------
    order : ndarray of shape (n,) or None
        Gate order of the map's rows (None without a gate: row order).
    tiles : ndarray of shape (k, 2), int
        Block indices ``(I, J)``, ``I <= J``.
    work_saved : float
        Fraction of pair distances skipped (0 without a gate).
    """
    if gate is None:
        nb = len(tile_spans(n, tile))
        I, J = np.triu_indices(nb)
        return None, np.stack([I, J], axis=1).astype(np.int64), 0.0
    order = gate.order()
    tiles, saved = gated_tiles(*gate.take(order), tile=tile, area_threshold=gate.area_threshold)
    return order, tiles, saved


def from_gate_order(D, order):
    """Reorder a map computed in gate order (``order``) back to feature-row order."""
    inv = np.argsort(order)
    return D[np.ix_(inv, inv)]


def distance_matrix(X, *, tile=1024, gate=None):
    """The full distance map (Eq. 5), or the gated map (Eq. 6), in memory.

    Parameters
    ----------
    X : ndarray of shape (n, F)
        Feature rows (``features.x``).
    tile : int
        Tile side; the result does not depend on it beyond float32 rounding.
    gate : Gate, optional
        With a gate, pairs failing Eq. 6-b/6-c are ``MAX`` (+inf) and tiles holding no
        passing pair are never computed.

    Returns
    -------
    ndarray of shape (n, n), float32
        In the row order of ``X``; symmetric, zero diagonal.
    """
    Xc = center(X)
    n = len(Xc)
    order, tiles, _ = tile_plan(n, tile=tile, gate=gate)
    if order is not None:
        Xc = Xc[order]
        g = gate.take(order)
    blocks = tile_spans(n, tile)
    D = np.full((n, n), MAX, np.float32)
    for I, J in tiles:
        (i0, i1), (j0, j1) = blocks[I], blocks[J]
        passing = None
        if order is not None:
            passing = gate_pass(*(v[i0:i1] for v in g), *(v[j0:j1] for v in g),
                                area_threshold=gate.area_threshold)
        T = tile_distances(Xc[i0:i1], None if I == J else Xc[j0:j1], passing=passing)
        D[i0:i1, j0:j1] = T
        if I != J:
            D[j0:j1, i0:i1] = T.T
    return D if order is None else from_gate_order(D, order)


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
    w = _binomial(m)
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


def _binomial(m):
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
    w, ks = (_binomial(m), np.arange(-m, m)) if m else (np.ones(1, np.float32), np.zeros(1, np.int64))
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
    w, ks = _binomial(m), range(-m, m)
    a1, b1 = a0 + T.shape[0], b0 + T.shape[1]
    r_lo, r_hi = max(i0, a0 + m), min(i1, a1 - m + 1)
    c_lo, c_hi = max(j0, b0 + m), min(j1, b1 - m + 1)
    out[:max(0, r_lo - i0)] = MAX
    out[max(0, r_hi - i0):] = MAX
    out[:, :max(0, c_lo - j0)] = MAX
    out[:, max(0, c_hi - j0):] = MAX
    if r_hi > r_lo and c_hi > c_lo:
        tmp = np.empty((min(_BAND, r_hi - r_lo), c_hi - c_lo), np.float32)
        for r0 in range(r_lo, r_hi, _BAND):
            r1 = min(r_hi, r0 + _BAND)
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


def _window_min(W, size):
    """Whether each cell of ``W`` less its ``size - 1`` border (``size // 2`` cells before, the rest after)
    is the minimum of its ``size`` x ``size`` window, as ``W <= scipy.ndimage.minimum_filter(W, size)``
    there (a twentieth of the time of scipy's filter on a 2240-row tile). ``W`` holds +inf off the map."""
    lo, hi = size // 2, size - size // 2 - 1
    C = _running_min(_running_min(W, size, 1), size, 0)
    return W[lo:W.shape[0] - hi, lo:W.shape[1] - hi] <= C


def local_minima(D, size):
    """Which cells of ``D`` are the minimum of their ``size`` x ``size`` window, cells off the map counting
    as +inf: ``D <= scipy.ndimage.minimum_filter(D, size, mode="constant", cval=inf)``, the same cells
    (:func:`_window_min`), in a tenth of the time."""
    D = np.asarray(D, np.float32)
    if size <= 1:
        return np.ones(D.shape, bool)
    lo, hi = size // 2, size - size // 2 - 1
    return _window_min(np.pad(D, ((lo, hi), (lo, hi)), constant_values=np.inf), size)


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
             gate=None, area_threshold=None, bound_rows=None, bound_cols=None, probes=None):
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
    for r0 in range(0, p, _BAND):
        r1 = min(p, r0 + _BAND)
        Wb = W[r0:r1 + size - 1]
        V = Wb[lo:lo + r1 - r0, lo:lo + q]
        keep = V <= br[r0:r1, None]
        if bc is not None:
            keep |= V <= bc[None, :]
        if size > 1:
            keep &= _window_min(Wb, size)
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
    for k, wk in zip(range(-m, m), _binomial(m)):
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


def knn_table(X, *, k, m=2, contiguous=None, min_length=1, size=1, gate=None, tile=1024, centre=None, probes=None):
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

    Returns
    -------
    index : ndarray of shape (n, k), int64
        Each row's k cheapest eligible columns by (cost, index), -1 where it has fewer finite ones.
    cost : ndarray of shape (n, k), float32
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
    return index, cost, gather_probes(probed, probes)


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


METHODS = ("auto", "dense", "knn")


def choose_method(n, method="auto", dense_max_rows=5000):
    """How transitions are found over ``n`` rows: ``"dense"`` (the whole map, stored, for the paper's
    figures) or ``"knn"`` (a k-nearest-neighbour table, memory O(n k)); ``"auto"`` is dense up to
    ``dense_max_rows`` rows."""
    if method not in METHODS:
        raise ValueError(f"distance.method must be one of {', '.join(METHODS)}; got {method!r}")
    if method == "auto":
        return "dense" if n <= dense_max_rows else "knn"
    return method
