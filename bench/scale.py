"""Scale benchmark: transitions by tiled kNN (``runtime.tiling.tiled_knn``) against a bare GEMM of the same pairs.

For each source and size: the kNN table as the flow computes it (dask threads, 2 workers of 1 BLAS thread,
features read from an uncompressed zarr array, the threshold's probe cells included) and, interleaved with
it in the same process, a bare BLAS call per tile of the same plan (``ssyrk`` on the diagonal, ``sgemm``
off it) on 2 threads of 1 BLAS thread, from features in memory: the kNN's rate is the bare GEMM's time
over the kNN's (medians of ``--repeat``). Peak RSS is VmHWM of a fresh process that only builds the table
(median of ``--rss-runs``). Where the dense answer fits (``--recall-max`` rows), the recall of the table
against the brute force over the dense filtered map (the same candidates: eligible local minima, gated).

Sources: ``synthetic`` features (runs of a swimming cycle: a tail-beat phase and a slow bend, projected to
2304 values, with noise; mode and motion area from the bend), and with ``--library STORE`` the pooled
library of a finished run (its ``features.x``, ``features.frames`` and ``posture.motion``; the first N rows).

    python bench/scale.py --write-clip lib.avi                  # 8 fish x 4500 frames: 36,000 rows
    fishflow run render -S source.path=lib.avi --store lib/store
    python bench/scale.py --sizes 4480 9000 36000 --library lib/store
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from fishflow.core import distance as d  # noqa: E402
from fishflow.core import dynfilter as dyn  # noqa: E402
from fishflow.core import knn as kn  # noqa: E402
from fishflow.core import tileplan as tp  # noqa: E402
from fishflow.core import loops as lp  # noqa: E402
from fishflow.engine.params import DistanceParams, LoopParams  # noqa: E402

SETTLE = 0.3  # s idle before each timed call: OpenBLAS's idle threads spin for about 0.1 s after a call


def synthetic_source(n, f, seed=0, run_frames=4500):
    """``(features writer, frames, gate)``: runs of ``run_frames`` rows (one fish each, a separator row
    between runs, as the pooled library), each a swimming cycle seen by a fixed random projection."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(6, f)).astype(np.float32)
    run = np.arange(n) // run_frames
    frames = np.arange(n) + run  # a gap after each run
    beat = np.cumsum(rng.uniform(0.25, 0.45, n))  # rad per frame
    bend = np.zeros(n)
    for t in range(1, n):  # a slow bend, now and then reversed
        bend[t] = 0.97 * bend[t - 1] + rng.normal(0, 0.08)
    bend = np.tanh(bend)
    mode = np.where(bend > 0.3, 1, np.where(bend < -0.3, -1, 0))
    area = 0.1 * bend + rng.normal(0, 0.005, n)
    gate = d.Gate(np.zeros(n, int), mode, area, DistanceParams().area_threshold)

    def rows(r0, r1):
        z = np.stack([np.cos(beat[r0:r1]), np.sin(beat[r0:r1]), bend[r0:r1], bend[r0:r1] ** 2,
                      np.cos(2 * beat[r0:r1]) * bend[r0:r1], np.ones(r1 - r0)], axis=1)
        noise = np.random.default_rng(seed + 1 + r0).normal(0, 0.15, (r1 - r0, f))
        return (z @ basis + noise).astype(np.float32)

    return rows, frames, gate


def library_source(store, n):
    """The first ``n`` rows of the pooled library of the newest run in ``store``, or None if it has fewer."""
    import glob

    from fishflow.store import Store
    st = Store(store)
    tasks = {}
    for p in sorted(glob.glob(os.path.join(store, "runs", "*.json"))):
        for t in json.load(open(p))["tasks"]:
            tasks[t["id"]] = t["key"]
    feats, motion = st.committed("features", tasks["features"]), st.committed("posture", tasks["posture"])
    X = feats.array("x")
    if X.shape[0] < n:
        return None
    frames = np.asarray(feats.array("frames")[:n])
    mot = motion.table("motion")
    gate = d.Gate(np.zeros(n, int), np.asarray(mot["mode"])[frames], np.asarray(mot["motion_area"])[frames],
                  DistanceParams().area_threshold)
    return (lambda r0, r1: np.asarray(X[r0:r1], np.float32)), frames, gate


