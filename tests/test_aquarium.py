"""The aquarium on tiny hand-made tanks: fish keep apart by steering, wander over the tank, and take the goals
handed to the nearest of them; and the engine's fan-in (list inputs) and per-task parameters."""
import itertools

import numpy as np
import pytest

import fishflow.tasks  # noqa: F401  (registers the tasks the flows name)
from fishflow.core import aquarium as aq, bodies
from fishflow.core.planner import PlayIndex
from fishflow.core.geometry import angle_diff, orientation_bin, screen_angle, unit_vector
from test_planner import SPEED, build, circle_world, make_db, position_table

LEGAL = (0.0, 0.0, 400.0, 300.0)
BODY = 15.0
SPRITE = np.zeros((1, 21, 21, 4), np.uint8)
SPRITE[0, 7:13, 2:18, 3] = 255  # a 16 x 6 px fish, centred, heading +x
DISCS = bodies.body_discs(SPRITE, np.array([0.0]))[0]


def make_nn_step(dbt, max_turn=15.0):
    """A deterministic stand-in for NNPlayer.step: of the turns it can make, the one nearest the goal's way whose
    move is clear (no move, only the turn, when none is), then swim; the bin's image."""
    lookup = {(int(b), int(m)): int(i) for i, b, m in zip(dbt["image"], dbt["orientation_bin"], dbt["mode"])}

    def step(state, goal, clear=None):
        want = float(np.clip(angle_diff(screen_angle(goal[0] - state["x"], goal[1] - state["y"]),
                                        state["heading_deg"]), -max_turn, max_turn))
        turns = np.r_[want, np.linspace(-max_turn, max_turn, 7)]
        turns = turns[np.argsort(np.abs(turns - want), kind="stable")]
        h = np.mod(state["heading_deg"] + turns, 360.0)
        xy = np.array([state["x"], state["y"]]) + SPEED * unit_vector(h)
        ok = np.ones(len(turns), bool) if clear is None else np.asarray(clear(xy[:, 0], xy[:, 1], h, 1), bool)
        c = int(np.argmax(ok))
        x, y = xy[c] if ok[c] else (state["x"], state["y"])
        mode = 0 if abs(turns[c]) < 1.0 else int(np.sign(turns[c]))
        return {"x": float(x), "y": float(y), "heading_deg": float(h[c]), "motion_area": 1.0 + abs(mode),
                "mode": mode, "image": lookup[(int(orientation_bin(h[c])), mode)]}

    return step


def tank_of(n, *, margin=2.0, lookahead=25, seed=0):
    """``n`` swimmers over one play index of the circle world (3 px a frame), not yet placed."""
    motion, loops = circle_world()
    # rotation-invariant jumps (each loop turns what follows), so a fish can head any way
    loops = dict(loops, rotation_deg=np.linspace(-120.0, 120.0, len(loops["id"])))
    G, _ = build(motion, loops, rotation=True)
    dbt = make_db()
    ptab = position_table(motion, loops)
    index = PlayIndex(G, motion, loops, ptab, db_table=dbt, rotation=True)
    fish = [aq.Swimmer(G, motion, loops, ptab, make_nn_step(dbt), db_table=dbt, legal=LEGAL, body_length=BODY,
                       cost_bound=2.0, index=index, seed=seed + i, rotation=True,
                       bodies_v=np.repeat(DISCS[None], len(motion["x"]), 0),
                       bodies_d=np.repeat(DISCS[None], len(dbt["image"]), 0)) for i in range(n)]
    wanders = [aq.Wander(motion["x"], motion["y"], (motion["x"].min(), motion["y"].min(), motion["x"].max(),
                                                     motion["y"].max()), LEGAL, np.random.default_rng(seed + i))
               for i in range(n)]
    return G, fish, wanders


