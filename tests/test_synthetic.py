"""Tests of the synthetic fish source: determinism, ground truth, behaviour, segmentability."""
import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from matplotlib.path import Path

from fishflow.core import swimming
from fishflow.core import synthetic as S
from fishflow.core.geometry import angle_diff, orientation_bin, quadrant, screen_angle

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def small():
    """A 200x160 clip of 120 frames, its truth and its rendering (dark)."""
    traj = swimming.simulate(120, width=200, height=160, seed=3)
    frames, masks = S.render(traj, 0, 120, seed=5)
    return traj, S.truth_table(traj), frames, masks


@pytest.fixture(scope="module")
def long_runs():
    """``simulate`` (cheap) over 2000 frames for several seeds, with their truth tables."""
    runs = [swimming.simulate(2000, seed=seed) for seed in range(4)]
    return runs, [S.truth_table(traj) for traj in runs]


# -- rendering -------------------------------------------------------------------------------

@settings(max_examples=8, deadline=None)
@given(split=st.integers(1, 9), color=st.sampled_from(S.COLORS))
def test_render_does_not_depend_on_the_split(split, color):
    traj = swimming.simulate(10, width=160, height=120, seed=1)
    whole = S.render(traj, 0, 10, color=color, seed=2)
    parts = [S.render(traj, 0, split, color=color, seed=2), S.render(traj, split, 10, color=color, seed=2)]
    for got, want in zip((np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])), whole):
        np.testing.assert_array_equal(got, want)


def test_render_seed_changes_noise_and_tank_only_through_the_seed():
    traj = swimming.simulate(3, width=160, height=120, seed=1)
    a, ma = S.render(traj, 0, 3, seed=0)
    b, mb = S.render(traj, 0, 3, seed=1)
    np.testing.assert_array_equal(ma, mb)
    assert np.abs(a.astype(int) - b).mean() > 1
    # Consecutive frames carry different sensor noise on the static tank.
    bg = ~(ma[0] | ma[1])
    assert np.abs(a[0].astype(int) - a[1])[bg].std() > 2


def test_render_shapes_and_types(small):
    traj, _, frames, masks = small
    assert frames.shape == (120, 160, 200, 3) and frames.dtype == np.uint8
    assert masks.shape == (120, 160, 200) and masks.dtype == bool
    area = masks.sum(axis=(1, 2))
    assert area.min() > 0.1 * traj.fish_length ** 2


def test_bad_arguments_are_refused():
    traj = swimming.simulate(3, width=160, height=120)
    with pytest.raises(ValueError, match="unknown color 'pink'; allowed: dark, koi"):
        S.render(traj, 0, 1, color="pink")
    with pytest.raises(ValueError, match="outside 0..3"):
        S.render(traj, 2, 5)
    with pytest.raises(ValueError, match="too small"):
        swimming.simulate(3, width=100, height=60, fish_length=40)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterize_matches_point_in_polygon(seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 2 * np.pi, 11))
    star = np.c_[20 + rng.uniform(4, 14, 11) * np.cos(t), 17 + rng.uniform(4, 14, 11) * np.sin(t)]
    blob = np.c_[30 + 6 * np.cos(t), 25 + 4 * np.sin(t)][::-1]          # opposite orientation
    yy, xx = np.mgrid[0:40, 0:45]
    pts = np.c_[xx.ravel(), yy.ravel()]
    want = (Path(star).contains_points(pts) | Path(blob).contains_points(pts)).reshape(40, 45)
    np.testing.assert_array_equal(S.rasterize([star, blob], (40, 45)), want)