def write_features(path, rows, n, f, chunk=512):
    import zarr
    z = zarr.create_array(store=path, shape=(n, f), chunks=(chunk, f), dtype="float32", compressors=None,
                          overwrite=True)
    total = np.zeros(f, np.float64)
    for r0 in range(0, n, chunk):
        block = rows(r0, min(n, r0 + chunk))
        z[r0:r0 + len(block)] = block
        total += block.sum(axis=0, dtype=np.float64)
    centre = (total / n).astype(np.float32)
    norms = np.concatenate([d.centred_sq_norms(np.asarray(z[r0:r0 + chunk]), centre) for r0 in range(0, n, chunk)])
    return centre, norms


def knn_run(path, n, frames, gate, centre, norms, tile, k):
    """The flow's kNN table (``distance_map`` past dense_max_rows), on dask threads x 2, BLAS 1 thread."""
    import dask
    from threadpoolctl import threadpool_limits

    from fishflow.runtime.tiling import tiled_knn
    lpar, dpar = LoopParams(), DistanceParams()
    a, b = lp.spread_pairs(n)
    r = np.arange(1, n)
    probes = (np.concatenate([r, a]), np.concatenate([r - 1, b]))
    with threadpool_limits(limits=1, user_api="blas"):
        blocks, probed = tiled_knn(path, tile=tile, k=k, m=dpar.filter_m, contiguous=np.diff(frames) == 1,
                                   min_length=lpar.min_length, size=lpar.neighbourhood, gate=gate, probes=probes,
                                   centre=centre, norms=norms, workers=2)
        *parts, _ = dask.compute(*blocks, probed, scheduler="threads", num_workers=2)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def gemm_run(Xc, tile):
    """A bare BLAS call per tile of the same plan, on 2 threads of 1 BLAS thread: the rate to reach."""
    from scipy.linalg import blas
    from threadpoolctl import threadpool_limits
    spans = tp.tile_spans(len(Xc), tile)
    diag, off = kn.knn_plan(len(Xc), tile)
    jobs = [(I, I) for g in diag for I, _ in g] + off

    def one(job):
        I, J = job
        A = Xc[slice(*spans[I])]
        if I == J:
            blas.ssyrk(1.0, A.T, trans=1)
        else:
            blas.sgemm(1.0, Xc[slice(*spans[J])].T, A.T, trans_a=1)

    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(2) as pool:
        list(pool.map(one, jobs))


def dense_reference(X, frames, gate, k, band=256):
    """Brute force over the dense filtered map: each row's k cheapest eligible local minima whose filter
    window passes Eq. 6, by (cost, index), the map held whole (n x n float32) with its filter."""
    from scipy.ndimage import minimum_filter
    lpar, dpar = LoopParams(), DistanceParams()
    n, m, size = len(X), dpar.filter_m, lpar.neighbourhood
    contiguous = np.diff(frames) == 1
    Dp = dyn.filter_dynamics(tp.distance_matrix(X, tile=tp.auto_tile(n, 2)), m=m, contiguous=contiguous)
    lo, hi = size // 2, size - size // 2 - 1
    run = dyn.run_ids(contiguous, n)
    b, md, a = gate.take(slice(None))
    idx, cost = np.full((n, k), -1, np.int64), np.full((n, k), np.inf, np.float32)
    cols = np.arange(n)
    for r0 in range(0, n, band):
        r1 = min(n, r0 + band)
        w0, w1 = max(0, r0 - lo), min(n, r1 + hi)
        M = minimum_filter(Dp[w0:w1], size=size, mode="constant", cval=np.inf)[r0 - w0:r1 - w0]
        C = np.where(Dp[r0:r1] <= M, Dp[r0:r1], np.inf)
        rows = np.arange(r0, r1)
        for kk in range(-m, m):
            ri, ci = np.clip(rows + kk, 0, n - 1), np.clip(cols + kk, 0, n - 1)
            ok = np.equal.outer(md[ri], md[ci]) & (np.abs(np.subtract.outer(a[ri], a[ci])) <= gate.area_threshold)
            C[~ok] = np.inf
        C[~kn.knn_eligible(rows[:, None], cols[None, :], run, lpar.min_length)] = np.inf
        order = np.lexsort((np.broadcast_to(cols, C.shape), C), axis=1)[:, :k]
        c = np.take_along_axis(C, order, 1)
        idx[r0:r1] = np.where(np.isfinite(c), order, -1)
        cost[r0:r1] = c
    return idx, cost


