"""The one module that owns the zarr store.

Layout under the store root::

    objects/<task>/<key>/        a committed task output: a zarr group, one member per output,
                                 and the marker ``_fishflow.json`` (written last, before the rename)
    staging/<task>-<key>-<rand>/  an output being written (owner host and pid in _owner.json, there from
                                 the folder's first moment on); never read
    quarantine/<task>-<key>-<rand>/  a committed output found damaged (files missing, marker unreadable),
                                 set aside by the run that found it, which recomputes it; removed by gc
    refs/<task>.json             what the last run of each flow task used (for ``status``)
    runs/<run>.json              run records; runs/<run>-dask-report.html
    sweeps/<sweep>.csv           sweep metric tables

An output is committed atomically: every chunk write finishes, the driver writes the marker, and the
staging folder is renamed into ``objects/``. Only the driver writes metadata; dask tasks receive store
*locations* (paths or URLs) and write chunk-aligned blocks with :func:`write_block`.

A store at an fsspec URL (``s3://bucket/store``; :func:`open_store`) has no atomic rename, so each
attempt writes straight into its own folder and the marker, one object written last, commits it::

    objects/<task>/<key>/<attempt>/     attempt = <time ns, hex>-<rand>; ``_owner.json`` first,
                                        the outputs, then ``_fishflow.json``
    refs/, runs/, sweeps/               as above, each file written whole (object puts are atomic)

An attempt without the marker is never read; the earliest committed attempt of a key is the output
(two runs racing on one key write identical data, and ``gc`` drops the later copy).
"""
from __future__ import annotations

import contextlib
import copy
import errno
import json
import mmap
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import fsspec.config  # zarr imports fsspec anyway
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from ..errors import FishflowError, short

__all__ = ["Store", "RemoteStore", "open_store", "Staging", "Committed", "open_array", "read_block", "read_rows",
           "iter_row_blocks", "write_behind", "aligned_empty", "RawChunks", "raw_rows", "row_pieces", "chunk_views",
           "write_chunk", "create_raw_array", "process_start",
           "read_symmetric", "write_block", "local_output", "MARKER"]

