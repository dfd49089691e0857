import networkx as nx
import numpy as np
import pytest

from fishflow.core.gateways import find_gateways
from fishflow.core.graph import build_graph, from_arrays, largest_scc, to_arrays


def straight_motion(n, *, invalid=(), dx=2.0):
    """Fish swimming right by ``dx`` per frame; ``invalid`` frames are dropped."""
    frame = np.arange(n)
    valid = ~np.isin(frame, list(invalid))
    return {"frame": frame, "valid": valid, "x": 10.0 + dx * frame, "y": np.full(n, 50.0) + 0.5 * frame,
            "heading_deg": np.full(n, 350.0), "orientation_bin": np.where(valid, 0, -1),
            "motion_area": 1.0 + 0.1 * frame, "mode": np.zeros(n, np.int64)}


def loops_table(pairs, cost=None):
    """Loops from (start j, end i) pairs: jump i -> j."""
    pairs = np.array(pairs, np.int64).reshape(-1, 2)
    c = np.linspace(0.1, 0.2, len(pairs)) if cost is None else np.asarray(cost, float)
    return {"id": np.arange(len(pairs)) + 100, "start": pairs[:, 0], "end": pairs[:, 1], "cost": c,
            "future_cost": 2 * c}


def db(n):
    return {"image": np.arange(n), "orientation_bin": np.zeros(n, np.int64), "mode": np.zeros(n, np.int64),
            "motion_area": np.ones(n), "heading_deg": np.full(n, 355.0)}


def gateways(pairs, dist=0.5):
    pairs = np.array(pairs, np.int64).reshape(-1, 2)
    return {"image": pairs[:, 0], "frame": pairs[:, 1], "distance": np.full(len(pairs), dist)}


def test_build_graph_nodes_and_edges():
    motion = straight_motion(8, invalid=(5,))
    loops = loops_table([(0, 4), (0, 4), (1, 5), (6, 7)], cost=[0.3, 0.2, 0.1, 0.4])
    G = build_graph(motion, loops, gateways([(0, 2), (1, 5)]), db(2), play_cost=0.05, jump_weight=2.0)
    assert sorted(n for n in G if n.startswith("v:")) == [f"v:{f}" for f in (0, 1, 2, 3, 4, 6, 7)]
    assert G.nodes["v:3"]["dx"] == 2.0 and G.nodes["v:3"]["dy"] == 0.5
    assert G.nodes["v:4"]["dx"] == 0.0  # frame 5 is invalid: nothing to play on to
    assert G.nodes["v:3"]["motion_area"] == pytest.approx(1.3)
    assert G.edges["v:2", "v:3"] == {"kind": "play", "cost": 0.05, "dx": 2.0, "dy": 0.5, "loop": -1, "rot": 0.0}
    assert not G.has_edge("v:4", "v:6")
    # duplicate loop: the cheapest (0.2, id 101) is kept, scaled by jump_weight; loops into frame 5 dropped;
    # a jump moves the fish as playing on would (frame 4 has no next frame: it stays)
    assert G.edges["v:4", "v:0"] == {"kind": "jump", "cost": 0.4, "dx": 0.0, "dy": 0.0, "loop": 101, "rot": 0.0}
    assert G.edges["v:7", "v:6"] == {"kind": "jump", "cost": 0.8, "dx": 0.0, "dy": 0.0, "loop": 103, "rot": 0.0}
    assert not G.has_edge("v:5", "v:1")
    # gateways both ways; the one to invalid frame 5 is skipped
    assert G.edges["d:0", "v:2"]["kind"] == "gateway" and G.edges["v:2", "d:0"]["cost"] == 0.5
    assert G.nodes["d:1"]["kind"] == "db" and G.degree("d:1") == 0


def test_a_jump_moves_as_playing_on_and_carries_its_rotation():
    motion = straight_motion(8)
    loops = dict(loops_table([(0, 3)]), rotation_deg=np.array([30.0]))
    G = build_graph(motion, loops, gateways([]), db(1))
    assert G.edges["v:3", "v:0"]["dx"] == G.nodes["v:3"]["dx"] == 2.0 and G.edges["v:3", "v:0"]["dy"] == 0.5
    assert G.edges["v:3", "v:0"]["rot"] == 30.0 and G.edges["v:0", "v:1"]["rot"] == 0.0


def test_build_graph_rejects_unknown_image():
    with pytest.raises(ValueError, match="image 9 is not in db_table"):
        build_graph(straight_motion(4), loops_table([(0, 3)]), gateways([(9, 1)]), db(2))