def gaps_of(play, n):
    """The least room between any two fish, per frame: their bodies' clearance, or their centroids' distance
    beyond half a body length, whichever is less (negative: they overlap)."""
    T = len(play["x"]) // n
    xy = np.column_stack([play["x"], play["y"]]).reshape(T, n, 2)
    h = np.asarray(play["heading_deg"], float).reshape(T, n)
    out = np.full(T, np.inf)
    for i, j in itertools.combinations(range(n), 2):
        out = np.minimum(out, aq.slack(xy[:, i], h[:, i], DISCS, xy[:, j], h[:, j], DISCS, BODY / 2, 0.0))
    return out


def converging(steer, apart):
    """Two fish from either side of the tank, each sent ``apart`` px past the middle: their ways cross head on."""
    G, fish, wanders = tank_of(2)
    ix = fish[0].ix

    def run_start(heading):  # the first frame of a straight run at that heading
        return next(m for m in ix.names if G.nodes[m]["heading_deg"] == heading
                    and G.nodes[ix.names[ix.vid[m] - 1]]["heading_deg"] != heading)

    fish[0].reset(run_start(0), (80.0, 150.0), heading_deg=0.0)
    fish[1].reset(run_start(180), (320.0, 150.0), heading_deg=180.0)
    tank = aq.Tank(fish, wanders, np.full(2, BODY), steer=steer)
    tank.give((200.0 + apart, 150.0), to=0)
    tank.give((200.0 - apart, 150.0), to=1)
    return tank, tank.run(600)


@pytest.mark.parametrize("apart", [80.0, 120.0])
def test_two_fish_on_a_collision_course_avoid_each_other(apart):
    blind, play = converging(False, apart)  # each fish plays as if alone
    assert gaps_of(play, 2).min() < 0, "the fixture must be a collision course"
    tank, play = converging(True, apart)
    gaps = gaps_of(play, 2)
    assert gaps.min() >= 0, f"the fish overlap in {int(np.sum(gaps < 0))} frames"
    assert all(g["reached"] is not None for g in tank.goals)
    # steering, not teleporting: every step is one the source makes (3 px a frame)
    steps = np.hypot(np.diff(play["x"].reshape(-1, 2), axis=0), np.diff(play["y"].reshape(-1, 2), axis=0))
    assert steps.max() <= 3.0 + 1e-6


def test_a_wandering_fish_with_no_goal_covers_the_tank():
    _, fish, wanders = tank_of(1)
    aq.place(fish, wanders, np.random.default_rng(0), clearance=0.0)
    tank = aq.Tank(fish, wanders, np.full(1, BODY))
    play = tank.run(3000)
    assert not tank.goals
    cells, _, _ = np.histogram2d(play["x"], play["y"], bins=(4, 3), range=((0, 400), (0, 300)))
    assert np.count_nonzero(cells) >= 10, f"cells never visited:\n{(cells == 0).astype(int)}"
    assert cells.max() / cells.sum() < 0.3  # no cell holds the fish most of the time


def test_a_click_goes_to_the_nearest_fish_and_a_feed_to_the_k_nearest():
    _, fish, wanders = tank_of(3)
    aq.place(fish, wanders, np.random.default_rng(1), clearance=4.0)
    tank = aq.Tank(fish, wanders, np.full(3, BODY))
    click = np.array([200.0, 150.0])
    d = [np.hypot(*(f.pose()[0] - click)) for f in fish]
    g, = tank.give(click)
    assert tank.goals[g]["fish"] == int(np.argmin(d))
    play = tank.run(600)
    assert tank.goals[g]["reached"] is not None
    sel = play["fish"] == tank.goals[g]["fish"]
    assert np.hypot(play["x"][sel] - click[0], play["y"][sel] - click[1]).min() <= BODY
    here = np.array([f.pose()[0] for f in fish])
    food = np.array([60.0, 60.0])
    ids = tank.feed(food, 2)
    assert sorted(tank.goals[i]["fish"] for i in ids) == sorted(np.argsort(np.hypot(*(here - food).T))[:2].tolist())
    assert len(tank.give((300.0, 200.0), to="all")) == 3


