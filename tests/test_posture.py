import cv2
import numpy as np
import pytest
from scipy.stats import spearmanr

from fishflow.core import backbone as B
from fishflow.core import posture as P
from fishflow.core.geometry import angle_diff, screen_angle

cv2.setNumThreads(1)


def bar(rows=(10, 19), cols=(10, 60), shape=(30, 70)):
    m = np.zeros(shape, bool)
    m[rows[0]:rows[1], cols[0]:cols[1]] = True
    return m


def arc_mask(radius=40.0, theta=np.pi / 2, half_width=3.5, size=120, mirror=False):
    """A bent bar: circular arc of the given turning angle, centre of curvature above it (y
    smaller), walked from left (tail) to right (head) it turns counter-clockwise on screen."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    cy = 10.0 if not mirror else size - 11.0
    r = np.hypot(xx - 60, yy - cy)
    a = np.arctan2(yy - cy, xx - 60)
    centre = np.pi / 2 if not mirror else -np.pi / 2
    off_centre = np.abs(angle_diff(np.degrees(a), np.degrees(centre)))
    return (np.abs(r - radius) <= half_width) & (off_centre <= np.degrees(theta) / 2)


def head_right(points):
    return points if points[0, 0] > points[-1, 0] else points[::-1]


def segment_area(theta):
    """Circular segment between an arc of turning angle theta and its chord, over length**2."""
    return (theta - np.sin(theta)) / (2 * theta**2)


# ----------------------------------------------------------------------------- pruning


def drawn(rows):
    return np.array([[ch != "." for ch in r] for r in rows])


def test_prune_branches_keeps_the_longer_end():
    sk = drawn(["..........",
                ".xxxxxxxx.",
                ".....x....",
                ".....x....",
                ".........."])
    path = B.prune_branches(sk, (1, 1))
    # numbering: (1, c) = c; the spur (2, 5) is a diagonal neighbour of (1, 4) so it gets 5,
    # (3, 5) gets 6, the row end (1, 8) gets 8: the row wins.
    np.testing.assert_array_equal(path, [(1, c) for c in range(1, 9)])


def test_prune_branches_follows_the_branch_with_the_highest_number():
    sk = drawn([".........",
                ".xxxxxxx.",
                ".....x...",
                ".....x...",
                ".....x...",
                ".....x...",
                ".........."[:9]])
    path = B.prune_branches(sk, (1, 1))
    # (5, 5) gets 8 > 7 at (1, 7); tracing back from it cuts the corner diagonally at (1, 4).
    expected = [(1, 1), (1, 2), (1, 3), (1, 4), (2, 5), (3, 5), (4, 5), (5, 5)]
    np.testing.assert_array_equal(path, expected)


def test_prune_branches_rejects_start_off_skeleton():
    with pytest.raises(ValueError, match="not a skeleton pixel"):
        B.prune_branches(np.eye(5, dtype=bool), (0, 1))


# ----------------------------------------------------------------------------- backbone


@pytest.mark.parametrize("method", ["skimage", "opencv"])
def test_straight_bar(method):
    m = bar()  # 9 rows x 50 columns, centre row 14
    r = B.skeleton_backbone(m, method=method)
    assert r["ok"] and r["reason"] == ""
    assert r["points"].shape == (16, 2)
    assert abs(r["length"] - 50.0) < 1.0  # extended to the mask boundary, not ~41 px of skeleton
    np.testing.assert_allclose(r["points"][:, 1], 14.0, atol=0.6)
    p = head_right(r["points"])
    assert abs(angle_diff(P.heading(p), 0.0)) < 1.0
    assert abs(P.motion_area(P.control_points(p))) < 1e-3
    np.testing.assert_allclose(r["thickness"][0], r["thickness"][1], rtol=0.05)
    np.testing.assert_allclose(np.diff(r["points"][:, 0]), np.diff(r["points"][:, 0]).mean(), atol=0.2)


def test_y_shaped_mask_short_branch_pruned():
    m = bar(rows=(20, 27), cols=(5, 65), shape=(40, 70))
    m[5:20, 30:33] = True  # a fin-like spur, 15 px, off the middle of the body
    r = B.skeleton_backbone(m)
    assert r["ok"]
    np.testing.assert_allclose(r["points"][:, 1], 23.0, atol=1.0)
    assert abs(r["length"] - 60.0) < 1.5


def test_forked_tail_is_cut_at_the_fork():
    m = np.zeros((40, 80), bool)
    m[15:26, 5:50] = True               # body, thick
    m[19:22, 50:60] = True              # thin peduncle (3 px) ending at x = 59
    for k in range(12):                 # two lobes diverging from the peduncle end
        m[18 - k:20 - k, 59 + k] = True
        m[21 + k:23 + k, 59 + k] = True
    r = B.skeleton_backbone(m)
    assert r["ok"]
    tail = r["points"][np.argmax(r["points"][:, 0])]
    assert 55 <= tail[0] <= 63 and abs(tail[1] - 20.0) <= 2.0  # near the fork, on the axis
    left = int(np.argmin(r["points"][[0, -1], 0]))
    assert r["thickness"][left] > r["thickness"][1 - left]  # the body end is the thick one


@pytest.mark.parametrize("mirror, sign", [(False, 1.0), (True, -1.0)])
def test_bent_bar_motion_area_sign_and_magnitude(mirror, sign):
    theta = np.pi / 2
    r = B.skeleton_backbone(arc_mask(theta=theta, mirror=mirror))
    assert r["ok"]
    assert abs(r["length"] - 40 * theta) < 0.08 * 40 * theta
    p = head_right(r["points"])
    a = P.motion_area(P.control_points(p))
    assert np.sign(a) == sign
    assert abs(abs(a) - segment_area(theta)) < 0.15 * segment_area(theta)
    # head turned counter-clockwise relative to the tail for the left bend (sign +)
    tail_dir = P.heading(p[::-1]) + 180.0
    assert np.sign(angle_diff(P.heading(p), tail_dir)) == sign


@pytest.mark.parametrize("theta_deg", [30, 60, 90, 150])
def test_motion_area_exact_arc(theta_deg):
    theta = np.radians(theta_deg)
    s = np.linspace(0, 1, 200)
    # left-turning arc walked tail -> head in screen coordinates, then converted to pixels (y down)
    phi = -theta / 2 + theta * s
    x, y_up = np.sin(phi) - np.sin(-theta / 2), -(np.cos(phi) - np.cos(-theta / 2))
    pts = np.stack([x, -y_up], 1)[::-1] * 100 / theta  # head -> tail, length 100
    a = P.motion_area(P.control_points(pts))
    assert a == pytest.approx(segment_area(theta), rel=0.01)
    assert P.motion_area(P.control_points(pts * [1, -1])) == pytest.approx(-a)


@pytest.mark.parametrize("mask, reason", [
    (np.zeros((10, 10), bool), "empty"),
    (np.pad(np.ones((3, 3), bool), 2), "too small"),
    (np.pad(np.ones((12, 12), bool), 2), "too round"),
])
def test_rejected_masks(mask, reason):
    r = B.skeleton_backbone(mask)
    assert not r["ok"] and r["reason"] == reason and np.isnan(r["points"]).all()


def test_darkness_of_each_end():
    m = bar()
    gray = np.full(m.shape, 120.0)
    gray[:, 50:] = 40.0  # dark eyes at the right end
    r = B.skeleton_backbone(m, gray=gray)
    right = int(np.argmax(r["points"][[0, -1], 0]))
    assert r["darkness"][right] < 60 and r["darkness"][1 - right] == pytest.approx(120.0)


def test_crop_backbones_world_coordinates():
    mask = np.zeros((2, 40, 80), bool)
    mask[0, 20:29, 15:65] = True
    r = B.crop_backbones(mask, np.array([15, 0]), np.array([20, 0]), np.array([65, 0]),
                         np.array([29, 0]), np.array([True, False]))
    assert r["ok"].tolist() == [True, False] and r["reason"].tolist() == [0, 1]
    np.testing.assert_allclose(np.sort(r["points"][0, [0, -1], 0]), [15 - 0.5, 64 + 0.5], atol=0.6)
    np.testing.assert_allclose(r["points"][0, :, 1], 24.0, atol=0.6)


# ----------------------------------------------------------------------------- shape helpers


def test_control_points_and_spline_on_a_line():
    pts = np.stack([np.linspace(60, 0, 16), np.full(16, 5.0)], 1)
    ctrl = P.control_points(pts)
    np.testing.assert_allclose(ctrl[:, 0], [60, 50, 40, 30, 10, 0])
    curve = P.bspline(ctrl, n=33)
    np.testing.assert_allclose(curve[[0, -1]], ctrl[[0, -1]])
    np.testing.assert_allclose(curve[:, 1], 5.0, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 30.0, 135.0, 270.0])
def test_heading_exact(angle):
    d = np.array([np.cos(np.radians(angle)), -np.sin(np.radians(angle))])
    pts = np.array([10.0, 10.0]) - np.arange(16)[:, None] * 3.0 * d  # head first
    assert P.heading(pts) == pytest.approx(angle, abs=1e-9)
    np.testing.assert_allclose(P.heading(np.stack([pts, pts])), angle, atol=1e-9)


# ----------------------------------------------------------------------------- head vs tail


def moving_bars(n, rng, direction=0.0, speed=3.0):
    d = np.array([np.cos(np.radians(direction)), -np.sin(np.radians(direction))])
    centre = 100 + np.arange(n)[:, None] * speed * d
    head = centre + 20 * d
    pts = head[:, None, :] - np.linspace(0, 40, 16)[None, :, None] * d  # head -> tail
    truth_flip = rng.random(n) < 0.5
    pts = np.where(truth_flip[:, None, None], pts[:, ::-1], pts)  # arbitrary end order
    return pts, centre, truth_flip


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_orient_sequence_viterbi_beats_noisy_thickness(seed):
    rng = np.random.default_rng(seed)
    n = 60
    pts, centre, truth = moving_bars(n, rng, direction=40.0, speed=0.0)  # still: no motion cue
    wrong = (np.arange(n) % 3 == 1) | ((np.arange(n) >= 40) & (np.arange(n) < 43))
    head_thick = np.where(wrong, 2.0, 4.0)  # on 37 % of frames, and 3 in a row, the tail looks thicker
    th = np.stack([head_thick, np.full(n, 3.0)], 1)
    th = np.where(truth[:, None], th[:, ::-1], th)
    valid = np.ones(n, bool)
    valid[[10, 11, 30]] = False
    flip = P.orient_sequence(pts, th, centre, valid)
    assert (flip[valid] == truth[valid]).all()
    assert not flip[~valid].any()
    greedy = th[:, 1] > th[:, 0]
    assert (greedy != truth)[valid].sum() >= 20  # the per-frame rule alone is wrong that often


def test_orient_sequence_uses_motion():
    rng = np.random.default_rng(3)
    pts, centre, truth = moving_bars(30, rng, direction=200.0, speed=4.0)
    th = np.full((30, 2), 3.0)  # no thickness cue at all
    flip = P.orient_sequence(pts, th, centre, np.ones(30, bool))
    assert (flip == truth).all()


# ----------------------------------------------------------------------------- time series


def test_swim_mode_synthetic_headings():
    h = np.concatenate([np.arange(20) * 4.0, np.full(20, 76.0), 76.0 - np.arange(20) * 4.0])
    h = np.mod(h + 340.0, 360.0)  # crosses 360 -> 0 while turning left
    mode, ok = P.swim_mode(h, np.ones(60, bool), delta=4, threshold_deg=8.0, return_valid=True)
    assert (mode[2:18] == 1).all() and (mode[23:38] == 0).all() and (mode[42:58] == -1).all()
    assert not ok[:2].any() and not ok[-2:].any() and (mode[~ok] == 0).all()
    valid = np.ones(60, bool)
    valid[10] = False
    m2 = P.swim_mode(h, valid, delta=4, threshold_deg=8.0)
    assert (m2[[8, 10, 12]] == 0).all() and (m2[[7, 9, 11, 13]] == 1).all()  # window ends at 10
    forward = P.swim_mode(h, np.ones(60, bool), delta=4, threshold_deg=8.0, centred=False)
    assert (forward[0:16] == 1).all() and forward[19] == 0 and (forward[40:56] == -1).all()


def test_controls_exact():
    x = np.arange(10) * 3.0
    y = np.arange(10) * 4.0
    h = np.array([350, 355, 0, 5, 10, 15, 20, 25, 30, 35.0])
    valid = np.ones(10, bool)
    valid[6] = False
    disp, turn = P.controls(x, y, h, valid, delta=2)
    np.testing.assert_allclose(disp[[0, 1, 2, 3, 5, 7]], 10.0)
    np.testing.assert_allclose(turn[[0, 1, 2, 3, 5, 7]], 10.0)
    assert np.isnan(disp[[4, 6, 8, 9]]).all() and np.isnan(turn[[4, 6, 8, 9]]).all()


def test_measure_sequence_table():
    rng = np.random.default_rng(5)
    n = 20
    pts, centre, truth = moving_bars(n, rng, direction=90.0, speed=3.0)
    th = np.where(truth[:, None], [[3.0, 4.0]], [[4.0, 3.0]])
    valid = np.ones(n, bool)
    valid[7] = False
    out = P.measure_sequence(pts, th, centre, valid)
    m = out["motion"]
    assert set(m) == {"frame", "valid", "x", "y", "head_x", "head_y", "tail_x", "tail_y",
                      "heading_deg", "orientation_bin", "motion_area", "mode", "displacement",
                      "turn_deg", "length"}
    assert all(len(v) == n for v in m.values())
    assert out["backbone"].shape == (n, 16, 2) and out["ctrl"].shape == (n, 6, 2)
    v = m["valid"]
    assert v.sum() == n - 1 and not v[7]
    np.testing.assert_allclose(m["heading_deg"][v], 90.0, atol=1e-6)
    assert (m["orientation_bin"][v] == 6).all() and m["orientation_bin"][7] == -1
    assert np.all(m["head_y"][v] < m["tail_y"][v])  # head up on screen
    np.testing.assert_allclose(m["length"][v], 40.0)
    np.testing.assert_allclose(m["displacement"][[0, 1, 3, 8]], 15.0)
    assert np.isnan(m["displacement"][[2, 7, 16]]).all()
    assert np.isnan(out["backbone"][7]).all()


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.slow
def test_synthetic_ground_truth():
    synthetic = pytest.importorskip("fishflow.core.synthetic")
    swimming = pytest.importorskip("fishflow.core.swimming")
    n = 160
    traj = swimming.simulate(n, width=640, height=480, seed=4)
    frames, masks = synthetic.render(traj, 0, n, seed=4)
    truth = synthetic.truth_table(traj, masks)
    gray = frames.mean(-1)
    boxes = [np.nonzero(m) for m in masks]
    x0 = np.array([c.min() for r, c in boxes]); x1 = np.array([c.max() + 1 for r, c in boxes])
    y0 = np.array([r.min() for r, c in boxes]); y1 = np.array([r.max() + 1 for r, c in boxes])
    b = B.crop_backbones(masks, x0, y0, x1, y1, np.ones(n, bool), gray=gray)
    centre = np.stack([truth["x"], truth["y"]], 1)
    m = P.measure_sequence(b["points"], b["thickness"], centre, b["ok"], darkness=b["darkness"])["motion"]
    v = m["valid"]
    assert v.mean() > 0.98
    err = np.abs(angle_diff(m["heading_deg"], truth["heading_deg"]))[v]
    assert np.median(err) <= 5.0 and np.percentile(err, 95) <= 15.0
    head = np.stack([m["head_x"], m["head_y"]], 1)
    t_head = np.stack([truth["head_x"], truth["head_y"]], 1)
    t_tail = np.stack([truth["tail_x"], truth["tail_y"]], 1)
    swaps = np.linalg.norm(head - t_tail, axis=1)[v] < np.linalg.norm(head - t_head, axis=1)[v]
    assert swaps.mean() <= 0.01
    assert spearmanr(m["motion_area"][v], truth["bend"][v]).statistic >= 0.8
    mode = truth["mode"]
    stable = np.array([3 <= t < n - 3 and (mode[t - 3:t + 4] == mode[t]).all() for t in range(n)]) & v
    assert (m["mode"] == mode)[stable].mean() >= 0.9


def crude_blobs(path, roi=955):
    """The throwaway segmentation of the real clip: median background, subtract > 25, open."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)[:, :roi])
    frames = np.stack(frames)
    bg = np.median(frames[np.linspace(0, len(frames) - 1, 50).astype(int)], axis=0).astype(np.uint8)
    cols = {k: [] for k in ("frame", "label", "x", "y", "area", "x0", "y0", "x1", "y1", "edge")}
    masks = {}
    for t, f in enumerate(frames):
        fg = cv2.morphologyEx((cv2.subtract(bg, f) > 25).astype(np.uint8), cv2.MORPH_OPEN,
                              np.ones((3, 3), np.uint8))
        n, lab, stats, cen = cv2.connectedComponentsWithStats(fg, connectivity=8)
        for k in range(1, n):
            x0, y0, w, h, a = stats[k]
            if a < 100:
                continue
            edge = x0 == 0 or y0 == 0 or x0 + w >= roi or y0 + h >= f.shape[0]
            for key, v in zip(cols, (t, k, *cen[k], a, x0, y0, x0 + w, y0 + h, edge)):
                cols[key].append(v)
            masks[t, k] = lab[y0:y0 + h, x0:x0 + w] == k
    return {k: np.array(v) for k, v in cols.items()}, masks, len(frames)


