import math

import cv2
import numpy as np
import pytest

from fishflow.core import model, nnplay, realism
from fishflow.core.geometry import N_BINS, angle_diff, orientation_bin

DELTA = 3
BODY = 20.0
RECT = (0.0, 0.0, 320.0, 240.0)


def _motion_table(n=1500, seed=0):
    """A fish swimming in bouts and glides: a kick, then the speed decays; it turns (and bends,
    larger area) mostly during the kicks, with a smoothly wandering turn rate."""
    rng = np.random.default_rng(seed)
    rate, speed = np.zeros(n), np.full(n, 3.0)
    for i in range(1, n):
        kick = rng.random() < 0.08
        speed[i] = 0.85 * speed[i - 1] + (rng.uniform(3, 6) if kick else 0.0) + rng.normal(0, 0.05)
        rate[i] = np.clip(0.8 * rate[i - 1] + rng.normal(0, 4.0 if kick else 1.5), -8, 8)
    speed = np.abs(speed)
    heading = np.mod(np.cumsum(rate), 360)
    x = np.cumsum(speed * np.cos(np.radians(heading)))
    y = np.cumsum(-speed * np.sin(np.radians(heading)))
    mode = np.where(rate > 1.5, 1, np.where(rate < -1.5, -1, 0))
    return dict(frame=np.arange(n), valid=np.ones(n, bool), x=x, y=y, heading_deg=heading,
                motion_area=100 + 10 * np.abs(rate), mode=mode)


@pytest.fixture(scope="module")
def trained():
    motion = _motion_table()
    X, Y, t = model.make_samples(motion, delta=DELTA)
    tr, va = model.split_blocks(t, seed=0)
    w = model.train(X, Y, hidden=8, epochs=30, train_idx=tr, val_idx=va)
    bins, modes, areas = np.meshgrid(np.arange(N_BINS), [-1, 0, 1], [100.0, 130.0, 160.0],
                                     indexing="ij")
    db = {"orientation_bin": bins.ravel(), "mode": modes.ravel(), "motion_area": areas.ravel(),
          "image": np.arange(bins.size), "heading_deg": bins.ravel() * 15.0}
    kw = dict(motion=motion, body_length=BODY, delta=DELTA)
    return w, db, kw


def _player(trained, legal=RECT, seed=0, **extra):
    w, db, kw = trained
    return nnplay.NNPlayer(w, db, kw["motion"], legal=legal, body_length=BODY, delta=DELTA,
                           rng=np.random.default_rng(seed), **extra)


def _inside(tab, legal):
    legal = np.asarray(legal)
    if legal.ndim == 2:
        r, c = np.round(tab["y"]).astype(int), np.round(tab["x"]).astype(int)
        ok = (r >= 0) & (r < legal.shape[0]) & (c >= 0) & (c < legal.shape[1])
        return bool(ok.all() and legal[r, c].all())
    x0, y0, x1, y1 = legal
    return bool(((tab["x"] >= x0) & (tab["x"] < x1) & (tab["y"] >= y0) & (tab["y"] < y1)).all())


def _budget(dist, motion, factor=3.0):
    """Frames allowed: distance at the source's mean speed plus a half turn at its p95 turn over
    delta frames."""
    speed, _ = realism.source_steps(motion)
    s = nnplay.motion_snippets(motion, delta=DELTA)
    turn_rate = np.percentile(np.abs(s["turn_delta"]), 95) / DELTA
    return math.ceil(factor * (dist / speed.mean() + 180 / turn_rate))


def _circle_mask():
    mask = np.zeros((240, 320), np.uint8)
    cv2.circle(mask, (160, 120), 110, 1, -1)
    return mask.astype(bool)


def _random_chase(trained, n_goals=30, seed=3):
    """One play chasing ``n_goals`` random goals in RECT, from the centre."""
    w, db, kw = trained
    goals = np.random.default_rng(seed).uniform((10, 10), (310, 230), size=(n_goals, 2))
    start = dict(x=160.0, y=120.0, heading_deg=30.0, motion_area=110.0, mode=0)
    return nnplay.play(w, db, start, goals, legal=RECT, seed=seed, **kw), goals


@pytest.mark.parametrize("legal", ["rect", "circle"])
def test_reaches_random_goals_inside_legal_area(trained, legal):
    w, db, kw = trained
    area = RECT if legal == "rect" else _circle_mask()
    rng = np.random.default_rng(42)
    speed, turn = realism.source_steps(kw["motion"])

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
        assert len(tab["x"]) <= _budget(dist, kw["motion"])
        assert _inside(tab, area)
        # per output frame, the fish moves and turns no more than the source did in one frame
        xs, ys = np.r_[x, tab["x"]], np.r_[y, tab["y"]]
        assert np.hypot(np.diff(xs), np.diff(ys)).max() <= speed.max() + 1e-6
        turns = angle_diff(tab["heading_deg"], np.r_[start["heading_deg"], tab["heading_deg"][:-1]])
        assert np.abs(turns).max() <= turn.max() + 1e-6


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
    other = nnplay.play(w, db, start, goals, legal=RECT, seed=6, **kw)
    assert len(other["x"]) != len(tab["x"]) or not np.array_equal(other["x"], tab["x"])
    png = nnplay.trajectory_png(tab, goals, RECT)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (450, 600, 3)