MARKER = "_fishflow.json"
OWNER = "_owner.json"
SUBFOLDERS = ("objects", "staging", "quarantine", "refs", "runs", "sweeps", "gc", "readers")
FIRST = "_first.json"  # in a URL store's key folder: which attempt committed first
_ATTEMPT = re.compile(r"^[0-9a-f]{16}-[0-9a-f]{8}$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_KEY = re.compile(r"^[0-9a-f]{8,64}$")
# lz4 at level 1. Measured on this project's arrays: byte shuffle encodes labels and masks 2-4x faster
# than bit shuffle at the same ratio, but float arrays 3x slower, so floats keep bit shuffle. Items of one
# or two bytes (masks, frames, blob labels) skip the shuffle: a segment run's uint16 labels, mostly zeros,
# wrote at 0.19-0.25 ms per 640x480 frame without it against 0.32-0.34 with it, read at 0.27-0.32 against
# 0.34-0.35, at the same size (105 against 103 kB per 32 frames); wider integers (table columns) keep it.
_COMPRESS_FLOAT = BloscCodec(cname="lz4", clevel=1, shuffle="bitshuffle")
_COMPRESS_NARROW = BloscCodec(cname="lz4", clevel=1, shuffle="noshuffle")
_COMPRESS_OTHER = BloscCodec(cname="lz4", clevel=1, shuffle="shuffle")
# Every chunk is written, empty or not: zarr's emptiness check cost 5-12x the write itself (measured), and
# completeness never rests on chunk counts anyway (the marker says what finished).
_ARRAY_CONFIG = {"write_empty_chunks": True}

# s3fs asks for an object's size (a HEAD) before every whole-object read, to split reads bigger than its
# block size (50 MiB) over max_concurrency ranged GETs: for a store's objects (metadata, table columns,
# chunks of a few MB) that doubled the requests. One GET each: a 64-frame flow to S3 (moto) made 670
# requests instead of 1046 and took 4.7-4.9 s instead of 6.8 s. An fsspec config of the user's (FSSPEC_S3
# or fsspec's config files) that sets max_concurrency wins; this module runs in every worker too. The
# setting is s3fs's, for the whole process: a file over 50 MiB that s3fs uploads or downloads whole (an
# mp4 that local_output uploads, say) also goes one part at a time.
fsspec.config.conf.setdefault("s3", {}).setdefault("max_concurrency", 1)


def _compressor(dtype):
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return _COMPRESS_FLOAT
    return _COMPRESS_NARROW if dtype.itemsize <= 2 else _COMPRESS_OTHER


def _safe(name: str, what="name") -> str:
    if not _NAME.fullmatch(str(name)):
        raise FishflowError(f"invalid store {what} {name!r}: use letters, digits and '_'")
    return name


# run ids, report and sweep names, file names under runs/ and sweeps/: never '/', never a leading '.'
_FILE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def _valid_rel(rel: str) -> bool:
    sub, _, name = str(rel).partition("/")
    return sub in ("runs", "sweeps", "gc", "readers") and bool(_FILE_NAME.fullmatch(name))


def _check_rel(rel: str) -> str:
    """A file beside the objects: ``runs/``, ``sweeps/``, ``gc/`` or ``readers/<name>``, never a path out
    of the store."""
    if not _valid_rel(rel):
        raise FishflowError(f"invalid store file {rel!r}: use runs/, sweeps/, gc/ or readers/<name>")
    return rel


def _check_report(name: str) -> str:
    if not _FILE_NAME.fullmatch(str(name)):
        raise FishflowError(f"invalid report name {name!r}: use letters, digits, '_', '-' and '.'")
    return name


def _check_key(key: str) -> str:
    if not _KEY.fullmatch(str(key)):
        raise FishflowError(f"invalid store key {key!r}")
    return key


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


def create_raw_array(location, shape, dtype, chunks, *, fill_value=0, attributes=None, overwrite=False) -> str:
    """Create an empty uncompressed zarr v3 array on a local disk by writing its ``zarr.json`` (the
    layout :class:`RawChunks` reads and writes); returns ``location``.

    The metadata is the zarr v3 specification's, the same zarr itself writes for these arguments with
    ``compressors=None`` (tested), written to a temporary file that is renamed into place, so a
    reader never sees part of it. ``zarr.create_array`` took 1.7-2.3 ms for this on the 2-core
    development VM, most of it in zarr's event loop; writing the file takes about 0.1 ms. Booleans,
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
        """The raw view of ``arr``, or None when its chunks are not plain files of plain bytes."""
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


def _pid_alive(pid: int, start=None) -> bool:
    """Whether process ``pid`` of this host is alive; with ``start`` (its start time as
    :func:`process_start` gave it), a process under that pid that started at another time is another
    one, given the pid after the one asked about was gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if start is not None:
        now = _start_ticks(pid)
        if now is not None and now != start:
            return False
    return True


def _start_ticks(pid: int) -> int | None:
    """When process ``pid`` started, in clock ticks since boot (/proc's field 22, which no clock change
    moves); None where there is no /proc."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def process_start() -> int | None:
    """This process's start (see :func:`_start_ticks`), for records that say which process they are
    of: with the pid, it tells a dead process from a later one given its pid."""
    return _start_ticks(os.getpid())


# A running attempt rewrites its owner file every HEARTBEAT seconds. An uncommitted attempt whose owner
# ran on another host (so its pid cannot be checked) and has not beaten for STALE_AFTER seconds belongs
# to a run that died: clean_staging removes it. STALE_AFTER allows for clocks a few minutes apart.
HEARTBEAT = 60.0
STALE_AFTER = 900.0


def _owner_record(started):
    return json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "pid_start": process_start(),
                       "started": started, "alive": time.time()})


def _is_dead(owner, host) -> bool:
    """Whether the run that owns an uncommitted attempt is gone (``owner`` None: debris)."""
    if not isinstance(owner, dict):
        return True
    try:
        if owner.get("host") == host:
            return not _pid_alive(int(owner["pid"]), owner.get("pid_start"))
        alive = owner.get("alive")  # owners written before heartbeats existed have none: kept
        return alive is not None and time.time() - float(alive) > STALE_AFTER
    except (KeyError, TypeError, ValueError):
        return True  # not an owner record fishflow wrote: debris


GC_HEARTBEAT = 10.0  # a gc rewrites its record this often while it deletes
RUN_MAX_AGE = 86400.0  # a "running" record of another host older than this is a run that died


def _in_progress(rec) -> bool:
    """A run (or reader) record with status ``running`` whose process is alive (this host: the same
    process, not a later one with its pid) or that started less than ``RUN_MAX_AGE`` s ago (another
    host)."""
    if not isinstance(rec, dict) or rec.get("status") != "running" or "pid" not in rec:
        return False
    try:
        if rec.get("host") == socket.gethostname():
            return _pid_alive(int(rec["pid"]), rec.get("pid_start"))
        return time.time() - float(rec.get("started", 0)) < RUN_MAX_AGE
    except (TypeError, ValueError):
        return False  # a record that is not one of ours


def _running_keys(records):
    """``(task, key)`` pairs planned by runs still in progress (:func:`_in_progress`)."""
    return {(t["id"], t["key"]) for rec in records if _in_progress(rec) for t in rec.get("tasks", [])}


def _removed_while_written(task_id):
    return FishflowError(f"the output of task '{task_id}' was removed while it was being written (another run "
                         f"took this attempt for dead: no heartbeat for {STALE_AFTER:.0f} s); run again")


class _Heartbeat:
    """Calls ``beat`` every ``every`` seconds (``HEARTBEAT``) in a daemon thread until stopped."""

    def __init__(self, beat, every=None):
        self._stop = threading.Event()
        self._every = HEARTBEAT if every is None else every
        self._thread = threading.Thread(target=self._run, args=(beat,), daemon=True, name="fishflow-heartbeat")
        self._thread.start()

    def _run(self, beat):
        while not self._stop.wait(self._every):
            try:
                beat()
            except Exception:  # noqa: BLE001 - a store that failed: the run itself reports it
                pass

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=30)


class Staging:
    """A task output being written. Driver-side; hands out locations for workers."""

    def __init__(self, store: "Store", task_id: str, key: str):
        self.store, self.task_id, self.key = store, task_id, key
        self.token = uuid.uuid4().hex[:8]  # unique to this attempt (engine: dask key suffix)
        self.path = store.root / "staging" / f"{task_id}-{key}-{self.token}"
        self._started = time.time()
        # born with its owner: the folder and its owner file are made under a hidden name and renamed
        # into place, so a staging folder without an owner is never a live one (clean_staging removes it)
        nascent = self.path.with_name(f".{self.path.name}.new")
        try:
            nascent.mkdir(parents=True)
            (nascent / OWNER).write_text(_owner_record(self._started))
            os.rename(nascent, self.path)
        except BaseException:
            shutil.rmtree(nascent, ignore_errors=True)  # a full disk, say: no debris
            raise
        try:
            self.group = zarr.open_group(str(self.path), mode="a", zarr_format=3)  # "w" would delete the owner
        except BaseException:
            shutil.rmtree(self.path, ignore_errors=True)
            raise
        self._heartbeat = _Heartbeat(self._beat)
        self.kinds: dict[str, str] = {}

    def _beat(self):
        owner = self.path / OWNER
        tmp = self.path / f".{OWNER}.tmp"
        if self.path.is_dir():
            tmp.write_text(_owner_record(self._started))
            os.replace(tmp, owner)

    def _check_owned(self):
        """Refuse to commit an attempt that another run removed as stale while this one was away."""
        if not (self.path / OWNER).exists():
            raise _removed_while_written(self.task_id)

    def location(self, name: str) -> str:
        return str(self.path / _safe(name, "output name"))

    def create_array(self, name, shape, dtype, chunks, *, fill_value=0, compress=True, kind="array",
                     direct_io=False):
        """Create an empty chunked array and return its location for chunk writes.

        ``direct_io`` (uncompressed arrays only): chunk writes and reads of whole chunks or rows
        use ``O_DIRECT`` where the file system has it (:class:`RawChunks`), for big arrays that
        are streamed once and read a chunk per task, such as the stored frames.
        """
        shape = tuple(int(s) for s in shape)
        chunks = tuple(max(1, min(int(c), s if s else 1)) for c, s in zip(chunks, shape))
        loc = self.location(name)
        if not compress and np.dtype(dtype).kind in _SPEC_DTYPES and "://" not in loc:
            # on a local disk (the map's tiles, the frames): the metadata file written here, not by zarr
            create_raw_array(loc, shape, dtype, chunks, fill_value=fill_value,
                             attributes={DIRECT_IO_ATTR: True} if direct_io else None)
            self.kinds[name] = kind
            return loc
        self.group.create_array(_safe(name, "output name"), shape=shape, dtype=dtype, chunks=chunks,
                                fill_value=fill_value, compressors=_compressor(dtype) if compress else None,
                                config=_ARRAY_CONFIG,
                                attributes={DIRECT_IO_ATTR: True} if direct_io and not compress else None)
        self.kinds[name] = kind
        return self.location(name)

    def adopt(self, name, kind="array"):
        """Record an output that a stage adapter created itself at :meth:`location`."""
        self.kinds[_safe(name, "output name")] = kind
        return self.location(name)

    def write_array(self, name, data, *, chunks=None, kind="array", compress=True):
        data = np.asarray(data)
        if chunks is None:
            chunks = data.shape if data.nbytes < 64 << 20 else (max(1, (64 << 20) // max(1, data[0].nbytes)),
                                                               *data.shape[1:])
        loc = self.create_array(name, data.shape, data.dtype, chunks or data.shape, kind=kind, compress=compress)
        if data.size:
            open_array(loc, "r+")[...] = data
        return loc

    def write_table(self, name, table: dict):
        """A table as a zarr group of 1-D columns; strings as utf-8 byte matrices."""
        lengths = {k: len(v) for k, v in table.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"table {name}: columns differ in length {lengths}")
        g = self.group.create_group(_safe(name, "output name"))
        strings = []
        for col, values in table.items():
            _safe(col, "column name")
            values = np.asarray(values)
            if values.dtype.kind in "US" or values.dtype == object:
                enc = [str(v).encode() for v in values]
                width = max([len(e) for e in enc] + [1])
                values = np.zeros((len(enc), width), np.uint8)
                for i, e in enumerate(enc):
                    values[i, :len(e)] = np.frombuffer(e, np.uint8)
                strings.append(col)
            g.create_array(col, shape=values.shape, dtype=values.dtype, chunks=values.shape or (1,),
                           compressors=_compressor(values.dtype))
            if values.size:
                g[col][...] = values
        g.attrs.update({"columns": list(table), "strings": strings})
        self.kinds[name] = "table"

    def write_arrays(self, name, arrays: dict):
        """Named arrays of any shapes as one zarr group (e.g. model weights): no pickles."""
        g = self.group.create_group(_safe(name, "output name"))
        for k, v in arrays.items():
            v = np.asarray(v)
            g.create_array(_safe(k, "array name"), shape=v.shape, dtype=v.dtype,
                           chunks=tuple(max(1, s) for s in v.shape), compressors=None)
            if v.size:
                g[k][...] = v
        g.attrs["names"] = list(arrays)
        self.kinds[name] = "arrays"

    def file(self, name, kind) -> str:
        """Path of a file output (e.g. ``mp4``) for a writer to fill in place; registered as ``kind``."""
        self.kinds[_safe(name, "output name")] = kind
        return str(self.path / f"{name}.{kind}")

    def write_bytes(self, name, data: bytes, kind="png"):
        (self.path / f"{_safe(name, 'output name')}.{kind}").write_bytes(data)
        self.kinds[name] = kind

    def write_json(self, name, obj):
        self.write_bytes(name, _dumps(obj).encode(), kind="json")

    def commit(self, meta: dict) -> "Committed":
        """Write the marker last, then move the folder into place atomically."""
        self._heartbeat.stop()
        self._check_owned()
        meta = dict(meta, task=self.task_id, key=self.key, outputs=self.kinds, committed=time.time())
        _remove_partial_writes(self.path)
        (self.path / MARKER).write_text(_dumps(meta))
        final = self.store.object_path(self.task_id, self.key)
        final.parent.mkdir(parents=True, exist_ok=True)
        for again in (False, True):
            try:
                os.rename(self.path, final)
                return Committed(final)
            except OSError:
                # another run committed the same key first, or a damaged object is in the way:
                # committed() sets that aside (quarantine/), and the rename is tried once more
                there = self.store.committed(self.task_id, self.key)
                if there is not None:
                    shutil.rmtree(self.path, ignore_errors=True)
                    return there
                if again:
                    raise

    def abort(self):
        self._heartbeat.stop()
        shutil.rmtree(self.path, ignore_errors=True)


def _remove_partial_writes(folder):
    """Remove the temporary files of chunk writes that never finished (a worker killed mid-write, its
    task then rerun elsewhere): ``RawChunks``' ``.<chunk>.<rand>.part`` and zarr's ``*.partial``."""
    for root, _, files in os.walk(folder):
        for f in files:
            if (f.startswith(".") and f.endswith(".part")) or f.endswith(".partial"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, f))


def _dumps(obj) -> str:
    """A store's JSON files (markers, refs, run records): indented, numpy values made plain."""
    return json.dumps(obj, indent=1, default=_jsonable)


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


class Damaged(Exception):
    """A committed output that cannot be what its marker says (internal: the store treats it as absent)."""


def _read_marker(path: Path) -> dict:
    """The marker of the object at ``path``; FileNotFoundError where there is none, :class:`Damaged`
    where it cannot be read as one (truncated, not JSON, not a marker)."""
    try:
        text = (path / MARKER).read_text()
    except (NotADirectoryError, IsADirectoryError):
        raise Damaged("not a folder with a marker") from None
    try:
        meta = json.loads(text)
    except ValueError:
        raise Damaged(f"its marker {MARKER} is unreadable (truncated?)") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("outputs"), dict) or "task" not in meta:
        raise Damaged(f"its marker {MARKER} is not a fishflow marker")
    return meta


