import os

import dask
import numpy as np
import pytest
import zarr
from hypothesis import given, settings, strategies as st
from scipy.spatial.distance import cdist

from fishflow.core import distance as d
from fishflow.core import dynfilter as dyn
from fishflow.core import tileplan as tp
from fishflow.core.features import sprite_features
from fishflow.store import read_symmetric
from fishflow.runtime.tiling import create_distance_array, tiled_distance


def features(n, f, seed, offset=3.0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, f)) + offset).astype(np.float32)


def reference(X):
    X = np.asarray(X, np.float64)
    return cdist(X, X)


def random_gate(n, seed, n_bins=4, threshold=2.0):
    rng = np.random.default_rng(seed)
    return d.Gate(rng.integers(0, n_bins, n), rng.integers(-1, 2, n), rng.uniform(0, 10, n), threshold)


def passing(gate):
    g = gate.take(slice(None))
    return d.gate_pass(*g, *g, area_threshold=gate.area_threshold)


def assert_close(D, ref, rtol=1e-4):
    np.testing.assert_allclose(D, ref, rtol=rtol, atol=rtol * ref.max())


@pytest.mark.parametrize("n, f, seed, tile", [(50, 30, 0, 16), (37, 7, 1, 50), (64, 200, 2, 64), (5, 3, 3, 2)])
def test_distance_matrix_matches_cdist(n, f, seed, tile):
    X = features(n, f, seed)
    D = tp.distance_matrix(X, tile=tile)
    assert D.dtype == np.float32 and D.shape == (n, n)
    assert_close(D, reference(X))
    assert np.array_equal(D, D.T)
    assert np.all(np.diag(D) == 0)


def test_distance_tile_off_diagonal():
    A, B = features(20, 11, 4), features(9, 11, 5)
    D = d.distance_tile(A, B, d.sq_norms(A), d.sq_norms(B))
    assert_close(D, cdist(A.astype(float), B.astype(float)))


@pytest.mark.parametrize("p, q, f", [(300, 300, 64), (129, 129, 5), (1, 1, 3), (260, 7, 33), (7, 260, 33)])
def test_distance_tile_bands_and_mirror(p, q, f):
    """The BLAS tile over several 128-row bands: a diagonal tile is the lower triangle's rows mirrored
    (exactly symmetric, zero diagonal), an off-diagonal one every cell; both match float64 cdist,
    whatever the inputs' memory order."""
    A = features(p, f, 7)
    B = A if p == q else features(q, f, 8)
    diagonal = B is A
    Af = np.asfortranarray(A)  # a Fortran-order input is copied to C order first
    D = d.distance_tile(Af, Af if diagonal else B, d.sq_norms(A), d.sq_norms(B), diagonal=diagonal)
    assert D.dtype == np.float32 and D.shape == (p, q) and D.flags.c_contiguous
    assert_close(D, cdist(A.astype(float), B.astype(float)))
    if diagonal:
        assert np.array_equal(D, D.T) and np.all(np.diag(D) == 0)


@pytest.mark.parametrize("p", [1, 5, 127, 128, 129, 300])
def test_diagonal_tile_unmirrored_is_the_lower_triangle_of_the_mirrored_one(p):
    A = features(p, 9, p)
    sq = d.sq_norms(A)
    full = d.distance_tile(A, A, sq, sq, diagonal=True)
    low = d.distance_tile(A, A, sq, sq, diagonal=True, mirror=False)
    upper = np.triu(np.ones((p, p), bool), 1)
    assert np.array_equal(low[~upper], full[~upper]) and np.all(low[upper] == d.MAX)
    assert np.array_equal(full, full.T) and np.all(np.diag(full) == 0)
    assert np.array_equal(d.mirror_lower(low.copy()), full)


