"""The player on a tank: N fish per viewer, a click to the nearest fish, shift-click to all, a feed to the k
nearest; over the websocket and in headless Chromium (the page's own state polled, never a fixed sleep)."""
import asyncio
import cv2
import numpy as np
import pytest

from fishflow.app.player import World
from fishflow.app.tank_play import TankShow
from fishflow.core import aquarium as aq
from fishflow.core.geometry import unit_vector
from test_aquarium import BODY, LEGAL, tank_of
from test_player import Server, ask, browser, click_at, connect, wait_for  # noqa: F401 (browser: a fixture)

FISH, S, FPS = 4, 31, 25.0
COLOURS = [(40, 140, 255, 255), (60, 200, 60, 255), (200, 80, 200, 255), (30, 30, 220, 255)]


def toy_tank_world(n=FISH, feed_k=2):
    """A tank of ``n`` fish over the circle world of test_aquarium (400 x 300, 3 px a frame), each viewer's
    placed with a seed of its own; fish are drawn as ellipses of their own colour, pointing their heading."""
    ix = tank_of(1)[1][0].ix  # the play index: its node names and headings
    heading = dict(zip(ix.names, ix.heading)) | dict(zip(ix.db_names, ix.db_heading))
    seeds = iter(range(1000))

    def make_planner():
        seed = next(seeds)
        _, fish, wanders = tank_of(n, seed=seed)
        aq.place(fish, wanders, np.random.default_rng(seed), clearance=4.0)
        tank = aq.Tank(fish, wanders, np.full(n, BODY))
        return TankShow(tank, [f"{i}/" for i in range(n)], feed_k=feed_k)

    def sprite(name):
        i, _, node = name.partition("/")
        img = np.zeros((S, S, 4), np.uint8)
        c, h = S // 2, heading.get(node, 0.0)
        cv2.ellipse(img, (c, c), (8, 3), -h, 0, 360, COLOURS[int(i) % len(COLOURS)], -1)
        hx, hy = c + 6 * unit_vector(h)
        cv2.circle(img, (int(round(hx)), int(round(hy))), 1, (0, 0, 0, 255), -1)
        return img

    plate = np.empty((300, 400, 3), np.uint8)
    plate[...] = np.linspace([150, 130, 90], [200, 180, 130], 300)[:, None, :]
    # every fish's prefix with every video row: the atlas holds them all, so frames carry no sprites
    nodes = [f"{i}/{m}" for i in range(n) for m in ix.names + list(ix.db_names)]
    return World(plate=plate, fps=FPS, legal=LEGAL, body_length=BODY, sprite=sprite, make_planner=make_planner,
                 start_node="", start_xy=(0.0, 0.0), nodes=nodes, fish=n)


@pytest.fixture(scope="module")
def tank_port():
    server = Server(toy_tank_world())
    yield server.port
    server.stop()


def test_each_viewer_gets_its_own_tank_of_fish(tank_port):
    async def run():
        a, hello = await connect(tank_port)
        b, _ = await connect(tank_port)
        fa = (await ask(a, {"type": "next", "n": 10}))["frames"]
        fb = (await ask(b, {"type": "next", "n": 10}))["frames"]
        a.close(), b.close()
        return hello, fa, fb

    hello, fa, fb = asyncio.run(run())
    assert hello["fish"] == FISH and hello["feed_k"] == 2
    assert [f["frame"] for f in fa] == list(range(10))
    assert all(len(f["fish"]) == FISH for f in fa + fb)
    xy = lambda frames: np.array([[r[2], r[3]] for r in frames[0]["fish"]])  # noqa: E731
    assert not np.allclose(xy(fa), xy(fb))  # two viewers, two tanks placed their own ways
    # one fish moves at most the source's 3 px a frame: the rows are a fish each, in the same order
    steps = np.hypot(*np.diff(np.array([[[r[2], r[3]] for r in f["fish"]] for f in fa]), axis=0).T)
    assert steps.max() <= 3.0 + 0.02


