"""Ingest benchmark: source + background + segment frames per second against a bare OpenCV decode loop
of the same file, and peak resident memory of the whole run (driver + dask workers).

    python bench/ingest.py [--frames 4480] [--width 640] [--height 480] [--scheduler local] [--repeat 3]

The clip is the built-in synthetic fish written to an MJPG AVI first (not timed). The run is
``fishflow run segment``: source, background and segment as one pass (README, "One pass over the
frames"); after the first round it also times them one by one (``--no-one-pass``; ``--no-apart`` skips
that). Each run is timed between two bare decodes of the clip, one right before it and one right after
(the VM's speed drifts within minutes): the ratio is to their mean, and to each of them.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import psutil

ROOT = Path(__file__).resolve().parents[1]


def decode_loop(path) -> tuple[float, int]:
    cap = cv2.VideoCapture(str(path))
    n = 0
    t0 = time.perf_counter()
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    return time.perf_counter() - t0, n


def raw_write(work, frame_bytes, chunk, n) -> float:
    """Seconds to write ``n`` frames of zeros-free bytes as ``chunk``-frame files (page cache, fsync-free)."""
    import numpy as np

    block = np.random.default_rng(0).integers(0, 256, chunk * frame_bytes, dtype=np.uint8)
    folder = Path(work) / "rawwrite"
    folder.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    for i in range(0, n, chunk):
        with open(folder / f"{i}", "wb") as f:
            f.write(memoryview(block)[:min(chunk, n - i) * frame_bytes])
    seconds = time.perf_counter() - t0
    import shutil

    shutil.rmtree(folder)
    return seconds


def tree_rss(proc: psutil.Process) -> int:
    total = 0
    for p in [proc] + proc.children(recursive=True):
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total


def ingest_run(cmd, store):
    """Run ``cmd`` (``fishflow run segment`` into a new ``store``): its run record, wall seconds and the
    peak resident memory of its process tree."""
    if store.exists():
        import shutil

        shutil.rmtree(store)
    t0 = time.perf_counter()
    proc = psutil.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peak = [0]

    def watch():
        while proc.poll() is None:
            peak[0] = max(peak[0], tree_rss(proc))
            time.sleep(0.05)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    out, _ = proc.communicate()
    wall = time.perf_counter() - t0
    th.join()
    if proc.returncode:
        print(out)
        sys.exit(proc.returncode)
    return json.loads(sorted((store / "runs").glob("*.json"))[-1].read_text()), wall, peak[0]


def ingest_tasks(rec):
    """The run record's entries of source, background and segment."""
    return [t for t in rec["tasks"] if t["id"] in ("source", "background", "segment")]


def task_span(rec):
    """From the first of source, background and segment starting to the last one's commit, the gaps
    between tasks included (a sum of task seconds would leave those out, and count twice any time in
    which tasks ran side by side)."""
    ours = ingest_tasks(rec)
    return max(t["finished"] for t in ours) - min(t["started"] for t in ours)


def bracketed_run(clip, cmd, store):
    """One round: a bare decode of ``clip``, the ingest run, and a bare decode again, back to back, so
    that the baseline is timed on both sides of the run it is set against (this VM's speed drifts by
    tens of percent within minutes). Returns both decode times, the frames decoded and ``ingest_run``'s
    record, wall seconds and peak memory."""
    # Files just deleted (a bench write, an earlier run's frames and workers) leave their memory freshly
    # touched, and a run would write into it several times faster than into memory the VM has not
    # touched yet. Freed pages go back to the host after about 2 s (free page reporting): wait first.
    time.sleep(5)
    before, n = decode_loop(clip)
    rec, wall, peak = ingest_run(cmd, store)
    after, _ = decode_loop(clip)
    return before, after, n, rec, wall, peak


def ratio(before, after, seconds):
    """The bare decode against ``seconds``: the mean of the decodes timed before and after the run."""
    return (before + after) / 2 / seconds


