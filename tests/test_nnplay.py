import math

import cv2
import numpy as np
import pytest

from fishflow import model, nnplay
from fishflow.geometry import N_BINS, angle_diff, orientation_bin

DELTA = 3
BODY = 20.0
RECT = (0.0, 0.0, 320.0, 240.0)


def _motion_table(n=1500, seed=0):
    """A fish with a smoothly wandering turn rate; it bends (larger area) while turning."""
    rng = np.random.default_rng(seed)
    rate = np.zeros(n)
    for i in range(1, n):
        rate[i] = np.clip(0.9 * rate[i - 1] + rng.normal(0, 1.0), -6, 6)
    heading = np.mod(np.cumsum(rate), 360)
    speed = 2 + 2 * rng.random(n)
    x = np.cumsum(speed * np.cos(np.radians(heading)))
    y = np.cumsum(-speed * np.sin(np.radians(heading)))
    mode = np.where(rate > 1.5, 1, np.where(rate < -1.5, -1, 0))
    return dict(frame=np.arange(n), valid=np.ones(n, bool), x=x, y=y, heading_deg=heading,
                motion_area=100 + 10 * np.abs(rate), mode=mode)


@pytest.fixture(scope="module")
def trained():
    X, Y, t = model.make_samples(_motion_table(), delta=DELTA)
    tr, va = model.split_blocks(t, seed=0)
    w = model.train(X, Y, hidden=8, epochs=30, train_idx=tr, val_idx=va)
    bins, modes, areas = np.meshgrid(np.arange(N_BINS), [-1, 0, 1], [100.0, 130.0, 160.0],
                                     indexing="ij")
    db = {"orientation_bin": bins.ravel(), "mode": modes.ravel(), "motion_area": areas.ravel(),
          "image": np.arange(bins.size)}
    kw = dict(speeds=X[:, 2], turn_limit_deg=float(np.percentile(np.abs(X[:, 3]), 95)),
              body_length=BODY, delta=DELTA)
    return w, db, kw


def _inside(tab, legal):
    legal = np.asarray(legal)
    if legal.ndim == 2:
        r, c = np.round(tab["y"]).astype(int), np.round(tab["x"]).astype(int)
        ok = (r >= 0) & (r < legal.shape[0]) & (c >= 0) & (c < legal.shape[1])
        return bool(ok.all() and legal[r, c].all())
    x0, y0, x1, y1 = legal
    return bool(((tab["x"] >= x0) & (tab["x"] < x1) & (tab["y"] >= y0) & (tab["y"] < y1)).all())


def _budget(dist, kw, factor=3.0):
    speed = np.mean(kw["speeds"]) / DELTA
    return math.ceil(factor * (dist / speed + 180 / (kw["turn_limit_deg"] / DELTA)))


def _circle_mask():
    mask = np.zeros((240, 320), np.uint8)
    cv2.circle(mask, (160, 120), 110, 1, -1)
    return mask.astype(bool)


@pytest.mark.parametrize("legal", ["rect", "circle"])
def test_reaches_random_goals_inside_legal_area(trained, legal):
    w, db, kw = trained
    area = RECT if legal == "rect" else _circle_mask()
    rng = np.random.default_rng(42)

    def sample_point(margin):
        while True:
            p = rng.uniform((margin, margin), (320 - margin, 240 - margin))
            if legal == "rect" or np.hypot(p[0] - 160, p[1] - 120) < 110 - margin:
                return p

    for k in range(20):
        x, y = sample_point(1.0)
        goal = sample_point(3.0)
        start = dict(x=x, y=y, heading_deg=rng.uniform(0, 360), motion_area=110.0, mode=0)
        tab = nnplay.play(w, db, start, [goal], legal=area, seed=k, **kw)
        dist = math.hypot(goal[0] - x, goal[1] - y)
        end = (tab["x"][-1], tab["y"][-1]) if len(tab["x"]) else (x, y)
        assert math.hypot(goal[0] - end[0], goal[1] - end[1]) <= BODY, (k, dist, len(tab["x"]))
        assert len(tab["x"]) <= _budget(dist, kw)
        assert _inside(tab, area)
        # motion stays within what the video showed, per output frame
        xs, ys = np.r_[x, tab["x"]], np.r_[y, tab["y"]]
        assert np.hypot(np.diff(xs), np.diff(ys)).max() <= kw["speeds"].max() / DELTA + 1e-6
        turns = angle_diff(tab["heading_deg"], np.r_[start["heading_deg"], tab["heading_deg"][:-1]])
        assert np.abs(turns).max() <= kw["turn_limit_deg"] / DELTA + 1e-6


