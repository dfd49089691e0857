"""The store's raw chunk files: reads and writes that bypass zarr's codec pipeline must give exactly what
zarr gives, with direct I/O, without it, and where the file system refuses it."""
import errno
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

from fishflow import store as st
from fishflow.store import DIRECT_IO_ATTR, RawChunks, open_array, read_block, read_rows, write_block

CASES = [((70, 5, 7, 3), (32, 5, 7, 3), "uint8"),   # frames: the last chunk is an edge chunk
         ((70, 9), (16, 9), "float32"),
         ((64, 480, 640, 3), (32, 480, 640, 3), "uint8")]  # chunk bytes a multiple of 4 KiB: no copy


def _array(path, shape, chunks, dtype, direct, compress=False):
    return zarr.create_array(store=str(path), shape=shape, chunks=chunks, dtype=dtype, fill_value=7,
                             compressors="auto" if compress else None,
                             attributes={DIRECT_IO_ATTR: True} if direct else None)


@pytest.mark.parametrize("direct", [False, True])
@pytest.mark.parametrize("shape,chunks,dtype", CASES)
def test_raw_chunks_read_and_write_what_zarr_does(tmp_path, shape, chunks, dtype, direct):
    x = np.random.default_rng(0).integers(0, 250, shape).astype(dtype)
    loc = tmp_path / "a"
    _array(loc, shape, chunks, dtype, direct)
    raw = RawChunks.of(open_array(str(loc)))
    assert raw is not None and raw.direct == (direct and bool(st._O_DIRECT))
    for s in range(0, shape[0], chunks[0]):
        write_block(str(loc), s, x[s:s + chunks[0]])
        assert raw.read_rows(s, s + 1) is not None  # the raw path was taken
    assert np.array_equal(zarr.open_array(str(loc))[...], x)  # zarr reads what the raw writes wrote
    n = shape[0]
    for a, b in [(0, chunks[0]), (3, 9), (n - 6, n), (n - 6, n + 20), (30, 40), (n - 1, n), (5, 5), (-3, n)]:
        got = read_block(str(loc), a, b)
        assert got.dtype == x.dtype and np.array_equal(got, x[a:b]), (a, b)
        assert got.flags.writeable  # like any array zarr returns...
        got[...] = 0  # ...and writing to it never reaches the store
    assert np.array_equal(read_block(str(loc), 0, chunks[0]), x[:chunks[0]])
    assert np.array_equal(read_rows(str(loc), [1, 5, 40, n - 1]), x[[1, 5, 40, n - 1]])
    for band in [(1, 3), (0, shape[1]), (shape[1] - 1, shape[1]), (2, 2)]:  # a band of each row's first axis
        pick = [1, 5, 40, n - 1]
        assert [raw.read_rows(r, r + 1, band=band) is not None for r in pick] == [True] * 4
        got = read_rows(str(loc), pick, band=band)
        assert got.dtype == x.dtype and np.array_equal(got, x[pick, band[0]:band[1]]), band
    for band in [(-3, shape[1]), (shape[1] + 2, shape[1] + 5), (3, 1)]:  # numpy's meanings, through zarr
        assert np.array_equal(read_rows(str(loc), [1, n - 1], band=band), x[[1, n - 1], band[0]:band[1]]), band
    assert read_rows(str(loc), [], band=(1, 3)).shape == (0, *x[:, 1:3].shape[1:])
    write_block(str(loc), 3, x[3:5] + 1)  # not chunk-aligned: zarr writes it
    y = x.copy()
    y[3:5] += 1
    assert np.array_equal(zarr.open_array(str(loc))[...], y)
    assert not any(f.endswith(".part") for _, _, fs in os.walk(loc) for f in fs)


def test_compressed_and_unwritten_chunks_go_through_zarr(tmp_path):
    x = np.arange(70 * 6, dtype=np.uint8).reshape(70, 6)
    _array(tmp_path / "c", x.shape, (32, 6), "uint8", True, compress=True)
    assert RawChunks.of(open_array(str(tmp_path / "c"))) is None
    write_block(str(tmp_path / "c"), 0, x)
    assert np.array_equal(read_block(str(tmp_path / "c"), 40, 50), x[40:50])
    assert np.array_equal(read_rows(str(tmp_path / "c"), [3, 40, 69], band=(2, 5)), x[[3, 40, 69], 2:5])
    _array(tmp_path / "u", x.shape, (32, 6), "uint8", True)
    assert np.array_equal(read_block(str(tmp_path / "u"), 40, 50), np.full((10, 6), 7, np.uint8))