def test_a_click_goes_to_the_nearest_fish_shift_to_all_and_a_feed_to_the_k_nearest(tank_port):
    async def run():
        conn, _ = await connect(tank_port)
        first = (await ask(conn, {"type": "next", "n": 1}))["frames"][0]
        goal = await ask(conn, {"type": "goal", "x": 200, "y": 150})
        frames = []
        for _ in range(40):  # until the goal is reached (up to 40 * 32 frames)
            frames += (await ask(conn, {"type": "next", "n": 32}))["frames"]
            if any("goals" in f and not f["goals"] for f in frames):
                break
        everyone = await ask(conn, {"type": "goal", "x": 100, "y": 100, "to": "all"})
        last = frames[-1]["fish"]
        fed = await ask(conn, {"type": "feed", "x": 300, "y": 200})
        errors = [await ask(conn, m) for m in ({"type": "goal", "x": 100, "y": 100, "to": "some"},
                                                {"type": "goal", "x": 100, "y": 100, "queue": True},
                                                {"type": "clear"}, {"type": "feed", "x": 5000, "y": 10})]
        conn.close()
        return first, goal, frames, everyone, last, fed, errors

    first, goal, frames, everyone, last, fed, errors = asyncio.run(run())
    here = np.array([[r[2], r[3]] for r in first["fish"]])
    nearest = int(np.argmin(np.hypot(*(here - [200, 150]).T)))
    assert goal["goals"] == [[200.0, 150.0, nearest]]
    done = next(k for k, f in enumerate(frames) if "goals" in f and not f["goals"])
    fish = frames[done]["fish"][nearest]
    assert np.hypot(fish[2] - 200, fish[3] - 150) <= BODY + 3.0  # reached within a body length (a frame's step)
    assert sorted(g[2] for g in everyone["goals"]) == list(range(FISH))
    now = np.array([[r[2], r[3]] for r in last])
    new = [g for g in fed["goals"] if g[:2] != [100.0, 100.0]]
    assert len(new) == 2  # feed_k: the two fish nearest to the food, each to a place around it
    assert sorted(g[2] for g in new) == sorted(np.argsort(np.hypot(*(now - [300, 200]).T))[:2].tolist())
    assert all(np.hypot(g[0] - 300, g[1] - 200) <= BODY for g in new)
    assert [e["type"] for e in errors] == ["error"] * 4
    assert "'to' must be" in errors[0]["message"] and "unknown key(s) ['queue']" in errors[1]["message"]
    assert "unknown message type 'clear'" in errors[2]["message"] and "outside the legal area" in errors[3]["message"]


# ---- headless Chromium --------------------------------------------------------------------------

@pytest.mark.browser
def test_the_page_shows_every_fish_and_sends_clicks_and_feeds(tank_port, browser, tmp_path):  # noqa: F811
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    browser.get(f"http://127.0.0.1:{tank_port}/")
    st = wait_for(browser, lambda s: s.get("played", 0) > 10 and len(s.get("fish", [])) == FISH)
    canvas = browser.find_element("id", "tank")
    help_text = browser.find_element("css selector", ".help.tank").text
    assert "shift-click" in help_text and "right-click (or F with the pointer" in help_text
    assert "the 2 nearest fish" in help_text  # the server's feed_k, not the page's default
    assert not browser.find_element("css selector", ".help.one").is_displayed()
    here = np.array([[f["x"], f["y"]] for f in st["fish"]])
    goal = (200.0, 150.0)
    click_at(browser, canvas, *goal)
    st = wait_for(browser, lambda s: len(s["goals"]) == 1)
    who = st["goals"][0][2]
    # the nearest fish then, give or take the frames played between the read and the click
    d = np.hypot(*(here - goal).T)
    assert d[who] <= d.min() + 2 * 3.0 * 25
    st = wait_for(browser, lambda s: s["reached"] >= 1 and not s["goals"])
    f = st["fish"][who]
    assert np.hypot(f["x"] - goal[0], f["y"] - goal[1]) <= BODY + 25 * 3.0  # reached a moment ago
    click_at(browser, canvas, 100, 100, shift=True)
    st = wait_for(browser, lambda s: len(s["goals"]) == FISH)
    assert sorted(g[2] for g in st["goals"]) == list(range(FISH))
    size = canvas.size
    ActionChains(browser).move_to_element_with_offset(canvas, int(300 - size["width"] / 2),
                                                      int(200 - size["height"] / 2)).context_click().perform()
    gv = st["gv"]
    st = wait_for(browser, lambda s: s["feeds"] == 1 and s["answered"] and s["answered"][0] > gv)
    near = lambda goals: [g for g in goals if np.hypot(g[0] - 300, g[1] - 200) <= BODY]  # noqa: E731
    assert len(near(st["answered"][1])) == 2  # feed_k fish, each to its place around the food
    canvas.send_keys("f")  # F feeds at the pointer, still at (300, 200)
    gv = st["answered"][0]
    st = wait_for(browser, lambda s: s["feeds"] == 2 and s["answered"][0] > gv)
    assert 2 <= len(near(st["answered"][1])) <= 4  # two more (less those reached meanwhile)
    canvas.send_keys(Keys.ESCAPE)
    assert "stays until a fish reaches it" in browser.find_element("id", "note").text
    st = wait_for(browser, lambda s: s["drawn"] > 100)
    assert not st["errors"] and st["mode"] is None
    browser.save_screenshot(str(tmp_path / "player_tank.png"))
    # the page goes on drawing; its frame rate is measured by bench/player.py, not asserted here
    t0 = st
    st = wait_for(browser, lambda s: s["drawn"] >= t0["drawn"] + 25, timeout=120)
    rate = 1000 * (st["drawn"] - t0["drawn"]) / (st["now"] - t0["now"])
    print(f"\ntank of {FISH} in Chromium: drawn {rate:.1f} fps; screenshot {tmp_path / 'player_tank.png'}")