def test_coverage_is_the_area_fraction():
    # Triangle (2.3, 1.2), (9.7, 3.4), (4.1, 8.9): compare with 32x32 point sampling per pixel.
    tri = np.array([[2.3, 1.2], [9.7, 3.4], [4.1, 8.9]])
    cov = S.coverage([tri], (11, 12))
    sub = (np.arange(32) + 0.5) / 32 - 0.5
    yy, xx = np.mgrid[0:11, 0:12]
    gx = (xx[..., None, None] + sub[None, None, None, :]).repeat(32, 2)
    gy = (yy[..., None, None] + sub[None, None, :, None]).repeat(32, 3)
    ref = Path(tri).contains_points(np.c_[gx.ravel(), gy.ravel()]).reshape(11, 12, -1).mean(-1)
    assert np.abs(cov - ref).max() < 0.13
    (ax, ay), (bx, by) = tri[1] - tri[0], tri[2] - tri[0]
    area = 0.5 * abs(ax * by - ay * bx)
    assert cov.sum() == pytest.approx(area, abs=0.02)


def test_frame_and_mask_show_the_same_fish(small):
    _, _, frames, masks = small
    tank = S.tank_texture(200, 160, 5, "dark").astype(float)
    diff = np.abs(frames.astype(float) - tank).max(-1)
    # Inside the mask the fish replaces the tank; away from it only noise and flicker remain.
    grown = np.stack([cv2.dilate(m.view(np.uint8), np.ones((3, 3), np.uint8)) for m in masks]).astype(bool)
    assert np.median(diff[masks]) > 80
    assert np.percentile(diff[~grown], 99.9) < 25


@pytest.mark.parametrize("color,darker", [("dark", True), ("koi", False)])
def test_fish_contrast(color, darker):
    traj = swimming.simulate(20, width=200, height=160, seed=0)
    frames, masks = S.render(traj, 0, 20, color=color)
    grey = frames.astype(float).mean(-1)
    fish, tank = grey[masks].mean(), grey[~masks].mean()
    assert (fish < tank - 60) if darker else (fish > tank + 60)


@pytest.mark.parametrize("color", S.COLORS)
def test_background_subtraction_recovers_the_mask(color):
    traj = swimming.simulate(100, width=640, height=480, seed=4)
    truth = S.truth_table(traj)
    frames, masks = S.render(traj, 0, 100, color=color, seed=4)
    plate = np.median(frames[::4], axis=0).astype(np.int16)
    kernel = np.ones((3, 3), np.uint8)
    ious, errors = [], []
    for i in range(0, 100, 5):
        diff = np.abs(frames[i].astype(np.int16) - plate).max(-1).astype(np.uint8)
        rough = diff > 25
        b = (diff > 0.5 * np.median(diff[rough])).astype(np.uint8)     # half the fish contrast
        b = cv2.morphologyEx(cv2.morphologyEx(b, cv2.MORPH_OPEN, kernel), cv2.MORPH_CLOSE, kernel)
        _, labels, stats, centroids = cv2.connectedComponentsWithStats(b)
        j = 1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])
        blob = labels == j
        ious.append((blob & masks[i]).sum() / (blob | masks[i]).sum())
        errors.append(np.hypot(*(centroids[j] - (truth["x"][i], truth["y"][i]))))
    assert np.median(ious) >= 0.95
    assert np.median(errors) <= 1.0


# -- ground truth ----------------------------------------------------------------------------

def test_truth_centroid_is_the_mask_centroid(small):
    _, truth, _, masks = small
    for i in range(0, 120, 7):
        rows, cols = np.nonzero(masks[i])
        assert abs(truth["x"][i] - cols.mean()) < 0.01 and abs(truth["y"][i] - rows.mean()) < 0.01
    np.testing.assert_allclose(S.truth_table(small[0], masks)["x"], truth["x"], atol=1e-9)


def test_truth_columns(small):
    traj, truth, _, _ = small
    assert set(truth) == {"frame", "x", "y", "head_x", "head_y", "tail_x", "tail_y", "heading_deg",
                          "mode", "bend", "speed"}
    assert all(len(v) == 120 for v in truth.values())
    mid = traj.midline
    assert mid.shape == (120, 16, 2) and mid.dtype == np.float32
    np.testing.assert_allclose(truth["head_x"], mid[:, 0, 0])
    np.testing.assert_allclose(truth["tail_y"], mid[:, -1, 1])
    front = screen_angle(*(mid[:, 0] - mid[:, 1]).T.astype(float))
    np.testing.assert_allclose(angle_diff(truth["heading_deg"], front), 0, atol=1e-9)
    assert ((truth["heading_deg"] >= 0) & (truth["heading_deg"] < 360)).all()