def ratio_text(before, after, seconds):
    """:func:`ratio`, then the ratio to each of the two decodes."""
    return (f"{ratio(before, after, seconds):.2f} (to the decode before the run: {before / seconds:.2f}, "
            f"after it: {after / seconds:.2f})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of (bare decode, the ingest run, bare decode): on a shared VM whose speed drifts, "
                         "each round's own ratio and their median say more than one")
    ap.add_argument("--apart", action=argparse.BooleanOptionalAction, default=True,
                    help="also time the three tasks one by one (fishflow run --no-one-pass), between bare decodes "
                         "of their own")
    ap.add_argument("--store", default=None, help="store location (default: WORKDIR/store)")
    ap.add_argument("-S", dest="overrides", action="append", default=[], help="extra parameter, key=value")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="fishflow-bench-"))
    clip = work / "clip.avi"
    if not clip.exists():
        subprocess.run([sys.executable, "-m", "fishflow", "synth", "--out", str(clip), "--frames", str(args.frames),
                        "--width", str(args.width), "--height", str(args.height)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
    raw = args.frames * args.width * args.height * 3
    print(f"clip: {clip} ({clip.stat().st_size / 1e6:.0f} MB on disk, {raw / 2**30:.2f} GiB raw), "
          f"{args.frames} frames {args.width}x{args.height}")
    # the disk's figures first, so that the bare decode is timed right before the run (and again right after)
    n = args.frames
    write_s = raw_write(work, args.width * args.height * 3, 32, n)
    print(f"bare write of the raw frames to new files beside the store: {write_s:.2f} s = "
          f"{raw / write_s / 1e9:.2f} GB/s (what storing the frames costs this filesystem, one writer)")
    store = Path(args.store) if args.store else work / "store"
    cmd = [sys.executable, "-m", "fishflow", "run", "segment", "--store", str(store), "--scheduler", args.scheduler,
           "-S", f"source.path={clip}"] + [x for kv in args.overrides for x in ("-S", kv)]
    decode_s, decode_after, n, rec, wall, peak_rss = bracketed_run(clip, cmd, store)
    tasks = {t["id"]: t["seconds"] for t in rec["tasks"]}
    ours = ingest_tasks(rec)
    first = min(t["started"] for t in ours)
    work_s = task_span(rec)
    at = {t["id"]: t["started"] - first for t in ours}
    print(f"bare OpenCV decode loop, timed right before the run and right after it: {decode_s:.2f} s and "
          f"{decode_after:.2f} s = {n / decode_s:.0f} and {n / decode_after:.0f} frames/s")
    print("task seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in tasks.items()) +
          f" (started at: source {at['source']:.2f} s, background {at['background']:.2f} s, "
          f"segment {at['segment']:.2f} s)")
    print(f"source+background+segment (first start to last commit): {work_s:.2f} s = {n / work_s:.0f} frames/s "
          f"(whole command incl. start-up and cluster: {wall:.2f} s = {n / wall:.0f} frames/s)")
    print(f"ratio to bare decode (task time): {ratio_text(decode_s, decode_after, work_s)}  (target >= 0.5)")
    decode_m = (decode_s + decode_after) / 2
    floor = (decode_m + write_s) / (os.cpu_count() or 1)
    print(f"floor for decoding and storing the frames alone, split over {os.cpu_count()} cores: {floor:.2f} s; "
          f"source+background+segment take {work_s / floor:.2f} x that")
    one_pass = all("one pass" in (t.get("reason") or "") for t in ours)
    if one_pass:
        print(f"they ran as one pass (decode, store, segment each chunk): it cannot beat the decode split over the "
              f"cores ({decode_m / (os.cpu_count() or 1):.2f} s) nor the disk taking the frames ({write_s:.2f} s); "
              f"it took {work_s:.2f} s")
    print(f"ratio to bare decode (whole command): {decode_m / wall:.2f}")
    print(f"peak resident memory, driver + workers: {peak_rss / 2**30:.2f} GiB (target <= 1.5 GB; raw clip "
          f"{raw / 2**30:.2f} GiB)")
    print(f"CPU cores: {os.cpu_count()}, scheduler: {args.scheduler}")
    if args.apart:  # the same run with the three tasks one by one: what the one pass saves (or costs) here
        d0, d1, _, rec_a, _, peak_a = bracketed_run(clip, cmd + ["--no-one-pass"], store)
        w_a = task_span(rec_a)
        secs = ", ".join(f"{t['id']} {t['seconds']:.2f}" for t in ingest_tasks(rec_a))
        print(f"the three tasks one by one (fishflow run --no-one-pass), between bare decodes of {d0:.2f} and "
              f"{d1:.2f} s: {w_a:.2f} s ({secs}), ratio {ratio_text(d0, d1, w_a)}, peak {peak_a / 2**30:.2f} GiB")
    if args.repeat > 1:
        ratios = [ratio(decode_s, decode_after, work_s)]
        for k in range(2, args.repeat + 1):
            d0, d1, _, rec_k, _, peak_k = bracketed_run(clip, cmd, store)
            w_s = task_span(rec_k)
            ratios.append(ratio(d0, d1, w_s))
            secs = ", ".join(f"{t['id']} {t['seconds']:.2f}" for t in rec_k["tasks"])
            print(f"round {k}: bare decode {d0:.2f} s before, {d1:.2f} s after, source+background+segment "
                  f"{w_s:.2f} s ({secs}), ratio {ratio_text(d0, d1, w_s)}, peak {peak_k / 2**30:.2f} GiB")
        print(f"ratio to bare decode in {len(ratios)} rounds: {', '.join(f'{r:.2f}' for r in ratios)}; "
              f"median {statistics.median(ratios):.2f}, lowest {min(ratios):.2f}  (target >= 0.5)")


if __name__ == "__main__":
    main()
