"""The game-engine bundle: atlas, node-link graph, policy tables, ONNX model, and its static web player."""
import json
import statistics
from pathlib import Path

import cv2
import networkx as nx
import numpy as np
import pytest

from conftest import committed, fishflow, headless_chromium
from fishflow.core import bundle as bd
from fishflow.core.graph import build_graph, from_arrays, largest_scc
from fishflow.core.model import predict
from test_planner import circle_world, make_db, make_gateways



def toy_graph():
    motion, loops = circle_world()
    dbt = make_db()
    return largest_scc(build_graph(motion, loops, make_gateways(motion, dbt), dbt, play_cost=0.01))[0]


# ---- pure parts -------------------------------------------------------------------------------------

def test_atlas_pages_hold_every_trimmed_sprite_once():
    rng = np.random.default_rng(0)
    sprites = []
    for k in range(60):
        s = np.zeros((40, 40, 4), np.uint8)
        h, w = rng.integers(3, 30, 2)
        y, x = rng.integers(0, 40 - h), rng.integers(0, 40 - w)
        s[y:y + h, x:x + w] = rng.integers(1, 256, (h, w, 4))
        sprites.append(s)
    sprites.append(np.zeros((40, 40, 4), np.uint8))  # an empty sprite keeps a 1 x 1 frame
    pages, places = bd.pack_atlas(sprites, page=128, pad=2)
    assert len(pages) > 1 and all(p.shape[0] <= 128 and p.shape[1] <= 128 for p in pages)
    cover = [np.zeros(p.shape[:2], int) for p in pages]
    for s, pl in zip(sprites, places):
        f, t = pl["frame"], pl["trim"]
        got = pages[pl["page"]][f["y"]:f["y"] + f["h"], f["x"]:f["x"] + f["w"]]
        np.testing.assert_array_equal(got, s[t["y"]:t["y"] + f["h"], t["x"]:t["x"] + f["w"]])
        untrimmed = np.zeros_like(s)
        untrimmed[t["y"]:t["y"] + f["h"], t["x"]:t["x"] + f["w"]] = got
        np.testing.assert_array_equal(untrimmed, s)  # nothing visible was trimmed away
        cover[pl["page"]][f["y"] - 2:f["y"] + f["h"] + 2, f["x"] - 2:f["x"] + f["w"] + 2] += 1
    assert max(c.max() for c in cover) == 1  # frames and their padding never overlap
    doc = bd.atlas_json([f"v:{k}" for k in range(len(sprites))], places, pages,
                        [f"p{k}.png" for k in range(len(pages))], [{"mode": 0}] * len(sprites))
    assert [t["size"] for t in doc["textures"]] == [{"w": p.shape[1], "h": p.shape[0]} for p in pages]
    frames = [f for t in doc["textures"] for f in t["frames"]]
    assert sorted(f["filename"] for f in frames) == sorted(f"v:{k}" for k in range(len(sprites)))
    assert all(f["pivot"] == {"x": 20.5 / 40, "y": 20.5 / 40} for f in frames)


def test_graph_json_is_node_link_and_reads_back_into_networkx():
    G = toy_graph()
    doc = bd.graph_json(G, max_turn_deg=180.0, start=("v:0", 10.0, 20.0))
    H = nx.node_link_graph(json.loads(json.dumps(doc)), edges="links")
    assert set(H.nodes) == set(G.nodes) and set(H.edges) == set(G.edges)
    for u, v, a in G.edges(data=True):
        b = H.edges[u, v]
        assert b["kind"] == a["kind"] and b["cost"] == pytest.approx(a["cost"], abs=1e-6)
        assert b["rot"] == pytest.approx(a["rot"], abs=1e-4)
        want = 0.0 if a["kind"] == "gateway" else (G.nodes[v]["heading_deg"] + a["rot"] - G.nodes[u]["heading_deg"]
                                                   + 180) % 360 - 180
        assert b["turn_deg"] == pytest.approx(want, abs=1e-3)
    assert [e["id"] for e in doc["links"]] == list(range(len(doc["links"])))
    assert doc["graph"]["start"] == {"node": "v:0", "x": 10.0, "y": 20.0}
    tight = bd.graph_json(G, max_turn_deg=5.0)  # jumps turning the fish more are left out
    assert 0 < tight["graph"]["refused_jumps"] and len(tight["links"]) == len(doc["links"]) - tight["graph"]["refused_jumps"]