def test_head_and_tail_sit_where_they_should(small):
    traj, truth, _, masks = small
    length = traj.fish_length
    for i in range(0, 120, 6):
        inside = cv2.distanceTransform(masks[i].view(np.uint8), cv2.DIST_L2, 5)
        outside = cv2.distanceTransform((~masks[i]).view(np.uint8), cv2.DIST_L2, 5)
        hx, hy = np.round([truth["head_x"][i], truth["head_y"][i]]).astype(int)
        tx, ty = np.round([truth["tail_x"][i], truth["tail_y"][i]]).astype(int)
        # The snout tip is on the outline; the fork centre is inside, next to the notch.
        assert inside[hy, hx] <= 1.5 and outside[hy, hx] <= 1.5
        assert masks[i, ty, tx] and inside[ty, tx] <= 0.12 * length + 1


def test_midline_length_is_the_fish_length(small):
    traj = small[0]
    fine = np.linalg.norm(np.diff(traj.spine, axis=1), axis=-1).sum(1)
    np.testing.assert_allclose(fine, traj.fish_length, rtol=1e-9)
    coarse = np.linalg.norm(np.diff(traj.midline.astype(float), axis=1), axis=-1).sum(1)
    assert np.all(np.abs(coarse / traj.fish_length - 1) < 0.01)
    assert swimming.simulate(2, width=640, height=480).fish_length == pytest.approx(0.18 * 480)


def test_heading_follows_motion_when_fast(long_runs):
    traj, truth = long_runs[0][0], long_runs[1][0]
    x, y = truth["x"], truth["y"]
    move = screen_angle(x[4:] - x[:-4], y[4:] - y[:-4])        # motion from t - 2 to t + 2
    heading = truth["heading_deg"][2:-2]
    fast = (truth["speed"][2:-2] > 0.04 * traj.fish_length) & (truth["mode"][2:-2] == 0)
    assert fast.sum() > 50
    assert np.percentile(np.abs(angle_diff(heading, move))[fast], 90) < 20


def test_bend_follows_the_turn(long_runs):
    for truth in long_runs[1]:
        bend, mode = truth["bend"], truth["mode"]
        assert np.median(bend[mode == 1]) > 15 and np.median(bend[mode == -1]) < -15
        assert np.median(np.abs(bend[mode == 0])) < 10


# -- behaviour -------------------------------------------------------------------------------

def test_fish_stays_inside_by_turning(long_runs):
    for traj in long_runs[0] + [swimming.simulate(2000, width=160, height=120, seed=9),
                             swimming.simulate(2000, width=1280, height=720, seed=8)]:
        pts = np.concatenate([traj.outline, traj.pectoral.reshape(len(traj), -1, 2)], axis=1)
        assert pts[..., 0].min() >= traj.margin and pts[..., 1].min() >= traj.margin
        assert pts[..., 0].max() <= traj.width - 1 - traj.margin
        assert pts[..., 1].max() <= traj.height - 1 - traj.margin
        # No teleport or sudden stop: small steps, bounded turn rate, smooth speed.
        assert np.linalg.norm(np.diff(traj.pivot, axis=0), axis=1).max() < 0.12 * traj.fish_length
        assert np.abs(traj.turn_rate).max() <= 8.0 + 1e-9
        assert np.abs(np.diff(traj.speed)).max() < 0.03 * traj.fish_length


