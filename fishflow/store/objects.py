"""An output being written (Staging) and a committed one (Committed), and what makes one damaged."""
from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zarr
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync

from ..errors import FishflowError, short
from .arrays import open_array, read_symmetric
from .layout import _ARRAY_CONFIG, _NAME, MARKER, OWNER, _compressor, _dumps, _safe
from .liveness import _Heartbeat, _owner_record, _removed_while_written

if TYPE_CHECKING:
    from .local import Store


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

    def create_array(self, name, shape, dtype, chunks, *, fill_value=0, compress=True, kind="array"):
        """Create an empty chunked array and return its location for chunk writes."""
        shape = tuple(int(s) for s in shape)
        chunks = tuple(max(1, min(int(c), s if s else 1)) for c, s in zip(chunks, shape))
        self.group.create_array(_safe(name, "output name"), shape=shape, dtype=dtype, chunks=chunks,
                                fill_value=fill_value, compressors=_compressor(dtype) if compress else None,
                                config=_ARRAY_CONFIG)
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

    def _put_group(self, name, fill):
        """A group of small arrays made by ``fill(group)`` in memory, then put into the attempt one object
        per key at once: zarr checks each new array's parents where it creates it (four requests an
        array on an object store), and in memory those checks cost nothing."""
        mem = zarr.storage.MemoryStore()
        fill(zarr.open_group(mem, mode="w", zarr_format=3))
        dest = self.group.store_path / _safe(name, "output name")

        async def copy():
            keys = [k async for k in mem.list()]
            bufs = await asyncio.gather(*(mem.get(k, default_buffer_prototype()) for k in keys))
            await asyncio.gather(*((dest / k).set(b) for k, b in zip(keys, bufs)))

        sync(copy())

    def write_table(self, name, table: dict):
        """A table as a zarr group of 1-D columns; strings as utf-8 byte matrices."""
        lengths = {k: len(v) for k, v in table.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"table {name}: columns differ in length {lengths}")
        strings, columns = [], {}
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
            columns[col] = values

        def fill(g):
            for col, values in columns.items():
                a = g.create_array(col, shape=values.shape, dtype=values.dtype, chunks=values.shape or (1,),
                                   compressors=_compressor(values.dtype))
                if values.size:
                    a[...] = values
            g.attrs.update({"columns": list(table), "strings": strings})

        self._put_group(name, fill)
        self.kinds[name] = "table"

    def write_arrays(self, name, arrays: dict):
        """Named arrays of any shapes as one zarr group (e.g. model weights): no pickles."""
        arrays = {_safe(k, "array name"): np.asarray(v) for k, v in arrays.items()}

        def fill(g):
            for k, v in arrays.items():
                a = g.create_array(k, shape=v.shape, dtype=v.dtype, chunks=tuple(max(1, s) for s in v.shape),
                                   compressors=None)
                if v.size:
                    a[...] = v
            g.attrs["names"] = list(arrays)

        self._put_group(name, fill)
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
    task then rerun elsewhere): zarr's ``*.partial`` and the ``.<name>.<rand>.part`` files of earlier
    versions."""
    for root, _, files in os.walk(folder):
        for f in files:
            if (f.startswith(".") and f.endswith(".part")) or f.endswith(".partial"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, f))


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


