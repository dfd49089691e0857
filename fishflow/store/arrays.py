"""Worker-side block I/O: zarr arrays opened by location, chunk-aligned reads and writes, raw chunk files
(O_DIRECT where the file system has it), the symmetric kind."""
from __future__ import annotations

import contextlib
import copy
import errno
import json
import mmap
import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path

import numpy as np
import zarr

from .layout import _ARRAY_CONFIG


# ------------------------------------------------------------------ worker-side block I/O
def open_array(location, mode: str = "r"):
    """Open the zarr array at a store location — inside a dask task.

    ``location`` is a path to an array, or a ``(store_path, array_path)`` pair for an array
    inside a group. Runtime config is not stored in the array's metadata, so a writer
    re-applies ``write_empty_chunks=True`` here (without it, zarr compares every chunk with
    the fill value before writing it). A local array opened ``r`` or ``r+`` is opened from its
    ``zarr.json`` read here (:func:`_open_local`); any other goes through ``zarr.open_array``.
    """
    store, path = location if isinstance(location, tuple) else (location, "")
    arr = _open_local(str(store), path, mode)
    if arr is None:
        if isinstance(location, tuple):
            arr = zarr.open_array(store=str(store), path=path, mode=mode, zarr_format=3)
        else:
            arr = zarr.open_array(str(location), mode=mode, zarr_format=3)
    return arr if mode == "r" else arr.with_config(_ARRAY_CONFIG)


# FISHFLOW_STORE_IO=zarr: every array through zarr's own API (no chunk files written or read beside it),
# the baseline bench/store_io.py measures the store's own chunk I/O against
_OWN_IO = os.environ.get("FISHFLOW_STORE_IO", "own") != "zarr"

_PARSED: dict = {}  # the bytes of an array's zarr.json -> its parsed metadata, never handed out itself
_PARSED_MAX = 256


def _open_local(store: str, path: str, mode: str):
    """The array at ``path`` in the local store ``store`` opened from its ``zarr.json``, or None where
    zarr must open it (another mode, a URL, no such file, not a zarr v3 array: zarr's own error).

    ``zarr.open_array`` reads the same file through zarr's event-loop thread, and a local store's
    read through a second thread: 0.6-1.1 ms an open on the 2-core development VM, against about
    0.05 ms here for metadata seen before (0.2 ms the first time). Metadata parsed once is kept by
    the file's exact bytes, so a changed file is parsed again; each array gets its own copy (zarr
    updates attributes in place)."""
    if mode not in ("r", "r+") or "://" in store:
        return None
    from zarr.core.metadata.v3 import ArrayV3Metadata
    from zarr.storage import LocalStore, StorePath

    try:
        raw = Path(store, path, "zarr.json").read_bytes()
    except OSError:
        return None
    md = _PARSED.get(raw)
    if md is None:
        try:
            meta = json.loads(raw)
        except ValueError:
            return None
        if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
            return None
        md = ArrayV3Metadata.from_dict(meta)
        if len(_PARSED) >= _PARSED_MAX:
            _PARSED.clear()
        _PARSED[raw] = md
    # a copy without the validation that dataclasses.replace runs again (0.25 of a 0.48 ms open)
    md = copy.copy(md)
    object.__setattr__(md, "attributes", json.loads(json.dumps(md.attributes)))
    local = LocalStore(store, read_only=mode == "r")
    return zarr.Array(zarr.AsyncArray(metadata=md, store_path=StorePath(local, path)))


_SPEC_DTYPES = {"b": "bool", "i": "int", "u": "uint", "f": "float"}


def _spec_fill(dtype, fill):
    """``fill`` as zarr v3 metadata writes it for ``dtype``: NaN and the infinities as strings."""
    if dtype.kind == "b":
        return bool(fill)
    if dtype.kind in "iu":
        return int(fill)
    fill = float(fill)
    if np.isnan(fill):
        return "NaN"
    return "Infinity" if fill == np.inf else "-Infinity" if fill == -np.inf else fill


