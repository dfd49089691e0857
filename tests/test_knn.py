"""Transitions by tiled k-nearest-neighbour search (knn.knn_table, tiling.tiled_knn, loops.find_loops_knn)
against brute force over the dense map, and the dense and kNN paths of the flow against each other."""
import dask
import numpy as np
import pytest
import zarr
from hypothesis import given, settings, strategies as st
from scipy.ndimage import minimum_filter

from fishflow.core import distance as d
from fishflow.core import dynfilter as dyn
from fishflow.core import knn as kn
from fishflow.core import loops as lp
from fishflow.core import tileplan as tp
from fishflow.runtime import tiling
from fishflow.runtime.tiling import tiled_knn

from conftest import committed, dask_processes, fishflow, run_record


def exact_features(n, f, seed, top=5):
    """Small integer features whose column mean is exactly 0 (rows come in +/- pairs): the GEMM form, the
    square roots and the filter's sums are then exact in float32 on every path, so the kNN table and the
    brute force over the dense map must agree cell for cell, ties included."""
    rng = np.random.default_rng(seed)
    half = rng.integers(-top, top + 1, size=(n // 2, f))
    X = np.concatenate([half, -half, np.zeros((n % 2, f))]).astype(np.float32)
    return X[rng.permutation(n)]


def gate_of(n, seed, bins=2):
    rng = np.random.default_rng(seed + 1)
    return d.Gate(rng.integers(0, bins, n), rng.integers(-1, 2, n), rng.integers(0, 6, n).astype(float), 2.0)


def brute(X, *, k, m, contiguous, min_length, size, gate):
    """The dense map, filtered, its local minima (the loops' window), the gate and the eligible cells:
    each row's k cheapest by (cost, index), the slow obvious way."""
    n = len(X)
    full = tp.distance_matrix(X, tile=max(n, 1))
    Dp = dyn.filter_dynamics(full, m=m, contiguous=contiguous) if m else full
    gated = None
    if gate is not None:
        G = tp.distance_matrix(X, tile=max(n, 1), gate=gate)
        gated = dyn.filter_dynamics(G, m=m, contiguous=contiguous) if m else G
    r, c = np.mgrid[0:n, 0:n]
    eligible = kn.knn_eligible(r, c, dyn.run_ids(contiguous, n), min_length)
    return kn.knn_reference(Dp, k, eligible=eligible, size=size, gated=gated), Dp


def breaks(n, seed, count):
    rng = np.random.default_rng(seed + 2)
    contiguous = np.ones(max(n - 1, 0), bool)
    if n > 1 and count:
        contiguous[rng.integers(0, n - 1, count)] = False
    return contiguous


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 70), f=st.integers(1, 12), k=st.integers(1, 9), m=st.integers(0, 2), size=st.integers(1, 6),
       tile=st.integers(1, 80), gated=st.booleans(), n_breaks=st.integers(0, 3), min_length=st.integers(1, 12),
       seed=st.integers(0, 2**16))
def test_knn_table_is_the_brute_force_answer_for_any_tile(n, f, k, m, size, tile, gated, n_breaks, min_length, seed):
    X = exact_features(n, f, seed)
    contiguous = breaks(n, seed, n_breaks)
    gate = gate_of(n, seed) if gated else None
    (want_idx, want_cost), Dp = brute(X, k=k, m=m, contiguous=contiguous, min_length=min_length, size=size,
                                      gate=gate)
    r = np.arange(1, n)
    probes = (np.concatenate([r, r[::-1]]), np.concatenate([r - 1, r[::3].repeat(3)[:len(r)]]))
    idx, cost, (D, Dprobe) = kn.knn_table(X, k=k, m=m, contiguous=contiguous, min_length=min_length, size=size,
                                         gate=gate, tile=tile, probes=probes)
    assert np.array_equal(cost, want_cost)
    assert np.array_equal(idx, want_idx)
    assert np.array_equal(Dprobe, Dp[probes])


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 70), f=st.integers(1, 12), k=st.integers(1, 4), extra=st.integers(1, 40), m=st.integers(0, 2),
       size=st.integers(1, 6), tile=st.integers(1, 80), gated=st.booleans(), min_length=st.integers(1, 12),
       quantile=st.floats(0.05, 1.0), seed=st.integers(0, 2**16))
