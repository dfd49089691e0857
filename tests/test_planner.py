import networkx as nx
import numpy as np
import pytest

from fishflow.core.gateways import find_gateways
from fishflow.core.geometry import angle_diff, orientation_bin, quadrant, screen_angle, unit_vector
from fishflow.core.graph import build_graph, largest_scc
from fishflow.core.planner import PLAY_COLUMNS, HybridPlanner
from fishflow.core.planner.search import way_legal

SPEED = 3.0


def motion_from_headings(headings, modes, *, invalid=()):
    """Source motion of a fish moving SPEED px per frame along ``headings`` (degrees)."""
    h = np.mod(np.asarray(headings, float), 360.0)
    step = SPEED * unit_vector(h)
    xy = np.vstack([[0.0, 0.0], np.cumsum(step, axis=0)[:-1]])
    frame = np.arange(len(h))
    valid = ~np.isin(frame, list(invalid))
    return {"frame": frame, "valid": valid, "x": xy[:, 0], "y": xy[:, 1], "heading_deg": h,
            "orientation_bin": np.where(valid, orientation_bin(h), -1),
            "motion_area": np.where(np.asarray(modes) == 0, 1.0, 2.0), "mode": np.asarray(modes, np.int64)}


def loops_where(motion, *, min_len=5, pairs=None):
    """Loops i -> j wherever frame i + 1 looks like j (same heading and mode), or the given (j, i)."""
    h, m, v = motion["heading_deg"], motion["mode"], motion["valid"]
    if pairs is None:
        n = len(h)
        pairs = [(j, i) for i in range(n - 1) for j in range(i - min_len + 1)
                 if v[i] and v[j] and v[i + 1] and abs(angle_diff(h[i + 1], h[j])) < 1e-6 and m[i + 1] == m[j]]
    pairs = np.array(pairs, np.int64).reshape(-1, 2)
    j, i = pairs[:, 0], pairs[:, 1]
    cost = np.full(len(pairs), 0.1)
    return {"id": np.arange(len(pairs)), "start": j, "end": i, "cost": cost, "future_cost": cost,
            "length": i - j + 1, "dx": motion["x"][i] - motion["x"][j], "dy": motion["y"][i] - motion["y"][j],
            "turn_deg": np.zeros(len(pairs))}


def position_table(motion, loops, *, max_len=40):
    """Segments between loop endpoints, as the position table records them."""
    ends = np.unique(np.concatenate([loops["start"], loops["end"]]))
    rows = [(f, t) for f in ends for t in ends if 0 < t - f <= max_len]
    f, t = (np.array([r[k] for r in rows], np.int64) for k in (0, 1))
    dx, dy = motion["x"][t] - motion["x"][f], motion["y"][t] - motion["y"][f]
    return {"from": f, "to": t, "quadrant": quadrant(dx, dy), "dx": dx, "dy": dy}


def make_db():
    """One database image per orientation bin and mode."""
    b, m = np.meshgrid(np.arange(24), [-1, 0, 1], indexing="ij")
    b, m = b.ravel(), m.ravel()
    return {"image": np.arange(len(b)), "orientation_bin": b, "mode": m,
            "motion_area": np.where(m == 0, 1.0, 2.0), "source_frame": np.zeros(len(b), np.int64),
            "rotation_deg": b * 15.0, "heading_deg": b * 15.0}


def features(heading, mode):
    return np.column_stack([np.cos(np.radians(heading)), np.sin(np.radians(heading)), 0.5 * np.asarray(mode)])


def make_gateways(motion, dbt, threshold=0.2):
    v = np.flatnonzero(motion["valid"])
    rows = {"orientation_bin": motion["orientation_bin"][v], "mode": motion["mode"][v]}
    return find_gateways(features(dbt["heading_deg"], dbt["mode"]), dbt,
                         features(motion["heading_deg"][v], motion["mode"][v]), rows, v, threshold=threshold)