@pytest.mark.slow
def test_real_clip_chosen_fish(real_clip):
    from fishflow.core.tracking import choose_fish, track_blobs
    blobs, masks, n = crude_blobs(real_clip)
    fish = choose_fish(track_blobs(blobs, gate_px=20, max_gap=2), blobs, n, choice="longest")
    pts = np.full((n, 16, 2), np.nan)
    th = np.full((n, 2), np.nan)
    for t in np.flatnonzero(fish["valid"]):
        r = B.skeleton_backbone(masks[t, fish["label"][t]])
        if r["ok"]:
            pts[t], th[t] = r["points"] + [fish["x0"][t], fish["y0"][t]], r["thickness"]
    centre = np.stack([fish["x"], fish["y"]], 1)
    m = P.measure_sequence(pts, th, centre, fish["valid"] & np.isfinite(th[:, 0]))["motion"]
    v = m["valid"]
    assert v.mean() >= 0.8
    vel = np.full((n, 2), np.nan)
    vel[1:-1] = (centre[2:] - centre[:-2]) / 2
    moving = v & (np.hypot(*vel.T) > 1.5)
    err = np.abs(angle_diff(m["heading_deg"], screen_angle(vel[:, 0], vel[:, 1])))[moving]
    assert (err <= 30).mean() >= 0.95
    both = v[1:] & v[:-1]
    assert np.abs(angle_diff(m["heading_deg"][1:], m["heading_deg"][:-1]))[both].max() <= 90