def test_heading_is_continuous_and_the_image_nearest(trained):
    _, db, _ = trained
    tab, _ = _random_chase(trained)
    h = tab["heading_deg"]
    assert len(np.unique(np.round(h, 3))) > 0.8 * len(h)
    # off the database's 15 deg bin centres: nothing snaps the heading to them
    off = np.abs(angle_diff(h, orientation_bin(h) * 15.0))
    assert np.mean(off > 0.5) > 0.8
    # the image is of the nearest bin, so the renderer turns it by less than half a bin
    assert (db["orientation_bin"][tab["image"]] == orientation_bin(h)).all()
    assert np.abs(angle_diff(h, db["heading_deg"][tab["image"]])).max() <= 7.5 + 1e-9


def test_speed_and_turn_distributed_as_the_source(trained):
    tab, goals = _random_chase(trained)
    m = realism.realism(tab, trained[2]["motion"])
    assert m["ks_speed"] <= 0.15 and m["ks_turn"] <= 0.15, m
    assert m["turn_median"] == pytest.approx(m["source_turn_median"], rel=0.25)
    assert m["speed_median"] == pytest.approx(m["source_speed_median"], rel=0.25)
    # snippets keep the source's order: a glide stays a glide (speed autocorrelation)
    speed, _ = realism.step_motion(tab["x"], tab["y"], tab["heading_deg"])
    source, _ = realism.source_steps(trained[2]["motion"])
    lag1 = lambda v: np.corrcoef(v[:-1], v[1:])[0, 1]  # noqa: E731
    assert lag1(speed) > 0.8 * lag1(source) > 0.5
    assert _inside(tab, RECT)
    last = [np.flatnonzero(tab["goal"] == g) for g in range(len(goals))]
    ends = np.array([[tab["x"][i[-1]], tab["y"][i[-1]]] for i in last if len(i)])
    assert len(ends) > 20 and (np.hypot(*(ends - goals[[len(i) > 0 for i in last]]).T) <= BODY).all()


def test_step_picks_matching_database_image(trained):
    _, db, _ = trained
    player = _player(trained)
    state = dict(x=100.0, y=100.0, heading_deg=10.0, motion_area=120.0, mode=0)
    for goal in ([300.0, 20.0], [20.0, 230.0], [100.0, 10.0]):
        for _ in range(15):
            state = player.step(state, goal)
            assert {"x", "y", "heading_deg", "motion_area", "mode", "image"} <= set(state)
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


def test_a_missing_cell_takes_the_nearest_bin(trained):
    w, db, kw = trained
    keep = ~((db["orientation_bin"] == 3) & (db["mode"] == 0))
    thin = {k: v[keep] for k, v in db.items()}
    player = nnplay.NNPlayer(w, thin, kw["motion"], legal=RECT, body_length=BODY, delta=DELTA,
                             rng=np.random.default_rng(0))
    img = player.pick_image(44.0, 0, 130.0)  # bin 3; its straight images are gone
    assert thin["mode"][thin["image"] == img] == 0
    assert thin["orientation_bin"][thin["image"] == img] in (2, 4)


def test_step_takes_a_state_without_cursor_and_keeps_its_own(trained):
    """The hybrid planner hands over a database node's state and then its own returned states."""
    player = _player(trained, seed=1)
    state = dict(x=100.0, y=100.0, heading_deg=200.0, motion_area=120.0, mode=0, image=7)
    seen = []
    for _ in range(30):
        state = dict(player.step(state, (250.0, 60.0)))
        seen.append(state["snippet"])
        state["x"], state["y"] = float(np.clip(state["x"], 0, 320)), float(np.clip(state["y"], 0, 240))
    assert max(seen) >= 0
    assert player.step({k: state[k] for k in ("x", "y", "heading_deg", "motion_area", "mode")},
                       (250.0, 60.0))["snippet"] >= -1


def test_never_leaves_when_driven_at_a_wall(trained):
    w, db, kw = trained
    # start 1 px from the right wall heading straight into it, goal in the far corner by a wall
    start = dict(x=318.5, y=120.0, heading_deg=0.0, motion_area=100.0, mode=0)
    tab = nnplay.play(w, db, start, [[2.0, 2.0], [318.0, 238.0]], legal=RECT, seed=1, **kw)
    assert _inside(tab, RECT)
    assert math.hypot(tab["x"][-1] - 318.0, tab["y"][-1] - 238.0) <= BODY