def make_nn_step(dbt, max_turn=15.0):
    """A deterministic stand-in for NNPlayer.step: turn toward the goal, swim, pick the bin's image."""
    lookup = {(int(b), int(m)): int(i) for i, b, m in zip(dbt["image"], dbt["orientation_bin"], dbt["mode"])}

    def step(state, goal):
        want = float(screen_angle(goal[0] - state["x"], goal[1] - state["y"]))
        turn = float(np.clip(angle_diff(want, state["heading_deg"]), -max_turn, max_turn))
        h = float(np.mod(state["heading_deg"] + turn, 360.0))
        mode = 0 if abs(turn) < 1.0 else int(np.sign(turn))
        dx, dy = SPEED * unit_vector(h)
        return {"x": state["x"] + dx, "y": state["y"] + dy, "heading_deg": h, "motion_area": 1.0 + abs(mode),
                "mode": mode, "image": lookup[(int(orientation_bin(h)), mode)]}

    return step


def build(motion, loops, *, scc=True, ptab=None, gateways=True, **kw):
    dbt = make_db()
    gw = make_gateways(motion, dbt) if gateways else {"image": np.zeros(0, np.int64), "frame": np.zeros(0, np.int64),
                                                      "distance": np.zeros(0, np.float32)}
    G = build_graph(motion, loops, gw, dbt, play_cost=0.01)
    if scc:
        G = largest_scc(G)[0]
    ptab = position_table(motion, loops) if ptab is None else ptab
    kw = {"legal": (0, 0, 400, 300), "body_length": 15.0, "cost_bound": 2.0, **kw}
    return G, HybridPlanner(G, motion, loops, ptab, make_nn_step(dbt), db_table=dbt, **kw)


def circle_world():
    """A full left-turning lap, then straight runs right, up, left and down joined by quarter turns."""
    h, m = list(range(0, 360, 10)), [1] * 36
    for k in range(4):
        h += [90 * k] * 15 + list(range(90 * k + 10, 90 * k + 100, 10))
        m += [0] * 15 + [1] * 9
    h += list(range(10, 370, 10))
    m += [1] * 36
    motion = motion_from_headings(h, m)
    return motion, loops_where(motion)


def check_play(G, play, legal):
    x0, y0, x1, y1 = legal
    assert set(play) == set(PLAY_COLUMNS)
    assert np.all((play["x"] >= x0) & (play["x"] <= x1) & (play["y"] >= y0) & (play["y"] <= y1))
    assert np.array_equal(play["frame"], np.arange(len(play["frame"])))
    for k in range(1, len(play["node"])):
        a, b = play["node"][k - 1], play["node"][k]
        step = (play["x"][k] - play["x"][k - 1], play["y"][k] - play["y"][k - 1])
        if play["mode"][k] == "video" and play["mode"][k - 1] == "video":
            e = G.edges[a, b]  # every video-to-video step follows a graph edge
            # sprites move by their own source displacement; a jump keeps the fish in place
            assert step == pytest.approx((e["dx"], e["dy"]), abs=1e-9)
            assert play["seam"][k] == (e["kind"] == "jump")
        elif play["mode"][k] != play["mode"][k - 1]:
            assert play["seam"][k] and step == (0.0, 0.0)


def check_budget(play, goals, start, speed, k=2.0, c=25.0):
    """Frames spent on each goal <= k x (distance from where its chase began) / speed + c."""
    prev = np.asarray(start, float)
    for g, goal in enumerate(goals):
        sel = np.flatnonzero(play["goal"] == g)
        d = float(np.hypot(*(np.asarray(goal) - prev)))
        assert len(sel) <= k * d / speed + c, f"goal {g}: {len(sel)} frames for {d:.0f} px"
        prev = np.array([play["x"][sel[-1]], play["y"][sel[-1]]])


def goals_reached(play, goals, body):
    first = []
    for g, goal in enumerate(goals):
        d = np.hypot(play["x"] - goal[0], play["y"] - goal[1])
        hit = np.flatnonzero((d <= body) & (play["goal"] == g))
        first.append(hit[0] if len(hit) else None)
    return first


