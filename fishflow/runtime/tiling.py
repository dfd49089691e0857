"""Dask adapter for the distance map: one delayed task per tile, zarr in and zarr out.

The map is symmetric, so it is stored once: each task reads only its two row blocks of
the features and writes its tile on or above the diagonal (of a diagonal tile, only its
lower triangle: MAX above it); the tiles below are never written, and
:func:`fishflow.store.read_symmetric` mirrors both on read (the store's ``symmetric``
output kind). Memory per task is about ``2 * tile * F + 2 * tile**2``
floats whatever n. Every tile subtracts one vector, the features' column mean (stored by
the ``features`` task, or summed here by a few parallel tasks), and its rows' squared
norms (stored by ``features`` too, or taken by the tile from its own rows), so with a
stored mean no task reads the whole feature array before the tiles start. A gated map's features are
first copied in gate order (a few tasks of ``permute_rows`` rows each), so that its tiles read contiguous
blocks of rows, whole chunks, rather than rows scattered over every chunk.
Tasks receive store *locations*, never open handles: a location is a path to a zarr
array, or a ``(store_path, array_path)`` pair for an array inside a group, opened with
``store.open_array``.
"""
from __future__ import annotations

import functools
import os
import threading

import dask
import numpy as np
from dask.base import tokenize

from ..core.distance import MAX, _blas, column_mean, distance_tile, gate_pass, sq_norms
from ..core.dynfilter import halo, run_ids, window_ok
from ..core.knn import again_tiles, knn_plan, knn_tile, merge_knn, probe_plan
from ..core.tileplan import gated_tasks, tile_plan, tile_spans, tile_tasks
from ..store import create_array, open_array as _open, write_chunk

__all__ = ["create_distance_array", "tiled_distance", "tiled_knn", "tiled_knn_again"]


def create_distance_array(location, n, *, tile):
    """Create the (n, n) float32 output array with chunks (tile, tile), uncompressed, filled with MAX;
    returns ``location`` (as the flow's ``Staging.create_array`` does: tasks open it themselves).

    Only the tiles on or above the diagonal get written; read the map back whole with
    :func:`fishflow.store.read_symmetric`.
    """
    return create_array(location, (n, n), np.float32, (tile, tile), fill_value=MAX, overwrite=True)


def _block_sum(features, r0, r1):
    """Column sum of feature rows ``r0:r1``, accumulated in float64."""
    return _open(features, "r")[r0:r1].sum(axis=0, dtype=np.float64)


def _mean_task(sums, n):
    return (np.sum(np.stack(sums), axis=0) / n).astype(np.float32)


def _read_centred(X, i0, i1, centre=None, norms=None):
    """Feature rows ``i0:i1`` as float32, centred on ``centre`` (None: on their own mean), and their
    squared norms (``norms[i0:i1]`` where the norms of all rows are given)."""
    block = np.asarray(X[i0:i1], np.float32)  # zarr's read is already a new array: centred in place
    block -= column_mean(block) if centre is None else centre
    return block, sq_norms(block) if norms is None else norms[i0:i1]


def _permute_task(features, permuted, rows, r0):
    X = _open(features, "r")
    _open(permuted, "r+")[r0:r0 + len(rows)] = X.get_orthogonal_selection((rows, slice(None)))