def test_snippets_follow_runs_of_a_library_timeline():
    """Two fish in one table, runs separated by an invalid row or a frame gap: no step crosses."""
    a, b = _motion_table(40, seed=1), _motion_table(30, seed=2)
    m = {k: np.concatenate([a[k], b[k]]) for k in a}
    m["frame"] = np.r_[np.arange(40), np.arange(100, 130)]
    m["frame"][20:] += 1  # a gap inside the first run
    m["valid"][50] = False
    s = nnplay.motion_snippets(m, delta=DELTA)
    expect, _ = realism.source_steps(m)
    assert np.array_equal(np.sort(s["speed"]), np.sort(expect))
    assert not np.isin(s["row"], [19, 39, 49, 50]).any()  # steps leaving a run's last row
    runs = np.split(s["row"], np.flatnonzero(np.diff(s["row"]) != 1) + 1)
    assert [len(r) for r in runs] == [19, 19, 9, 18]
    assert all((s["left"][np.isin(s["row"], r)] == np.arange(len(r), 0, -1)).all() for r in runs)
    step = s["row"] == 0
    assert s["disp_delta"][step] == pytest.approx(np.hypot(m["x"][DELTA] - m["x"][0], m["y"][DELTA] - m["y"][0]))


@pytest.mark.parametrize("bad,match", [
    (dict(legal=(10, 10, 5, 50)), "rectangle .* is empty"),
    (dict(legal=np.zeros((4, 4), bool)), "no legal pixel"),
    (dict(motion="no steps"), "no two consecutive valid frames"),
])
def test_bad_setup_is_reported(trained, bad, match):
    w, db, kw = trained
    motion = kw["motion"]
    if bad.get("motion") == "no steps":
        motion = dict(motion, valid=np.arange(len(motion["valid"])) % 2 == 0)
    with pytest.raises(ValueError, match=match):
        nnplay.NNPlayer(w, db, motion, legal=bad.get("legal", RECT), body_length=BODY, delta=DELTA,
                        rng=np.random.default_rng(0))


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
    # Turning round first, at the source's own turn rates, costs frames beyond the straight run,
    # but not many.
    assert 0.5 < t["frames_per_straight"][1] < 2.5
    one = nnplay.play(w, db, starts[1], goals[1:], legal=RECT, seed=1, **kw)
    assert len(one["x"]) == t["frames"][1]  # trial i uses seed + i
    with pytest.raises(ValueError, match="one goal per start"):
        nnplay.goal_trials(w, db, starts, goals[:1], legal=RECT, **kw)


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_a_fish_pinned_facing_a_wall_beside_another_comes_free(trained, side):
    """In a tank (``clear`` given), a fish nose to the wall with another fish beside it can neither swim on nor
    turn toward the other: it turns away, about one end or on the spot, or slides along the wall, and swims off,
    not stands."""
    player = _player(trained, seed=2)
    other = np.array([160.0 + side * 24.0, 1.0])

    def clear(x, y, heading, frames, image=None, keep=0.0):  # centroid and head keep clear of the other
        x, y, heading = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(heading, float))
        hx, hy = x + 10 * np.cos(np.radians(heading)), y - 10 * np.sin(np.radians(heading))
        return (np.hypot(x - other[0], y - other[1]) >= 22.0) & (np.hypot(hx - other[0], hy - other[1]) >= 12.0)

    state = dict(x=160.0, y=1.0, heading_deg=90.0, motion_area=100.0, mode=0)
    xy = [(state["x"], state["y"])]
    for _ in range(75):
        state = player.step(state, (160.0, 200.0), clear=clear)
        assert clear(state["x"], state["y"], state["heading_deg"], 1)
        xy.append((state["x"], state["y"]))
    moved = np.hypot(*np.diff(np.array(xy), axis=0).T) > 0
    assert moved[-10:].all(), f"stood still in {np.count_nonzero(~moved[-10:])} of the last 10 frames"
    # it got off the wall and faces away from it, toward its goal (a turn about one end, hemmed in like this,
    # goes a third of the source's turn rate a frame: it takes a while)
    assert state["y"] > 3.0 and np.sin(np.radians(state["heading_deg"])) < -0.5, state


def test_the_turns_a_fish_is_shown_are_the_ones_it_counts(trained):
    """The player balances the speeds and turns it shows against the source's by counting them; where the frame
    played is not the snippet's (a fish hemmed in turns away instead), it counts the turn it made: counting the
    snippet's left a crowded tank's fish short of gentle turns."""
    player = _player(trained, seed=2)
    other = np.array([183.0, 120.0])  # just ahead: the snippet's moves do not keep clear of it

    def clear(x, y, heading, frames, image=None, keep=0.0):
        x, y, heading = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(heading, float))
        hx, hy = x + 10 * np.cos(np.radians(heading)), y - 10 * np.sin(np.radians(heading))
        return (np.hypot(x - other[0], y - other[1]) >= 22.0) & (np.hypot(hx - other[0], hy - other[1]) >= 12.0)

    state = dict(x=160.0, y=120.0, heading_deg=0.0, motion_area=100.0, mode=0)
    turns = []
    for _ in range(40):
        new = player.step(state, (300.0, 120.0), clear=clear)
        turns.append(abs(float(angle_diff(new["heading_deg"], state["heading_deg"]))))
        state = new
    shown = np.bincount(np.searchsorted(player._edges[1], turns, side="right"), minlength=player._shown.shape[1])
    assert np.array_equal(player._shown[1], shown)