def test_turning_modes(long_runs):
    for traj in long_runs[0]:
        mode, rate = traj.mode, traj.turn_rate
        assert set(np.unique(mode)) == {-1, 0, 1}
        assert np.abs(rate[mode == 0]).max() < 0.5
        starts = np.flatnonzero(np.diff(mode)) + 1
        phases = [p for p in np.split(np.arange(len(mode)), starts)[1:-1] if mode[p[0]] != 0]
        lengths = np.array([len(p) for p in phases])
        assert np.mean((lengths >= 10) & (lengths <= 60)) > 0.85
        peak = np.array([np.abs(rate[p]).max() for p in phases])
        assert np.mean((peak >= 2.5) & (peak <= 8.0)) > 0.9
        assert all(np.sign(rate[p[len(p) // 2]]) == mode[p[0]] for p in phases)


def test_fish_explores_every_direction(long_runs):
    for traj, truth in zip(*long_runs):
        first = slice(0, 1200)
        assert len(np.unique(orientation_bin(truth["heading_deg"][first]))) == 24
        step = np.diff(traj.pivot[first], axis=0)
        assert set(np.unique(quadrant(step[:, 0], step[:, 1]))) == {1, 2, 3, 4}


def test_speed_bursts_and_coasts(long_runs):
    for traj in long_runs[0]:
        bl = traj.speed / traj.fish_length * traj.fps          # body lengths per second
        assert np.percentile(bl, 95) > 1.5 and np.percentile(bl, 5) < 0.6
        accelerating = np.diff(traj.speed) > 0
        assert 0.1 < accelerating.mean() < 0.6                 # short bursts, long coasts


def test_behaviour_is_defined_per_second():
    slow = swimming.simulate(600, width=640, height=480, seed=2, fps=50.0)
    fast = swimming.simulate(300, width=640, height=480, seed=2, fps=25.0)
    assert np.median(slow.speed) * 2 == pytest.approx(np.median(fast.speed), rel=0.35)


# -- a fish that rests -----------------------------------------------------------------------

def _bouts(flag):
    """(start, stop) of each run of True in ``flag``."""
    edges = np.flatnonzero(np.diff(np.r_[0, flag.astype(np.int8), 0]))
    return list(zip(edges[::2], edges[1::2]))


@pytest.fixture(scope="module")
def resting_runs():
    return [(f, swimming.simulate(3000, seed=seed, rest_fraction=f)) for seed in range(3) for f in (0.2, 0.5)]


def test_no_rest_is_the_clip_without_rests():
    """rest_fraction 0 draws nothing for rests: the clip is the one without the option, and a clip with
    rests is that same clip up to its first rest (the rests have a generator of their own)."""
    plain = swimming.simulate(600, seed=4)
    assert not plain.resting.any()
    rests = swimming.simulate(600, seed=4, rest_fraction=0.5)
    first = int(np.argmax(rests.resting))
    assert first > 0 and rests.resting.any()
    assert np.array_equal(rests.pivot[:first + 1], plain.pivot[:first + 1])
    assert np.array_equal(rests.spine[:first], plain.spine[:first])
    with pytest.raises(ValueError, match="rest_fraction"):
        swimming.simulate(10, rest_fraction=1.0)


def test_the_fish_rests_about_the_asked_share_in_bouts_of_a_few_seconds(resting_runs):
    for f, traj in resting_runs:
        mid = traj.midline.astype(float)  # the truth table's heading and bend, without its centroids
        front, rear = screen_angle(*(mid[:, 0] - mid[:, 1]).T), screen_angle(*(mid[:, -2] - mid[:, -1]).T)
        truth = {"speed": traj.speed, "heading_deg": front, "bend": angle_diff(front, rear)}
        rest = traj.resting
        assert abs(rest.mean() - f) < 0.08, (traj.seed, f, rest.mean())
        still = truth["speed"] == 0
        assert abs(still.mean() - f) < 0.1 and not still[~rest].any()
        bouts = _bouts(rest)
        assert len(bouts) >= 5
        for a, b in bouts:
            if b < len(traj):  # the last bout may run past the clip's end
                assert 2.0 * traj.fps - 1 <= b - a <= 5.0 * traj.fps + 1
            stop = a + int(0.3 * traj.fps)  # stopped within 0.3 s: speed exactly 0, heading kept
            assert still[stop:b].all()
            assert (traj.mode[a:b] == 0).all() and (traj.turn_rate[stop:b] == 0).all()
            heading = truth["heading_deg"][stop:b]
            assert np.abs(angle_diff(heading, heading[0])).max() < 1  # the tail's stir only
            assert np.abs(truth["bend"][stop:b]).max() < 3
        assert np.median(truth["speed"][~rest]) > 0.02 * traj.fish_length  # it swims between rests


def test_a_fish_that_rests_stays_inside_and_never_jumps(resting_runs):
    for _, traj in resting_runs:
        pts = np.concatenate([traj.outline, traj.pectoral.reshape(len(traj), -1, 2)], axis=1)
        assert pts[..., 0].min() >= traj.margin and pts[..., 1].min() >= traj.margin
        assert pts[..., 0].max() <= traj.width - 1 - traj.margin
        assert pts[..., 1].max() <= traj.height - 1 - traj.margin
        assert np.linalg.norm(np.diff(traj.pivot, axis=0), axis=1).max() < 0.12 * traj.fish_length
        assert np.abs(np.diff(traj.speed)).max() < 0.03 * traj.fish_length  # it brakes, it does not halt


@pytest.mark.parametrize("color", S.COLORS)
def test_a_clip_that_rests_half_the_time_renders_and_segments(color):
    """The plate (the median of 50 frames over the clip) has no fish in it, though the fish sits still
    for seconds at a time: every frame, resting or not, gives one blob on the fish."""
    from fishflow.core import polarity as pol
    from fishflow.core import segment as seg

    traj = swimming.simulate(1200, width=320, height=240, seed=3, rest_fraction=0.5)
    sampled = np.linspace(0, 1199, 50).round().astype(int)
    plate = seg.background_plate(np.concatenate([S.render(traj, i, i + 1, color=color, seed=3)[0] for i in sampled]))
    shown = np.arange(5, 1200, 30)
    frames, masks = (np.concatenate(a) for a in zip(*(S.render(traj, i, i + 1, color=color, seed=3) for i in shown)))
    polarity = pol.auto_polarity(frames, plate).polarity
    assert polarity == ("dark" if color == "dark" else "light")
    labels, blobs = seg.segment_frames(frames, plate, polarity=polarity)
    assert np.array_equal(np.unique(blobs["frame"]), np.arange(len(shown)))
    fish = labels == 1
    iou = (fish & masks).sum((1, 2)) / (fish | masks).sum((1, 2))
    resting = traj.resting[shown]
    assert resting.sum() >= 10 and iou[resting].min() > 0.85 and np.median(iou) > 0.93


def test_mosaic_puts_each_fish_in_its_own_tank(small):
    traj, _, frames, masks = small
    one, one_masks = S.mosaic([traj], 0, 120, cols=1, seed=5)
    assert np.array_equal(one, frames) and np.array_equal(one_masks, masks)  # one tank: the clip itself
    trajs = [swimming.simulate(40, width=200, height=160, seed=s) for s in range(3)]
    big, big_masks = S.mosaic(trajs, 10, 40, cols=2, seed=7)
    assert big.shape == (30, 320, 400, 3) and big_masks.shape == (30, 320, 400)
    for k, t in enumerate(trajs):  # tank k is that fish's own clip, seeded seed + k
        y, x = (k // 2) * 160, (k % 2) * 200
        f, m = S.render(t, 10, 40, seed=7 + k)
        assert np.array_equal(big[:, y:y + 160, x:x + 200], f) and np.array_equal(big_masks[:, y:y + 160, x:x + 200], m)
    assert not big_masks[:, 160:, 200:].any()  # the empty fourth tank
    for k, t in enumerate(trajs):  # each fish keeps its margin from its tank's walls: fish never touch
        y, x, g = (k // 2) * 160, (k % 2) * 200, int(t.margin)
        tank = big_masks[:, y:y + 160, x:x + 200]
        assert tank.any() and not (tank[:, :g].any() or tank[:, -g:].any() or tank[:, :, :g].any()
                                   or tank[:, :, -g:].any())
    with pytest.raises(ValueError, match="same frame size and length"):
        S.mosaic([trajs[0], swimming.simulate(40, width=160, height=160, seed=0)], 0, 5, cols=2)