@functools.cache
def _blas_controller():
    """threadpoolctl's view of this process's BLAS, found once (a search of the loaded libraries costs
    1.5-6 ms; a limit set through it afterwards, 0.03 ms); None without threadpoolctl. The tiles' GEMMs
    run in scipy's BLAS, a library apart from numpy's, so it is loaded first to be among those found."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    _blas()
    return ThreadpoolController()


_running = [0]  # tile tasks running in this process (the threaded scheduler, a worker of several threads)
_running_lock = threading.Lock()


def _tile_task(features, out, centre, norms, work, blas_threads, *_after):
    """Compute and write ``work.tiles`` (``_Work``), a list of ``(spans, passing_args)``; each row
    block is read once."""
    return _with_blas(blas_threads, _tile_work, features, out, centre, norms, work.tiles)


def _with_blas(blas_threads, fn, *args):
    """``fn(*args)``, its GEMMs on up to ``blas_threads`` threads.

    ``blas_threads`` > 1: the map has fewer tasks than workers (a map of one tile, for instance), so
    this task's GEMMs may use the cores the idle workers leave, up to this machine's count (a worker
    of fishflow's LocalCluster runs BLAS on one thread). BLAS limits hold for the whole process, so
    only a task that starts alone in its process raises them, and it restores them on leaving;
    tasks that start meanwhile leave them alone."""
    with _running_lock:
        alone = _running[0] == 0
        _running[0] += 1
    try:
        controller = _blas_controller() if blas_threads > 1 and alone else None
        if controller is None:
            return fn(*args)
        with controller.limit(limits=min(blas_threads, os.cpu_count() or 1), user_api="blas"):
            return fn(*args)
    finally:
        with _running_lock:
            _running[0] -= 1


def _tile_work(features, out, centre, norms, tiles):
    X = _open(features, "r")
    Z = _open(out, "r+")
    blocks = {}

    def rows(span, own_mean=False):
        if span not in blocks:
            c, sq = (None, None) if own_mean else (centre, norms)
            blocks[span] = _read_centred(X, *span, c, sq)
        return blocks[span]

    if centre is None:  # the whole map is one diagonal tile: its own rows give the mean
        rows(tiles[0][0][0], own_mean=True)

    for spans, passing_args in tiles:
        diagonal = spans[0] == spans[1]
        (A, a_sq), (B, b_sq) = (rows(spans[k]) for k in (0, 1))
        D = distance_tile(A, B, a_sq, b_sq, diagonal=diagonal, mirror=False)  # readers mirror a diagonal tile
        A = B = None
        if passing_args is not None:
            D[~gate_pass(*passing_args[0], *passing_args[1], area_threshold=passing_args[2])] = MAX
        write_chunk(Z, (spans[0][0] // Z.chunks[0], spans[1][0] // Z.chunks[1]), D)
        D = None  # free before the next tile
    return [spans for spans, _ in tiles]


def tiled_distance(features_zarr, out_zarr, *, tile, name="distance_map", gate=None, gate_features=None,
                   permute_rows=2048, centre=None, norms=None, workers=2):
    """Delayed tasks that fill ``out_zarr`` with the distance map of ``features_zarr``.

    Parameters
    ----------
    features_zarr : str or (str, str)
        Location of the (n, F) float32 features array (``features.x``).
    out_zarr : str or (str, str)
        Location of the (n, n) float32 output, created beforehand with chunks
        ``(tile, tile)`` and ``fill_value=MAX`` (``create_distance_array``).
    tile : int
        Tile side; must equal the output chunk side so every write is chunk-aligned.
    name : str
        Prefix of every dask key (``<name>-<token>``), as shown by the dashboard.
    gate : fishflow.distance.Gate, optional
        Eq. 6 gate over the feature rows. Rows and columns of the output are then in
        ``gate.order()`` order (``distance.from_gate_order`` restores row order), failing
        pairs hold ``MAX`` (+inf), and tiles with no passing pair get no task at all.
    gate_features : str or (str, str), optional
        With a gate: where to write a copy of the features in gate order (an (n, F)
        float32 array, created here with chunks ``(tile, F)``), which the tiles then read;
        rows of one (bin, mode) group are spread over the whole clip. Required with a gate.
    permute_rows : int
        Rows per task that writes the sorted copy (rounded to whole tiles).
    centre : ndarray of shape (F,), optional
        The vector every tile subtracts from its rows before the GEMM form (for precision;
        distances do not depend on it): the features' column mean, which the ``features``
        task stores (``distance.column_mean``). Without it, a few parallel tasks sum blocks
        of the features first.
    norms : ndarray of shape (n,), optional
        With ``centre``: the squared norms of the centred rows, ``distance.sq_norms(X - centre)``,
        which the ``features`` task stores (``features.sq_norms``), so that no tile takes them
        again (1.6-3 ms a 1000-row block of 2304 features). Without them, each tile takes the
        norms of its own rows: the same values, row by row.
    workers : int
        Parallel workers the tasks will run on: a gated map's small tiles are grouped into
        about 4 tasks per worker (``tileplan.gated_tasks``), and a map of fewer tasks than
        workers runs each task's BLAS on ``workers // tasks`` threads (at most the cores).

    Returns
    -------
    list of dask.delayed.Delayed
        One task per group of ``tileplan.tile_tasks`` (an off-diagonal tile, or two
        diagonal tiles, half the work each) or, with a gate, of ``tileplan.gated_tasks``
        (tiles sharing row blocks), all on or above the diagonal; each writes only its
        tiles and returns their ``((i0, i1), (j0, j1))`` row spans. Their
        dependencies (also keyed ``<name>-<token>``): with a gate and ``gate_features``,
        the tasks writing the sorted copy; without ``centre``, the tasks summing the features.

    Raises
    ------
    ValueError
        If the output's shape or chunks do not match, or a gate comes without ``gate_features``.
    """
    X = _open(features_zarr, "r")
    n, n_features = X.shape
    out = _open(out_zarr, "r")
    if out.shape != (n, n) or out.chunks != (tile, tile):
        raise ValueError(f"output {out_zarr!r} must have shape {(n, n)} and chunks {(tile, tile)}; "
                         f"got shape {out.shape} and chunks {out.chunks}")
    if gate is not None and gate_features is None:
        raise ValueError("a gate needs gate_features=<location> for a copy of the features in gate order")
    order, tiles, _ = tile_plan(n, tile=tile, gate=gate)
    blocks = tile_spans(n, tile)
    token = tokenize(features_zarr, out_zarr, tile, centre, norms, None if gate is None else
                     (gate_features, order, *gate.take(order), gate.area_threshold))
    key = lambda *parts: f"{name}-{tokenize(token, *parts)}"
    if centre is not None:
        centre = np.asarray(centre, np.float32)
        if centre.shape != (n_features,):
            raise ValueError(f"centre must have shape ({n_features},); got {centre.shape}")
        if norms is not None:
            norms = np.asarray(norms, np.float32)
            if norms.shape != (n,):
                raise ValueError(f"norms must have shape ({n},); got {norms.shape}")
    elif norms is not None:
        raise ValueError("norms are the norms of rows centred on a given centre: give centre too")
    elif len(blocks) > 1:  # blocks of whole tiles, at least 1024 rows: a few parallel reads of the features
        step = tile * -(-1024 // tile)
        sums = [dask.delayed(_block_sum)(features_zarr, r0, min(n, r0 + step), dask_key_name=key("sum", r0))
                for r0 in range(0, n, step)]
        centre = dask.delayed(_mean_task)(sums, n, dask_key_name=key("mean"))
    source, written = features_zarr, {}
    if gate is not None:
        create_array(gate_features, (n, n_features), np.float32, (tile, n_features), overwrite=True)
        step = tile * max(1, permute_rows // tile)
        for r0 in range(0, n, step):
            task = dask.delayed(_permute_task)(features_zarr, gate_features, order[r0:r0 + step], r0,
                                               dask_key_name=key("permute", r0))
            written.update((I, task) for I in range(r0 // tile, (r0 + step) // tile))
        source = gate_features
        if norms is not None:  # the tiles read the sorted copy's rows
            norms = norms[order]
    tasks = []
    groups = tile_tasks(tiles) if gate is None else gated_tasks(tiles, blocks, workers=workers)
    blas_threads = max(1, int(workers) // max(1, len(groups)))
    for group in groups:
        work, deps = [], {}
        for I, J in group:
            spans = (blocks[I], blocks[J])
            passing_args = None
            if gate is not None:
                passing_args = (gate.take(order[slice(*spans[0])]), gate.take(order[slice(*spans[1])]),
                                gate.area_threshold)
            work.append((spans, passing_args))
            deps.update((t.key, t) for t in (written.get(I), written.get(J)) if t is not None)
        tasks.append(dask.delayed(_tile_task)(source, out_zarr, centre, norms, _Work(work), blas_threads,
                                              *deps.values(),
                                              dask_key_name=key(*(int(b) for t in group for b in t))))
    return tasks


class _Work:
    """A task's tiles, handed over whole: dask does not walk into it looking for collections (a gated
    map's tiles carry their rows' gate arrays, and walking them cost more than planning the map)."""

    __slots__ = ("tiles",)

    def __init__(self, tiles):
        self.tiles = tiles


class _Rows:
    """What every kNN tile reads of the map's rows, put in the graph once (``window_ok``, ``run_ids``, the
    Eq. 6 gate's columns and threshold) rather than copied into each task."""

    __slots__ = ("ok", "run", "gate", "area_threshold", "min_length", "size")

    def __init__(self, ok, run, gate, area_threshold, min_length, size):
        self.ok, self.run, self.gate, self.area_threshold = ok, run, gate, area_threshold
        self.min_length, self.size = min_length, size


