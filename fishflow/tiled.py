"""Dask adapter for the distance map: one delayed task per tile, zarr in and zarr out.

Each task reads only its two row blocks of the features array and writes its tile and
the mirrored tile, so memory per task is about ``2 * tile * F + 2 * tile**2`` floats
whatever n; the row norms (n floats) come from one statistics task that every tile
shares. A gated map first writes the features in gate order (a few tasks of
``permute_rows`` rows each), so its tiles read contiguous blocks as well.
Tasks receive store *locations*, never open handles: a location is a path to a zarr
array, or a ``(store_path, array_path)`` pair for an array inside a group, opened with
``store.open_array``.
"""
from __future__ import annotations

import dask
import numpy as np
import zarr
from dask.base import tokenize

from .distance import MAX, distance_tile, gate_pass, sq_norms, tile_plan, tile_spans
from .store import open_array as _open

__all__ = ["create_distance_array", "tiled_distance"]


def create_distance_array(location, n, *, tile):
    """Create the (n, n) float32 output array with chunks (tile, tile), uncompressed, filled with MAX."""
    store, path = location if isinstance(location, tuple) else (location, "")
    return zarr.create_array(store=str(store), name=path or None, shape=(n, n), chunks=(tile, tile),
                             dtype="float32", compressors=None, fill_value=MAX, overwrite=True)


def _row_stats(features, block, order=None):
    """Column mean of the features and squared norms of the mean-centred rows, in one task.

    Every tile centres its rows with this mean and takes their norms from here, so no tile
    recomputes them. Two streaming passes of ``block`` rows, sums in float64 (one read and a
    float32 sum when the features fit in one block). With
    ``order`` (a gate order) the norms are returned in that order.
    """
    X = _open(features, "r")
    n = X.shape[0]
    if n <= block:  # one read serves both passes
        mean, _, norms = _centre(X[...])
        return mean, (norms if order is None else norms[order])
    total = np.zeros(X.shape[1], np.float64)
    for r0 in range(0, n, block):
        total += X[r0:r0 + block].sum(axis=0, dtype=np.float64)
    mean = (total / n).astype(np.float32)
    norms = np.empty(n, np.float32)
    for r0 in range(0, n, block):
        norms[r0:r0 + block] = sq_norms(_read_rows(X, slice(r0, r0 + block), mean))
    return mean, (norms if order is None else norms[order])


def _centre(rows):
    """Rows centred on their own mean: ``(mean, centred rows, squared norms)``. A float32
    C-order ``rows`` (a fresh read) is centred in place."""
    rows = np.ascontiguousarray(rows, np.float32)
    # A float32 sum is 6x faster than a float64 mean here (0.2 against 1.4 ms at 1000 x 2304, measured)
    # and precise enough: distances do not depend on the vector subtracted, only conditioning does.
    mean = rows.sum(axis=0) / np.float32(len(rows))
    rows -= mean
    return mean, rows, sq_norms(rows)


def _read_rows(X, rows, mean):
    block = np.ascontiguousarray(X[rows], np.float32)
    block -= mean
    return block


def _permute_task(features, permuted, rows, r0):
    X = _open(features, "r")
    _open(permuted, "r+")[r0:r0 + len(rows)] = X.get_orthogonal_selection((rows, slice(None)))


def _tile_task(features, out, stats, spans, passing_args, *_after):
    X = _open(features, "r")
    (i0, i1), (j0, j1) = spans
    diagonal = spans[0] == spans[1]
    if stats is None:  # the whole map is this one diagonal tile: its own rows give the statistics
        _, A, norms = _centre(X[i0:i1])
        D = distance_tile(A, A, norms, norms, diagonal=True)
    else:
        mean, norms = stats
        A = _read_rows(X, slice(i0, i1), mean)
        B = A if diagonal else _read_rows(X, slice(j0, j1), mean)
        D = distance_tile(A, B, norms[i0:i1], norms[j0:j1], diagonal=diagonal)
    if passing_args is not None:
        D[~gate_pass(*passing_args[0], *passing_args[1], area_threshold=passing_args[2])] = MAX
    Z = _open(out, "r+")
    Z[i0:i1, j0:j1] = D
    if not diagonal:
        Z[j0:j1, i0:i1] = D.T
    return spans


def tiled_distance(features_zarr, out_zarr, *, tile, name="distance_map", gate=None, gate_features=None,
                   permute_rows=2048):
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
    gate_features : str or (str, str)
        Required with a gate: where to write the features in gate order (an (n, F)
        float32 array, created here with chunks ``(tile, F)``). Rows of one (bin, mode)
        group are spread over the whole clip, so tiles read this sorted copy instead.
    permute_rows : int
        Rows per task that writes the sorted copy (rounded to whole tiles).

    Returns
    -------
    list of dask.delayed.Delayed
        One task per computed tile on or above the diagonal; each returns its
        ``((i0, i1), (j0, j1))`` row spans. Their dependencies (also keyed
        ``<name>-<token>``) are one task computing the column mean used for centring and
        the centred rows' squared norms (n floats, shared by every tile) and, with a
        gate, the tasks writing the sorted features.

    Raises
    ------
    ValueError
        If the output's shape or chunks do not match, or a gate comes without
        ``gate_features``.
    """
    X = _open(features_zarr, "r")
    n, n_features = X.shape
    out = _open(out_zarr, "r")
    if out.shape != (n, n) or out.chunks != (tile, tile):
        raise ValueError(f"output {out_zarr!r} must have shape {(n, n)} and chunks {(tile, tile)}; "
                         f"got shape {out.shape} and chunks {out.chunks}")
    if gate is not None and gate_features is None:
        raise ValueError("a gate needs gate_features=<location> for the features in gate order")
    order, tiles, _ = tile_plan(n, tile=tile, gate=gate)
    blocks = tile_spans(n, tile)
    token = tokenize(features_zarr, out_zarr, tile, None if gate is None else
                     (gate_features, order, *gate.take(order), gate.area_threshold))
    key = lambda *parts: f"{name}-{tokenize(token, *parts)}"
    stats_rows = max(256, (32 << 20) // max(1, 4 * n_features))  # ~32 MB of features per read
    stats = None if len(blocks) == 1 else \
        dask.delayed(_row_stats)(features_zarr, stats_rows, order, dask_key_name=key("stats"))
    source, written = features_zarr, {}
    if gate is not None:
        store, path = gate_features if isinstance(gate_features, tuple) else (gate_features, "")
        zarr.create_array(store=str(store), name=path or None, shape=(n, n_features), chunks=(tile, n_features),
                          dtype="float32", compressors=None, overwrite=True)
        step = tile * max(1, permute_rows // tile)
        for r0 in range(0, n, step):
            task = dask.delayed(_permute_task)(features_zarr, gate_features, order[r0:r0 + step], r0,
                                               dask_key_name=key("permute", r0))
            written.update((I, task) for I in range(r0 // tile, (r0 + step) // tile))
        source = gate_features
    tasks = []
    for I, J in tiles:
        spans = (blocks[I], blocks[J])
        passing_args = None
        if gate is not None:
            passing_args = (gate.take(order[slice(*spans[0])]), gate.take(order[slice(*spans[1])]),
                            gate.area_threshold)
        after = {t.key: t for t in (written.get(I), written.get(J)) if t is not None}.values()
        tasks.append(dask.delayed(_tile_task)(source, out_zarr, stats, spans, passing_args, *after,
                                              dask_key_name=key(int(I), int(J))))
    return tasks
