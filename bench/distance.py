"""Distance-map benchmark: tiled dask/zarr map vs bare numpy GEMM vs scipy cdist.

Every figure is a ratio against a baseline timed in the same run (best of ``--repeat``).
Features are random normal float32 (GEMM time does not depend on the values). The gate
uses synthetic but fish-like motion: heading as a smooth random walk (about 4 degrees per
frame), mode from the turn rate, motion area as a slow random walk around 600 px^2.

    python bench/distance.py --sizes 1000 2000 4480 9000
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import dask
import numpy as np
import zarr
from scipy.spatial.distance import cdist

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from fishflow.core import distance as d  # noqa: E402
from fishflow.core import tileplan as tp  # noqa: E402
from fishflow.core.geometry import angle_diff, orientation_bin  # noqa: E402
from fishflow.engine.params import DistanceParams  # noqa: E402
from fishflow.store import read_symmetric  # noqa: E402
from fishflow.runtime.tiling import create_distance_array, tiled_distance  # noqa: E402


def blas_report():
    """BLAS threads as threadpoolctl reports them, or from OpenBLAS itself when it is absent."""
    lines = [f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '<unset>')}, "
             f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '<unset>')}"]
    try:
        from threadpoolctl import threadpool_info
        for info in threadpool_info():
            lines.append(f"threadpoolctl: {info.get('internal_api')} {info.get('version')} "
                         f"threads={info.get('num_threads')} arch={info.get('architecture')}")
    except ImportError:
        lines.append("threadpoolctl: not installed; asking numpy's OpenBLAS directly")
        path = next((ln.split()[-1] for ln in open("/proc/self/maps") if "openblas" in ln.lower()), None)
        if path:
            lib = ctypes.CDLL(path)
            for suffix in ("64_", ""):
                get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
                core = getattr(lib, f"scipy_openblas_get_corename{suffix}", None)
                if get and core:
                    core.restype = ctypes.c_char_p
                    lines.append(f"OpenBLAS {os.path.basename(path)}: threads={get()} "
                                 f"core={core().decode()}")
                    break
    return "\n".join(lines)


def fish_gate(n, seed=0):
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 4.0, n)) % 360
    turn = angle_diff(np.roll(heading, -1), heading)
    mode = np.where(turn > 2.0, 1, np.where(turn < -2.0, -1, 0))
    area = 600 + np.cumsum(rng.normal(0, 5.0, n))
    return d.Gate(orientation_bin(heading), mode, area, 0.1 * float(np.median(area)))


SETTLE = 0.3  # s of idle before each timed call (--settle)
# a size repeats each run about BUDGET / (one numpy GEMM) times, within these: at N = 1000 a GEMM on two
# threads took 36-50 ms (best of 15; medians 54-67 ms) from one process to the next, while the map on one
# BLAS thread took 80-82 ms in five runs of the same hour, so short sizes need many calls before both the
# baseline and the map meet the second core free
BUDGET, MAX_REPEAT = 1.5, 40


def best(runs, repeat, clear=None):
    """Best time of each run, the runs interleaved so that load from other processes hits all alike.

    ``clear`` maps a run to the path it writes, which is removed before each of its calls, outside the time:
    a flow's map is created in a new staging folder and no task removes an old one (removing the last
    call's 4 MB map inside the timing cost 1.5-2 ms at N = 1000, 0.1x of the GEMM).

    Each call starts after ``SETTLE`` seconds of idle. OpenBLAS's idle threads spin (``sched_yield``)
    for 2**28 TSC cycles, about 0.1 s, after every threaded call before they sleep, and this process
    holds two OpenBLAS pools, numpy's (the baseline's ``X @ X.T``) and scipy's (the tiles' ``ssyrk`` /
    ``sgemm``): back to back, the pool of the call before spins on both cores through the next call,
    whichever it is (measured here: a 1000-row diagonal tile 22 -> 37 ms, numpy's ``X @ X.T``
    24 -> 34 ms, medians of 8). A flow worker holds one pool (BLAS on one thread: none), so it never
    pays this; the bench measures each call without it.
    """
    times = {k: [] for k in runs}
    for _ in range(repeat):
        for k, fn in runs.items():
            if k in (clear or {}):
                shutil.rmtree(clear[k], ignore_errors=True)
            time.sleep(SETTLE)
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: min(v) for k, v in times.items()}


def one_blas_thread(fn, *args, **kw):
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1, user_api="blas"):
        return fn(*args, **kw)


def run_tiled(feats, out, n, tile, gate, scheduler, centre=None, norms=None, **kw):
    """The flow's distance map: ``centre`` is the features' column mean and ``norms`` the squared norms of
    the centred rows, which the features task stores beside them (``features.mean``, ``features.sq_norms``);
    None sums the features first, in parallel tasks, and each tile takes its rows' norms."""
    create_distance_array(out, n, tile=tile)
    # as the flow does: a gated map's tiles read a copy of the features in gate order
    sorted_feats = None if gate is None else out + ".gate_features"
    dask.compute(*tiled_distance(feats, out, tile=tile, gate=gate, gate_features=sorted_feats, centre=centre,
                                 norms=norms), scheduler=scheduler, **kw)