def _knn_tiles(features, centre, norms, rows, jobs, k, m, *diagonal):
    """Run the kNN tiles ``jobs`` (``(spans, probes)`` each), reading each halo block once; the bounds of
    an off-diagonal tile's rows and columns come from the ``diagonal`` tasks' results."""
    X = _open(features, "r")
    n = X.shape[0]
    bounds = {I: cost.max(axis=1) for res in diagonal for I, (_, cost) in res["rows"].items()}
    blocks, out = {}, {"rows": {}, "probes": []}

    def read(span):
        if span not in blocks:
            blocks[span] = _read_centred(X, *span, centre, norms)
        return blocks[span]

    for (I, J), (si, sj), probes in jobs:
        hi, hj = halo(si, n, m, rows.size), halo(sj, n, m, rows.size)
        (A, a_sq), (B, b_sq) = read(hi), read(hj)
        res = knn_tile(A, B, a_sq, b_sq, rows=si, cols=sj, halo_rows=hi, halo_cols=hj, n=n, k=k, m=m, ok=rows.ok,
                       run=rows.run, min_length=rows.min_length, size=rows.size, gate=rows.gate,
                       area_threshold=rows.area_threshold, bound_rows=bounds.get(I) if I != J else None,
                       bound_cols=bounds.get(J) if I != J else None, probes=None if probes is None else probes[:2])
        out["rows"][I] = res["rows"]
        if res["cols"] is not None:
            out["rows"][J] = res["cols"]
        if probes is not None:
            out["probes"].append((probes[2], res["probes"]))
        A = B = None
    return out