def test_planner_reaches_goals_in_circle_world():
    motion, loops = circle_world()
    G, planner = build(motion, loops, horizon=60)
    goals = [(330, 150), (330, 50), (90, 60), (70, 240), (260, 250), (200, 150)]
    play = planner.plan("v:0", (200, 150), goals, max_frames=3000)
    check_play(G, play, planner.legal)
    first = goals_reached(play, goals, 15.0)
    assert None not in first and first == sorted(first)
    assert len(play["node"]) == first[-1] + 1
    video = np.mean(play["mode"] == "video")
    print(f"circle world: {len(play['node'])} frames for {len(goals)} goals, video {video:.0%}, "
          f"{int(play['seam'].sum())} seams, switches {[s['to'] for s in planner.switches]}")
    assert video > 0.5
    assert (play["seam"] & (play["mode"] == "video")).sum() > 3  # the loops are used
    assert planner.speed == pytest.approx(SPEED)
    check_budget(play, goals, (200, 150), SPEED)  # heads for each goal instead of wandering


def test_planner_never_leaves_a_small_legal_area():
    motion, loops = circle_world()
    legal = (100, 80, 260, 200)
    G, planner = build(motion, loops, legal=legal, horizon=60)
    goals = [(255, 85), (105, 195), (255, 195), (105, 85)]
    play = planner.plan("v:40", (180, 140), goals, max_frames=3000)
    check_play(G, play, legal)
    print(f"small legal area: {len(play['node'])} frames, video {np.mean(play['mode'] == 'video'):.0%}, "
          f"{planner.clamped_frames} clamped nn frames")
    assert None not in goals_reached(play, goals, 15.0)
    check_budget(play, goals, (180, 140), SPEED)


def walk(video, path, theta=0.0):
    """Fish positions and rotations along ``path`` by walking it edge by edge (each step moves by the
    edge's displacement turned by the rotation so far, then turns by the edge's rotation)."""
    xy, rot = np.zeros((len(path), 2)), np.full(len(path), float(theta))
    for k in range(1, len(path)):
        e = video.edges[path[k - 1], path[k]]
        r = np.radians(rot[k - 1])
        step = np.array([e["dx"] * np.cos(r) + e["dy"] * np.sin(r), e["dy"] * np.cos(r) - e["dx"] * np.sin(r)])
        xy[k], rot[k] = xy[k - 1] + step, rot[k - 1] + e["rot"]
    return xy, rot


def check_reach(G, planner, sources, cost_bound):
    video = G.subgraph([n for n in G if n.startswith("v:")]).copy()
    video.remove_edges_from(planner.refused_jumps)
    ix, search = planner.ix, planner.search
    seen = set()  # (way legal, legal where it ends)
    for source in sources:
        s = ix.vid[source]
        R = search.reach(s)
        # starts inside the legal area, near its walls and at its centre: ways that stay in, that end out, and
        # that leave and come back (legal where they end, not on the way)
        x0, y0, x1, y1 = search.legal
        origins = np.array([(x0 + d, (y0 + y1) / 2) for d in (5, 15, 30)] + [((x0 + x1) / 2, y0 + d) for d in (5, 15)]
                           + [(x1 - d, y1 - d) for d in (5, 15)] + [((x0 + x1) / 2, (y0 + y1) / 2)])
        v_all = np.array([ix.vid[n] for n in ix.names if n in G and np.isfinite(R["dist"][ix.vid[n]])])
        legal = np.array([way_legal(R, search.inside, o, 0.0, v_all) for o in origins])
        ref = nx.single_source_dijkstra_path_length(video, source, cutoff=cost_bound, weight="cost")
        got = {ix.names[i]: R["dist"][i] for i in np.flatnonzero(np.isfinite(R["dist"]))}
        assert set(got) == set(ref) and 10 < len(got) < len(ix.names)
        assert all(got[n] == pytest.approx(ref[n]) for n in ref)
        for n in ref:  # offsets, rotations, frames and legality of the way by walking the path edge by edge
            path = [source] + [ix.names[i] for i in search.path(R, s, ix.vid[n])]
            xy, rot = walk(video, path)
            v = ix.vid[n]
            assert R["steps"][v] == len(path) - 1
            np.testing.assert_allclose(R["off"][v], xy[-1], atol=1e-9)
            np.testing.assert_allclose(R["phi"][v], rot[-1], atol=1e-9)
            at = int(np.flatnonzero(v_all == v)[0])
            for o, got_legal in zip(origins, legal[:, at]):
                inside = search.inside(o + xy)
                assert got_legal == inside.all()
                seen.add((bool(got_legal), bool(inside[-1])))
    assert seen == {(True, True), (False, False), (False, True)}


