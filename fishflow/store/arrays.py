"""Worker-side block I/O: zarr arrays opened by location, chunk-aligned reads and writes, the symmetric kind.

Every array is read and written through zarr's own API, with no chunk file written or read beside it:
hand-written chunk files made the whole flow at most 1.24x faster (``docs/benchmarks.md``), too little
for the code they took."""
from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np
import zarr

from .layout import _ARRAY_CONFIG


# ------------------------------------------------------------------ worker-side block I/O
def open_array(location, mode: str = "r"):
    """Open the zarr array at a store location — inside a dask task.

    ``location`` is a path to an array, or a ``(store_path, array_path)`` pair for an array
    inside a group. Runtime config is not stored in the array's metadata, so a writer
    re-applies ``write_empty_chunks=True`` here (without it, zarr compares every chunk with
    the fill value before writing it).
    """
    if isinstance(location, tuple):
        store, path = location
        arr = zarr.open_array(store=str(store), path=path, mode=mode, zarr_format=3)
    else:
        arr = zarr.open_array(str(location), mode=mode, zarr_format=3)
    return arr if mode == "r" else arr.with_config(_ARRAY_CONFIG)


def create_array(location, shape, dtype, chunks, *, fill_value=0, overwrite=False) -> str:
    """Create an empty uncompressed array at a store location, local or at a URL, for tasks that fill
    it chunk by chunk; returns ``location``."""
    store, path = location if isinstance(location, tuple) else (location, "")
    zarr.create_array(store=str(store), name=path or None, shape=tuple(shape), chunks=tuple(chunks),
                      dtype=np.dtype(dtype), compressors=None, fill_value=fill_value, overwrite=overwrite)
    return location


def read_block(location: str, start: int, stop: int) -> np.ndarray:
    """Rows ``start:stop`` along the first axis of the array at ``location``."""
    return open_array(location, "r")[start:stop]


def iter_row_blocks(location: str, start: int, stop: int, block: int):
    """Rows ``start:stop`` in blocks of ``block`` rows (:func:`read_block` each), the next block read
    by a second thread while the caller works on this one, so a task that walks several chunks
    never stops for a read."""
    from concurrent.futures import ThreadPoolExecutor

    spans = [(s, min(stop, s + block)) for s in range(start, stop, block)]
    if not spans:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="read-ahead") as pool:
        ahead = pool.submit(read_block, location, *spans[0])
        for k in range(len(spans)):
            current = ahead.result()
            if k + 1 < len(spans):
                ahead = pool.submit(read_block, location, *spans[k + 1])
            yield current


@contextlib.contextmanager
def write_behind():
    """Yield ``write(location, start, data)``, which runs :func:`write_block` on a second thread with
    at most one write pending, so the caller goes on (decoding, segmenting) while its last block is
    written; ``data`` must stay unchanged until the next ``write`` returns. The last write is waited
    for on leaving; a failed write raises at the next ``write`` or there."""
    from concurrent.futures import ThreadPoolExecutor

    pending = None
    with ThreadPoolExecutor(1, thread_name_prefix="write-behind") as pool:
        def write(location, start, data):
            nonlocal pending
            if pending is not None:
                pending.result()
            pending = pool.submit(write_block, location, start, data)

        yield write
        if pending is not None:
            pending.result()


def write_chunk(arr, coords, data) -> None:
    """Write ``data`` as the chunk at block coordinates ``coords`` of the open array ``arr`` (an
    edge chunk's data may be smaller)."""
    sel = tuple(slice(c * k, c * k + s) for c, k, s in zip(coords, arr.chunks, np.shape(data)))
    arr[sel] = data


def read_rows(location: str, rows) -> np.ndarray:
    """The rows ``rows`` (sorted frame numbers) of the array at ``location``, one read per chunk that
    holds any of them."""
    rows = [int(r) for r in rows]
    arr = open_array(location, "r")
    out, c = [], arr.chunks[0]
    for c0 in sorted({r // c * c for r in rows}):
        part = [r - c0 for r in rows if c0 <= r < c0 + c]
        out.append(arr[c0:min(arr.shape[0], c0 + c)][part])
    return np.concatenate(out) if out else np.empty((0, *arr.shape[1:]), arr.dtype)


def read_symmetric(arr) -> np.ndarray:
    """The whole (n, n) matrix from an array of kind ``symmetric``, read into memory.

    A symmetric output stores its square chunks above the diagonal, and of each chunk on the
    diagonal its lower triangle, diagonal included (half the writes, and no mirror pass where
    the map is written; what lies above a diagonal chunk's diagonal is not read). Each chunk
    below the diagonal is the transpose of its mirror, and each diagonal chunk's upper triangle
    the transpose of its lower one, both copied here. Chunks never written (a gated map's
    skipped tiles) read as the fill value on both sides.
    """
    D = np.asarray(arr[...])
    n, t = D.shape[0], arr.chunks[0]
    if D.shape != (n, n) or arr.chunks != (t, t):
        raise ValueError(f"a symmetric array must be square with square chunks; got shape {D.shape}, "
                         f"chunks {arr.chunks}")
    for i0 in range(0, n, t):
        block = D[i0:i0 + t, i0:i0 + t]
        upper = np.triu_indices(len(block), 1)
        block[upper] = block.T[upper]
        for j0 in range(i0 + t, n, t):
            D[j0:j0 + t, i0:i0 + t] = D[i0:i0 + t, j0:j0 + t].T
    return D


def write_block(location: str, start: int, data: np.ndarray) -> None:
    """Write ``data`` at rows ``start:start+len(data)``; callers keep blocks chunk-aligned."""
    open_array(location, "r+")[start:start + len(data)] = data


def is_url(location) -> bool:
    """True for an fsspec URL other than ``file://`` (those stores have no atomic rename)."""
    return isinstance(location, str) and "://" in location and not location.startswith("file://")


@contextlib.contextmanager
def local_output(location: str):
    """A local path for a writer that needs a real file (an mp4 encoder): ``location`` itself, or a
    temporary file that is uploaded to the URL ``location`` when the writer finishes without error."""
    if not is_url(location):
        yield location
        return
    import fsspec

    with tempfile.TemporaryDirectory(prefix="fishflow-out-") as tmp:
        path = os.path.join(tmp, location.rsplit("/", 1)[-1])
        yield path
        fs, remote = fsspec.core.url_to_fs(location)
        fs.put_file(path, remote)