@pytest.mark.parametrize("goal", [(50.0, 5.0), (200.0, 250.0), None])
def test_a_crowd_never_steers_a_fish_into_the_wall_beside_it(goal):
    """A fish swimming along the top wall with three fish just below it: whatever it heads for (along the wall,
    away from it, or nowhere), it steers off the wall, not into it. Summed, the three pushes outweighed the
    wall's, and fish driven out of a crowd were pinned along the walls and in the corners of a tank."""
    from fishflow.core.crowd import steer_point

    others = np.array([[[x, 25.0]] * 10 for x in (185.0, 200.0, 215.0)])  # (3 fish, 10 frames, xy): still
    goal = None if goal is None else np.array(goal)
    p = steer_point(np.array([200.0, 5.0]), 180.0, 3.0, goal, others, np.full(3, 7.5), LEGAL, 50.0)
    assert p[1] > 5.0, f"steers at {p.round(1).tolist()}, into the wall"


@pytest.mark.parametrize("seed", range(5))
def test_body_discs_cover_the_mask_and_their_gaps_match_a_brute_force_distance(seed):
    rng = np.random.default_rng(seed)
    sprites = np.zeros((2, 41, 41, 4), np.uint8)
    for s in sprites:  # a bent blob with a fin: random discs drawn into the mask
        yy, xx = np.mgrid[:41, :41]
        for cx, cy, r in zip(rng.uniform(8, 32, 5), rng.uniform(14, 26, 5), rng.uniform(2, 6, 5)):
            s[..., 3] |= (((xx - cx) ** 2 + (yy - cy) ** 2) <= r * r).astype(np.uint8) * 255
    heading = rng.uniform(0, 360, 2)
    discs = bodies.body_discs(sprites, heading)
    xy, turn = rng.uniform(-20, 20, (2, 2)), rng.uniform(-90, 90, 2)
    pts = []
    for k in range(2):
        rows, cols = np.nonzero(sprites[k, ..., 3])
        local = np.column_stack([cols - 20, rows - 20]).astype(float)
        c = bodies.disc_centres(np.zeros(2), heading[k], discs[k])
        inside = np.hypot(*(local[:, None] - c[None]).T).T <= discs[k, :, 2][None] - np.sqrt(0.5) + 1e-9
        assert inside.any(axis=1).all(), "a mask pixel lies outside the discs"
        # the fish placed at xy[k], turned by turn[k]: its discs and its heading turn with it
        cw = bodies.disc_centres(xy[k], heading[k] + turn[k], discs[k])
        pts.append((cw, discs[k, :, 2]))
    (ca, ra), (cb, rb) = pts
    brute = min(np.hypot(*(ca[a] - cb[b])) - ra[a] - rb[b] for a in range(len(ra)) for b in range(len(rb)))
    got = aq.body_gaps(xy[0], heading[0] + turn[0], discs[0], xy[1], heading[1] + turn[1], discs[1])
    assert got == pytest.approx(brute, abs=1e-9)


def write_flow(tmp_path, tasks):
    import yaml

    path = tmp_path / "flow.yaml"
    path.write_text(yaml.safe_dump({"flow": "t", "tasks": tasks}, sort_keys=False))
    return path


SOURCES = [{"id": "source", "run": "source", "params": ["source", "synthetic"]},
           {"id": "koi_source", "run": "source", "params": ["source", "synthetic"],
            "with": {"synthetic.color": "koi", "synthetic.frames": 40}}]


def test_a_flow_gives_a_task_its_own_parameters_and_lists_of_inputs(tmp_path):
    from fishflow.engine.flow import load_flow
    from fishflow.engine.run import plan
    from fishflow.engine.params import load_params

    flow = load_flow(write_flow(tmp_path, SOURCES))
    inst = plan(flow, load_params(["params.yaml"]))
    assert inst["source"].values["synthetic.color"] == "dark"
    assert inst["koi_source"].values["synthetic.color"] == "koi"
    assert inst["source"].key != inst["koi_source"].key
    fan = write_flow(tmp_path, SOURCES + [{"id": "tank", "run": "tank_render", "params": ["render"], "inputs": {
        "play": "source.info", "plate": "source.frames", "info": "source.info",
        "rgba": ["source.frames", "koi_source.frames"], "db": ["source.frames", "koi_source.frames"]}}])
    tank = plan(load_flow(fan), load_params(["params.yaml"]))["tank"]
    assert {n: up for n, (up, _, _) in tank.inputs.items() if n.startswith("rgba")} == {
        "rgba[0]": "source", "rgba[1]": "koi_source"}