def test_policy_tables_satisfy_the_bellman_equation():
    G = toy_graph()
    doc = bd.graph_json(G, start=("v:0", 0, 0))
    t = bd.policy_tables(doc, speed=4.0, turn_rate=10.0, directions=8, gamma=0.9)
    assert t["residual"] < 1e-6
    V, best = t["cost_to_go"], t["best_edge"]
    K = 8
    pol = bd.policy_json(doc, t)
    client = bd.TableClient(doc, pol, legal=(-1e9, -1e9, 1e9, 1e9))
    for k, n in enumerate(doc["nodes"]):
        for b in range(K):
            rho = (b * 45.0 + 180) % 360 - 180
            qs = {e["id"]: client.q(e, rho, b) for e in client.out[k]}
            if n["kind"] == "db":
                after = rho - np.clip(rho, -10, 10)
                p = after / 45.0
                k0 = int(np.floor(p))
                v = (1 - (p - k0)) * V[k, k0 % K] + (p - k0) * V[k, (k0 + 1) % K]
                qs[bd.SWIM] = 0.5 - np.cos(np.radians(after)) + 0.9 * v
            # the tables were rounded to 1e-4 in policy.json: compare with that slack
            assert min(qs.values()) == pytest.approx(V[k, b], abs=1e-3)
            assert qs[int(best[k, b])] == pytest.approx(min(qs.values()), abs=1e-3)
            if n["kind"] == "video":
                assert best[k, b] in qs  # the best edge leaves this node


def test_the_table_client_turns_toward_a_goal_behind_it():
    """In the circle world the fish swims right first; a goal to its left is reached by the tables."""
    G = toy_graph()
    doc = bd.graph_json(G, start=("v:0", 200.0, 150.0))
    t = bd.policy_tables(doc, speed=4.0, turn_rate=10.0, directions=16)
    c = bd.TableClient(doc, bd.policy_json(doc, t), legal=(20, 20, 380, 280))
    c.reset("v:0", (200.0, 150.0))
    for goal in [(40.0, 150.0), (350.0, 60.0), (200.0, 260.0)]:
        for n in range(400):
            r = c.step(goal)
            assert 20 <= r["x"] <= 380 and 20 <= r["y"] <= 280
            if np.hypot(r["x"] - goal[0], r["y"] - goal[1]) <= 15:
                break
        assert n < 399, f"goal {goal} not reached"


def test_onnx_model_matches_numpy_inference():
    rng = np.random.default_rng(1)
    w = {"W1": rng.normal(0, 1, (20, 4)).astype(np.float32), "b1": rng.normal(0, 1, 20).astype(np.float32),
         "W2": rng.normal(0, 1, (2, 20)).astype(np.float32), "b2": rng.normal(0, 1, 2).astype(np.float32),
         "in_mean": np.array([0.1, 0.0, 5.0, 0.0]), "in_std": np.array([0.05, 0.8, 3.0, 20.0]),
         "out_mean": np.array([0.1, 0.0]), "out_std": np.array([0.05, 0.8])}
    model = bd.onnx_model(w)
    X = np.column_stack([rng.uniform(0, 0.3, 500), rng.integers(-1, 2, 500), rng.uniform(0, 20, 500),
                         rng.uniform(-90, 90, 500)])
    diff = bd.onnx_check(model, w, X)
    print(f"\nONNX vs numpy on random weights: max abs diff {diff:.2e}")
    assert diff <= 1e-5
    w_bad = dict(w, b2=w["b2"] + 1e-3)  # the check sees a model that is not the one it compares with
    assert bd.onnx_check(bd.onnx_model(w_bad), w, X) > 1e-4


