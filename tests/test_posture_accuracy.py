"""Motion parameters against the synthetic source's ground truth, through segmentation as the flow does."""
import cv2
import numpy as np
import pytest

from fishflow.core import backbone, posture, segment as seg, swimming, synthetic
from fishflow.tasks.posture import truth_metrics
from fishflow.core.tracking import choose_fish, track_blobs

CASES = [((640, 480), 0, "dark"), ((640, 480), 1, "koi"), ((640, 480), 4, "dark"),
         ((1280, 720), 2, "dark"), ((1280, 720), 3, "koi")]


def _measure(size, seed, color):
    n = 500 if size[0] <= 640 else 250
    w, h = size
    traj = swimming.simulate(n, width=w, height=h, seed=seed)
    frames, _ = synthetic.render(traj, 0, n, color=color, seed=seed)
    plate = seg.background_plate(frames[:: max(1, n // 50)])
    labels, blobs = seg.segment_frames(frames, plate, polarity="dark" if color == "dark" else "light")
    fish = choose_fish(track_blobs(blobs, gate_px=30, max_gap=2), blobs, n, choice="largest")
    lab = np.asarray(fish["label"])
    masks = (labels == lab[:, None, None]) & (lab[:, None, None] > 0)
    gray = np.stack([cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames])  # as the posture task does
    bb = backbone.crop_backbones(masks, fish["x0"], fish["y0"], fish["x1"], fish["y1"], fish["valid"], gray=gray)
    res = posture.measure_sequence(bb["points"], bb["thickness"], np.stack([fish["x"], fish["y"]], 1),
                                   np.asarray(fish["valid"], bool) & bb["ok"], darkness=bb["darkness"])
    return truth_metrics(res["motion"], synthetic.truth_table(traj)), res["motion"]


@pytest.mark.slow
@pytest.mark.parametrize("size,seed,color", CASES)
def test_motion_parameters_against_ground_truth(size, seed, color):
    m, motion = _measure(size, seed, color)
    print(f"{size[0]}x{size[1]} seed {seed} {color}: valid {np.mean(motion['valid']):.3f}, " +
          ", ".join(f"{k} {v:.3f}" for k, v in m.items()))
    assert np.mean(motion["valid"]) >= 0.95
    assert m["heading_err_median"] <= 5 and m["heading_err_p95"] <= 15
    assert m["head_tail_swaps"] <= 0.01
    assert m["mode_agreement"] >= 0.9
    assert m["area_bend_spearman"] >= 0.8
    assert m["centroid_err_median"] <= 1.0