def _knn_task(blas_threads, *args):
    return _with_blas(blas_threads, _knn_tiles, *args)


def _knn_merge(I, k, *results):
    return merge_knn([res["rows"][I] for res in results if I in res["rows"]], k)


def _knn_probes(size, *results):
    D, Dp = np.full(size, MAX, np.float32), np.full(size, MAX, np.float32)
    for res in results:
        for pos, (d, dp) in res["probes"]:
            D[pos], Dp[pos] = d, dp
    return D, Dp


def tiled_knn(features_zarr, *, tile, k, m=2, contiguous=None, min_length=1, size=1, gate=None, probes=None,
              centre=None, norms=None, name="distance_map", workers=2):
    """Delayed tasks that compute the kNN table of the filtered map of ``features_zarr`` (as
    ``knn.knn_table`` does in memory), holding no more than a tile of the map at a time.

    Parameters
    ----------
    features_zarr : str or (str, str)
        Location of the (n, F) float32 features, in time order.
    tile : int
        Block side (at most 8192).
    k, m, contiguous, min_length, size, gate
        As for ``knn.knn_table``.
    probes : (ndarray, ndarray), optional
        Cells whose distance and ungated filtered cost are wanted.
    centre, norms : ndarray, optional
        As for :func:`tiled_distance` (``features.mean``, ``features.sq_norms``).
    name : str
        Prefix of every dask key.
    workers : int
        Parallel workers: a table of fewer tasks than workers runs each task's BLAS on more threads.

    Returns
    -------
    blocks : list of dask.delayed.Delayed
        One per row block of ``tile`` rows, in order: its ``(index, cost)``, each (rows, k).
    probed : dask.delayed.Delayed or None
        ``(D, D')`` at the probes.

    Notes
    -----
    The diagonal tiles run first (two to a task); each off-diagonal tile then takes, as the bound of
    each row's and column's k-th cost, its k-th within its own diagonal block, so that it looks at a
    handful of cells per row (``knn.knn_tile``). Per row block, one task merges the candidates
    of every tile that holds its rows; dask frees a tile's candidates once both its blocks merged.
    """
    X = _open(features_zarr, "r")
    n = X.shape[0]
    if not 0 < tile <= 8192:
        raise ValueError(f"a kNN tile side is 1 to 8192 rows; got {tile}")
    token = tokenize(features_zarr, tile, k, m, contiguous, min_length, size, centre, norms, probes, None if gate is None
                     else (*gate.take(slice(None)), gate.area_threshold))
    key = lambda *parts: f"{name}-{tokenize(token, *parts)}"
    if centre is None:
        if norms is not None:
            raise ValueError("norms are the norms of rows centred on a given centre: give centre too")
        step = tile * -(-1024 // tile)
        sums = [dask.delayed(_block_sum)(features_zarr, r0, min(n, r0 + step), dask_key_name=key("sum", r0))
                for r0 in range(0, n, step)]
        centre = dask.delayed(_mean_task)(sums, n, dask_key_name=key("mean"))
    else:
        centre = np.asarray(centre, np.float32)
        norms = None if norms is None else np.asarray(norms, np.float32)
    rows = dask.delayed(_Rows(window_ok(n, m, contiguous), run_ids(contiguous, n),
                              None if gate is None else gate.take(slice(None)),
                              None if gate is None else float(gate.area_threshold), int(min_length), int(size)),
                        name=key("rows"))
    spans = tile_spans(n, tile)
    plan = probe_plan(n, tile, probes)
    diag, off = knn_plan(n, tile)
    blas_threads = max(1, int(workers) // max(1, len(diag) + len(off)))
    job = lambda I, J: ((I, J), (spans[I], spans[J]), plan.get((I, J)))
    by_block = {I: [] for I in range(len(spans))}
    diag_of, with_probes = {}, []
    for group in diag:
        t = dask.delayed(_knn_task)(blas_threads, features_zarr, centre, norms, rows, [job(I, J) for I, J in group],
                                    k, m, dask_key_name=key("diag", *(I for I, _ in group)))
        for I, _ in group:
            diag_of[I] = t
            by_block[I].append(t)
        if any(tile_ij in plan for tile_ij in group):
            with_probes.append(t)
    for I, J in off:
        deps = list({diag_of[I].key: diag_of[I], diag_of[J].key: diag_of[J]}.values())
        t = dask.delayed(_knn_task)(blas_threads, features_zarr, centre, norms, rows, [job(I, J)], k, m, *deps,
                                    dask_key_name=key("tile", I, J))
        by_block[I].append(t)
        by_block[J].append(t)
        if (I, J) in plan:
            with_probes.append(t)
    blocks = [dask.delayed(_knn_merge)(I, k, *by_block[I], dask_key_name=key("merge", I)) for I in range(len(spans))]
    probed = None
    if probes is not None:
        probed = dask.delayed(_knn_probes)(len(np.asarray(probes[0])), *with_probes, dask_key_name=key("probes"))
    return blocks, probed


def _knn_again(features, centre, norms, rows, I, spans, k, m, full, threshold):
    X = _open(features, "r")
    return again_tiles(lambda span: _read_centred(X, *span, centre, norms), I, spans, n=X.shape[0], k=k, m=m,
                       ok=rows.ok, run=rows.run, min_length=rows.min_length, size=rows.size, gate=rows.gate,
                       area_threshold=rows.area_threshold, full=full, threshold=threshold)


def _knn_again_task(blas_threads, *args):
    return _with_blas(blas_threads, _knn_again, *args)


def tiled_knn_again(features_zarr, full, threshold, *, tile, k, centre, norms=None, m=2, contiguous=None, min_length=1,
                    size=1, gate=None, name="loops", workers=2):
    """Delayed tasks of the second kNN search (``knn.again_tiles``, as ``knn.knn_table`` does with
    ``threshold`` and ``k_max``): per row block holding rows of ``full`` (bool, (n,)), every candidate of
    those rows not above ``threshold``, at most ``k``, from that block's tiles with every column block.
    The other arguments are :func:`tiled_knn`'s (``centre`` given). Returns the tasks, each giving
    ``(rows, index, cost)`` for ``knn.widen``."""
    X = _open(features_zarr, "r")
    n = X.shape[0]
    if not 0 < tile <= 8192:
        raise ValueError(f"a kNN tile side is 1 to 8192 rows; got {tile}")
    full = np.asarray(full, bool)
    token = tokenize(features_zarr, tile, k, m, contiguous, min_length, size, centre, norms, full, float(threshold),
                     None if gate is None else (*gate.take(slice(None)), gate.area_threshold))
    key = lambda *parts: f"{name}-{tokenize(token, *parts)}"
    rows = dask.delayed(_Rows(window_ok(n, m, contiguous), run_ids(contiguous, n),
                              None if gate is None else gate.take(slice(None)),
                              None if gate is None else float(gate.area_threshold), int(min_length), int(size)),
                        name=key("rows"))
    spans = tile_spans(n, tile)
    blocks = [I for I, (a, b) in enumerate(spans) if full[a:b].any()]
    blas_threads = max(1, int(workers) // max(1, len(blocks)))
    centre = np.asarray(centre, np.float32)
    norms = None if norms is None else np.asarray(norms, np.float32)
    share = dask.delayed(full, name=key("full"))
    return [dask.delayed(_knn_again_task)(blas_threads, features_zarr, centre, norms, rows, I, spans, k, m, share,
                                          float(threshold), dask_key_name=key("again", I)) for I in blocks]