# ---- the exported bundle ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bundle_dir(synthetic_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / "fish"
    p = fishflow("export", "bundle", "--out", str(out), store=synthetic_store, check=0)
    print(p.stdout)
    return out


def load(d, name):
    return json.loads((Path(d) / name).read_text())


def test_bundle_files_and_manifest(bundle_dir, synthetic_store):
    m = load(bundle_dir, "manifest.json")
    assert m["format"] == "fishflow-bundle" and m["format_version"] == 1
    assert m["source"]["fps"] == 25.0 and m["source"]["body_length_px"] > 0
    assert m["versions"]["numpy"] and m["versions"]["onnx"] and m["versions"]["python"]
    files = [m["files"][k] for k in ("atlas", "graph", "policy", "motion_model", "plate")]
    files += m["files"]["atlas_pages"] + m["files"]["player"]
    assert sorted(p.name for p in bundle_dir.iterdir()) == sorted(files + ["manifest.json"])
    print(f"\nbundle: {', '.join(f'{p.name} {p.stat().st_size / 1e3:.0f} kB' for p in sorted(bundle_dir.iterdir()))}")

    # every graph node has its frame, and the frame's pixels are the node's sprite
    atlas, graph = load(bundle_dir, "atlas.json"), load(bundle_dir, "graph.json")
    frames = {f["filename"]: (t["image"], f) for t in atlas["textures"] for f in t["frames"]}
    assert set(frames) == {n["id"] for n in graph["nodes"]}
    sprites = committed(synthetic_store, "sprites").array("rgba")
    pages = {t["image"]: cv2.imread(str(bundle_dir / t["image"]), cv2.IMREAD_UNCHANGED) for t in atlas["textures"]}
    for n in graph["nodes"][::97]:
        if n["kind"] != "video":
            continue
        img, f = frames[n["id"]]
        r, s = f["frame"], f["spriteSourceSize"]
        want = np.asarray(sprites[n["index"]])[s["y"]:s["y"] + s["h"], s["x"]:s["x"] + s["w"]]
        np.testing.assert_array_equal(pages[img][r["y"]:r["y"] + r["h"], r["x"]:r["x"] + r["w"]], want)
        assert (f["heading_deg"], f["mode"], f["dx"], f["dy"]) == (n["heading_deg"], n["mode"], n["dx"], n["dy"])

    # the node-link graph is the run's graph, less the jumps the planner refuses
    G = from_arrays(committed(synthetic_store, "graph").arrays("graph"))
    H = nx.node_link_graph(graph, edges="links")
    assert set(H.nodes) == set(G.nodes) and set(H.edges) <= set(G.edges)
    assert G.number_of_edges() - H.number_of_edges() == graph["graph"]["refused_jumps"]
    kinds = {e["kind"] for e in graph["links"]}
    assert kinds == {"play", "jump", "gateway"}


def test_onnx_in_the_bundle_matches_the_runs_model(bundle_dir, synthetic_store):
    import onnxruntime as ort

    from fishflow.core.model import make_samples

    w = committed(synthetic_store, "train_model").arrays("weights")
    X = make_samples(committed(synthetic_store, "posture").table("motion"), delta=5)[0]
    sess = ort.InferenceSession(str(bundle_dir / "motion_model.onnx"), providers=["CPUExecutionProvider"])
    diff = float(np.max(np.abs(sess.run(["y"], {"x": X})[0] - predict(w, X))))
    m = load(bundle_dir, "manifest.json")["onnx"]
    print(f"\nONNX (onnxruntime) vs fishflow.core.model.predict on the run's {len(X)} samples: max abs diff {diff:.2e}; "
          f"recorded at export: {m['max_abs_diff_vs_numpy']:.2e} over {m['checked_inputs']} inputs")
    assert diff <= 1e-5 and m["max_abs_diff_vs_numpy"] <= 1e-5