# ---- a tank from a finished run of flows/aquarium.yaml ----------------------------------------------------

def test_play_on_an_aquarium_flow_that_has_not_run_says_what_to_run(tmp_path):
    from conftest import fishflow
    from fishflow.store import Store

    Store(tmp_path / "store")  # a store where nothing ran
    p = fishflow("play", "--flow", "flows/aquarium.yaml", "--port", "0", store=tmp_path / "store")
    assert p.returncode == 2, p.stdout + p.stderr
    assert "has not run with these parameters: run 'fishflow run aquarium --flow flows/aquarium.yaml'" in p.stderr


@pytest.mark.slow
def test_the_player_of_an_aquarium_run_shows_each_sources_fish_with_its_own_sprites(aquarium_store):
    from fishflow.app.cli import build_parser
    from fishflow.app.setup import _setup
    from fishflow.app.world import load_world

    args = build_parser().parse_args(["play", "--flow", "flows/aquarium.yaml", "-S", "synthetic.frames=400",
                                      "-S", "aquarium.fish=4", "--store", str(aquarium_store)])
    world = load_world(*(_setup(args, store="e")[i] for i in (3, 0, 2)))  # four fish over a run of two
    assert world.fish == 4 and world.plate.shape == (480, 640, 3)
    assert {n.partition("/")[0] for n in world.nodes} == {"0", "1"}  # both sources' sprites, told apart
    dark, koi = (world.sprite(next(n for n in world.nodes if n.startswith(f"{k}/v:"))) for k in (0, 1))
    server = Server(world)
    try:
        async def run():
            conn, hello = await connect(server.port)
            frames = (await ask(conn, {"type": "next", "n": 8}))["frames"]
            conn.close()
            return hello, frames

        hello, frames = asyncio.run(run())
    finally:
        server.stop()
    assert hello["fish"] == 4 and hello["atlas"]
    names = [f[0] for f in frames[0]["fish"]]
    assert [n.partition("/")[0] for n in names] == ["0", "0", "1", "1"]  # dealt to the sources in turn
    assert all(n in set(world.nodes) for fr in frames for n in (f[0] for f in fr["fish"]))
    # the dark fish and the koi look different: their sprites are their own
    mean = lambda s: s[..., :3][s[..., 3] > 0].mean()  # noqa: E731
    assert abs(mean(dark) - mean(koi)) > 20


def test_feeds_count_against_the_open_goals(tank_port):
    """A feed opens a goal for each fish it draws, so feeding without pause is refused like clicking is,
    once ``max_goals`` per fish are open."""
    async def run():
        conn, hello = await connect(tank_port)
        answers = [await ask(conn, {"type": "feed", "x": 200, "y": 150}) for _ in range(4 * hello["max_goals"])]
        conn.close()
        return hello, answers

    hello, answers = asyncio.run(run())
    most = hello["max_goals"] * FISH
    refused = [a for a in answers if a["type"] == "error"]
    assert refused and all("too many goals" in a["message"] for a in refused)
    assert max(len(a["goals"]) for a in answers if a["type"] != "error") <= most