def test_chases_goals_in_turn_and_is_repeatable(trained):
    w, db, kw = trained
    goals = np.array([[60.0, 50.0], [280.0, 200.0], [50.0, 210.0]])  # A, B, C of Fig. 11
    start = dict(x=160.0, y=120.0, heading_deg=90.0, motion_area=100.0, mode=0)
    tab = nnplay.play(w, db, start, goals, legal=RECT, seed=5, **kw)
    assert list(tab) == ["frame", "image", "x", "y", "heading_deg", "mode", "motion_area",
                         "goal"]
    assert (np.diff(tab["goal"]) >= 0).all() and set(tab["goal"].tolist()) == {0, 1, 2}
    for g in range(3):
        last = np.flatnonzero(tab["goal"] == g)[-1]
        assert math.hypot(tab["x"][last] - goals[g, 0], tab["y"][last] - goals[g, 1]) <= BODY
    again = nnplay.play(w, db, start, goals, legal=RECT, seed=5, **kw)
    for k in tab:
        np.testing.assert_array_equal(tab[k], again[k])
    png = nnplay.trajectory_png(tab, goals, RECT)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (450, 600, 3)


def test_step_picks_matching_database_image(trained):
    w, db, kw = trained
    player = nnplay.NNPlayer(w, db, legal=RECT, rng=np.random.default_rng(0), **kw)
    state = dict(x=100.0, y=100.0, heading_deg=10.0, motion_area=120.0, mode=0)
    for goal in ([300.0, 20.0], [20.0, 230.0], [100.0, 10.0]):
        for _ in range(15):
            state = player.step(state, goal)
            assert set(state) == {"x", "y", "heading_deg", "motion_area", "mode", "image"}
            row = state["image"]
            assert db["orientation_bin"][row] == orientation_bin(state["heading_deg"])
            assert db["mode"][row] == state["mode"]
            same = ((db["orientation_bin"] == db["orientation_bin"][row])
                    & (db["mode"] == state["mode"]))
            best = np.abs(db["motion_area"][same] - state["motion_area"]).min()
            assert abs(db["motion_area"][row] - state["motion_area"]) == best
    # turning hard to the left shows the model's left-turn state
    state = dict(x=160.0, y=120.0, heading_deg=0.0, motion_area=100.0, mode=0)
    modes = [(state := player.step(state, (150.0, 20.0)))["mode"] for _ in range(6)]
    assert modes[-1] == 1


def test_never_leaves_when_driven_at_a_wall(trained):
    w, db, kw = trained
    # start 1 px from the right wall heading straight into it, goal in the far corner by a wall
    start = dict(x=318.5, y=120.0, heading_deg=0.0, motion_area=100.0, mode=0)
    tab = nnplay.play(w, db, start, [[2.0, 2.0], [318.0, 238.0]], legal=RECT, seed=1, **kw)
    assert _inside(tab, RECT)
    assert math.hypot(tab["x"][-1] - 318.0, tab["y"][-1] - 238.0) <= BODY


@pytest.mark.parametrize("bad,match", [
    (dict(legal=(10, 10, 5, 50)), "rectangle .* is empty"),
    (dict(legal=np.zeros((4, 4), bool)), "no legal pixel"),
    (dict(speeds=[np.nan]), "speeds"),
])
def test_bad_setup_is_reported(trained, bad, match):
    w, db, kw = trained
    args = dict(kw, legal=RECT, rng=np.random.default_rng(0))
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        nnplay.NNPlayer(w, db, **args)


def test_random_trials_inside_the_rectangle_and_seeded():
    m = _motion_table(50)
    m["valid"][:25] = False
    starts, goals = nnplay.random_trials(m, RECT, 30, seed=5)
    again, goals2 = nnplay.random_trials(m, RECT, 30, seed=5)
    assert starts == again and np.array_equal(goals, goals2)
    xy = np.array([[s["x"], s["y"]] for s in starts])
    for p in (xy, goals):
        assert ((p >= 0) & (p < [320, 240])).all()
    areas = {s["motion_area"] for s in starts}
    assert areas <= set(m["motion_area"][25:]) and len(areas) > 1
    with pytest.raises(ValueError, match="no valid frame"):
        nnplay.random_trials({**m, "valid": np.zeros(50, bool)}, RECT, 3, seed=0)


def test_goal_trials_scores_each_chase(trained):
    w, db, kw = trained
    starts = [dict(x=50.0, y=50.0, heading_deg=0.0, motion_area=110.0, mode=0),
              dict(x=100.0, y=100.0, heading_deg=180.0, motion_area=110.0, mode=0)]
    goals = np.array([[60.0, 50.0], [250.0, 180.0]])  # the first is within one body length already
    t = nnplay.goal_trials(w, db, starts, goals, legal=RECT, **kw)
    assert t["frames"][0] == 0 and t["reached"][0] and t["final_distance"][0] == pytest.approx(10.0)
    assert t["distance"][1] == pytest.approx(np.hypot(150, 80))
    assert t["reached"][1] and 0 < t["frames"][1] <= t["budget"][1] and t["final_distance"][1] <= BODY
    assert (t["outside"] == 0).all()
    # Turning round first costs frames beyond the straight run, but not many.
    assert 0.5 < t["frames_per_straight"][1] < 2.0
    one = nnplay.play(w, db, starts[1], goals[1:], legal=RECT, seed=1, **kw)
    assert len(one["x"]) == t["frames"][1]  # trial i uses seed + i
    with pytest.raises(ValueError, match="one goal per start"):
        nnplay.goal_trials(w, db, starts, goals[:1], legal=RECT, **kw)