def test_policy_tables_steer_to_20_random_goals_in_1000_steps(bundle_dir):
    graph, policy, m = (load(bundle_dir, f) for f in ("graph.json", "policy.json", "manifest.json"))
    K, N = policy["directions"], len(graph["nodes"])
    assert policy["nodes"] == [n["id"] for n in graph["nodes"]] and K in (8, 16)
    V, best = np.asarray(policy["cost_to_go"]), np.asarray(policy["best_edge"])
    assert V.shape == (N, K) and best.shape == (N, K) and np.isfinite(V).all()
    out = {}
    for e in graph["links"]:
        out.setdefault(e["source"], set()).add(e["id"])
    for k, n in enumerate(graph["nodes"]):  # each best edge leaves its node (or a database image swims)
        ok = out.get(n["id"], set()) | ({bd.SWIM} if n["kind"] == "db" else set())
        assert set(best[k].tolist()) <= ok, n["id"]

    legal, body = m["legal"], m["source"]["body_length_px"]
    c = bd.TableClient(graph, policy, legal=legal)
    c.reset(m["start"]["node"], (m["start"]["x"], m["start"]["y"]))
    rng = np.random.default_rng(0)
    goal, reached, rows, per_goal, t_goal = None, 0, [], [], 0
    for t in range(1000):
        while goal is None or np.hypot(*(goal - c.xy)) <= body:  # a goal already reached needs no step
            goal = rng.uniform(legal[:2], legal[2:])
            t_goal = t
        r = c.step(goal)
        rows.append(r)
        x0, y0, x1, y1 = legal
        assert x0 <= r["x"] <= x1 and y0 <= r["y"] <= y1
        if np.hypot(r["x"] - goal[0], r["y"] - goal[1]) <= body:
            reached += 1
            per_goal.append(t + 1 - t_goal)
            goal = None
            if reached == 20:
                break
    modes = [r["mode"] for r in rows]
    how = {h: sum(r["how"] == h for r in rows) for h in {r["how"] for r in rows}}
    print(f"\npolicy tables ({N} nodes x {K} directions): {reached} random goals reached in {len(rows)} steps "
          f"(frames per goal median {statistics.median(per_goal):.0f}, max {max(per_goal)}); video frames "
          f"{modes.count('video') / len(rows):.0%}, database-image frames {modes.count('nn') / len(rows):.0%}; {how}")
    assert reached == 20
    # video steps follow graph links: the fish moves by its source step turned by its rotation
    links = {(e["source"], e["target"]): e for e in graph["links"]}
    for a, b in zip(rows, rows[1:]):
        if a["mode"] == b["mode"] == "video" and (a["node"], b["node"]) in links:
            e = links[a["node"], b["node"]]
            step = np.hypot(b["x"] - a["x"], b["y"] - a["y"])
            assert step == pytest.approx(np.hypot(e["dx"], e["dy"]), abs=1e-6)
        elif a["mode"] == b["mode"] == "video":
            pytest.fail(f"{a['node']} -> {b['node']} is not a link")


def test_export_bundle_replaces_a_folder_only_with_force(synthetic_store, bundle_dir, tmp_path):
    p = fishflow("export", "bundle", "--out", str(bundle_dir), store=synthetic_store)
    assert p.returncode == 2 and "already exists: give --force" in p.stderr
    (tmp_path / "notes.txt").write_text("mine")
    p = fishflow("export", "bundle", "--out", str(tmp_path), store=synthetic_store)
    assert p.returncode == 2 and [f.name for f in tmp_path.iterdir()] == ["notes.txt"]
    fishflow("export", "bundle", "--out", str(tmp_path), "--force", store=synthetic_store, check=0)
    assert not (tmp_path / "notes.txt").exists() and (tmp_path / "manifest.json").exists()
    assert [f.name for f in tmp_path.parent.iterdir() if f.name.startswith(f".{tmp_path.name}.")] == []