def test_rows_at_k_searched_again_hold_every_candidate_under_the_threshold(n, f, k, extra, m, size, tile, gated,
                                                                          min_length, quantile, seed):
    """A row whose k candidates all cost less than the threshold is searched again: it then holds every
    candidate of the brute force under the threshold (by cost, then index), up to k_max; the other rows
    keep their k cheapest."""
    X = exact_features(n, f, seed)
    contiguous = breaks(n, seed, 2)
    gate = gate_of(n, seed) if gated else None
    k_max = k + extra
    (want_idx, want_cost), _ = brute(X, k=k_max, m=m, contiguous=contiguous, min_length=min_length, size=size,
                                     gate=gate)
    finite = want_cost[np.isfinite(want_cost)]
    threshold = float(np.quantile(finite, quantile)) if finite.size else 1.0
    kw = dict(m=m, contiguous=contiguous, min_length=min_length, size=size, gate=gate, tile=tile)
    first, first_cost, _ = kn.knn_table(X, k=k, **kw)
    idx, cost, _ = kn.knn_table(X, k=k, threshold=threshold, k_max=k_max, **kw)
    full = kn.rows_at_k(first_cost, threshold)
    assert idx.shape[1] >= k and idx.shape[1] <= k_max
    for r in range(n):
        if full[r]:
            under = want_cost[r] <= threshold
            got = np.isfinite(cost[r])
            assert np.array_equal(cost[r][got], want_cost[r][under]), r
            assert np.array_equal(idx[r][got], want_idx[r][under]), r
        else:
            assert np.array_equal(cost[r, :k], first_cost[r]) and np.array_equal(idx[r, :k], first[r])
            assert not np.isfinite(cost[r, k:]).any()
    # rows that still fill the wider table have more than k_max candidates under the threshold
    still = kn.rows_at_k(cost, threshold) & full
    assert np.all(np.sum(want_cost[still] < threshold, axis=1) >= min(k_max, cost.shape[1]))


@pytest.mark.parametrize("gated", [False, True])
@pytest.mark.parametrize("tile, chunk", [(16, 7), (50, 50), (200, 33)])
def test_tiled_knn_through_zarr_is_the_in_memory_table(tmp_path, gated, tile, chunk):
    n, k = 200, 5
    X = exact_features(n, 9, 3)
    contiguous = breaks(n, 3, 3)
    gate = gate_of(n, 3) if gated else None
    loc = str(tmp_path / "x.zarr")
    z = zarr.create_array(store=loc, shape=X.shape, chunks=(chunk, X.shape[1]), dtype="float32")
    z[...] = X
    probes = (np.arange(1, n), np.arange(n - 1))
    kw = dict(k=k, m=2, contiguous=contiguous, min_length=6, size=5, gate=gate)
    for centre, norms in ((None, None), (d.column_mean(X), d.centred_sq_norms(X, d.column_mean(X)))):
        blocks, probed = tiled_knn(loc, tile=tile, probes=probes, centre=centre, norms=norms, name="distance_map", **kw)
        assert all(b.key.startswith("distance_map-") for b in blocks) and probed.key.startswith("distance_map-")
        *parts, (D, Dp) = dask.compute(*blocks, probed, scheduler="threads")
        idx, cost, (D0, Dp0) = kn.knn_table(X, tile=64, probes=probes, **kw)
        assert np.array_equal(np.concatenate([p[0] for p in parts]), idx)
        assert np.array_equal(np.concatenate([p[1] for p in parts]), cost)
        assert np.array_equal(D, D0) and np.array_equal(Dp, Dp0)