def test_distance_tile_fills_its_own_output(monkeypatch):
    """BLAS writes the tile in place (no copy of the (p, q) array on the way out), and a wrapper that
    returns a copy instead still gives the same tile."""
    A, B = features(40, 9, 9), features(30, 9, 10)
    blas = d._blas()
    seen = []

    def spy(fn):
        def call(*args, **kw):
            out = fn(*args, **kw)
            seen.append(np.shares_memory(out, kw["c"]))
            return out
        return call

    class Spy:
        ssyrk, sgemm = spy(blas.ssyrk), spy(blas.sgemm)

    monkeypatch.setattr(d, "_blas", lambda: Spy)
    want = [d.distance_tile(A, A, d.sq_norms(A), d.sq_norms(A), diagonal=True),
            d.distance_tile(A, B, d.sq_norms(A), d.sq_norms(B))]
    assert seen == [True, True]

    class Copying:  # as f2py does when it cannot fill the array it is given
        ssyrk = staticmethod(lambda *a, c, **kw: blas.ssyrk(*a, c=c.copy(order="F"), **kw))
        sgemm = staticmethod(lambda *a, c, **kw: blas.sgemm(*a, c=c.copy(order="F"), **kw))

    monkeypatch.setattr(d, "_blas", lambda: Copying)
    got = [d.distance_tile(A, A, d.sq_norms(A), d.sq_norms(A), diagonal=True),
           d.distance_tile(A, B, d.sq_norms(A), d.sq_norms(B))]
    for g, w in zip(got, want):
        assert np.array_equal(g, w)


def test_center_keeps_distances():
    X = features(30, 5, 6, offset=100.0)
    Xc = d.center(X)
    assert np.abs(Xc.mean(axis=0)).max() < 1e-4
    assert_close(reference(Xc), reference(X), rtol=1e-5)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 60), f=st.integers(1, 40), t1=st.integers(1, 70), t2=st.integers(1, 70),
       seed=st.integers(0, 2**16), gated=st.booleans())
def test_result_does_not_depend_on_tile_size(n, f, t1, t2, seed, gated):
    X = features(n, f, seed)
    gate = random_gate(n, seed) if gated else None
    D1, D2 = tp.distance_matrix(X, tile=t1, gate=gate), tp.distance_matrix(X, tile=t2, gate=gate)
    assert np.array_equal(np.isinf(D1), np.isinf(D2))
    fin = np.isfinite(D1)
    np.testing.assert_allclose(D1[fin], D2[fin], rtol=1e-5, atol=1e-5 * max(D1[fin].max(initial=0), 1))


def test_gate_pass_hand_worked():
    P = d.gate_pass([3, 3, 4], [0, 1, 0], [10, 10, 10], [3, 4], [0, 0], [12.5, 10], area_threshold=2.0)
    # (3,0,10) vs (3,0,12.5): area differs by 2.5 > 2; vs (4,0,10): other bin
    assert P.tolist() == [[False, False], [False, False], [False, True]]


@pytest.mark.parametrize("seed, tile", [(0, 8), (1, 5), (2, 64)])
def test_gated_map_is_full_map_where_gate_passes(seed, tile):
    n = 60
    X, gate = features(n, 12, seed), random_gate(n, seed)
    full, gated = tp.distance_matrix(X, tile=tile), tp.distance_matrix(X, tile=tile, gate=gate)
    P = passing(gate)
    assert P.any() and (~P).any()
    assert_close(gated[P], full[P])
    assert np.all(gated[~P] == d.MAX) and d.MAX == np.inf