def _group_members(group: Path, attr: str):
    """The member names a table or named-arrays group lists in its ``attr``, or None if its metadata
    cannot be read."""
    try:
        names = json.loads((group / "zarr.json").read_text()).get("attributes", {}).get(attr)
    except (OSError, ValueError, AttributeError):
        return None
    return names if isinstance(names, list) else None


def _missing_files(path: Path, outputs: dict) -> str | None:
    """What is missing from the committed object at ``path`` whose marker lists ``outputs`` (name ->
    kind): the first output (a table's column, a named array) whose metadata or file is gone; None
    when everything is there. Chunks are not counted (a gated map skips tiles)."""
    for name, kind in outputs.items():
        if not (isinstance(name, str) and _NAME.fullmatch(name) and isinstance(kind, str)):
            return f"its marker names an output {short(name)} of kind {short(kind)}"
        if kind in ("table", "arrays"):
            members = _group_members(path / name, "columns" if kind == "table" else "names")
            if members is None:
                return f"output '{name}' is missing or its metadata is unreadable"
            gone = next((m for m in members if not (path / name / str(m) / "zarr.json").is_file()), None)
            if gone is not None:
                return f"output '{name}' has lost its {'column' if kind == 'table' else 'array'} '{gone}'"
        elif kind in ("array", "frames", "symmetric"):
            if not (path / name / "zarr.json").is_file():
                return f"output '{name}' is missing"
        elif not (path / f"{name}.{kind}").is_file():
            return f"output '{name}' ({name}.{kind}) is missing"
    return None