def test_a_file_system_without_direct_io_is_written_through_the_page_cache(tmp_path, monkeypatch):
    real_open = os.open

    def no_direct(path, flags, *a, **k):
        if st._O_DIRECT and flags & st._O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", no_direct)
    x = np.random.default_rng(1).integers(0, 255, (64, 480, 640, 3), dtype=np.uint8)
    _array(tmp_path / "a", x.shape, (32, 480, 640, 3), "uint8", True)
    write_block(str(tmp_path / "a"), 0, x[:32])
    write_block(str(tmp_path / "a"), 32, x[32:])
    assert np.array_equal(read_block(str(tmp_path / "a"), 32, 64), x[32:])
    assert np.array_equal(zarr.open_array(str(tmp_path / "a"))[...], x)


def test_direct_io_is_how_frames_are_stored_not_what_they_are(tmp_path):
    from conftest import fishflow
    from test_engine import SMALL, _keys

    assert _keys([("source.direct_io", False)])["source"] == _keys([])["source"]
    store = tmp_path / "store"
    fishflow("run", "source", *SMALL, "--scheduler", "sync", store=store, check=0)
    frames = next((store / "objects" / "source").glob("*/frames"))
    arr = zarr.open_array(str(frames), mode="r")
    assert arr.attrs[DIRECT_IO_ATTR] is True and RawChunks.of(arr) is not None
    st_ = fishflow("status", "source", *SMALL, "-S", "source.direct_io=false", store=store, check=0)
    assert "up to date" in next(ln for ln in st_.stdout.splitlines() if ln.startswith("source ")), st_.stdout


