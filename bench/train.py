"""Motion-model training benchmark: 200 epochs on 4480 samples vs a bare numpy GEMM.

The paper trains its 4-20-2 back-propagation network on the 4480 frames of its clip in
about 70 s for 200 epochs (Table 1). This trains ``fishflow.core.model.train`` with the
paper's settings on 4480 samples and prints the seconds and the ratio to one numpy
GEMM of the same floating-point operations, timed in the same process (best of
``--repeat``). Both run single-threaded.

Samples come from the ground truth of the built-in synthetic clip (trajectory midline ->
control points -> motion area, truth centroid/heading/mode), so no video is processed;
``--store`` takes ``posture.motion`` from a finished pipeline run instead. The validation
error of the next motion area is printed against the persistence and linear baselines,
with and without learning-rate annealing.

    python bench/train.py
    python bench/train.py --store /tmp/st4480
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads OpenBLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from fishflow.core import model, posture  # noqa: E402
from fishflow.core import swimming  # noqa: E402
from fishflow.core import synthetic as syn  # noqa: E402


def synthetic_motion(n_frames, seed):
    """A ``posture.motion``-like table from the synthetic clip's ground truth."""
    traj = swimming.simulate(n_frames, seed=seed)
    truth = syn.truth_table(traj)
    area = np.array([posture.motion_area(posture.control_points(m)) for m in traj.midline])
    return {"frame": truth["frame"], "valid": np.ones(n_frames, bool), "x": truth["x"],
            "y": truth["y"], "heading_deg": truth["heading_deg"], "motion_area": area,
            "mode": truth["mode"].astype(np.int64)}


def store_motion(root):
    """``posture.motion`` of the newest run in ``root`` that has it."""
    from fishflow.store import Store

    store = Store(root)
    for rec in sorted(store.runs(), key=lambda r: r.get("started", ""), reverse=True):
        for t in rec.get("tasks", []):
            if t.get("id") == "posture" and store.committed("posture", t["key"]) is not None:
                return store.committed("posture", t["key"]).table("motion")
    raise SystemExit(f"{root}: no committed posture.motion")


def train_flops(n_train, n_all, hidden, n_in, n_out, epochs):
    """Multiply-adds x 2 of training: forward + backward per sample per step, plus the
    per-epoch loss evaluation (a forward pass over the training and validation rows)."""
    step = 2 * hidden * (n_in + n_out) + 2 * hidden * (n_in + 2 * n_out)
    evaluate = 2 * hidden * (n_in + n_out) * n_all
    return epochs * (n_train * step + evaluate)


def gemm_seconds(flops, repeat):
    """Best time of one square float32 numpy GEMM of about ``flops`` operations."""
    n = max(int(round((flops / 2) ** (1 / 3))), 1)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(n, n)).astype(np.float32), rng.normal(size=(n, n)).astype(np.float32)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return best, n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=4480, help="samples trained on (first n)")
    ap.add_argument("--store", help="take posture.motion from this store instead")
    ap.add_argument("--delta", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="GEMM repeats (best of)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    if args.store:
        motion = store_motion(args.store)
    else:
        motion = synthetic_motion(args.samples + args.delta, args.seed)
    X, Y, t = model.make_samples(motion, delta=args.delta)
    X, Y, t = X[:args.samples], Y[:args.samples], t[:args.samples]
    tr, va = model.split_blocks(t, seed=args.seed, gap=args.delta)
    print(f"samples {len(X)} (train {len(tr)}, validation {len(va)}), delta {args.delta}, "
          f"source {'store ' + args.store if args.store else 'synthetic truth'}")

    results = {}
    for anneal in (True, False):
        t0 = time.perf_counter()
        w = model.train(X, Y, epochs=args.epochs, seed=args.seed, anneal=anneal,
                        train_idx=tr, val_idx=va)
        secs = time.perf_counter() - t0
        results[anneal] = (secs, w, model.evaluate(w, X, Y, va, tr))

    flops = train_flops(len(tr), len(tr) + len(va), w["W1"].shape[0], X.shape[1], Y.shape[1],
                        args.epochs)
    g_secs, n = gemm_seconds(flops, args.repeat)
    secs = results[True][0]
    print(f"train 4-{w['W1'].shape[0]}-2, {args.epochs} epochs, lr 0.5, momentum 0.5, batch 32: "
          f"{secs:.2f} s ({flops / 1e9:.3f} GFLOP; paper: about 70 s)")
    print(f"numpy GEMM {n}x{n} @ {n}x{n} of the same FLOPs: {g_secs * 1e3:.2f} ms; "
          f"training / GEMM = {secs / g_secs:.0f}x")
    for anneal, (s, w, e) in results.items():
        lt = w["loss_train"]
        print(f"anneal={anneal!s:5}: {s:.2f} s; loss_train epoch 1 {lt[0]:.3f}, 20 {lt[19]:.3f}, "
              f"{len(lt)} {lt[-1]:.3f}; validation rmse of the next motion area: model "
              f"{e['rmse_area_model']:.5f}, persistence {e['rmse_area_persistence']:.5f}, linear "
              f"{e['rmse_area_linear']:.5f}; mode accuracy model {e['mode_acc_model']:.3f}, "
              f"linear {e['mode_acc_linear']:.3f}")


if __name__ == "__main__":
    main()