@pytest.mark.parametrize("change, message", [
    ({"with": {"synthetic.colour": "koi"}}, r"with: unknown parameter 'synthetic.colour'; did you mean 'synthetic.color'"),
    ({"with": {"segment.threshold": 3}}, r"with: 'segment.threshold' is not among the params the task declares"),
    ({"with": {"synthetic.color": "blue"}}, r"'synthetic.color' = 'blue' is not one of 'dark', 'koi'"),
])
def test_a_bad_with_is_refused_with_its_name(tmp_path, change, message):
    from fishflow.engine.flow import load_flow
    from fishflow.engine.run import plan
    from fishflow.engine.params import load_params
    from fishflow.errors import FishflowError

    with pytest.raises(FishflowError, match=message):
        plan(load_flow(write_flow(tmp_path, [dict(SOURCES[0], **change)])), load_params(["params.yaml"]))


def test_a_list_for_an_input_that_takes_one_is_refused(tmp_path):
    from fishflow.engine.flow import load_flow
    from fishflow.errors import FishflowError

    bad = SOURCES + [{"id": "background", "run": "background", "params": ["background"],
                      "inputs": {"frames": ["source.frames", "koi_source.frames"]}}]
    with pytest.raises(FishflowError, match=r"input 'frames' takes one 'task.output', not a list"):
        load_flow(write_flow(tmp_path, bad))


def test_a_crowded_tank_of_the_synthetic_fish_keeps_swimming_and_never_overlaps(aquarium_store):
    """Ten of the synthetic default's fish (87 px long) in its 640 x 480 tank with the default margin, four of
    them handed goals: over 300 frames no two overlap (sprite masks, and centroids half a body length apart),
    and none stands jammed: a fish that meets others swims round them, turns about its head or tail, or drifts
    off, and is never still for more than half a second, and the fish swim and turn as the source does (KS of
    speed and |turn rate|) (a tank whose fish kept the margin by turning on the
    spot locked three fish in a corner; one whose fish turned on the spot when nothing else fitted stood them
    still in 17% of their frames, up to 20 on end)."""
    from fishflow.core.realism import still_runs
    from fishflow.tasks.aquarium import committed_run, make_tank, tank_quality

    n, T = 10, 300
    sources, ap, pp, kw = committed_run(aquarium_store)
    source = sources[0]  # the dark fish alone
    ap.fish, ap.seed = n, 0
    tank, (x0, y0, x1, y1) = make_tank([source], ap, pp, **kw)
    rng = np.random.default_rng(1)
    events = [(int(t), "goal", (rng.uniform(x0, x1), rng.uniform(y0, y1)), 1) for t in np.linspace(10, 150, 4)]
    play = tank.run(T, events)
    play["source"] = np.zeros(len(play["fish"]), np.int64)
    bad, per = tank_quality(play, tank.fish, [source], tank.body)
    assert not bad.any(), f"two fish overlap in frames {np.flatnonzero(bad)[:10].tolist()}"
    still, longest = still_runs(np.column_stack([play["x"], play["y"]]).reshape(T, n, 2), tol=0.05)
    fps = float(source["info"]["fps"])
    assert longest.max() <= fps / 2, f"fish {int(np.argmax(longest))} stood still {int(longest.max())} frames on end"
    assert still.mean() < 0.1, f"the fish stood still in {still.mean():.0%} of their frames"
    # and they swim as the source fish does. Over 300 frames a fish's KS against the 400-frame source's steps reads
    # up to 0.10 off its long-run value by chance alone (the two-sample 5% critical value), so each fish may
    # read up to 0.25 and the tank's median at most 0.15 (before the crowd cap and the varied turns, the speeds
    # read 0.314 at worst and 0.157 at the median)
    for k in ("ks_speed", "ks_turn"):
        v = np.array([r[k] for r in per])
        assert v.max() <= 0.25 and np.median(v) <= 0.15, (k, np.round(np.sort(v), 3).tolist())