def create_array(location, shape, dtype, chunks, *, fill_value=0, overwrite=False) -> str:
    """Create an empty uncompressed array at a store location, local or at a URL, for tasks that fill
    it chunk by chunk; returns ``location``. Locally it is :func:`create_raw_array`'s; at a URL (or with
    ``FISHFLOW_STORE_IO=zarr``) zarr writes the same metadata."""
    store, path = location if isinstance(location, tuple) else (location, "")
    if "://" not in str(store) and _OWN_IO:
        return create_raw_array(location, shape, dtype, chunks, fill_value=fill_value, overwrite=overwrite)
    zarr.create_array(store=str(store), name=path or None, shape=tuple(shape), chunks=tuple(chunks),
                      dtype=np.dtype(dtype), compressors=None, fill_value=fill_value, overwrite=overwrite)
    return location


def create_raw_array(location, shape, dtype, chunks, *, fill_value=0, attributes=None, overwrite=False) -> str:
    """Create an empty uncompressed zarr v3 array on a local disk by writing its ``zarr.json`` (the
    layout :class:`RawChunks` reads and writes); returns ``location``.

    The metadata is the zarr v3 specification's, the same zarr itself writes for these arguments with
    ``compressors=None`` (tested), written to a temporary file that is renamed into place, so a
    reader never sees part of it. ``zarr.create_array`` costs about twenty times as much, most of it
    in zarr's event loop, and a task creates many of these. Booleans,
    integers and floats only, in this machine's byte order (little-endian, as zarr writes them)."""
    store, path = location if isinstance(location, tuple) else (location, "")
    dtype = np.dtype(dtype)
    if dtype.kind not in _SPEC_DTYPES or "://" in str(store) or sys.byteorder != "little":
        raise ValueError(f"create_raw_array: a local array of booleans, integers or floats; got {dtype} at {store}")
    shape = tuple(int(s) for s in shape)
    chunks = tuple(int(c) for c in chunks)
    if len(chunks) != len(shape) or any(c < 1 for c in chunks):
        raise ValueError(f"create_raw_array: chunks {chunks} do not fit shape {shape}")
    name = "bool" if dtype.kind == "b" else f"{_SPEC_DTYPES[dtype.kind]}{8 * dtype.itemsize}"
    codec = {"name": "bytes"} if dtype.itemsize == 1 else {"name": "bytes", "configuration": {"endian": "little"}}
    meta = {"shape": list(shape), "data_type": name,
            "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
            "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
            "fill_value": _spec_fill(dtype, fill_value), "codecs": [codec], "attributes": dict(attributes or {}),
            "zarr_format": 3, "node_type": "array", "storage_transformers": []}
    root = Path(store, path)
    if root.joinpath("zarr.json").exists() or (root.exists() and any(root.iterdir())):
        if not overwrite:
            raise FileExistsError(f"create_raw_array: {root} already holds an array or files")
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".zarr.json.{uuid.uuid4().hex[:12]}.part"
    tmp.write_text(json.dumps(meta, indent=2))
    os.replace(tmp, root / "zarr.json")
    return location


def read_block(location: str, start: int, stop: int) -> np.ndarray:
    """Rows ``start:stop`` along the first axis of the array at ``location``.

    Rows of an uncompressed array on a local disk that lie in one chunk (the stored frames, read a
    chunk per task) are read from the chunk file itself (:class:`RawChunks`): with direct I/O for
    an array created with ``direct_io=True``, else mapped copy-on-write from the page cache.
    """
    arr = open_array(location, "r")
    raw = RawChunks.of(arr)
    view = None if raw is None else raw.read_rows(start, stop)
    return arr[start:stop] if view is None else view


def iter_row_blocks(location: str, start: int, stop: int, block: int):
    """Rows ``start:stop`` in blocks of ``block`` rows (:func:`read_block` each), the next block read
    by a second thread while the caller works on this one: a direct-I/O read waits on the disk,
    not the CPU, so a task that walks several chunks never stops for a read."""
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


def raw_rows(arr):
    """The :class:`RawChunks` of the open array ``arr`` when its chunks are raw files that span every
    axis but the first (a chunk is a run of whole rows), else None."""
    raw = RawChunks.of(arr)
    return raw if raw is not None and tuple(arr.chunks[1:]) == tuple(arr.shape[1:]) else None