def test_reach_matches_networkx_and_a_walk_of_the_path():
    motion, loops = circle_world()
    G, planner = build(motion, loops, cost_bound=0.25)
    check_reach(G, planner, ("v:0", "v:37", "v:100", "v:150"), 0.25)


def test_rotated_jumps_turn_the_displacements_that_follow():
    # the circle world with every jump turning what follows by a different angle
    motion, loops = circle_world()
    loops = dict(loops, rotation_deg=np.linspace(-170.0, 170.0, len(loops["id"])))
    G, planner = build(motion, loops, cost_bound=0.25, rotation=True, max_turn_deg=360.0)
    check_reach(G, planner, ("v:0", "v:37", "v:100", "v:150"), 0.25)
    # and the play itself: after each jump the fish moves by its source steps turned by the rotation so far
    play = planner.plan("v:0", (200, 150), [(330, 150), (90, 60)], max_frames=2000)
    theta = 0.0
    for k in range(1, len(play["node"])):
        a, b = play["node"][k - 1], play["node"][k]
        if play["mode"][k] == "video" and play["mode"][k - 1] == "video":
            e = G.edges[a, b]
            r = np.radians(play["rotation_deg"][k - 1])
            want = (e["dx"] * np.cos(r) + e["dy"] * np.sin(r), e["dy"] * np.cos(r) - e["dx"] * np.sin(r))
            assert (play["x"][k] - play["x"][k - 1], play["y"][k] - play["y"][k - 1]) == pytest.approx(want)
            assert play["rotation_deg"][k] == pytest.approx(play["rotation_deg"][k - 1] + e["rot"])
            # the sprite is drawn turned: its heading in the world is the source heading plus the rotation
            assert play["heading_deg"][k] == pytest.approx(
                np.mod(G.nodes[b]["heading_deg"] + play["rotation_deg"][k], 360.0))
            theta += e["rot"]
    assert abs(theta) > 0  # rotated jumps were played


def straight_world():
    """A fish that only ever swims right (heading 0): loops 29 -> 0 and 20 -> 10."""
    motion = motion_from_headings(np.zeros(30), np.zeros(30, np.int64))
    return motion, loops_where(motion, pairs=[(0, 29), (10, 20)])


@pytest.mark.parametrize("goal, expect_nn", [((60, 150), True), ((360, 155), False)])
def test_goal_in_a_quadrant_no_loop_serves_forces_nn(goal, expect_nn):
    motion, loops = straight_world()
    G, planner = build(motion, loops)
    play = planner.plan("v:2", (200, 150), [goal], max_frames=800)
    check_play(G, play, planner.legal)
    assert goals_reached(play, [goal], 15.0)[0] is not None
    nn = np.flatnonzero(play["mode"] == "nn")
    assert bool(len(nn)) == expect_nn
    if expect_nn:
        assert planner.switches[0]["to"] == "nn"
        assert planner.switches[0]["reason"].startswith("no segment toward the goal")
        k = nn[0]  # entered through a gateway, not a cut
        assert G.edges[play["node"][k - 1], play["node"][k]]["kind"] == "gateway"


def mirrored_world():
    """Right-swimming frames 0..19, a gap, left-swimming frames 21..40; the jump 40 -> 0 flips the fish."""
    h = [0.0] * 20 + [180.0] * 21
    motion = motion_from_headings(h, np.zeros(41, np.int64), invalid=(20,))
    return motion, loops_where(motion, pairs=[(0, 19), (21, 40), (0, 40)])


@pytest.mark.parametrize("max_turn, expect_jump", [(135.0, False), (181.0, True)])
def test_mirrored_loop_is_refused(max_turn, expect_jump):
    motion, loops = mirrored_world()
    G, planner = build(motion, loops, scc=False, max_turn_deg=max_turn)
    assert (("v:40", "v:0") in planner.refused_jumps) != expect_jump
    play = planner.plan("v:25", (200, 150), [(350, 150)], max_frames=800)
    check_play(G, play, planner.legal)
    assert goals_reached(play, [(350, 150)], 15.0)[0] is not None
    steps = set(zip(play["node"][:-1].tolist(), play["node"][1:].tolist()))
    assert (("v:40", "v:0") in steps) == expect_jump
    assert bool(np.any(play["mode"] == "nn")) != expect_jump