def test_rest_is_measured_in_bouts_against_the_source():
    """A source fish that swims 3 px a frame and rests 10 frames in every 50 (here, with a frame where it was not
    seen): a play that does the same rests as much, one that never stops rests not at all, and one that only
    pauses a frame at a time does not rest either (a quarter of a second, at 25 fps, is 6 frames)."""
    from fishflow.core.realism import rest

    T = 500
    speed = np.where(np.arange(T) % 50 < 40, 3.0, 0.0)
    x = np.r_[0.0, np.cumsum(speed)]
    motion = {"frame": np.arange(T + 1), "valid": np.ones(T + 1, bool), "x": x, "y": np.zeros(T + 1),
              "heading_deg": np.zeros(T + 1)}
    motion["valid"][25] = False  # mid-swim: the two steps either side are not the source's
    same = rest({"x": x, "y": np.zeros(T + 1)}, motion, 25.0)
    assert same["source_rest_share"] == pytest.approx(100 / 498)
    assert same["rest_share"] == pytest.approx(0.2) and same["rest_bout_median"] == same["source_rest_bout_median"] == 10
    never = rest({"x": 3.0 * np.arange(T + 1), "y": np.zeros(T + 1)}, motion, 25.0)
    assert never["rest_share"] == 0.0 and never["rest_bout_median"] == 0.0
    jerky = rest({"x": np.r_[0.0, np.cumsum(np.where(np.arange(T) % 5 == 0, 0.0, 3.0))], "y": np.zeros(T + 1)},
                 motion, 25.0)
    assert jerky["rest_share"] == 0.0


class _Drifter:
    """A fish for :class:`Rests` alone: it swims ``speed`` px a frame along x, and rests (0 px) while told to."""

    def __init__(self, speed):
        self.speed, self.x, self._mode, self._pending, self.rests, self._left = speed, 0.0, "nn", None, [], 0

    resting = property(lambda self: self._left > 0)

    def pose(self):
        return np.array([self.x, 0.0]), 0.0, None

    def rest(self, step, frames):
        self.rests.append((step, frames))
        self._left = frames

    def play(self):
        self._left = max(self._left - 1, 0) if self._left else 0
        self.x += 0.0 if self._left else self.speed


@pytest.mark.parametrize("speed", [3.0, 0.1])
def test_a_wanderer_rests_as_much_as_its_source_and_no_more(speed):
    """The source rests in bouts (2-4 s) between swims: a fish that swims on by itself is given the source's bouts
    until it has rested as large a share of its frames as the source did, and a fish slow enough by itself (a
    crowded one) is given none; a fish that is handed a goal does not rest."""
    rng = np.random.default_rng(0)
    source = np.concatenate([np.r_[[3.0] * int(rng.integers(100, 250)), [0.05] * int(rng.integers(50, 100))]
                             for _ in range(20)])
    steps = {"speed": source, "left": np.arange(len(source), 0, -1)}
    bouts = aq.rest_bouts_of(steps, 25.0)
    assert len(bouts[0]) == 20 and bouts[4] == pytest.approx(np.mean(source < 0.75))
    fish, rests = _Drifter(speed), aq.Rests(bouts, np.random.default_rng(1))
    for _ in range(6000):
        fish.play()
        rests.tick(fish, lambda: None, True)
    rested = sum(n for _, n in fish.rests) / 6000
    if speed > 1:
        assert set(s for s, _ in fish.rests) <= set(bouts[0].tolist()) and len(fish.rests) >= 10
        assert rested == pytest.approx(bouts[4], abs=0.05)
    else:
        assert fish.rests == []
    chasing = _Drifter(3.0)
    rests = aq.Rests(bouts, np.random.default_rng(1))
    for _ in range(2000):
        chasing.play()
        rests.tick(chasing, lambda: None, False)
    assert chasing.rests == []