def test_largest_scc_cuts_dead_end_and_isolated_group():
    # 0..9 loop back (9 -> 0); 10..14 play on from 9 and end: a dead end;
    # 15..19 invalid; 20..25 loop among themselves but are never reached from 0..9.
    motion = straight_motion(26, invalid=range(15, 20))
    loops = loops_table([(0, 9), (20, 25), (2, 12)])  # 12 -> 2 is one way out of the dead end...
    G = build_graph(motion, loops, gateways([(0, 3), (1, 22), (2, 13)]), db(3))
    kept, report = largest_scc(G)
    # ...so 10..12 join the component; 13..14 are a dead end
    assert sorted(kept.nodes[n]["index"] for n in kept if n.startswith("v:")) == list(range(13))
    assert report["cut_frames"].tolist() == [13, 14, 20, 21, 22, 23, 24, 25]
    assert report["cut_loops"].tolist() == [101]
    assert report["component_sizes"].tolist() == [13, 6, 1, 1]
    assert report["cut_images"].tolist() == [1, 2]
    assert "d:0" in kept and kept.has_edge("d:0", "v:3") and kept.has_edge("v:3", "d:0")
    assert nx.is_strongly_connected(kept.subgraph([n for n in kept if n.startswith("v:")]))


def test_largest_scc_fig8_two_groups():
    # group A (0..9) plays into group B (10..29) but B never leads back: A is cut.
    loops = loops_table([(0, 9), (2, 7), (10, 29), (15, 25)])
    kept, report = largest_scc(build_graph(straight_motion(30), loops, gateways([(0, 5)]), db(1)))
    assert report["cut_frames"].tolist() == list(range(10))
    assert report["cut_loops"].tolist() == [100, 101]
    assert "d:0" not in kept and len(kept) == 20


def test_graph_round_trips_through_arrays():
    motion = straight_motion(12, invalid=(6,))
    G = build_graph(motion, loops_table([(0, 5), (7, 11), (1, 4)]), gateways([(0, 2), (1, 8), (0, 9)]), db(2))
    for graph in (G, largest_scc(G)[0]):
        arrays = to_arrays(graph)
        assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
        back = from_arrays(arrays)
        assert list(back.nodes(data=True)) == list(graph.nodes(data=True))
        assert list(back.edges(data=True)) == list(graph.edges(data=True))
        assert all(type(v) is type(graph.nodes[n][k]) for n, a in back.nodes(data=True) for k, v in a.items())


def slow_gateways(db_f, db_t, fx, mot, frames, threshold):
    out = []
    for m in range(len(db_f)):
        for n in range(len(fx)):
            if mot["orientation_bin"][n] < 0:
                continue
            if db_t["orientation_bin"][m] == mot["orientation_bin"][n] and db_t["mode"][m] == mot["mode"][n]:
                d = np.linalg.norm(db_f[m].astype(float) - fx[n])
                if d <= threshold:
                    out.append((int(db_t["image"][m]), int(frames[n]), d))
    return sorted(out, key=lambda r: (r[0], r[2], r[1]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_find_gateways_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    m, n, F = 30, 60, 16
    db_f = (rng.normal(size=(m, F)) + 5.0).astype(np.float32)
    fx = (db_f[rng.integers(0, m, n)] + 0.4 * rng.normal(size=(n, F))).astype(np.float32)
    db_t = {"image": np.arange(m) + 1000, "orientation_bin": rng.integers(0, 2, m), "mode": rng.integers(0, 2, m)}
    mot = {"orientation_bin": rng.integers(-1, 2, n), "mode": rng.integers(0, 2, n)}
    frames = np.sort(rng.choice(500, n, replace=False))
    thr = 2.5
    got = find_gateways(db_f, db_t, fx, mot, frames, threshold=thr)
    ref = slow_gateways(db_f, db_t, fx, mot, frames, thr)
    assert len(ref) > 5
    ref_d = {(a, b): d for a, b, d in ref}
    got_d = dict(zip(zip(got["image"].tolist(), got["frame"].tolist()), got["distance"].tolist()))
    assert len(got_d) == len(got["image"])
    # float32 may flip a pair lying right at the threshold; every other pair must agree
    for key in set(ref_d) ^ set(got_d):
        assert abs(ref_d.get(key, got_d.get(key)) - thr) < 1e-3
    for key in set(ref_d) & set(got_d):
        assert got_d[key] == pytest.approx(ref_d[key], abs=1e-3)
    assert np.all(np.diff(got["image"]) >= 0)


def test_video_components_are_networkxs_on_random_graphs():
    from fishflow.core.graph import _video_components

    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(0, 30))
        G = nx.DiGraph()
        G.add_nodes_from((f"v:{i}", {"kind": "video", "index": i}) for i in range(n))
        G.add_nodes_from((f"d:{i}", {"kind": "db", "index": i}) for i in range(int(rng.integers(0, 5))))
        names = list(G.nodes)
        for _ in range(int(rng.integers(0, 3 * n + 2)) if names else 0):
            G.add_edge(*rng.choice(names, 2))
        video = [m for m, k in G.nodes(data="kind") if k == "video"]
        want = sorted(map(sorted, nx.strongly_connected_components(G.subgraph(video))))
        assert sorted(map(sorted, _video_components(G, video))) == want