def test_gated_tiles_never_drop_a_passing_pair_and_save_work():
    n, tile = 300, 16
    rng = np.random.default_rng(7)
    gate = d.Gate(rng.integers(0, 24, n), rng.integers(-1, 2, n), rng.uniform(0, 50, n), 5.0)
    order = gate.order()
    g = gate.take(order)
    tiles, saved = tp.gated_tiles(*g, tile=tile, area_threshold=gate.area_threshold)
    P = d.gate_pass(*g, *g, area_threshold=gate.area_threshold)
    r, c = np.nonzero(P)
    needed = {(min(a, b), max(a, b)) for a, b in zip(r // tile, c // tile)}
    assert needed == {tuple(t) for t in tiles}
    _, saved_unsorted = tp.gated_tiles(*gate.take(slice(None)), tile=tile, area_threshold=5.0)
    assert saved > 0.7 > saved_unsorted  # sorting is what makes whole tiles fail


def test_from_gate_order_inverts_the_order():
    D = np.arange(16.0).reshape(4, 4)
    order = np.array([2, 0, 3, 1])
    assert np.array_equal(d.from_gate_order(D[np.ix_(order, order)], order), D)


def slow_filter(D, m, contiguous):
    n = len(D)
    w = {1: [1, 1], 2: [1, 3, 3, 1]}[m]
    w = np.array(w) / sum(w)
    out = np.full((n, n), np.inf)
    linked = lambda r: r - m >= 0 and r + m - 1 < n and all(contiguous[r - m:r + m - 1])
    for i in range(n):
        for j in range(n):
            if linked(i) and linked(j):
                out[i, j] = sum(w[k + m] * D[i + k, j + k] for k in range(-m, m))
    return out


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("gap", [None, 9])
def test_filter_dynamics(m, gap):
    n = 20
    D = tp.distance_matrix(features(n, 6, m))
    contiguous = np.ones(n - 1, bool)
    if gap is not None:
        contiguous[gap] = False
    Dp = dyn.filter_dynamics(D, m=m, contiguous=None if gap is None else contiguous, chunk=7)
    expected = slow_filter(D, m, contiguous)
    assert np.array_equal(np.isinf(Dp), np.isinf(expected))
    fin = np.isfinite(expected)
    np.testing.assert_allclose(Dp[fin], expected[fin], rtol=1e-6)
    # boundary rows/columns: window leaves the matrix
    assert np.all(np.isinf(Dp[:m])) and np.all(np.isinf(Dp[n - m + 1:]))
    assert np.all(np.isinf(Dp[:, :m])) and np.all(np.isinf(Dp[:, n - m + 1:]))
    if gap is not None:  # rows whose window straddles the break between rows 9 and 10
        assert np.all(np.isinf(Dp[gap + 1 - m + 1:gap + m + 1]))
        assert np.isfinite(Dp[gap - m + 1, gap - m + 1]) and np.isfinite(Dp[gap + m + 1, gap + m + 1])


def test_filter_keeps_gated_cells_infinite():
    D = tp.distance_matrix(features(12, 4, 0))
    D[6, 3] = D[3, 6] = d.MAX
    Dp = dyn.filter_dynamics(D, m=2)
    assert np.isinf(Dp[6, 3]) and np.isinf(Dp[7, 4]) and np.isfinite(Dp[8, 3])


def write_features(path, X, rows_per_chunk=7, compress=True):
    """Features in zarr, compressed or (as the features task stores them) not."""
    z = zarr.create_array(store=str(path), shape=X.shape, chunks=(rows_per_chunk, X.shape[1]), dtype="float32",
                          compressors="auto" if compress else None)
    z[:] = X
    return str(path)


@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize("n, tile", [(50, 16), (33, 33), (40, 7)])
def test_tiled_through_zarr_equals_reference(tmp_path, n, tile, compress):
    X = features(n, 25, n)
    feats = write_features(tmp_path / "x.zarr", X, compress=compress)
    out = str(tmp_path / "d.zarr")
    create_distance_array(out, n, tile=tile)
    tasks = tiled_distance(feats, out, tile=tile)
    nb = -(-n // tile)
    assert len(tasks) == nb * (nb - 1) // 2 + -(-nb // 2)  # diagonal tiles go two to a task
    assert all(t.key.startswith("distance_map-") for t in tasks)
    dask.compute(*tasks, scheduler="synchronous")
    Z = zarr.open_array(out, mode="r")
    assert Z.nchunks_initialized == nb * (nb + 1) // 2  # the tiles below the diagonal are never written
    if nb > 1:
        assert np.all(np.isinf(Z[tile:2 * tile, :tile]))
    stored, R = Z[...], reference(X)
    for i0 in range(0, n, tile):  # a diagonal tile holds its lower triangle; readers mirror it
        blk, want = stored[i0:i0 + tile, i0:i0 + tile], R[i0:i0 + tile, i0:i0 + tile]
        upper = np.triu(np.ones(blk.shape, bool), 1)
        assert np.all(np.isinf(blk[upper]))
        assert_close(np.where(upper, want, blk), want)
    D = read_symmetric(Z)
    assert_close(D, R)
    np.testing.assert_allclose(D, tp.distance_matrix(X, tile=tile), rtol=1e-6, atol=1e-6)
    assert np.array_equal(D, D.T) and np.all(np.diag(D) == 0)


def test_tiled_gated_through_zarr(tmp_path):
    n, tile = 80, 8
    X = features(n, 10, 1)
    rng = np.random.default_rng(1)
    gate = d.Gate(rng.integers(0, 6, n), rng.integers(-1, 2, n), rng.uniform(0, 10, n), 2.0)
    feats = write_features(tmp_path / "x.zarr", X)
    out = ("%s" % (tmp_path / "store.zarr"), "distance_map/gated")
    zarr.open_group(out[0], mode="w")
    create_distance_array(out, n, tile=tile)
    with pytest.raises(ValueError, match="gate_features"):
        tiled_distance(feats, out, tile=tile, gate=gate)
    tasks = tiled_distance(feats, out, tile=tile, gate=gate, name="gated",
                           gate_features=(out[0], "distance_map/gate_features"), permute_rows=20)
    _, tiles, saved = tp.tile_plan(n, tile=tile, gate=gate)
    groups = tp.gated_tasks(tiles, tp.tile_spans(n, tile), workers=2)
    assert len(tasks) == len(groups) < len(tiles) < (n // tile) * (n // tile + 1) // 2 and saved > 0
    graph = {k: v for t in tasks for k, v in dict(t.__dask_graph__()).items()}
    assert all(str(k).startswith("gated-") for k in graph)
    assert sum("_permute_task" in str(v) for v in graph.values()) == 5  # 80 rows, 16 per task
    dask.compute(*tasks, scheduler="synchronous")
    Dg = d.from_gate_order(read_symmetric(zarr.open_array(out[0], path=out[1], mode="r")), gate.order())
    expected = tp.distance_matrix(X, tile=tile, gate=gate)
    assert np.array_equal(np.isinf(Dg), np.isinf(expected))
    P = passing(gate)
    assert np.all(np.isinf(Dg[~P]))
    assert_close(Dg[P], reference(X)[P])


def test_tiled_rejects_misaligned_output(tmp_path):
    feats = write_features(tmp_path / "x.zarr", features(20, 3, 0))
    out = str(tmp_path / "d.zarr")
    create_distance_array(out, 20, tile=8)
    with pytest.raises(ValueError, match=r"chunks \(5, 5\)"):
        tiled_distance(feats, out, tile=5)


def test_sprite_features_ignore_background_and_have_the_documented_size():
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, (3, 64, 64, 4), dtype=np.uint8)
    rgba[..., 3] = 0
    rgba[:, 16:48, 20:44, 3] = 255
    other = rgba.copy()
    outside = rgba[..., 3] == 0
    other[..., :3][outside] = rng.integers(0, 256, (outside.sum(), 3), dtype=np.uint8)
    F = sprite_features(rgba)
    assert F.shape == (3, 48 * 48) and F.dtype == np.float32
    np.testing.assert_array_equal(F, sprite_features(other))
    assert sprite_features(rgba, channels="grey_alpha", size=40).shape == (3, 40 * 40 * 2)
    white = np.full((1, 96, 96, 4), 255, np.uint8)
    np.testing.assert_allclose(sprite_features(white), 1.0, atol=1e-6)
    half = white.copy()
    half[..., 3] = 0
    half[:, :, 48:, 3] = 255  # right half of the fish only
    f = sprite_features(half).reshape(48, 48)
    assert np.all(f[:, :24] == 0) and np.allclose(f[:, 24:], 1.0)


@pytest.mark.parametrize("n, workers", [(300, 2), (1000, 2), (2000, 2), (4480, 2), (9000, 2), (9000, 8),
                                        (50000, 2), (5000, 3), (1100, 1), (3000, 1)])
def test_auto_tile_takes_the_fewest_blocks_that_balance_the_workers(n, workers):
    side = tp.auto_tile(n, workers)
    nb = -(-n // side)
    assert (nb - 1) * side < n <= nb * side
    if n <= 1024 or (workers == 1 and n <= 2240):
        assert side == n  # one tile: splitting a small map (or one for one worker) only adds fixed costs
        return
    tasks = tp.tile_tasks(tp.tile_plan(n, tile=side)[1])
    work = sorted((sum(0.5 if I == J else 1.0 for I, J in t) for t in tasks), reverse=True)
    assert max(work) == 1.0 and len(tasks) >= workers  # equal tasks, enough for every worker
    loads = [0.0] * workers
    for w in work:
        loads[loads.index(min(loads))] += w
    balanced = max(loads) <= 1.05 * sum(work) / workers
    assert side <= 2240 and (balanced or -(-n // (nb + 1)) < 1024)
    fewer = nb - 1  # one block fewer: the side would exceed 2240, or the workers would not balance
    assert fewer < 2 or -(-n // fewer) > 2240 or tp._balance(fewer, workers) > 1.05


def test_auto_tile_for_the_benchmark_sizes_on_two_workers():
    assert [tp.auto_tile(n, 2) for n in (1000, 2000, 4480, 9000)] == [1000, 1000, 2240, 1800]


def test_tile_writers_skip_zarrs_emptiness_check(tmp_path):
    # zarr keeps runtime config out of the metadata, so each task's open must re-apply
    # write_empty_chunks; without it zarr compares every tile with the fill value first
    from fishflow.runtime.tiling import _open

    out = str(tmp_path / "d.zarr")
    create_distance_array(out, 8, tile=4)
    assert _open(out, "r+").config.write_empty_chunks
    assert _open((str(tmp_path), "d.zarr"), "r+").config.write_empty_chunks


@st.composite
def _rows_and_tile(draw):
    """A map side and a tile side of at most 6 tiles a side (each tile is a dask task and a zarr write;
    tile sides from 1 still come up with small maps)."""
    n = draw(st.integers(2, 45))
    return n, draw(st.integers(-(-n // 6), 50))


@settings(max_examples=25, deadline=None)
@given(shape=_rows_and_tile(), f=st.integers(1, 20), seed=st.integers(0, 2**16), gated=st.booleans(),
       compress=st.booleans())
@pytest.mark.slow
def test_tiled_zarr_map_does_not_depend_on_tile_size(shape, f, seed, gated, compress):
    """The dask/zarr path (block sums, per-tile norms, upper tiles only, mirrored on read) at any tile
    side equals the float64 reference where Eq. 6 passes, and is +inf exactly where it fails."""
    import tempfile

    n, tile = shape
    X = features(n, f, seed)
    gate = random_gate(n, seed) if gated else None
    with tempfile.TemporaryDirectory() as tmp:
        feats, out = write_features(f"{tmp}/x.zarr", X, rows_per_chunk=5, compress=compress), f"{tmp}/d.zarr"
        create_distance_array(out, n, tile=tile)
        sorted_copy = f"{tmp}/g.zarr" if gated else None  # a gated map's tiles read a copy in gate order
        dask.compute(*tiled_distance(feats, out, tile=tile, gate=gate, gate_features=sorted_copy),
                     scheduler="synchronous")
        D = read_symmetric(zarr.open_array(out, mode="r"))
    if gate is not None:
        D = d.from_gate_order(D, gate.order())
    P = passing(gate) if gate is not None else np.ones((n, n), bool)
    assert np.all(np.isinf(D[~P])) and np.all(np.isfinite(D[P]))
    ref = reference(X)
    np.testing.assert_allclose(D[P], ref[P], rtol=1e-4, atol=1e-4 * max(ref.max(), 1))
    assert np.array_equal(D, D.T) and np.all(np.diag(D) == 0)


@pytest.mark.parametrize("gated", [False, True])
@pytest.mark.parametrize("compress", [False, True])
def test_stored_norms_give_the_map_the_tiles_take_themselves(tmp_path, gated, compress):
    """Tiles handed the features' stored squared norms (features.sq_norms) write bit for bit the map of
    tiles that take the norms of their own rows: full maps at two tile sides, and gated maps whose tiles
    read a copy in gate order (norms in gate order)."""
    n, f = 70, 40
    X = features(n, f, 3)
    gate = random_gate(n, 3) if gated else None
    centre = d.column_mean(X)
    norms = d.centred_sq_norms(X, centre, rows=16)
    assert np.array_equal(norms, d.sq_norms(X - centre))
    feats = write_features(tmp_path / "x.zarr", X, rows_per_chunk=9, compress=compress)
    maps = []
    for tile in (16, 35):
        for k, stored in enumerate((None, norms)):
            out = str(tmp_path / f"d{tile}-{k}.zarr")
            create_distance_array(out, n, tile=tile)
            copy = str(tmp_path / f"g{tile}-{k}.zarr") if gated else None
            dask.compute(*tiled_distance(feats, out, tile=tile, gate=gate, gate_features=copy, centre=centre,
                                         norms=stored), scheduler="synchronous")
            maps.append(read_symmetric(zarr.open_array(out, mode="r")))
        assert np.array_equal(maps[-2], maps[-1]), tile
    with pytest.raises(ValueError, match="norms must have shape"):
        tiled_distance(feats, out, tile=35, centre=centre, norms=norms[:-1])
    with pytest.raises(ValueError, match="give centre too"):
        tiled_distance(feats, out, tile=35, norms=norms)


@pytest.mark.parametrize("n, tile, workers", [(4480, 64, 2), (1200, 64, 2), (9000, 256, 8), (300, 64, 2),
                                            (12000, 256, 2)])
def test_gated_tasks_group_tiles_that_share_rows_within_bounds(n, tile, workers):
    rng = np.random.default_rng(n)
    heading = np.cumsum(rng.normal(0, 4.0, n)) % 360
    gate = d.Gate((((heading + 7.5) % 360) // 15).astype(int), rng.integers(-1, 2, n) * 0,
                  600 + np.cumsum(rng.normal(0, 5.0, n)), 30.0)
    _, tiles, _ = tp.tile_plan(n, tile=tile, gate=gate)
    spans = tp.tile_spans(n, tile)
    groups = tp.gated_tasks(tiles, spans, workers=workers)
    flat = [t for g in groups for t in g]
    assert sorted(flat) == sorted(map(tuple, tiles.tolist()))  # every tile once
    rows = [sum(spans[b][1] - spans[b][0] for b in {x for t in g for x in t}) for g in groups]
    assert max(rows) <= 3072
    cost = lambda t: (spans[t[0]][1] - spans[t[0]][0]) * (spans[t[1]][1] - spans[t[1]][0]) / (1 + (t[0] == t[1]))
    work = [sum(map(cost, g)) for g in groups]
    smallest = 512 ** 2  # gated_tasks' default: below this, a task's fixed costs outweigh its work
    if sum(work) >= 4 * workers * smallest:
        assert len(groups) >= min(len(flat), 2 * workers)  # enough tasks to keep the workers busy
    else:
        assert len(groups) <= max(1, -(-sum(work) // smallest) * 2)  # a small map: a few tasks of enough work
    assert len(groups) < len(flat) or len(flat) <= 2 * workers  # and fewer tasks than tiles
    assert max(work) <= max(sum(work) / (4 * workers), max(map(cost, flat)), smallest) + 1e-9


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores")
def test_a_map_of_fewer_tasks_than_workers_uses_their_cores_for_blas(tmp_path, monkeypatch):
    """A dask worker runs BLAS on one thread; a one-tile map (one task) on two workers gets two BLAS
    threads for its GEMM, and a map with a task for every worker keeps one each."""
    from threadpoolctl import threadpool_info, threadpool_limits

    import fishflow.runtime.tiling as tiled

    seen = []
    real = tiled.distance_tile

    def spy(*a, **k):
        seen.append(max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"))
        return real(*a, **k)

    monkeypatch.setattr(tiled, "distance_tile", spy)
    X = features(40, 6, 0)
    feats = write_features(tmp_path / "x.zarr", X, compress=False)
    with threadpool_limits(1, user_api="blas"):
        for tile, want in ((40, 2), (20, 1)):  # one task; then 2 tasks (an off-diagonal tile, two diagonal ones)
            out = str(tmp_path / f"d{tile}.zarr")
            create_distance_array(out, 40, tile=tile)
            seen.clear()
            dask.compute(*tiled_distance(feats, out, tile=tile, workers=2), scheduler="synchronous")
            assert seen and set(seen) == {want}, (tile, seen)
            assert_close(read_symmetric(zarr.open_array(out, mode="r")), reference(X))
        assert max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas") == 1  # restored


def _gated_tiles_brute(b, m, a, tile, area_threshold):
    spans = tp.tile_spans(len(b), tile)
    keep = [(I, J) for I, (i0, i1) in enumerate(spans) for J, (j0, j1) in enumerate(spans) if J >= I
            and d.gate_pass(b[i0:i1], m[i0:i1], a[i0:i1], b[j0:j1], m[j0:j1], a[j0:j1],
                            area_threshold=area_threshold).any()]
    return np.array(keep, dtype=np.int64).reshape(-1, 2)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 300), tile=st.integers(1, 80), seed=st.integers(0, 2**16), sort=st.booleans(),
       bins=st.integers(1, 24), threshold=st.floats(0, 5), nan=st.booleans())
@pytest.mark.slow
def test_gated_tiles_equal_a_check_of_every_tile(n, tile, seed, sort, bins, threshold, nan):
    """The group-by-group plan keeps exactly the tiles that hold a passing pair, in gate order (its
    fast path) and in any order (where it falls back to trying every tile)."""
    rng = np.random.default_rng(seed)
    b, m, a = rng.integers(0, bins, n), rng.integers(-1, 2, n), rng.uniform(0, 10, n)
    if nan:
        a[rng.random(n) < 0.1] = np.nan
    if sort:
        o = d.gate_order(b, m, a)
        b, m, a = b[o], m[o], a[o]
    tiles, saved = tp.gated_tiles(b, m, a, tile=tile, area_threshold=threshold)
    want = _gated_tiles_brute(b, m, a, tile, threshold)
    assert np.array_equal(tiles, want)
    spans = tp.tile_spans(n, tile)
    work = sum((spans[I][1] - spans[I][0]) * (spans[J][1] - spans[J][0]) * (1 if I == J else 2) for I, J in want)
    assert saved == pytest.approx(1 - work / n ** 2)


def test_gated_tiles_take_the_group_path_in_gate_order_and_fall_back_otherwise():
    rng = np.random.default_rng(5)
    n, tile = 2000, 64
    b, m, a = rng.integers(0, 24, n), rng.integers(-1, 2, n), rng.uniform(0, 10, n)
    nb = len(tp.tile_spans(n, tile))
    assert tp._passing_blocks(b, m, a, tile, nb, 0.5) is None  # rows in clip order: groups span every block
    o = d.gate_order(b, m, a)
    fast = tp._passing_blocks(b[o], m[o], a[o], tile, nb, 0.5)
    assert fast is not None
    assert np.array_equal(np.argwhere(np.triu(fast)), _gated_tiles_brute(b[o], m[o], a[o], tile, 0.5))


@pytest.mark.parametrize("shape", [(0, 5), (5, 0), (1, 1), (1, 4), (4, 1), (2, 2), (130, 7), (130, 8), (7, 300),
                                   (300, 300)])
def test_clamp_root_is_numpys_root_of_the_clamped_values(shape):
    """clamp_root goes through OpenCV for float32 rows; it must give numpy's values, whole or lower triangle,
    and numpy's own path must serve the arrays OpenCV cannot take (strided rows, float64)."""
    rng = np.random.default_rng(len(shape) + shape[0])
    G = (rng.standard_normal(shape) * 1e3).astype(np.float32)
    if G.size:
        G.flat[::7], G.flat[::13] = 0, 3.4e38
    want = np.sqrt(np.maximum(G, 0))
    assert np.array_equal(d.clamp_root(G.copy()), want)
    if shape[0] == shape[1]:
        lo = np.tril(np.ones(shape, bool))
        assert np.array_equal(d.clamp_root(G.copy(), lower=True)[lo], want[lo])
    assert np.array_equal(d.clamp_root(np.repeat(G, 2, axis=1)[:, ::2]), want)
    assert np.array_equal(d.clamp_root(G[::-1].copy()[::-1]), want)  # rows in reverse order in memory
    wide = G.astype(np.float64)
    assert np.array_equal(d.clamp_root(wide.copy()), np.sqrt(np.maximum(wide, 0)))


def test_a_tile_of_rows_with_nan_or_infinite_values_is_refused():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((5, 8)).astype(np.float32)
    for bad in (np.nan, np.inf):
        B = A.copy()
        B[2, 3] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            d.distance_tile(A, B, d.sq_norms(A), d.sq_norms(B))