def recall(idx, ref):
    """Share of the reference's (finite) entries that the table holds, over all rows."""
    hit = total = 0
    for a, b in zip(idx, ref):
        want = set(b[b >= 0].tolist())
        total += len(want)
        hit += len(want & set(a[a >= 0].tolist()))
    return hit / total if total else 1.0


def vm_hwm_mb():
    return int(next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")).split()[1]) / 1024


def prepare(source, n, f, tmp, library):
    got = synthetic_source(n, f) if source == "synthetic" else library_source(library, n)
    if got is None:
        return None
    rows, frames, gate = got
    path = os.path.join(tmp, f"{source}{n}.zarr")
    centre, norms = write_features(path, rows, n, f)
    np.save(path + ".centre.npy", centre)
    np.save(path + ".norms.npy", norms)
    return path, frames, gate


def child(args):
    """One (source, size) in this process: ``--child time`` (interleaved kNN and GEMM, then the recall) or
    ``--child rss`` (one kNN table, then VmHWM). Prints one JSON line."""
    import zarr
    from fishflow.runtime.cluster import keep_big_arrays_on_the_heap
    keep_big_arrays_on_the_heap()  # as the CLI does where the threads scheduler runs the tiles
    got = library_source(args.library, args.n) if args.source == "library" else synthetic_source(args.n, args.f)
    _, frames, gate = got
    path = os.path.join(args.tmp, f"{args.source}{args.n}.zarr")
    centre, norms = np.load(path + ".centre.npy"), np.load(path + ".norms.npy")
    n, tile, k = args.n, args.tile or tp.auto_tile(args.n, 2), args.k
    out = {"source": args.source, "n": n, "tile": tile, "k": k}
    if args.child == "rss":
        base = vm_hwm_mb()
        knn_run(path, n, frames, gate, centre, norms, tile, k)
        out.update(rss_after_imports=base, rss=vm_hwm_mb())
        print(json.dumps(out))
        return
    Xc = np.asarray(zarr.open_array(path, mode="r")[...]) - centre
    kn.knn_table(Xc[:300], k=k, size=5)  # imports and first calls outside the timings
    gemm_run(Xc[:300], 100)
    t_knn, t_gemm = [], []
    for _ in range(args.repeat):
        time.sleep(SETTLE)
        t0 = time.perf_counter()
        idx, cost = knn_run(path, n, frames, gate, centre, norms, tile, k)
        t_knn.append(time.perf_counter() - t0)
        time.sleep(SETTLE)
        t0 = time.perf_counter()
        gemm_run(Xc, tile)
        t_gemm.append(time.perf_counter() - t0)
    out.update(knn=t_knn, gemm=t_gemm, rows_full=float(np.mean(np.isfinite(cost[:, -1]))))
    if n <= args.recall_max:
        Xc = None
        X = np.asarray(zarr.open_array(path, mode="r")[...])
        ref, _ = dense_reference(X, frames, gate, k)
        out["recall"] = recall(idx, ref)
    print(json.dumps(out))


def write_clip(path, *, fish, frames, tank, cols, seed=0, fps=25.0):
    """A long clip of ``fish`` fish, each in its own ``tank`` (w, h) tank (``synthetic.mosaic``), as an AVI:
    the source of a pooled library of about ``fish * frames`` rows."""
    from fishflow.core import swimming, synthetic
    from fishflow.io.video import VideoWriter
    trajs = [swimming.simulate(frames, width=tank[0], height=tank[1], seed=seed + k, fps=fps) for k in range(fish)]
    rows = -(-fish // cols)
    with VideoWriter(path, fps, (cols * tank[0], rows * tank[1])) as out:
        for s in range(0, frames, 64):
            block, _ = synthetic.mosaic(trajs, s, min(frames, s + 64), cols=cols, seed=seed)
            for frame in block:
                out.write(frame)
    print(f"wrote {path}: {fish} fish in {cols} x {rows} tanks of {tank[0]} x {tank[1]} px, {frames} frames")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write-clip", metavar="AVI", help="only write the several-fish clip (--fish, --frames, --tank, "
                                                       "--cols) and exit")
    p.add_argument("--fish", type=int, default=8)
    p.add_argument("--frames", type=int, default=4500)
    p.add_argument("--tank", default="256x192", help="each fish's tank, WxH px")
    p.add_argument("--cols", type=int, default=4)
    p.add_argument("--sizes", type=int, nargs="+", default=[4480, 9000, 36000])
    p.add_argument("--library", help="a store whose newest run has features and posture (the pooled library)")
    p.add_argument("--sources", nargs="+", default=None, help="synthetic and/or library (default: both if "
                                                             "--library is given)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--rss-runs", type=int, default=3)
    p.add_argument("--k", type=int, default=DistanceParams().knn_k)
    p.add_argument("--tile", type=int, default=0, help="0 = tileplan.auto_tile(n, 2), as the flow does")
    p.add_argument("--recall-max", type=int, default=9000, help="largest n whose dense answer is computed")
    p.add_argument("-f", type=int, default=2304, help="feature size of the synthetic source")
    p.add_argument("--child", choices=("time", "rss"), help=argparse.SUPPRESS)
    p.add_argument("--source", help=argparse.SUPPRESS)
    p.add_argument("-n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--tmp", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.write_clip:
        w, h = (int(v) for v in a.tank.split("x"))
        return write_clip(a.write_clip, fish=a.fish, frames=a.frames, tank=(w, h), cols=a.cols)
    if a.child:
        return child(a)
    sources = a.sources or (["synthetic", "library"] if a.library else ["synthetic"])
    tmp = tempfile.mkdtemp(prefix="fishflow-scale-")
    print(f"kNN k={a.k}, tile {a.tile or 'auto'}, medians of {a.repeat} (RSS: of {a.rss_runs}); 2 workers x 1 BLAS "
          f"thread; {SETTLE:g} s idle before each timed call; features in {tmp}")
    print(f"{'source':10s} {'rows':>6s} {'tile':>5s} {'GEMM s':>8s} {'kNN s':>8s} {'rate':>6s} {'peak RSS MB':>12s} "
          f"{'recall':>7s}  runs (kNN / GEMM s)")
    rows = []
    for source in sources:
        for n in a.sizes:
            got = prepare(source, n, a.f, tmp, a.library)
            if got is None:
                print(f"{source:10s} {n:6d}  (the library has fewer rows)")
                continue
            cmd = [sys.executable, os.path.abspath(__file__), "--source", source, "-n", str(n), "--tmp", tmp,
                   "--k", str(a.k), "--tile", str(a.tile), "--repeat", str(a.repeat), "--recall-max",
                   str(a.recall_max), "-f", str(a.f)] + (["--library", a.library] if a.library else [])
            res = json.loads(subprocess.check_output(cmd + ["--child", "time"]).splitlines()[-1])
            rss = [json.loads(subprocess.check_output(cmd + ["--child", "rss"]).splitlines()[-1])
                   for _ in range(a.rss_runs)]
            t_knn, t_gemm = float(np.median(res["knn"])), float(np.median(res["gemm"]))
            peak = float(np.median([r["rss"] for r in rss]))
            rec = f"{res['recall']:.4f}" if "recall" in res else "-"
            runs = " ".join(f"{x:.2f}" for x in res["knn"]) + " / " + " ".join(f"{x:.2f}" for x in res["gemm"])
            peaks = " ".join(f"{r['rss']:.0f}" for r in rss)
            print(f"{source:10s} {n:6d} {res['tile']:5d} {t_gemm:8.2f} {t_knn:8.2f} {t_gemm / t_knn:6.2f} {peak:12.0f} "
                  f"{rec:>7s}  {runs}; RSS {peaks} (after imports {rss[0]['rss_after_imports']:.0f}); "
                  f"rows with k candidates {res['rows_full']:.2f}", flush=True)
            rows.append(res)
            shutil.rmtree(got[0], ignore_errors=True)
    shutil.rmtree(tmp, ignore_errors=True)
    print("targets: rate >= 0.70 at 36000 rows, peak RSS <= 4096 MB, recall >= 0.99 at 9000 rows")


if __name__ == "__main__":
    main()
