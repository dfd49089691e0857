"""The tiles of a distance map (paper section 4.1): which to compute, how to group them into tasks.

A map of n rows is cut into square blocks of ``tile`` rows; only the blocks on or above the diagonal
are computed (the map is symmetric), and with the Eq. 6 gate only those holding a passing pair
(:func:`gated_tiles`, rows in ``distance.gate_order``). :func:`tile_tasks` and :func:`gated_tasks`
group the tiles into tasks that keep the workers equally busy, :func:`auto_tile` picks the side, and
:func:`distance_matrix` builds the whole map in memory from the same tiles (the reference the tiled
map on zarr is tested against).
"""
from __future__ import annotations

import numpy as np

from .distance import MAX, center, from_gate_order, gate_pass, tile_distances

__all__ = ["auto_tile", "distance_matrix", "gated_tasks", "gated_tiles", "tile_plan", "tile_spans", "tile_tasks"]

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