class Committed:
    """A committed task output, read-only."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.meta = _read_marker(self.path)

    def missing(self) -> str | None:
        """What is missing from this output's files (see :func:`_missing_files`), or None."""
        return _missing_files(self.path, self.meta["outputs"])

    def kind(self, name):
        try:
            return self.meta["outputs"][name]
        except KeyError:
            raise FishflowError(f"task '{self.meta['task']}' has no stored output '{name}'") from None

    def location(self, name) -> str:
        return str(self.path / _safe(name, "output name"))

    def array(self, name):
        return open_array(self.location(name), "r")

    def table(self, name) -> dict:
        g = zarr.open_group(self.location(name), mode="r", zarr_format=3, use_consolidated=False)
        strings = set(g.attrs.get("strings", []))
        out = {}
        for col in g.attrs["columns"]:
            v = g[col][...]
            if col in strings:
                v = np.array([bytes(r).rstrip(b"\0").decode() for r in v], dtype=object)
            out[col] = v
        return out

    def arrays(self, name) -> dict:
        g = zarr.open_group(self.location(name), mode="r", zarr_format=3, use_consolidated=False)
        out = {}
        for k in g.attrs.get("names", []):
            try:
                out[k] = np.asarray(g[k][...])
            except Exception as e:  # a damaged entry must not pass for data
                raise FishflowError(f"stored array '{name}/{k}' in {self.path} cannot be read: "
                                    f"{type(e).__name__}") from None
        return out

    def bytes(self, name) -> bytes:
        return (self.path / f"{_safe(name, 'output name')}.{self.kind(name)}").read_bytes()

    def json(self, name):
        return json.loads(self.bytes(name))

    def load(self, name):
        kind = self.kind(name)
        if kind == "table":
            return self.table(name)
        if kind in ("array", "frames"):
            return self.array(name)
        if kind == "symmetric":
            return read_symmetric(self.array(name))
        if kind == "json":
            return self.json(name)
        if kind == "arrays":
            return self.arrays(name)
        return self.bytes(name)


