"""Worker-side block I/O (``store.arrays``): reads and writes of rows, blocks and chunks, through zarr."""
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

from fishflow import store as st
from fishflow.store import iter_row_blocks, open_array, read_block, read_rows, write_block

CASES = [((70, 5, 7, 3), (32, 5, 7, 3), "uint8"),   # frames: the last chunk is an edge chunk
         ((70, 9), (16, 9), "float32")]


def _array(path, shape, chunks, dtype, compress=False):
    return zarr.create_array(store=str(path), shape=shape, chunks=chunks, dtype=dtype, fill_value=7,
                             compressors="auto" if compress else None)


@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("shape,chunks,dtype", CASES)
def test_blocks_and_rows_read_what_was_written(tmp_path, shape, chunks, dtype, compress):
    x = np.random.default_rng(0).integers(0, 250, shape).astype(dtype)
    loc = str(tmp_path / "a")
    _array(loc, shape, chunks, dtype, compress)
    for s in range(0, shape[0], chunks[0]):
        write_block(loc, s, x[s:s + chunks[0]])
    assert np.array_equal(zarr.open_array(loc)[...], x)
    n = shape[0]
    for a, b in [(0, chunks[0]), (3, 9), (n - 6, n), (n - 6, n + 20), (30, 40), (n - 1, n), (5, 5)]:
        got = read_block(loc, a, b)
        assert got.dtype == x.dtype and np.array_equal(got, x[a:b]), (a, b)
    pick = [1, 5, 40, n - 1]
    assert np.array_equal(read_rows(loc, pick), x[pick])
    assert read_rows(loc, []).shape == (0, *x.shape[1:])
    blocks = list(iter_row_blocks(loc, 3, n, chunks[0]))
    assert np.array_equal(np.concatenate(blocks), x[3:]) and len(blocks) == -(-(n - 3) // chunks[0])
    write_block(loc, 3, x[3:5] + 1)  # not chunk-aligned: zarr reads, changes and writes the chunk
    y = x.copy()
    y[3:5] += 1
    assert np.array_equal(zarr.open_array(loc)[...], y)


def test_unwritten_chunks_read_as_the_fill_value(tmp_path):
    _array(tmp_path / "u", (70, 6), (32, 6), "uint8")
    assert np.array_equal(read_block(str(tmp_path / "u"), 40, 50), np.full((10, 6), 7, np.uint8))
    assert np.array_equal(read_rows(str(tmp_path / "u"), [0, 69]), np.full((2, 6), 7, np.uint8))


@pytest.mark.parametrize("compress", [False, True])
def test_write_chunk_writes_tiles_edge_tiles_included(tmp_path, compress):
    """A distance tile writes 2-D tiles, edge tiles smaller than a chunk included; each reads back
    through zarr, and unwritten tiles keep the fill value."""
    m = tmp_path / "m"
    zarr.create_array(store=str(m), shape=(20, 20), chunks=(8, 8), dtype="float32", fill_value=np.inf,
                      compressors="auto" if compress else None)
    D = np.arange(400, dtype=np.float32).reshape(20, 20)
    out = open_array(str(m), "r+")
    for I, J in [(0, 0), (0, 2), (2, 2), (1, 2)]:
        st.write_chunk(out, (I, J), D[I * 8:I * 8 + 8, J * 8:J * 8 + 8])
    want = np.full((20, 20), np.inf, np.float32)
    for I, J in [(0, 0), (0, 2), (2, 2), (1, 2)]:
        want[I * 8:I * 8 + 8, J * 8:J * 8 + 8] = D[I * 8:I * 8 + 8, J * 8:J * 8 + 8]
    assert np.array_equal(zarr.open_array(str(m))[...], want)


def test_create_array_makes_an_empty_uncompressed_array_and_refuses_to_overwrite(tmp_path):
    loc = str(tmp_path / "a")
    st.create_array(loc, (10, 6), "float32", (4, 6), fill_value=np.inf)
    a = zarr.open_array(loc, mode="r")
    assert a.shape == (10, 6) and a.chunks == (4, 6) and not a.compressors and np.isinf(a[...]).all()
    with pytest.raises(zarr.errors.ContainsArrayError):
        st.create_array(loc, (10, 6), "float32", (4, 6))
    st.create_array(loc, (2, 2), "uint8", (2, 2), overwrite=True)
    assert open_array(loc).shape == (2, 2)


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
    loc = staging.create_array("frames", (8, 4, 4, 3), "uint8", (4, 4, 4, 3), compress=False)
    write_block(loc, 0, np.ones((8, 4, 4, 3), np.uint8))
    (Path(loc) / "c" / "0" / "0" / "0" / ".0.deadbeef.part").write_bytes(b"half")
    (Path(loc) / "c" / "1" / "0" / "0" / "0.1234.partial").write_bytes(b"half")
    committed = staging.commit({})
    left = [f for _, _, fs in os.walk(committed.location("frames")) for f in fs if "part" in f]
    assert left == [] and np.array_equal(committed.load("frames")[...], np.ones((8, 4, 4, 3), np.uint8))