@pytest.mark.parametrize("gated", [False, True])
def test_tiled_second_search_through_zarr_is_the_in_memory_one(tmp_path, gated):
    n, k, k_max = 200, 3, 40
    X = exact_features(n, 9, 4)
    contiguous = breaks(n, 4, 3)
    area = np.repeat(np.random.default_rng(4).integers(0, 4, n // 10), 10).astype(float)  # slow, as a fish's
    gate = d.Gate(np.zeros(n, int), np.zeros(n, int), area, 1.0) if gated else None
    loc = str(tmp_path / "x.zarr")
    z = zarr.create_array(store=loc, shape=X.shape, chunks=(33, X.shape[1]), dtype="float32")
    z[...] = X
    kw = dict(m=2, contiguous=contiguous, min_length=6, size=5, gate=gate)
    first, first_cost, _ = kn.knn_table(X, k=k, tile=64, **kw)
    threshold = float(np.quantile(first_cost[np.isfinite(first_cost)], 0.8))
    full = kn.rows_at_k(first_cost, threshold)
    assert full.any()
    idx, cost, _ = kn.knn_table(X, k=k, tile=64, threshold=threshold, k_max=k_max, **kw)
    centre = d.column_mean(X)
    tasks = tiling.tiled_knn_again(loc, full, threshold, tile=50, k=k_max, centre=centre,
                                   norms=d.centred_sq_norms(X, centre), **kw)
    assert len(tasks) == len({r // 50 for r in np.flatnonzero(full)})
    got = kn.widen(first, first_cost, dask.compute(*tasks, scheduler="threads"))
    assert np.array_equal(got[0], idx) and np.array_equal(got[1], cost)
    assert idx.shape[1] > k


def test_knn_table_costs_match_float_features_to_rounding():
    """On ordinary float features the tiles and the dense map round apart; the table's costs still match
    the brute force's to float32 rounding, and its cells are the same where no two costs nearly tie."""
    rng = np.random.default_rng(5)
    n, k = 240, 6
    X = np.cumsum(rng.normal(size=(n, 30)), axis=0).astype(np.float32)
    contiguous = breaks(n, 5, 2)
    (want_idx, want_cost), _ = brute(X, k=k, m=2, contiguous=contiguous, min_length=8, size=5, gate=None)
    idx, cost, _ = kn.knn_table(X, k=k, m=2, contiguous=contiguous, min_length=8, size=5, tile=64)
    assert np.array_equal(np.isinf(cost), np.isinf(want_cost))
    fin = np.isfinite(want_cost)
    np.testing.assert_allclose(cost[fin], want_cost[fin], rtol=1e-5)
    assert np.mean(idx == want_idx) > 0.99


@settings(max_examples=40, deadline=None)
@given(p=st.integers(1, 30), q=st.integers(1, 30), size=st.integers(1, 7), seed=st.integers(0, 2**16))
def test_window_minimum_is_scipys(p, q, size, seed):
    rng = np.random.default_rng(seed)
    W = rng.integers(0, 4, (p + size - 1, q + size - 1)).astype(np.float32)  # ties on purpose
    W[rng.random(W.shape) < 0.2] = np.inf
    lo = size // 2
    want = (W <= minimum_filter(W, size=size, mode="constant", cval=np.inf))[lo:lo + p, lo:lo + q]
    assert np.array_equal(dyn.window_min(W, size), want)


def test_merge_does_not_depend_on_the_order_of_the_parts():
    rng = np.random.default_rng(0)
    parts = [(rng.integers(0, 50, (4, 3)), rng.integers(0, 5, (4, 3)).astype(np.float32)) for _ in range(4)]
    parts[1][0][0, :] = -1
    parts[1][1][0, :] = np.inf
    a = kn.merge_knn(parts, 5)
    b = kn.merge_knn(parts[::-1], 5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    cat_idx, cat_cost = np.concatenate([p[0] for p in parts], 1), np.concatenate([p[1] for p in parts], 1)
    for r in range(4):  # the 5 smallest by (cost, index)
        ok = cat_idx[r] >= 0
        want = sorted(zip(cat_cost[r][ok], cat_idx[r][ok]))[:5]
        assert list(zip(a[1][r], a[0][r])) == want


def test_choose_method():
    assert d.choose_method(5000, "auto", 5000) == "dense" and d.choose_method(5001, "auto", 5000) == "knn"
    assert d.choose_method(10, "knn") == "knn" and d.choose_method(10 ** 6, "dense") == "dense"
    with pytest.raises(ValueError, match="distance.method must be one of auto, dense, knn; got 'sparse'"):
        d.choose_method(10, "sparse")


def periodic(n, period, f=30, noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(period, f))
    return (base[np.arange(n) % period] + noise * rng.normal(size=(n, f))).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("gated", [False, True])
@pytest.mark.parametrize("m", [0, 2])
def test_knn_loops_are_the_dense_loops(seed, gated, m):
    """Two runs of a periodic clip: the kNN table's transitions are find_loops' on the dense map (the
    gated map with the full map's fill), all of them once k holds every candidate under the threshold,
    and a subset, the cheapest, with a smaller k."""
    n, size, min_length = 260, 5, 5
    X = periodic(n, 23, seed=seed)
    frames = np.arange(n)
    frames[130:] += 1
    contiguous = np.diff(frames) == 1
    rng = np.random.default_rng(seed)
    mode = np.where(rng.random(n) < 0.05, rng.integers(-1, 2, n), 0)
    gate = d.Gate(np.zeros(n, int), mode, rng.uniform(0, 3, n), 2.0) if gated else None
    full = tp.distance_matrix(X, tile=64)
    Dp = dyn.filter_dynamics(full, m=m, contiguous=contiguous) if m else full
    r = np.flatnonzero(contiguous) + 1
    typical = float(np.median(Dp[r, r - 1][np.isfinite(Dp[r, r - 1])]))
    factor = 1.0 if m else 1.5
    kw = dict(min_length=min_length, threshold_factor=factor, neighbourhood=size, typical=typical)
    if gated:
        G = tp.distance_matrix(X, tile=64, gate=gate)
        Dg = dyn.filter_dynamics(G, m=m, contiguous=contiguous) if m else G
        dense = lp.find_loops(Dg, frames, fill=lambda a, b: Dp[a, b], **kw)
    else:
        dense = lp.find_loops(Dp, frames, **kw)
    cells = lambda t: set(zip(t["start"].tolist(), t["end"].tolist()))
    assert len(dense["id"]) > 20
    found = {}
    for k, k_max in ((3, 0), (64, 0), (3, 64)):  # (3, 64): the rows at 3 searched again, up to 64 each
        idx, cost, _ = kn.knn_table(X, k=k, m=m, contiguous=contiguous, min_length=min_length, size=size, gate=gate,
                                   tile=50, threshold=factor * typical, k_max=k_max)
        stats = {}
        found[k, k_max] = lp.find_loops_knn(idx, cost, frames, min_length=min_length, threshold=factor * typical,
                                            stats=stats)
        if k_max or k == 64:
            assert stats["rows_at_k"] == 0
    found[64] = found[64, 0]
    found[3] = found[3, 0]
    assert cells(found[64]) == cells(dense) == cells(found[3, 64])
    by = {c: v for c, v in zip(zip(dense["start"].tolist(), dense["end"].tolist()), dense["cost"])}
    np.testing.assert_allclose([by[c] for c in zip(found[64]["start"].tolist(), found[64]["end"].tolist())],
                               found[64]["cost"], rtol=1e-4, atol=1e-5)  # the GEMM form's float32 rounding
    np.testing.assert_allclose(np.sort(found[64]["future_cost"]), np.sort(dense["future_cost"]), rtol=1e-3)
    assert cells(found[3]) < cells(dense)


def test_flow_dense_and_knn_give_the_same_loops(synthetic_store):
    """The default flow's loops from the dense maps and, forced, from the kNN table: the same transitions."""
    dense = committed(synthetic_store, "loops").table("loops")
    runs = synthetic_store / "runs"
    before = set(runs.iterdir())
    try:
        fishflow("run", "loops", "-S", "distance.method=knn", store=synthetic_store, check=0)
        rec = run_record(synthetic_store)
        assert rec["by_id"]["distance_map"]["metrics"]["knn"] == 1.0
        assert rec["by_id"]["loops"]["metrics"]["knn_rows_at_k"] < 0.01 * len(np.unique(dense["end"]))
        knn = committed(synthetic_store, "loops").table("loops")
        key = lambda t: set(zip(t["start"].tolist(), t["end"].tolist()))
        assert len(key(dense)) >= 20 and key(knn) == key(dense)
    finally:
        # the dense loops are the store's again, and the other tests of this store read its newest run
        # record (metrics, dask report, figures): that of the whole flow, so this test's records go
        fishflow("run", "loops", store=synthetic_store, check=0)
        for p in set(runs.iterdir()) - before:
            p.unlink()


@pytest.mark.slow
def test_knn_loops_on_separately_started_workers_are_the_local_ones(tmp_path):
    """The kNN path on a cluster of a separately started ``dask scheduler`` and two ``dask worker``
    processes (this checkout's fishflow) finds the transitions the synchronous scheduler finds: the
    map's blocks of 64 rows make 15 tiles on and above the diagonal, spread over the workers, then
    merged per row block."""
    small = ["-S", "synthetic.frames=300", "-S", "synthetic.width=320", "-S", "synthetic.height=240",
             "-S", "source.chunk=50", "-S", "distance.method=knn", "-S", "distance.tile=64"]
    with dask_processes() as address:
        fishflow("run", "loops", *small, "--scheduler", address, store=tmp_path / "a", check=0)
    fishflow("run", "loops", *small, "--scheduler", "sync", store=tmp_path / "b", check=0)
    assert run_record(tmp_path / "a")["by_id"]["distance_map"]["metrics"]["knn"] == 1.0
    a, b = (committed(tmp_path / s, "loops").table("loops") for s in "ab")
    order = [np.lexsort((t["end"], t["start"])) for t in (a, b)]
    assert len(a["id"]) >= 20
    for col in ("start", "end", "length"):
        assert np.array_equal(a[col][order[0]], b[col][order[1]]), col
    for col in ("cost", "future_cost"):  # BLAS threads may differ between the two: float32 rounding
        np.testing.assert_allclose(a[col][order[0]], b[col][order[1]], rtol=1e-4, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(p=st.integers(1, 40), q=st.integers(1, 40), size=st.integers(1, 7), seed=st.integers(0, 2**16))
def test_local_minima_of_a_map_are_scipys(p, q, size, seed):
    rng = np.random.default_rng(seed)
    D = rng.integers(0, 4, (p, q)).astype(np.float32)
    D[rng.random(D.shape) < 0.2] = np.inf
    assert np.array_equal(dyn.local_minima(D, size), D <= minimum_filter(D, size=size, mode="constant", cval=np.inf))