# ---- the static web player --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with headless_chromium(tmp_path_factory.mktemp("chromium"), (900, 760)) as driver:
        yield driver


def bundle_state(driver):
    return driver.execute_script("return Object.assign({now: performance.now()}, window.fishflowBundle)")


@pytest.mark.browser
def test_static_player_reaches_a_click_from_file_url(bundle_dir, browser, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get((bundle_dir / "index.html").as_uri())  # file://: no server at all
    WebDriverWait(browser, 30, 0.1).until(lambda d: (bundle_state(d) or {}).get("played", 0) > 10)
    canvas = browser.find_element("id", "tank")
    m = load(bundle_dir, "manifest.json")
    W, H = m["source"]["width"], m["source"]["height"]
    size = canvas.size
    scale = size["width"] / W

    def click(x, y):
        ActionChains(browser).move_to_element_with_offset(canvas, int((x - W / 2) * scale),
                                                          int((y - H / 2) * scale)).click().perform()

    st = bundle_state(browser)
    goal = (120.0, 380.0) if st["x"] > W / 2 else (520.0, 100.0)
    click(*goal)
    start = bundle_state(browser)
    assert start["goal"] == pytest.approx(goal, abs=2 / scale + 1)
    d0 = np.hypot(start["x"] - goal[0], start["y"] - goal[1])
    # polled, with a generous timeout: a loaded machine is slow, not wrong
    WebDriverWait(browser, 180, 0.1).until(lambda d: bundle_state(d)["reached"] > start["reached"])
    st = bundle_state(browser)
    secs = (st["now"] - start["now"]) / 1000
    drawn = (st["drawn"] - start["drawn"]) / secs
    played = (st["played"] - start["played"]) / secs
    tick = statistics.median(st["tickMs"])
    browser.save_screenshot(str(tmp_path / "bundle_page.png"))
    click(5, 5)  # outside the legal area: the goal is moved to its edge, and the page says so
    WebDriverWait(browser, 60, 0.05).until(lambda d: "moved to its edge" in d.find_element("id", "status").text)
    note = browser.find_element("id", "status").text
    after = bundle_state(browser)
    print(f"\nstatic bundle page (file://): goal at {d0:.0f} px reached after {secs:.1f} s; drawn {drawn:.1f} fps, "
          f"fish frames {played:.1f} fps at a source fps of {m['source']['fps']:g}; a frame's script work median "
          f"{tick:.2f} ms; {st['swims']} database-image frames, {st['wall']} wall turns; errors {st['errors']}")
    assert st["reached"] == start["reached"] + 1 and not st["errors"]
    # loose bounds only (a loaded machine draws fewer): the page plays, and never faster than the source
    assert drawn >= 5 and played <= 1.08 * m["source"]["fps"]
    x0, y0 = m["legal"][:2]
    assert after["goal"] == pytest.approx([x0, y0], abs=1.0) and "moved to its edge" in note


def test_without_database_images_the_client_holds_the_fish_inside():
    G = toy_graph()
    G.remove_nodes_from([n for n, k in G.nodes(data="kind") if k == "db"])
    doc = bd.graph_json(G, start=("v:0", 200.0, 150.0))
    pol = bd.policy_json(doc, bd.policy_tables(doc, speed=4.0, turn_rate=10.0, directions=8))
    c = bd.TableClient(doc, pol, legal=(150, 100, 250, 200))  # smaller than the fish's loops
    c.reset("v:0", (200.0, 150.0))
    rows = [c.step((240.0, 190.0)) for _ in range(300)]
    assert all(150 <= r["x"] <= 250 and 100 <= r["y"] <= 200 for r in rows)
    assert all(r["mode"] == "video" for r in rows) and any(r["how"] == "wall: held at the edge" for r in rows)