def in_memory_tiles(X, tile, centre, norms):
    """The flow's tiles computed from arrays in memory, one after another, results dropped: the map's
    compute (centring, GEMM, clamp, sqrt; the norms given) without zarr I/O and without assembling it."""
    n = len(X)
    _, tiles, _ = tp.tile_plan(n, tile=tile)
    spans = tp.tile_spans(n, tile)
    for I, J in tiles:
        (i0, i1), (j0, j1) = spans[I], spans[J]
        A = X[i0:i1] - centre
        B = A if I == J else X[j0:j1] - centre
        d.distance_tile(A, B, norms[i0:i1], norms[j0:j1], diagonal=I == J, mirror=False)  # as the flow stores them


def write_upper(path, M, tile):
    """Bare zarr write of the tiles the flow stores (on or above the diagonal), from memory."""
    Z = zarr.open_array(create_distance_array(path, len(M), tile=tile), mode="r+")
    spans = tp.tile_spans(len(M), tile)
    for I, J in tp.tile_plan(len(M), tile=tile)[1]:
        (i0, i1), (j0, j1) = spans[I], spans[J]
        Z[i0:i1, j0:j1] = M[i0:i1, j0:j1]


def least_stored_map(raw, sq, n, n_features, out):
    """The least a map kept in files can cost, as one tile: features already centred in a raw file
    (mapped, no copy), their squared norms given, BLAS ``ssyrk`` adding ``-2 X X^T`` onto the norms'
    sum, clamp and root of the lower triangle only, the (n, n) result written over the file ``out``
    that already exists at that size (its pages in the page cache: cheaper than the new file a map
    needs); no dask, no zarr, no centring, no norms: less than the flow's tile does (which, like this,
    leaves the triangle above the diagonal to the map's readers)."""
    import mmap

    from scipy.linalg import blas
    with open(raw, "rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    A = np.frombuffer(mapped, np.float32).reshape(n, n_features)
    G = d.norms_sum(sq, sq, lower=True)  # the flow's diagonal tile's own passes (distance_tile)
    blas.ssyrk(-2.0, A.T, beta=1.0, c=G.T, trans=1, overwrite_c=1)
    d.clamp_root(G, lower=True)
    with open(out, "r+b") as f:
        f.write(G.data)
    del A
    mapped.close()


def _vm_hwm_mb():
    line = next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM"))
    return int(line.split()[1]) / 1024


def peak_child(feats, out, n, tile):
    """Peak RSS (VmHWM) of a fresh process that only builds the map: threaded scheduler, 2 threads of
    1 BLAS thread each (as each flow worker runs it)."""
    code = (f"import sys; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r});"
            "import distance as b;"
            "import tracemalloc; tracemalloc.start(); base = b._vm_hwm_mb();"
            f"import numpy; c = numpy.load({os.path.join(os.path.dirname(feats), f'mean{n}.npy')!r});"
            f"s = numpy.load({os.path.join(os.path.dirname(feats), f'norms{n}.npy')!r});"
            f"b.one_blas_thread(b.run_tiled, {feats!r}, {out!r}, {n}, {tile}, None, 'threads', c, s, num_workers=2);"
            "print(base, b._vm_hwm_mb(), tracemalloc.get_traced_memory()[1] / 2**20)")
    base, peak, traced = map(float, subprocess.check_output([sys.executable, "-c", code]).split())
    return base, peak, traced


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 4480, 9000])
    p.add_argument("--features", type=int, default=2304, help="feature size (48 x 48 grey = 2304)")
    p.add_argument("--tile", type=int, default=0, help="tile side; 0 = tileplan.auto_tile(n, 2), as the flow does")
    p.add_argument("--gated-tile", type=int, default=DistanceParams().gated_tile,
                   help="tile side of the gated map (default: the flow's, distance.gated_tile)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--cdist-rows", type=int, default=1000)
    p.add_argument("--cluster", action=argparse.BooleanOptionalAction, default=True,
                   help="also time a LocalCluster(2 workers x 1 thread), the flow's default scheduler")
    p.add_argument("--settle", type=float, default=SETTLE,
                   help="seconds of idle before each timed call, so no BLAS pool still spins from the call "
                        "before (0 = back to back)")
    a = p.parse_args()
    globals()["SETTLE"] = a.settle
    # as fishflow's CLI does for its driver, where the threads scheduler runs the tiles (and the
    # LocalCluster for its workers): frame- and tile-sized arrays reuse warm heap memory
    from fishflow.runtime.cluster import keep_big_arrays_on_the_heap
    keep_big_arrays_on_the_heap()
    print(blas_report())
    client, stack = None, contextlib.ExitStack()
    if a.cluster:  # the flow's own LocalCluster: 2 workers x 1 thread, BLAS on 1 thread, glibc heap settings
        from fishflow.runtime.cluster import connect
        client = stack.enter_context(connect("local", n_workers=2, progress=False)).client
        for worker, report in client.run(blas_report).items():
            print(f"worker {worker}: " + report.replace("\n", "; "))
    rng = np.random.default_rng(0)
    tmp = tempfile.mkdtemp(prefix="fishflow-bench-")
    print(f"features: random normal float32, F={a.features}; tile={a.tile or 'auto'}, gated tile={a.gated_tile}; "
          f"best of {a.repeat} or more (as many as fit in about {BUDGET:g} s of numpy GEMMs, up to {MAX_REPEAT}); "
          f"{SETTLE:g} s idle before each timed call; store {tmp}")
    for n in a.sizes:
        X = rng.standard_normal((n, a.features), dtype=np.float32)
        feats, out = f"{tmp}/x{n}.zarr", f"{tmp}/d{n}.zarr"
        z = zarr.create_array(store=feats, shape=X.shape, chunks=(256, a.features), dtype="float32",
                              compressors=None, overwrite=True)
        z[:] = X
        tile = a.tile or tp.auto_tile(n, 2)
        gate = fish_gate(n)
        gout = f"{tmp}/g{n}.zarr"
        # what the features task stores beside the features (features.mean, features.sq_norms)
        centre = d.column_mean(X)
        norms = d.centred_sq_norms(X, centre)
        np.save(f"{tmp}/mean{n}.npy", centre)
        np.save(f"{tmp}/norms{n}.npy", norms)
        runs = {"numpy": lambda: X @ X.T,
                "threads x2": lambda: run_tiled(feats, out, n, tile, None, "threads", centre, norms, num_workers=2),
                "threads x1": lambda: run_tiled(feats, out, n, tile, None, "threads", centre, norms, num_workers=1)}
        runs["threads x2, BLAS 1"] = lambda: one_blas_thread(
            run_tiled, feats, out, n, tile, None, "threads", centre, norms, num_workers=2)
        if client is not None:
            runs["LocalCluster 2x1"] = lambda: run_tiled(feats, out, n, tile, None, None, centre, norms)
        runs["gated"] = lambda: run_tiled(feats, gout, n, a.gated_tile, gate, "threads", centre, norms,
                                           num_workers=2)
        runs["no stored mean"] = lambda: one_blas_thread(  # its own output: the error check reads `out`
            run_tiled, feats, out + ".nomean", n, tile, None, "threads", None, num_workers=2)
        X @ X.T  # warm, then a first timing sets the repeat count: short runs vary most on a shared VM
        t0 = time.perf_counter()
        X @ X.T
        repeat = max(a.repeat, min(MAX_REPEAT, int(BUDGET / (time.perf_counter() - t0))))
        t_runs = best(runs, repeat, clear={k: gout if k == "gated" else out + ".nomean" if k == "no stored mean"
                                           else out for k in runs if k != "numpy"})
        # where the time goes, timed after the comparison above so that it cannot disturb it
        M, wout = np.ones((n, n), np.float32), f"{tmp}/w{n}.zarr"
        t_mem, t_read, t_write = best({
            "in memory": lambda: in_memory_tiles(X, tile, centre, norms),
            "zarr read": lambda: zarr.open_array(feats, mode="r")[...],
            "zarr write": lambda: write_upper(wout, M, tile)},
            repeat, clear={"zarr write": wout}).values()
        t_back = best({"read back": lambda: read_symmetric(zarr.open_array(out, mode="r"))}, repeat)["read back"]
        t_least = None
        if n <= 2000:  # where the target is missed: what even the least a stored map can do costs
            raw, Xc = f"{tmp}/xc{n}.bin", X - centre
            Xc.tofile(raw)
            sq = d.sq_norms(Xc)
            Xc = None
            least = f"{tmp}/least{n}.bin"
            np.zeros((n, n), np.float32).tofile(least)
            t_least = best({"numpy": lambda: X @ X.T,
                            "least": lambda: least_stored_map(raw, sq, n, a.features, least)}, repeat)
            os.remove(raw)
            os.remove(least)
        t_np, t_gated, t_nomean = t_runs.pop("numpy"), t_runs.pop("gated"), t_runs.pop("no stored mean")
        sched, t_full = min(t_runs.items(), key=lambda kv: kv[1])
        D = read_symmetric(zarr.open_array(out, mode="r"))
        rows = np.sort(rng.choice(n, 200, replace=False))
        sample = D[np.ix_(rows, rows)]
        D = None
        err = np.abs(sample - cdist(X[rows].astype(float), X[rows].astype(float))) / sample.max()
        m = min(n, a.cdist_rows)
        t_cd = best({"cdist": lambda: cdist(X[:m], X[:m])}, 1)["cdist"] * (n / m) ** 2
        _, _, saved = tp.tile_plan(n, tile=a.gated_tile, gate=gate)
        P = gate.take(slice(None))
        pair_pass = float(d.gate_pass(*P, *P, area_threshold=gate.area_threshold).mean())
        print(f"\nN={n}  map {n * n * 4 / 1e6:.0f} MB, features {X.nbytes / 1e6:.0f} MB, tile {tile}, best of {repeat}")
        print(f"  numpy X @ X.T               {t_np:7.3f} s")
        for k, t in t_runs.items():
            print(f"  tiled -> zarr, {k:18s} {t:7.3f} s  = {t / t_np:.2f} x numpy")
        print(f"  best tiled ({sched})   vs numpy {t_full / t_np:.2f} x (target <= 1.25); every tile "
              f"subtracts the column mean and takes the norms stored with the features (features.mean, "
              f"features.sq_norms)")
        print(f"  without a stored mean (parallel tasks sum the features first; threads x2, BLAS 1): "
              f"{t_nomean:.3f} s = {t_nomean / t_np:.2f} x numpy")
        print(f"  where it goes: the same tiles computed in memory, one after another, {t_mem / t_np:.2f} x numpy; "
              f"bare zarr read of the features {t_read / t_np:.2f} x; bare zarr write of the stored tiles "
              f"(on or above the diagonal) {t_write / t_np:.2f} x")
        if t_least is not None:
            print(f"  the least a stored map can cost (bench.least_stored_map: one tile, features centred and "
                  f"mapped, norms given, ssyrk, root of one triangle, written over an existing file; no dask, zarr "
                  f"or centring): {t_least['least'] / t_least['numpy']:.2f} x numpy (timed again beside it: "
                  f"{t_least['numpy']:.3f} s)")
        print(f"  reading the stored map back whole (store.read_symmetric mirrors the tiles below the diagonal "
              f"and each diagonal tile's triangle): {t_back:.3f} s = {t_back / t_np:.2f} x numpy (paid by each "
              f"reader, not part of the map time)")
        print(f"  cdist (timed on {m} rows, scaled by pairs) {t_cd:8.2f} s  -> tiled is {t_cd / t_full:.1f} x faster "
              f"(target >= 10)")
        print(f"  gated (threads x2, tile {a.gated_tile}) {t_gated:7.3f} s = {t_gated / t_full:.2f} x full tiled; "
              f"work saved {saved:.1%} (pairs passing Eq. 6: {pair_pass:.1%})")
        print(f"  max |tiled - cdist| / max distance on a 200 x 200 sample: {err.max():.1e}")
        if n >= 4480:
            base, peak, traced = peak_child(feats, out, n, tile)
            print(f"  peak RSS of a process building the map: {peak:.0f} MB (after imports {base:.0f} MB; "
                  f"peak of live Python/numpy allocations {traced:.0f} MB); "
                  f"map + features = {(n * n * 4 + X.nbytes) / 2**20:.0f} MiB")
        X = M = None  # free before the next size
        for path in (feats, out, out + ".nomean", gout, gout + ".gate_features", wout):
            shutil.rmtree(path, ignore_errors=True)
        os.remove(f"{tmp}/mean{n}.npy")
        os.remove(f"{tmp}/norms{n}.npy")
    stack.close()
    os.rmdir(tmp)
    print(f"\nmax RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