def uturn_world():
    """Right for 5 frames, a 180 degree turn over 10 frames, then left for 30; one segment 0 -> 44."""
    h = [0.0] * 5 + list(np.arange(1, 11) * 18.0) + [180.0] * 30
    m = [0] * 5 + [1] * 10 + [0] * 30
    motion = motion_from_headings(h, m)
    loops = loops_where(motion, pairs=[])
    ptab = {"from": np.array([0]), "to": np.array([44])}
    return motion, loops, ptab


@pytest.mark.parametrize("max_turn, expect_nn", [(135.0, True), (200.0, False)])
def test_segment_turning_the_fish_around_is_refused(max_turn, expect_nn):
    motion, loops, ptab = uturn_world()
    G, planner = build(motion, loops, scc=False, ptab=ptab, max_turn_deg=max_turn, min_nn_frames=1000)
    goal = (60, 145)
    play = planner.plan("v:0", (200, 150), [goal], max_frames=800)
    check_play(G, play, planner.legal)
    assert play["mode"][1] == ("nn" if expect_nn else "video")
    assert goals_reached(play, [goal], 15.0)[0] is not None


def test_interactive_goal_change_replans():
    motion, loops = circle_world()
    G, planner = build(motion, loops, horizon=60)
    planner.reset("v:0", (200, 150))
    planner.set_goals([(330, 150)])
    rows = [planner.next_frame() for _ in range(10)]
    planner.set_goals([(80, 60)])
    for _ in range(1500):
        rows.append(planner.next_frame())
        if rows[-1]["goal"] == 0 and np.hypot(rows[-1]["x"] - 80, rows[-1]["y"] - 60) <= 15:
            break
    assert np.hypot(rows[-1]["x"] - 80, rows[-1]["y"] - 60) <= 15
    assert rows[-1]["frame"] == len(rows) - 1
    after = planner.next_frame()  # all goals reached: the fish keeps swimming, goal -1
    assert after["goal"] == -1 and set(after) == set(PLAY_COLUMNS)


def test_start_outside_legal_area_is_rejected():
    motion, loops = straight_world()
    _, planner = build(motion, loops)
    with pytest.raises(ValueError, match="outside the legal area"):
        planner.reset("v:0", (500, 10))


def test_without_gateways_the_fish_still_reaches_a_goal_no_loop_serves():
    # a goal behind the right-swimming fish needs the network, and no database image looks like a frame
    motion, loops = straight_world()
    G, planner = build(motion, loops, gateways=False)
    assert not any(k == "db" for _, k in G.nodes(data="kind"))
    play = planner.plan("v:2", (200, 150), [(60, 150)], max_frames=800)
    check_play(G, play, planner.legal)
    assert goals_reached(play, [(60, 150)], 15.0)[0] is not None
    assert planner.switches[0]["reason"].endswith("no gateway within the cost bound")
    assert np.any(play["mode"] == "nn")


def test_without_video_loops_the_network_plays_alone():
    motion, loops = straight_world()
    dbt = make_db()
    G = build_graph(motion, loops_where(motion, pairs=[]), make_gateways(motion, dbt), dbt)
    G = G.subgraph([n for n, k in G.nodes(data="kind") if k == "db"]).copy()  # what `graph` keeps then
    planner = HybridPlanner(G, motion, loops_where(motion, pairs=[]), {"from": np.zeros(0, np.int64)},
                            make_nn_step(dbt), db_table=dbt, legal=(0, 0, 400, 300), body_length=15.0, cost_bound=2.0)
    goals = [(60, 150), (300, 60)]
    play = planner.plan("d:0", (200, 150), goals, max_frames=800)
    assert set(play["mode"]) == {"nn"} and None not in goals_reached(play, goals, 15.0)
    # the heading is the network's own, the database image turned to it
    turned = np.array([angle_diff(h, dbt["heading_deg"][int(n[2:])]) for h, n in zip(play["heading_deg"], play["node"])])
    np.testing.assert_allclose(play["rotation_deg"], turned, atol=1e-9)