def test_workers_keep_frame_sized_arrays_on_the_heap():
    """dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536, after which every array over 128 KiB is a fresh
    mmap that page-faults in; fishflow's worker plugin (and its driver) undo that."""
    import subprocess
    import sys

    code = """
import ctypes, resource, sys
import numpy as np
from fishflow.runtime.cluster import keep_big_arrays_on_the_heap
ctypes.CDLL("libc.so.6").mallopt(-1, 65536)  # what the nanny's environment does
if sys.argv[1] == "fix":
    keep_big_arrays_on_the_heap()
np.ones((480, 640, 3), np.uint8)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    a = np.ones((480, 640, 3), np.uint8)  # a frame: 900 KiB
    del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
    faults = {how: int(subprocess.check_output([sys.executable, "-c", code, how], text=True))
              for how in ("nanny", "fix")}
    assert faults["nanny"] > 50 * 100 and faults["fix"] < 50 * 10, faults


def test_a_commit_leaves_no_partial_chunk_files(tmp_path):
    """A worker killed mid-write leaves its temporary chunk file; the rerun task writes the chunk again,
    and the commit does not keep the leftover."""
    from fishflow.store import Store

    store = Store(tmp_path / "store")
    staging = store.staging("source", "ab" * 8)
    loc = staging.create_array("frames", (8, 4, 4, 3), "uint8", (4, 4, 4, 3), compress=False, direct_io=True)
    write_block(loc, 0, np.ones((8, 4, 4, 3), np.uint8))
    (Path(loc) / "c" / "0" / "0" / "0" / ".0.deadbeef.part").write_bytes(b"half")
    (Path(loc) / "c" / "1" / "0" / "0" / "0.1234.partial").write_bytes(b"half")
    committed = staging.commit({})
    left = [f for _, _, fs in os.walk(committed.location("frames")) for f in fs if "part" in f]
    assert left == [] and np.array_equal(committed.load("frames")[...], np.ones((8, 4, 4, 3), np.uint8))


@pytest.mark.parametrize("compress", [False, True])
def test_row_pieces_cover_any_rows_and_write_chunk_writes_what_zarr_does(tmp_path, compress, monkeypatch):
    """A distance tile reads rows across several chunks as per-chunk pieces and writes 2-D tiles, edge
    tiles included: the pieces joined are exactly the rows, and each tile reads back through zarr."""
    x = np.random.default_rng(3).standard_normal((70, 9)).astype(np.float32)
    loc = tmp_path / "x"
    _array(loc, x.shape, (16, 9), "float32", False, compress=compress)
    zarr.open_array(str(loc), mode="r+")[...] = x
    arr = open_array(str(loc))
    if not compress:  # the raw path: each piece is one chunk's rows, read without zarr
        def no_zarr(*a, **k):
            raise AssertionError("read through zarr")
        monkeypatch.setattr(type(arr), "__getitem__", no_zarr)
    for a, b in [(0, 70), (3, 9), (10, 40), (16, 32), (60, 80), (69, 70)]:
        pieces = st.row_pieces(arr, a, b)
        assert np.array_equal(np.concatenate(pieces), x[a:b]), (a, b)
        if not compress:
            assert [len(p) for p in pieces] == [min(b, 70, (r // 16 + 1) * 16) - r
                                               for r in [a] + list(range((a // 16 + 1) * 16, min(b, 70), 16))]
    monkeypatch.undo()
    m = tmp_path / "m"
    zarr.create_array(store=str(m), shape=(20, 20), chunks=(8, 8), dtype="float32", fill_value=np.inf,
                      compressors="auto" if compress else None)
    D = np.arange(400, dtype=np.float32).reshape(20, 20)
    out = open_array(str(m), "r+")
    for I, J in [(0, 0), (0, 2), (2, 2), (1, 2)]:  # (0, 2), (1, 2), (2, 2): edge tiles, smaller than a chunk
        st.write_chunk(out, (I, J), D[I * 8:I * 8 + 8, J * 8:J * 8 + 8])
    got = zarr.open_array(str(m))[...]
    want = np.full((20, 20), np.inf, np.float32)
    for I, J in [(0, 0), (0, 2), (2, 2), (1, 2)]:
        want[I * 8:I * 8 + 8, J * 8:J * 8 + 8] = D[I * 8:I * 8 + 8, J * 8:J * 8 + 8]
    assert np.array_equal(got, want)
    assert (RawChunks.of(out) is None) == compress


@pytest.mark.parametrize("dtype,fill", [("float32", np.inf), ("float32", -np.inf), ("float64", np.nan),
                                        ("float32", 0.5), ("uint8", 7), ("uint16", 0), ("int64", -3),
                                        ("bool", False), ("bool", True)])
def test_create_raw_array_writes_the_metadata_zarr_writes(tmp_path, dtype, fill):
    """The store writes an uncompressed array's zarr.json itself: zarr must read the same array from it
    as from the file zarr itself writes for the same arguments (shapes, chunk grid, codec, fill,
    attributes), and reads and writes through both agree."""
    shape, chunks, attrs = (10, 6, 3), (4, 6, 3), {DIRECT_IO_ATTR: True, "fps": 25.0}
    ours = st.create_raw_array(str(tmp_path / "ours"), shape, dtype, chunks, fill_value=fill, attributes=attrs)
    theirs = zarr.create_array(store=str(tmp_path / "theirs"), shape=shape, chunks=chunks, dtype=dtype,
                               fill_value=fill, compressors=None, attributes=attrs)
    a = zarr.open_array(ours, mode="r")
    assert a.metadata.to_dict() == theirs.metadata.to_dict()
    assert np.array_equal(a[...], theirs[...], equal_nan=dtype != "bool")  # the fill value, unwritten
    x = np.random.default_rng(1).integers(0, 2, shape).astype(dtype)
    open_array(ours, "r+")[:4] = x[:4]
    assert np.array_equal(zarr.open_array(ours, mode="r")[:4], x[:4])
    with pytest.raises(FileExistsError):
        st.create_raw_array(ours, shape, dtype, chunks)
    st.create_raw_array(ours, (2, 2), dtype, (2, 2), fill_value=fill, overwrite=True)
    assert open_array(ours).shape == (2, 2) and not (Path(ours) / "c").exists()  # the old chunks are gone


def test_local_open_is_zarrs_open_and_sees_every_change(tmp_path):
    """open_array reads a local array's zarr.json itself and keeps the parsed metadata by the file's
    bytes: the array it gives is the one zarr.open_array gives, a changed file (attributes, shape) is
    seen at once, and attributes written through one open array never reach another's metadata."""
    loc = str(tmp_path / "a")
    zarr.create_array(store=loc, shape=(8, 3), chunks=(4, 3), dtype="float32", compressors="auto",
                      attributes={"k": 1})
    for mode in ("r", "r+"):
        assert st._open_local(loc, "", mode) is not None  # the store's own open, not zarr's
        mine, theirs = open_array(loc, mode), zarr.open_array(loc, mode=mode)
        assert mine.metadata.to_dict() == theirs.metadata.to_dict() and mine.read_only == theirs.read_only
    w = open_array(loc, "r+")
    w[...] = np.arange(24, dtype=np.float32).reshape(8, 3)
    r = open_array(loc)
    w.attrs["k"] = 2  # rewrites zarr.json; r was opened before and keeps what it read
    assert dict(r.attrs) == {"k": 1} and dict(open_array(loc).attrs) == {"k": 2}
    assert np.array_equal(open_array(loc)[...], np.arange(24).reshape(8, 3))
    zarr.create_array(store=loc, shape=(5,), chunks=(5,), dtype="int16", overwrite=True)
    assert open_array(loc).shape == (5,) and open_array(loc).dtype == np.int16
    with pytest.raises(FileNotFoundError):
        open_array(str(tmp_path / "missing"))
    g = zarr.open_group(str(tmp_path / "g"), mode="w")
    g.create_array("x", shape=(3,), dtype="uint8")
    assert open_array((str(tmp_path / "g"), "x")).shape == (3,)


def test_read_rows_of_a_one_dimensional_array(tmp_path):
    x = np.arange(70, dtype=np.int64)
    _array(tmp_path / "v", x.shape, (32,), "int64", False)
    write_block(str(tmp_path / "v"), 0, x)
    assert np.array_equal(read_rows(str(tmp_path / "v"), [0, 33, 69]), x[[0, 33, 69]])
    assert read_rows(str(tmp_path / "v"), []).shape == (0,)