class Store:
    """A fishflow store at a local path (or ``file://`` URL) that every dask worker can reach."""

    def __init__(self, root, mode="w"):
        """``mode``: ``w`` creates the store if need be (and checks it can be written); ``r`` only reads
        (a store that is not there reads as empty and is not created); ``a`` needs an existing store and
        checks it can be written; ``e`` needs an existing store and writes nothing here (commands that
        only read outputs: a store this user may only read still serves them)."""
        root = str(root)
        if root.startswith("file://"):
            root = root[len("file://"):]
        elif "://" in root:
            raise FishflowError(f"store {root!r}: only local or shared-filesystem paths (or file:// URLs) "
                                "are supported")
        self.root = Path(root).resolve()
        self.url_root = str(self.root)
        if self.root.exists() and not self.root.is_dir():
            raise FishflowError(f"store {self.root} is a file, not a store folder: give --store a folder (new or "
                                "a fishflow store)")
        if mode in ("a", "e") and not (self.root / "objects").is_dir():
            raise FishflowError(f"no fishflow store at {self.root}: run 'fishflow run' first (or give --store)")
        self.mode = mode
        self._damaged: dict = {}  # (task, key) -> why its committed output was found damaged
        self._bad_refs: set = set()  # tasks whose ref could not be read
        if mode in ("r", "e"):
            return
        try:
            for sub in SUBFOLDERS:
                (self.root / sub).mkdir(parents=True, exist_ok=True)
                probe = self.root / sub / f".probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
                probe.write_text("ok")
                probe.unlink()
        except OSError as e:
            where = f" ({e.filename})" if e.filename else ""
            raise FishflowError(f"store {self.root} is not writable: {e.strerror}{where}") from None

    # -- objects
    def object_path(self, task_id, key) -> Path:
        p = self.root / "objects" / _safe(task_id, "task id") / _check_key(key)
        if self.root not in p.resolve().parents:
            raise FishflowError(f"store key {task_id}/{key} escapes the store {self.root} (a symbolic link "
                                f"out of it; 'fishflow run' removes such links from objects/, never their targets)")
        return p

    def where(self, task_id, key) -> str:
        """Where the output of ``task_id`` at ``key`` lives, for a message."""
        return str(self.object_path(task_id, key))

    def committed(self, task_id, key) -> Committed | None:
        """The committed output, or None: never committed, taken out by gc, or damaged (files missing, an
        unreadable marker: :meth:`damage` says why). A store opened to write sets a damaged output
        aside in ``quarantine/``, so that the run recomputes it; commands that only read leave it."""
        p = self.object_path(task_id, key)
        for _ in range(2):  # twice: gc may take an object out, and a run commit it anew, while it is checked
            try:
                c = Committed(p)
                why = c.missing()
            except FileNotFoundError:  # never committed, or just taken out by gc
                return None
            except Damaged as e:
                why = str(e)
            if why is None:
                return c
        if not os.path.lexists(p):
            return None  # taken out (by gc) while it was being checked: absent, not damaged
        self._damaged[task_id, key] = why
        if self.mode in ("w", "a"):
            self._quarantine(task_id, key, p)
        return None

    def damage(self, task_id, key) -> str | None:
        """Why the committed output of ``task_id`` at ``key`` was found damaged by this store handle, or
        None."""
        return getattr(self, "_damaged", {}).get((task_id, key))

    def _quarantine(self, task_id, key, p: Path):
        """Move a damaged object out of ``objects/`` into ``quarantine/`` (atomically: a reader finds it
        whole or absent), where gc removes it."""
        dest = self.root / "quarantine" / f"{task_id}-{key}-{uuid.uuid4().hex[:8]}"
        try:
            dest.parent.mkdir(exist_ok=True)
            os.rename(p, dest)
        except FileNotFoundError:
            pass  # another run set it aside first

    def staging(self, task_id, key) -> Staging:
        return Staging(self, _safe(task_id, "task id"), _check_key(key))

    def clean_staging(self, keys=None) -> list[str]:
        """Remove staging folders of runs that are no longer alive, and uncommitted objects.

        ``keys`` (``(task_id, key)`` pairs) is accepted for the URL store's sake; the local
        staging folder is one listing, so all of it is checked.

        A run is gone when its process on this host is dead, or, for a run on another host sharing
        the store, when its heartbeat (the owner file, rewritten every ``HEARTBEAT`` s) is older
        than ``STALE_AFTER`` s."""
        removed = []
        host = socket.gethostname()
        for e in self._entries("staging"):
            p = Path(e.path)
            if e.is_symlink():  # never a staging folder: the link goes, never what it points to
                self._remove_tree(p)
                removed.append(p.name)
                continue
            if not e.is_dir(follow_symlinks=False):
                continue
            try:
                owner = json.loads((p / OWNER).read_text())
            except (OSError, ValueError):
                # a staging folder has its owner from its first moment on (Staging): one without is
                # debris (a late worker write after an abort, a gc that died); only one still being
                # born (.<name>.new) may be ownerless this instant, and is judged by its age
                owner = None
                if e.name.startswith(".") and time.time() - e.stat(follow_symlinks=False).st_mtime < 3600:
                    continue
            if not isinstance(owner, dict) or _is_dead(owner, host):
                self._remove_tree(p)
                removed.append(p.name)
        for tdir in self._entries("objects"):
            if tdir.is_symlink():
                self._remove_tree(Path(tdir.path))
                removed.append(f"{tdir.name} (a symbolic link; what it points to is left alone)")
                continue
            for e in self._entries(f"objects/{tdir.name}") if tdir.is_dir(follow_symlinks=False) else ():
                p = Path(e.path)
                if e.is_symlink():
                    self._remove_tree(p)
                    removed.append(f"{tdir.name}/{e.name} (a symbolic link; what it points to is left alone)")
                elif not os.path.lexists(p / MARKER):
                    self._delete(p)
                    removed.append(f"{tdir.name}/{e.name}")
        return removed

    # -- deleting, only ever inside the store
    def _inside(self, path) -> bool:
        """Whether ``path``, its last part not followed if a link, lies in the store (every folder above
        it resolved)."""
        parent = os.path.realpath(os.path.dirname(os.path.abspath(path)))
        return parent == str(self.root) or parent.startswith(str(self.root) + os.sep)

    def _entries(self, rel: str) -> list:
        """The entries (``os.DirEntry``, name order) of the store's folder ``rel``, which must be a real
        folder inside the store (FishflowError otherwise: a link out of the store is never walked)."""
        folder = self.root / rel
        real = os.path.realpath(folder)
        if real != str(folder):
            raise FishflowError(f"{folder} leads out of the store {self.root} (to {real}): fishflow deletes only "
                                f"inside the store; remove that link by hand")
        try:
            with os.scandir(folder) as it:
                return sorted(it, key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            return []

    def _remove_tree(self, p: Path):
        """Delete ``p``: a link itself (never what it points to), or a folder and everything in it
        (links inside it removed as links: ``shutil.rmtree`` does not follow them); refused (nothing
        deleted) unless ``p`` lies in the store."""
        if not self._inside(p):
            raise FishflowError(f"refusing to delete {p}: it is not inside the store {self.root}")
        if os.path.islink(p) or os.path.isfile(p):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(p)
            return
        shutil.rmtree(p, ignore_errors=True)

    # -- refs: what each flow task last ran with
    def write_ref(self, task_id, info: dict):
        p = self.root / "refs" / f"{_safe(task_id, 'task id')}.json"
        tmp = p.with_suffix(f".tmp{os.getpid()}-{uuid.uuid4().hex[:6]}")
        tmp.write_text(_dumps(info))
        os.replace(tmp, p)
        self._bad_refs.discard(task_id)

    def read_ref(self, task_id) -> dict | None:
        """What the last run of ``task_id`` used, or None: none recorded, or a ref that cannot be read
        (truncated; :meth:`ref_damaged` then says so, and gc keeps every object of that task)."""
        p = self.root / "refs" / f"{_safe(task_id, 'task id')}.json"
        try:
            ref = json.loads(p.read_text())
        except FileNotFoundError:
            return None
        except (ValueError, IsADirectoryError):
            ref = None
        if not isinstance(ref, dict):
            self._bad_refs.add(task_id)
            return None
        return ref

    def ref_damaged(self, task_id) -> bool:
        """Whether :meth:`read_ref` found the ref of ``task_id`` unreadable."""
        return task_id in getattr(self, "_bad_refs", ())

    # -- small files beside the objects (sweep tables): written whole, atomically
    def put_text(self, rel: str, text: str) -> str:
        """Write ``text`` to ``<root>/<rel>`` (``rel`` like ``sweeps/<id>.csv``); returns where it went."""
        p = self._rel(rel)
        tmp = p.with_name(f".{p.name}.tmp{uuid.uuid4().hex[:6]}")
        tmp.write_text(text)
        os.replace(tmp, p)
        return str(p)

    def put_file(self, local: str, rel: str) -> str:
        p = self._rel(rel)
        shutil.copyfile(local, p)
        return str(p)

    def _rel(self, rel: str) -> Path:
        return self.root / _check_rel(rel)

    def file_location(self, rel: str) -> str:
        """Where ``runs/<name>`` or ``sweeps/<name>`` lives (a path here, a URL in a remote store)."""
        return str(self._rel(rel))

    def has_file(self, rel: str) -> bool:
        """Whether ``rel`` is there; a name the store could not hold is simply not there."""
        return _valid_rel(rel) and self._rel(rel).is_file()

    def read_text(self, rel: str) -> str:
        return self._rel(rel).read_text()

    # -- HTML reports: built in a local folder, which for this store is their home
    @contextlib.contextmanager
    def report_dir(self, name: str):
        """A fresh local folder for the report ``reports/<name>/``; in place for a local store."""
        out = self.root / "reports" / _check_report(name)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        yield out

    def report_page(self, name: str):
        return self.root / "reports" / _check_report(name) / "index.html"

    # -- run records
    def new_run_id(self) -> str:
        return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + f"-{os.getpid()}-{uuid.uuid4().hex[:4]}"

    def run_path(self, run_id, suffix=".json") -> Path:
        return self.root / "runs" / f"{run_id}{suffix}"

    def write_run(self, run_id, record: dict):
        self.put_text(f"runs/{run_id}.json", _dumps(record))

    def runs(self) -> list[dict]:
        return self._list_json("runs")

    def mark_dead_runs(self, by: str) -> list[str]:
        """Mark the records of runs that were killed (status ``running``, and no longer in progress: their
        process gone from this host, or another host's run older than ``RUN_MAX_AGE``) as ``dead``;
        ``by`` is the run that found them. Returns their ids."""
        found = []
        for name, rec in self._named_json("runs"):
            if not isinstance(rec, dict) or rec.get("status") != "running" or "pid" not in rec or _in_progress(rec):
                continue
            rec["status"] = "dead"
            rec["error"] = (f"the run's process (pid {rec.get('pid')} on {rec.get('host')}) was gone when run {by} "
                            f"started: it was killed, or its machine stopped")
            self.put_text(f"runs/{name}", _dumps(rec))
            found.append(str(rec.get("run", name[:-len(".json")])))
        return found

    def _list_json(self, sub) -> list[dict]:
        """The JSON records in ``<root>/<sub>/``, in name order; a torn or vanished one is skipped."""
        return [rec for _, rec in self._named_json(sub)]

    def _named_json(self, sub) -> list[tuple[str, object]]:
        """``(file name, record)`` of the JSON records in ``<root>/<sub>/``, in name order; a torn or
        vanished one is skipped."""
        out = []
        for p in sorted((self.root / sub).glob("*.json")):
            try:
                out.append((p.name, json.loads(p.read_text())))
            except (OSError, ValueError):
                continue
        return out

    def remove_file(self, rel: str):
        self._rel(rel).unlink(missing_ok=True)

    # -- gc, and runs or readers that start while it deletes
    @contextlib.contextmanager
    def _gc_intent(self):
        """While gc deletes, its record ``gc/<id>.json`` (host, pid, heartbeat) says so.

        gc writes it before its last read of the run and reader records; a run or reader writes its
        own record before it looks for gc records (:meth:`wait_for_gc`). So either gc sees the run
        and keeps its keys, or the run sees gc and waits until it has finished, before it looks
        anything up."""
        rel, started, stopped = f"gc/{self.new_run_id()}.json", time.time(), threading.Event()

        def beat():
            if not stopped.is_set():
                self.put_text(rel, _owner_record(started))

        beat()
        heartbeat = _Heartbeat(beat, GC_HEARTBEAT)
        try:
            yield
        finally:
            stopped.set()
            heartbeat.stop()
            self.remove_file(rel)

    def gc_in_progress(self) -> list[dict]:
        """Records of the gc runs deleting from this store now. One of this host is alive while its
        process is and its heartbeat is fresh (a reused pid does not keep a dead gc alive); one of
        another host until its heartbeat is ``STALE_AFTER`` s old (clocks differ)."""
        host, now = socket.gethostname(), time.time()
        return [r for r in self._list_json("gc") if isinstance(r, dict) and "pid" in r and not _is_dead(r, host)
                and not (r.get("host") == host and now - float(r.get("alive", 0)) > 6 * GC_HEARTBEAT)]

    def wait_for_gc(self, log=print, timeout=None, poll=0.2):
        """Return once no gc is deleting from this store; a run or reader calls this after writing its
        record, and before it looks up any cached output. It waits as long as the gc lives (``timeout``
        None), and raises after ``timeout`` seconds otherwise."""
        t0, told = time.monotonic(), False
        while busy := self.gc_in_progress():
            who = f"gc (pid {busy[0].get('pid')} on {busy[0].get('host')})"
            if not told:
                log(f"waiting for {who} to finish deleting old entries from {self.url_root}; a gc of "
                    f"another host that stopped is taken for dead {STALE_AFTER:.0f} s after its last "
                    f"heartbeat (if you know it is gone, remove its record in {self.url_root}/gc/)")
                told = True
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise FishflowError(f"a {who} has been deleting from store {self.url_root} for more than "
                                    f"{timeout:.0f} s: run again when it has finished")
            time.sleep(poll)

    def _readers(self) -> list[dict]:
        return self._list_json("readers")

    def _clean_readers(self) -> list[str]:
        """Remove the records of readers whose process is gone (killed before it could remove its own)."""
        gone = [r["run"] for r in self._readers() if r.get("run") and not _in_progress(r)]
        for rid in gone:
            self.remove_file(f"readers/{rid}.json")
        return [f"readers/{rid}.json" for rid in gone]

    @contextlib.contextmanager
    def reading(self, keys, command="read"):
        """For a command that reads committed outputs without running (export, play, report): while
        it reads, its record ``readers/<id>.json`` (like a running run's) makes gc keep ``keys``
        (``(task_id, key)`` pairs); it waits for a gc already deleting before it yields."""
        rid = self.new_run_id()
        rel = f"readers/{rid}.json"
        try:
            self.put_text(rel, _dumps({"run": rid, "command": command, "status": "running",
                                       "host": socket.gethostname(), "pid": os.getpid(),
                                       "pid_start": process_start(), "started": time.time(),
                                       "tasks": [{"id": t, "key": k} for t, k in keys]}))
        except OSError as e:
            # a store this user may only read (permissions, a read-only mount) is still exported from; its
            # gc is someone else's, whom no record of ours could reach anyway
            if not isinstance(e, PermissionError) and e.errno != errno.EROFS:
                raise
            rel = None
        try:
            self.wait_for_gc()
            yield
        finally:
            if rel is not None:
                with contextlib.suppress(OSError):
                    self.remove_file(rel)

    def gc(self, keep_runs: int = 5) -> list[str]:
        """Remove objects that neither the last ``keep_runs`` runs, nor a run still in progress (its
        record is written first with every key it plans), nor the refs refer to (a ref that cannot be
        read keeps every object of its task); and what ``quarantine/`` holds. Links are never
        followed: one in ``objects/`` is removed itself, what it points to is left alone; nothing
        outside the store is deleted."""
        live = self._live_keys(keep_runs)
        doomed = []
        for tdir in self._entries("objects"):
            if tdir.is_symlink() or not tdir.is_dir(follow_symlinks=False):
                continue  # links: clean_staging below removes them, never what they point to
            doomed += [(tdir.name, Path(e.path)) for e in self._entries(f"objects/{tdir.name}")
                       if not e.is_symlink() and not _is_live(live, tdir.name, e.name)]
        removed = []
        with self._gc_intent():
            live |= self._live_keys(keep_runs)  # a run or reader that started (or even finished) meanwhile
            for tid, p in doomed:
                if not _is_live(live, tid, p.name) and self._delete(p):
                    removed.append(f"{tid}/{p.name}")
            for e in self._entries("quarantine"):
                self._remove_tree(Path(e.path))
                removed.append(f"quarantine/{e.name}")
        return removed + self.clean_staging() + self._clean_readers()

    def _live_keys(self, keep_runs) -> set:
        """What gc keeps: the keys of the last ``keep_runs`` runs, of runs still in progress, and of
        each task's ref (its latest result); ``(task, None)`` keeps every key of a task whose ref
        cannot be read."""
        runs = self.runs()
        live = {(t["id"], t["key"]) for rec in (runs[-keep_runs:] if keep_runs > 0 else []) for t in rec.get("tasks", [])}
        live |= _running_keys(runs + self._readers())
        live |= {(tid, ref.get("key") if isinstance(ref, dict) else None) for tid, ref in self._refs()}
        return live

    def _refs(self):
        """``(task, ref)`` for every ref; ref None where it cannot be read."""
        for e in self._entries("refs"):
            if e.name.endswith(".json") and not e.name.startswith("."):
                try:
                    ref = json.loads(Path(e.path).read_text())
                except FileNotFoundError:
                    continue  # replaced this instant by a run writing it
                except (OSError, ValueError):
                    ref = None
                yield e.name[:-len(".json")], ref if isinstance(ref, dict) else None

    def _delete(self, p: Path) -> bool:
        """Take an object out of objects/ atomically (its marker goes with it), then delete it; False if
        it was gone already (another gc). A link is removed itself, never what it points to."""
        if os.path.islink(p):
            self._remove_tree(p)
            return True
        gone = self.root / "staging" / f"gc-{uuid.uuid4().hex[:8]}"
        if not (self._inside(p) and self._inside(gone)):
            raise FishflowError(f"refusing to delete {p}: it is not inside the store {self.root}")
        try:
            os.rename(p, gone)
        except FileNotFoundError:
            return False
        self._remove_tree(gone)
        return True


def _is_live(live: set, task_id, key) -> bool:
    """Whether gc keeps ``task_id``'s ``key`` (``live`` from ``_live_keys``)."""
    return (task_id, key) in live or (task_id, None) in live


# ------------------------------------------------------------------ stores at fsspec URLs
def open_store(root, mode="w") -> "Store":
    """The store at ``root``: a local path or ``file://`` URL (:class:`Store`), or an fsspec URL such as
    ``s3://bucket/store`` that every worker can reach (:class:`RemoteStore`). ``mode`` as for
    :class:`Store` (a URL store has no folders to create)."""
    return RemoteStore(root) if is_url(str(root)) else Store(root, mode)


def _attempt_name() -> str:
    return f"{time.time_ns():016x}-{uuid.uuid4().hex[:8]}"


class _RemoteStaging(Staging):
    """An attempt written in place under ``objects/<task>/<key>/``; the marker written last commits it."""

    def __init__(self, store: "RemoteStore", task_id: str, key: str):
        self.store, self.task_id, self.key = store, task_id, key
        attempt = _attempt_name()
        self.token = attempt.rsplit("-", 1)[1]
        self.path = f"{store.key_dir(task_id, key)}/{attempt}"
        # the owner first: an attempt that has any object has an owner, so one without is debris
        self._started = time.time()
        self._beat()
        # mode "a": "w" would delete the owner again
        self.group = zarr.open_group(store.url(self.path), mode="a", zarr_format=3)
        self.kinds = {}
        self._committed = False
        self._heartbeat = _Heartbeat(self._beat)

    def _beat(self):
        self.store.fs.pipe_file(f"{self.path}/{OWNER}", _owner_record(self._started).encode())

    def _check_owned(self):
        if self.store._read_json(f"{self.path}/{OWNER}") is None:
            raise _removed_while_written(self.task_id)

    def location(self, name: str) -> str:
        return self.store.url(f"{self.path}/{_safe(name, 'output name')}")

    def file(self, name, kind) -> str:
        """URL of a file output; a writer fills it through :func:`local_output`."""
        self.kinds[_safe(name, "output name")] = kind
        return self.store.url(f"{self.path}/{name}.{kind}")

    def write_bytes(self, name, data: bytes, kind="png"):
        self.store.fs.pipe_file(f"{self.path}/{_safe(name, 'output name')}.{kind}", data)
        self.kinds[name] = kind

    def commit(self, meta: dict) -> "Committed":
        self._heartbeat.stop()
        self._check_owned()
        meta = dict(meta, task=self.task_id, key=self.key, outputs=self.kinds, committed=time.time())
        self.store.fs.pipe_file(f"{self.path}/{MARKER}", _dumps(meta).encode())
        self._committed = True
        if self.store._first(self.task_id, self.key) is None:  # never overwrite a claim (where create is
            self.store._claim_first(self.task_id, self.key, self.path)  # not atomic, that would)
        return self.store.committed(self.task_id, self.key)

    def abort(self):
        self._heartbeat.stop()
        if not self._committed:  # once the marker is stored, others may be reading it
            self.store._rm(self.path)


class _RemoteCommitted(Committed):
    def __init__(self, store: "RemoteStore", path: str, meta: dict):
        self.store, self.path, self.meta = store, path, meta

    def location(self, name) -> str:
        return self.store.url(f"{self.path}/{_safe(name, 'output name')}")

    def bytes(self, name) -> bytes:
        return self.store.fs.cat_file(f"{self.path}/{_safe(name, 'output name')}.{self.kind(name)}")


class RemoteStore(Store):
    """A fishflow store at an fsspec URL (``s3://bucket/store``, ``gs://...``) that every worker reaches.

    Credentials and endpoints come from the filesystem's own configuration (for S3: the AWS
    environment variables or config files, ``AWS_ENDPOINT_URL`` for a non-AWS server), so that
    a location is a plain URL any worker can open.
    """

    def __init__(self, url):
        import fsspec

        self.url_root = str(url).rstrip("/")
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url_root)
        except (ImportError, ValueError) as e:
            raise FishflowError(f"store {url!r}: {e}") from None
        self.root = self.root.rstrip("/")
        self._seen: dict = {}
        probe = f"{self.root}/staging/.probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        try:
            self.fs.pipe_file(probe, b"ok")
            self.fs.rm_file(probe)
        except Exception as e:  # the filesystem's own error types: no bucket, no credentials, refused
            raise FishflowError(f"store {url!r} is not writable: {type(e).__name__}: {e}") from None

    def url(self, path: str) -> str:
        return self.fs.unstrip_protocol(path)

    def key_dir(self, task_id, key) -> str:
        return f"{self.root}/objects/{_safe(task_id, 'task id')}/{_check_key(key)}"

    def where(self, task_id, key) -> str:
        return self.url(self.key_dir(task_id, key))

    def _ls(self, path) -> list[str]:
        try:
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False, refresh=True))
        except FileNotFoundError:
            return []

    def _read_json(self, path):
        try:
            return json.loads(self.fs.cat_file(path))
        except (FileNotFoundError, ValueError):  # absent, or a torn write: never read as data
            return None

    def _rm(self, path):
        try:
            self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass

    def _attempts(self, task_id, key):
        """``[(attempt path, marker or None)]`` of a key, in name (start) order."""
        d = self.key_dir(task_id, key)
        return [(f"{d}/{a}", self._read_json(f"{d}/{a}/{MARKER}")) for a in self._ls(d) if _ATTEMPT.fullmatch(a)]

    # The first attempt of a key to commit is its output for every reader. Where the filesystem can
    # create a file only if it is absent (S3's If-None-Match: fsspec mode="create"), the key's FIRST
    # file records which attempt that is: its committer (or, if it died first, the first reader that
    # finds the attempt) creates it, and whoever loses that race reads the winner's. Elsewhere the
    # order comes from the commit times (the server's, then the hosts' clocks).
    def _first(self, task_id, key):
        rec = self._read_json(f"{self.key_dir(task_id, key)}/{FIRST}")
        return rec.get("attempt") if isinstance(rec, dict) else None

    def _claim_first(self, task_id, key, path) -> str | None:
        """Record ``path`` as the key's first committed attempt (callers have found none recorded);
        returns the attempt name recorded (None where the filesystem cannot create exclusively)."""
        name = path.rsplit("/", 1)[1]
        try:
            self.fs.pipe_file(f"{self.key_dir(task_id, key)}/{FIRST}", _dumps({"attempt": name}).encode(),
                              mode="create")
        except FileExistsError:
            pass
        except Exception:  # noqa: BLE001 - no exclusive create here, or a conflict or throttling
            pass           # answer: whatever claim there is now (None: the times decide)
        return self._first(task_id, key)

    def _commit_time(self, path, meta) -> float:
        """When the marker was stored, by the storage server's clock where it tells (S3 LastModified),
        so that hosts with skewed clocks agree; else the committing host's time."""
        try:
            info = self.fs.info(f"{path}/{MARKER}")
        except FileNotFoundError:
            return float("inf")
        for k in ("LastModified", "mtime", "updated", "created"):
            v = info.get(k)
            try:
                if hasattr(v, "timestamp"):
                    return float(int(v.timestamp()))  # whole seconds whatever the backend reports
                if v is not None:
                    return float(v)
            except (TypeError, ValueError):
                continue
        return float(meta.get("committed", 0.0))

    def _committed_attempts(self, task_id, key, attempts=None):
        """``[(path, marker)]`` of the committed attempts of a key (of ``attempts``, its listing, if
        given), the first to commit first."""
        done = [(p, m) for p, m in (self._attempts(task_id, key) if attempts is None else attempts)
                if m is not None]
        if not done:
            return done
        if len(done) > 1:
            # the server's clock may count whole seconds (S3): the committing hosts' clocks break ties
            done.sort(key=lambda pm: (self._commit_time(*pm), float(pm[1].get("committed", 0.0)), pm[0]))
        names = [p.rsplit("/", 1)[1] for p, _ in done]
        first = self._first(task_id, key)
        if first is None:  # none recorded (its committer died first, or an older store): claim it
            first = self._claim_first(task_id, key, done[0][0])
        if first in names:
            done.insert(0, done.pop(names.index(first)))
        elif first is not None:  # claimed after this listing read its marker: read the claimed one
            path = f"{self.key_dir(task_id, key)}/{first}"
            meta = self._read_json(f"{path}/{MARKER}")
            if meta is not None:
                done.insert(0, (path, meta))
            # else: the claimed attempt is gone (a gc that died before removing the claim): times decide
        return done

    def committed(self, task_id, key) -> Committed | None:
        # A committed attempt never changes, so one lookup serves every later call in this process;
        # gc clears it. The first attempt to commit stays the output: a later one never displaces it.
        if (task_id, key) in self._seen:
            return self._seen[task_id, key]
        done = self._committed_attempts(task_id, key)
        if not done:
            return None
        self._seen[task_id, key] = c = _RemoteCommitted(self, *done[0])
        return c

    def staging(self, task_id, key) -> Staging:
        return _RemoteStaging(self, _safe(task_id, "task id"), _check_key(key))

    def _each_key(self):
        for tid in self._ls(f"{self.root}/objects"):
            if _NAME.fullmatch(tid):
                for key in self._ls(f"{self.root}/objects/{tid}"):
                    if _KEY.fullmatch(key):
                        yield tid, key

    def clean_staging(self, keys=None) -> list[str]:
        """Remove attempts without a marker whose run is no longer alive (or that have no owner): a dead
        process on this host, or another host's run whose heartbeat is older than ``STALE_AFTER`` s.

        ``keys`` (``(task_id, key)`` pairs, the ones a run is about to compute) limits the check to
        those keys: one listing each, instead of listing the whole store at every run start (debris
        of other keys is never read, and ``gc`` checks every key). The same listing answers the run's
        cache lookups of those keys: a run calls this after its record is written and any gc has
        finished (:meth:`wait_for_gc`), so what it finds committed stays.
        """
        removed, host = [], socket.gethostname()
        for tid, key in (self._each_key() if keys is None else sorted(set(keys))):
            attempts = self._attempts(tid, key)
            if keys is not None and (done := self._committed_attempts(tid, key, attempts)):
                self._seen.setdefault((tid, key), _RemoteCommitted(self, *done[0]))
            for path, meta in attempts:
                if meta is not None:
                    continue
                owner = self._read_json(f"{path}/{OWNER}")
                if _is_dead(owner, host):
                    self._rm(path)
                    removed.append(f"{tid}/{key}/{path.rsplit('/', 1)[1]}")
        return removed

    def write_ref(self, task_id, info: dict):
        self.fs.pipe_file(f"{self.root}/refs/{_safe(task_id, 'task id')}.json",
                          _dumps(info).encode())

    def read_ref(self, task_id) -> dict | None:
        return self._read_json(f"{self.root}/refs/{_safe(task_id, 'task id')}.json")

    def _refs(self):
        """``(task, ref)`` for every ref; ref None where it cannot be read (gc keeps all of that task)."""
        for name in self._ls(f"{self.root}/refs"):
            if name.endswith(".json"):
                ref = self._read_json(f"{self.root}/refs/{name}")
                yield name[:-len(".json")], ref if isinstance(ref, dict) else None

    def run_path(self, run_id, suffix=".json") -> str:
        return self.url(f"{self.root}/runs/{run_id}{suffix}")

    def _named_json(self, sub) -> list[tuple[str, object]]:
        recs = ((name, self._read_json(f"{self.root}/{sub}/{name}")) for name in self._ls(f"{self.root}/{sub}")
                if name.endswith(".json"))
        return [(name, r) for name, r in recs if r is not None]

    def remove_file(self, rel: str):
        try:
            self.fs.rm_file(self._remote_rel(rel))
        except FileNotFoundError:
            pass

    def put_text(self, rel: str, text: str) -> str:
        p = self._remote_rel(rel)
        self.fs.pipe_file(p, text.encode())
        return self.url(p)

    def put_file(self, local: str, rel: str) -> str:
        p = self._remote_rel(rel)
        self.fs.put_file(local, p)
        return self.url(p)

    def _remote_rel(self, rel: str) -> str:
        return f"{self.root}/{_check_rel(rel)}"

    def file_location(self, rel: str) -> str:
        return self.url(self._remote_rel(rel))

    def has_file(self, rel: str) -> bool:
        return _valid_rel(rel) and self.fs.isfile(self._remote_rel(rel))

    def read_text(self, rel: str) -> str:
        return self.fs.cat_file(self._remote_rel(rel)).decode()

    @contextlib.contextmanager
    def report_dir(self, name: str):
        """A local scratch folder for the report; uploaded to ``reports/<name>/`` (replacing an older
        one) when it is built without error."""
        dest = f"{self.root}/reports/{_check_report(name)}"
        with tempfile.TemporaryDirectory(prefix="fishflow-report-") as tmp:
            yield Path(tmp)
            self._rm(dest)
            for f in sorted(Path(tmp).iterdir()):
                self.fs.put_file(str(f), f"{dest}/{f.name}")

    def report_page(self, name: str) -> str:
        return self.url(f"{self.root}/reports/{_check_report(name)}/index.html")

    def gc(self, keep_runs: int = 5) -> list[str]:
        """Remove objects that neither the last ``keep_runs`` runs, nor a run still in progress (its
        record is written first with every key it plans), nor the refs refer to; and the later copies
        of a key that two racing runs both committed (readers use the first)."""
        live = self._live_keys(keep_runs)
        self._seen.clear()
        doomed = []
        for tid, key in self._each_key():
            committed = [p for p, _ in self._committed_attempts(tid, key)]
            doomed += [(tid, key, path, _is_live(live, tid, key), path == committed[0]) for path in
                       (committed if not _is_live(live, tid, key) else committed[1:])]
        removed = []
        with self._gc_intent():
            live |= self._live_keys(keep_runs)  # a run or reader that started (or even finished) meanwhile
            for tid, key, path, extra_copy, first in doomed:
                if extra_copy or not _is_live(live, tid, key):
                    try:
                        self.fs.rm_file(f"{path}/{MARKER}")  # no longer committed before any data goes
                    except FileNotFoundError:
                        continue  # another gc took it
                    self._rm(path)
                    if first:  # the key's output is gone: the next commit is its first again
                        self._rm(f"{self.key_dir(tid, key)}/{FIRST}")
                    removed.append(f"{tid}/{key}/{path.rsplit('/', 1)[1]}")
        return removed + self.clean_staging() + self._clean_readers()
