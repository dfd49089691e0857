"""Time of the full posture measurement per frame against thinning alone on the same crops.

Run: ``python bench/posture.py [n_frames]``. Crops come from a synthetic clip (always) and from
the real clip ``../shared/data/idtracker_test_A.avi`` when present (fish masks from a median
background). Both timings are taken in this process; the figure to compare is the ratio.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import numpy as np
from skimage.morphology import skeletonize

from fishflow.core import backbone, posture, swimming, synthetic

REAL_CLIP = Path(__file__).resolve().parents[2] / "shared" / "data" / "idtracker_test_A.avi"


def synthetic_crops(n):
    traj = swimming.simulate(n, width=640, height=480, seed=0)
    frames, masks = synthetic.render(traj, 0, n, seed=0)
    out = []
    for f, m in zip(frames, masks):
        r, c = np.nonzero(m)
        box = (slice(max(r.min() - 2, 0), r.max() + 3), slice(max(c.min() - 2, 0), c.max() + 3))
        out.append((m[box], f[box].mean(-1)))
    return out


def real_crops(n):
    cap = cv2.VideoCapture(str(REAL_CLIP))
    grey = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        grey.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)[:, :955])
    grey = np.stack(grey)
    bg = np.median(grey[np.linspace(0, len(grey) - 1, 50).astype(int)], axis=0).astype(np.uint8)
    out = []
    for g in grey:
        fg = cv2.morphologyEx((cv2.subtract(bg, g) > 25).astype(np.uint8), cv2.MORPH_OPEN,
                              np.ones((3, 3), np.uint8))
        k, lab, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
        for i in range(1, k):
            x, y, w, h, a = stats[i]
            if 100 <= a <= 800:  # single fish
                box = (slice(max(y - 2, 0), y + h + 2), slice(max(x - 2, 0), x + w + 2))
                out.append((lab[box] == i, g[box]))
                break
        if len(out) == n:
            break
    return out


def best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench(name, crops):
    n = len(crops)

    def thinning():
        for m, _ in crops:
            skeletonize(np.pad(m, 1))

    def full():
        res = [backbone.skeleton_backbone(m, gray=g) for m, g in crops]
        pts = np.stack([r["points"] for r in res])
        th = np.stack([r["thickness"] for r in res])
        dk = np.stack([r["darkness"] for r in res])
        ok = np.array([r["ok"] for r in res])
        centre = np.nanmean(pts, axis=1)
        posture.measure_sequence(pts, th, centre, ok, darkness=dk)

    t_thin, t_full = best_of(thinning), best_of(full)
    print(f"{name}: {n} crops, thinning alone {1e3 * t_thin / n:.3f} ms/frame, "
          f"full posture {1e3 * t_full / n:.3f} ms/frame, ratio full/thinning {t_full / t_thin:.1f}")


def main():
    cv2.setNumThreads(1)
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    bench("synthetic", synthetic_crops(n))
    if REAL_CLIP.exists():
        bench("idtracker_test_A", real_crops(n))
    else:
        print(f"real clip {REAL_CLIP} absent: skipped")


if __name__ == "__main__":
    main()