def _raw_pieces(raw, start, stop):
    """Rows ``start:stop`` (0 <= start) of a :func:`raw_rows` array, one piece per chunk, or None where
    a chunk is missing (zarr's fill value) or the range is empty."""
    c0, start, stop = raw.chunks[0], int(start), min(int(stop), raw.shape[0])
    if stop <= start:
        return None
    starts = [start, *range((start // c0 + 1) * c0, stop, c0)]  # one per chunk
    pieces = [raw.read_rows(a, min(stop, (a // c0 + 1) * c0)) for a in starts]
    return None if any(p is None for p in pieces) else pieces


def row_pieces(arr, start: int, stop: int) -> list:
    """Rows ``start:stop`` of the open array ``arr`` as consecutive pieces, one per chunk, for a
    caller that copies them on (a distance tile centres its rows as it copies): an uncompressed
    array's pieces are its chunk files mapped or read directly (:class:`RawChunks`), without
    zarr's copies; any other array gives one zarr read."""
    raw = raw_rows(arr) if start >= 0 else None
    pieces = None if raw is None else _raw_pieces(raw, start, stop)
    return [arr[start:stop]] if pieces is None else pieces


def chunk_views(arr) -> list | None:
    """Every chunk of the open array ``arr`` as a view of its rows (a mapped chunk file, paged in only
    where read; a direct-I/O array's chunks are read whole instead), or None unless it is a
    :func:`raw_rows` array with every chunk written: rows in any order are then gathered without zarr."""
    raw = raw_rows(arr)
    return None if raw is None else _raw_pieces(raw, 0, arr.shape[0])


def write_chunk(arr, coords, data) -> None:
    """Write ``data`` as the chunk at block coordinates ``coords`` of the open array ``arr`` (an
    edge chunk's data may be smaller): the chunk file itself for an uncompressed local array
    (:meth:`RawChunks.write_chunk`), else through zarr."""
    raw = RawChunks.of(arr)
    if raw is not None:
        raw.write_chunk(tuple(coords), data)
        return
    sel = tuple(slice(c * k, c * k + s) for c, k, s in zip(coords, arr.chunks, np.shape(data)))
    arr[sel] = data


def read_rows(location: str, rows, band=None) -> np.ndarray:
    """The rows ``rows`` (sorted frame numbers) of the array at ``location``, one read per chunk
    through zarr, or one read per row of a raw array (:class:`RawChunks`), so a few rows out of
    many chunks never cost whole chunks. ``band`` = (b0, b1): only ``[b0:b1]`` of each row's first
    axis (a band of a frame's image rows, one contiguous read of a raw array)."""
    rows = [int(r) for r in rows]
    arr = open_array(location, "r")
    sel = () if band is None else (slice(int(band[0]), int(band[1])),)
    empty = np.empty((0, *arr.shape[1:]), arr.dtype)[(slice(None), *sel)]
    raw = RawChunks.of(arr)
    if raw is not None:
        got = [raw.read_rows(r, r + 1, band=band) for r in rows]
        if all(g is not None for g in got):
            return np.concatenate(got) if got else empty
    out, c = [], arr.chunks[0]
    for c0 in sorted({r // c * c for r in rows}):
        part = [r - c0 for r in rows if c0 <= r < c0 + c]
        out.append(arr[(slice(c0, min(arr.shape[0], c0 + c)), *sel)][part])
    return np.concatenate(out) if out else empty


_ALIGN = 4096  # direct I/O: buffer address, file offset and length in multiples of this
_O_DIRECT = getattr(os, "O_DIRECT", 0)
DIRECT_IO_ATTR = "fishflow_direct_io"


def aligned_empty(shape, dtype=np.uint8) -> np.ndarray:
    """``np.empty`` whose data starts on a 4 KiB boundary (a direct-I/O buffer)."""
    shape = (shape,) if np.isscalar(shape) else tuple(shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + _ALIGN, np.uint8)
    off = (-raw.ctypes.data) % _ALIGN
    return raw[off:off + nbytes].view(dtype).reshape(shape)


class RawChunks:
    """The chunk files of a zarr v3 array stored as plain bytes on a local disk, read and written
    without zarr's codec pipeline.

    Only where the layout makes a chunk file exactly its chunk's bytes in C order: a local store,
    one ``bytes`` codec in native order (no compression, no sharding) and the default ``c/i/j/..``
    chunk keys; zarr stores edge chunks whole, padded with the fill value, and so does this.
    A chunk is written to a new file that is renamed into place (as zarr does), so a chunk being
    read is never rewritten under its reader. Arrays created with ``direct_io=True``
    (:meth:`Staging.create_array`) are written and read with ``O_DIRECT`` where the file
    system allows it: frames streamed in and read once per task skip the page cache, whose
    first touch of fresh memory costs more than the disk write itself on a virtual machine
    (measured on the 2-core development VM: 0.48-0.69 GB/s buffered against 1.40-2.16 GB/s direct
    writes of the 3.85 GiB of a 4480-frame clip, 3.4-4.0 GB/s direct reads of its chunks).
    """

    def __init__(self, arr, root):
        self.root, self.shape, self.chunks = root, tuple(arr.shape), tuple(arr.chunks)
        self.dtype = np.dtype(arr.dtype)
        self.fill = arr.metadata.fill_value
        self.direct = bool(_O_DIRECT) and bool(arr.attrs.get(DIRECT_IO_ATTR, False))
        self.chunk_bytes = self.dtype.itemsize * int(np.prod(self.chunks, dtype=np.int64))
        self.row_bytes = self.chunk_bytes // max(1, self.chunks[0])

    @classmethod
    def of(cls, arr):
        """The raw view of ``arr``, or None when its chunks are not plain files of plain bytes (or the
        store's own I/O is turned off: ``FISHFLOW_STORE_IO=zarr``)."""
        if not _OWN_IO:
            return None
        from zarr.codecs import BytesCodec
        from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding
        from zarr.storage import LocalStore

        md = arr.metadata
        if (not isinstance(arr.store, LocalStore) or md.zarr_format != 3 or arr.ndim == 0
                or not isinstance(md.chunk_key_encoding, DefaultChunkKeyEncoding)
                or md.chunk_key_encoding.separator != "/" or len(md.codecs) != 1
                or not isinstance(md.codecs[0], BytesCodec)):
            return None
        dtype = np.dtype(arr.dtype)
        endian = md.codecs[0].endian
        if dtype.kind not in "biuf" or (dtype.itemsize > 1 and endian is not None
                                        and endian.value != sys.byteorder):
            return None
        return cls(arr, Path(arr.store.root, arr.path))

    def path(self, coords) -> Path:
        return self.root.joinpath("c", *(str(int(c)) for c in coords))

    # -- reading ------------------------------------------------------------------------------
    def read_rows(self, start, stop, band=None):
        """Rows ``start:stop`` if they lie in one chunk that spans every other axis, else None;
        ``band`` = (b0, b1): of one row (``stop == start + 1``), only ``[b0:b1]`` of its first axis."""
        c0 = self.chunks[0]
        if start < 0 or stop < 0 or self.chunk_bytes == 0:
            return None  # numpy's negative indices, and empty chunks: zarr's own reading
        start, stop = int(start), min(int(stop), self.shape[0])
        if stop <= start or self.chunks[1:] != self.shape[1:] or start // c0 != (stop - 1) // c0:
            return None
        c = start // c0
        offset, nbytes, shape = (start - c * c0) * self.row_bytes, (stop - start) * self.row_bytes, self.shape[1:]
        if band is not None:
            b0, b1 = int(band[0]), int(band[1])
            if stop != start + 1 or len(self.shape) < 2 or b0 < 0 or b1 < 0:
                return None  # numpy's negative indices: zarr's own reading
            b1 = min(self.shape[1], b1)
            if b1 < b0:
                return None
            line = self.row_bytes // max(1, self.shape[1])
            offset, nbytes, shape = offset + b0 * line, (b1 - b0) * line, (b1 - b0, *self.shape[2:])
        data = self._read(self.path((c,) + (0,) * (len(self.shape) - 1)), offset, nbytes)
        return None if data is None else data.view(self.dtype).reshape(stop - start, *shape)

    def _read(self, path, offset, nbytes):
        try:
            if os.stat(path).st_size != self.chunk_bytes:
                return None
        except FileNotFoundError:
            return None  # never written: zarr gives the fill value
        if self.direct:
            got = self._read_direct(path, offset, nbytes)
            if got is not None:
                return got
        with open(path, "rb") as f:
            # copy-on-write: the array is writable like any other read; a write never reaches the file
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
        return np.frombuffer(mm, np.uint8, count=nbytes, offset=offset)

    @staticmethod
    def _read_direct(path, offset, nbytes):
        a0 = offset // _ALIGN * _ALIGN
        a1 = -(-(offset + nbytes) // _ALIGN) * _ALIGN
        try:
            fd = os.open(path, os.O_RDONLY | _O_DIRECT)
        except OSError:
            return None  # this file system has no direct I/O: read through the page cache
        try:
            buf = aligned_empty(a1 - a0)
            done, need = 0, offset + nbytes - a0
            while done < need:
                n = os.preadv(fd, [memoryview(buf)[done:]], a0 + done)
                if n <= 0:
                    return None
                done += n
            return buf[offset - a0:offset - a0 + nbytes]
        except OSError:
            return None
        finally:
            os.close(fd)

    # -- writing ------------------------------------------------------------------------------
    def write_rows(self, start, data) -> bool:
        """Write rows ``start:start+len(data)`` as whole chunks; False (nothing written) unless they
        start a chunk, span every other axis and end on a chunk boundary or the array's end."""
        c0 = self.chunks[0]
        data = np.asarray(data)
        stop = start + len(data)
        if (start < 0 or self.chunk_bytes == 0 or start % c0 or self.chunks[1:] != self.shape[1:]
                or data.shape[1:] != self.shape[1:]
                or (stop % c0 and stop != self.shape[0]) or stop > self.shape[0] or data.dtype != self.dtype):
            return False
        tail = (0,) * (len(self.shape) - 1)
        for r in range(start, stop, c0):
            self.write_chunk((r // c0,) + tail, data[r - start:r - start + c0])
        return True

    def write_chunk(self, coords, data):
        """Write the chunk at ``coords``; an edge chunk's ``data`` may be smaller (padded here)."""
        data = np.asarray(data, self.dtype)
        if data.shape != self.chunks or not data.flags.c_contiguous or (self.direct and (
                data.ctypes.data % _ALIGN or self.chunk_bytes % _ALIGN)):
            full = aligned_empty(-(-self.chunk_bytes // _ALIGN) * _ALIGN)
            chunk = full[:self.chunk_bytes].view(self.dtype).reshape(self.chunks)
            if data.shape != self.chunks:
                chunk[...] = self.fill
            chunk[tuple(slice(0, s) for s in data.shape)] = data
            buf = full
        else:
            buf = data.reshape(-1).view(np.uint8)
        path = self.path(coords)
        if not path.parent.is_dir():
            if not self.root.is_dir():  # removed (an aborted attempt): never made again by a late write
                raise FileNotFoundError(errno.ENOENT, "the array was removed while it was being written",
                                        str(self.root))
            path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.part")
        try:
            if not (self.direct and self._write_direct(tmp, buf, self.chunk_bytes)):
                with open(tmp, "wb") as f:
                    f.write(memoryview(buf)[:self.chunk_bytes])
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    @staticmethod
    def _write_direct(path, buf, nbytes) -> bool:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | _O_DIRECT, 0o644)
        except OSError:
            return False  # no direct I/O here: the caller writes through the page cache
        try:
            view, done = memoryview(buf), 0
            while done < len(view):
                n = os.write(fd, view[done:])
                if n <= 0:
                    raise OSError(f"short write to {path}")
                done += n
            if len(view) != nbytes:
                os.ftruncate(fd, nbytes)
            return True
        except OSError as e:
            if e.errno == errno.EINVAL and done == 0:
                return False
            raise
        finally:
            os.close(fd)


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
    arr = open_array(location, "r+")
    raw = RawChunks.of(arr)
    if raw is None or not raw.write_rows(start, data):
        arr[start:start + len(data)] = data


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


