"""The store's own chunk I/O against zarr's API, end to end: the whole default flow (source to render)
on one clip, run with the store's chunk files (mapped reads, O_DIRECT frames) and with every array
through zarr (``FISHFLOW_STORE_IO=zarr``), alternately, each into a fresh store.

    python bench/store_io.py [--frames 4480] [--width 640] [--height 480] [--repeat 3] [--target render]

Each round runs both ways back to back (the order alternates between rounds, as the VM's speed drifts);
the ratio is zarr's wall time over the store's own, per round, and its median. Issue 29's rule: the
store keeps its own I/O only if that ratio is at least 1.5.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_run(clip, store, target, io, extra):
    if store.exists():
        shutil.rmtree(store)
    env = {**os.environ, "FISHFLOW_STORE_IO": io}
    cmd = [sys.executable, "-m", "fishflow", "run", target, "--store", str(store), "-S", f"source.path={clip}",
           *[x for kv in extra for x in ("-S", kv)]]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        print(p.stdout[-3000:], p.stderr[-3000:])
        sys.exit(p.returncode)
    done = [line for line in p.stdout.splitlines() if line.startswith("done:")]
    shutil.rmtree(store, ignore_errors=True)  # a 4480-frame store holds about 4 GiB of frames
    return wall, done[-1] if done else ""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--target", default="render")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("-S", dest="overrides", action="append", default=[], help="extra parameter, key=value")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="fishflow-storeio-"))
    clip = work / "clip.avi"
    if not clip.exists():  # written beside, then renamed: a bench killed while writing leaves no half clip
        part = work / "clip.part.avi"
        part.unlink(missing_ok=True)
        subprocess.run([sys.executable, "-m", "fishflow", "synth", "--out", str(part), "--frames", str(args.frames),
                        "--width", str(args.width), "--height", str(args.height)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        part.rename(clip)
    print(f"clip: {args.frames} frames {args.width}x{args.height}; fishflow run {args.target}, fresh store each time")
    ratios = []
    for r in range(args.repeat):
        order = ("own", "zarr") if r % 2 == 0 else ("zarr", "own")
        secs = {}
        for io in order:
            secs[io], done = one_run(clip, work / f"store-{io}", args.target, io, args.overrides)
            print(f"  round {r + 1} {io:>4}: {secs[io]:7.1f} s wall   {done}", flush=True)
        ratios.append(secs["zarr"] / secs["own"])
        print(f"round {r + 1}: zarr / own = {ratios[-1]:.2f}", flush=True)
    print(f"median zarr / own over {len(ratios)} rounds: {statistics.median(ratios):.2f} "
          f"(the store's own I/O stays only at >= 1.5)")


if __name__ == "__main__":
    main()
