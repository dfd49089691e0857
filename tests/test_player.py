"""The browser player: protocol, refusals, several viewers, and a real headless Chromium page."""
import asyncio
import base64
import json
import math
import re
import statistics
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest
from tornado.httpclient import HTTPClientError, HTTPRequest
from tornado.httpserver import HTTPServer
from tornado.netutil import bind_sockets
from tornado.testing import bind_unused_port
from tornado.websocket import websocket_connect

from conftest import headless_chromium
from fishflow.core.geometry import unit_vector
from fishflow.core.graph import build_graph, largest_scc
from fishflow.core.planner import HybridPlanner
from fishflow.app.player import World, make_app
from fishflow.core.render import composite
from test_planner import circle_world, make_db, make_gateways, make_nn_step, position_table

LEGAL, BODY, FPS, S = (20.0, 20.0, 380.0, 280.0), 15.0, 30.0, 31


def toy_world(atlas=True):
    """The planner tests' circle world in a 400 x 300 tank, with drawn fish sprites (every node's in the
    atlas, or with ``atlas=False`` none: each is sent with the first frame that shows it)."""
    motion, loops = circle_world()
    dbt = make_db()
    G = largest_scc(build_graph(motion, loops, make_gateways(motion, dbt), dbt, play_cost=0.01))[0]
    ptab = position_table(motion, loops, max_len=12)  # fewer segments: a light planner for 2 cores
    rng = np.random.default_rng(0)
    plate = np.empty((300, 400, 3), np.uint8)
    plate[...] = np.linspace([90, 70, 30], [150, 120, 60], 300)[:, None, :]
    plate += rng.integers(0, 12, plate.shape, dtype=np.uint8)
    heading = {f"v:{f}": h for f, h in zip(motion["frame"], motion["heading_deg"])}
    heading.update({f"d:{i}": h for i, h in zip(dbt["image"], dbt["heading_deg"])})

    def sprite(node):
        img = np.zeros((S, S, 4), np.uint8)
        c = S // 2
        colour = (40, 140, 255, 255) if node.startswith("v:") else (255, 170, 60, 255)
        cv2.ellipse(img, (c, c), (12, 5), -heading[node], 0, 360, colour, -1)
        hx, hy = c + 8 * unit_vector(heading[node])
        cv2.circle(img, (int(round(hx)), int(round(hy))), 2, (0, 0, 0, 255), -1)
        return img

    def make_planner():
        return HybridPlanner(G, motion, loops, ptab, make_nn_step(dbt), legal=LEGAL, body_length=BODY,
                             cost_bound=2.0, horizon=60, db_table=dbt)

    nodes = None if atlas else []  # None: the nodes of the planner's index
    return World(plate=plate, fps=FPS, legal=LEGAL, body_length=BODY, sprite=sprite,
                 make_planner=make_planner, start_node="v:0", start_xy=(200.0, 150.0), nodes=nodes)


@pytest.fixture(scope="module")
def world():
    return toy_world()


class Server:
    """The player for ``world`` served from a background thread on 127.0.0.1 (a free port, or ``port``)."""

    def __init__(self, world, port=None, **options):
        if port is None:
            sock, port = bind_unused_port()
        else:
            sock, = bind_sockets(port, address="127.0.0.1")
        self.port, self.box, ready = port, {}, threading.Event()
        box = self.box

        def run():
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)

            async def start():
                box["app"] = make_app(world, **options)
                box["server"] = HTTPServer(box["app"])
                box["server"].add_sockets([sock])
                ready.set()

            loop.run_until_complete(start())
            box["loop"] = loop
            loop.run_forever()
            for v in list(box["app"].settings["viewers"]):  # websockets are not the HTTP server's to close
                v.close(1001, "server stopped")
            loop.run_until_complete(box["server"].close_all_connections())
            loop.run_until_complete(loop.shutdown_default_executor())
            loop.close()

        self.thread = threading.Thread(target=run, name="player-server", daemon=True)
        self.thread.start()
        assert ready.wait(30)

    def stop(self):
        if not self.thread.is_alive():
            return
        self.box["loop"].call_soon_threadsafe(self.box["server"].stop)
        self.box["loop"].call_soon_threadsafe(self.box["loop"].stop)
        self.thread.join(10)


def serve_in_thread(world, **options):
    """Serve the player for ``world`` from a background thread on a free port; yields the port."""
    server = Server(world, **options)
    yield server.port
    server.stop()


@pytest.fixture(scope="module")
def port(world):
    """The player served from a background thread on a free port."""
    yield from serve_in_thread(world)


@pytest.fixture(scope="module")
def plain_world():
    return toy_world(atlas=False)


@pytest.fixture(scope="module")
def plain_port(plain_world):
    """A player whose world packs no atlas: sprites go with the frames (and a client may pull 30 s ahead)."""
    yield from serve_in_thread(plain_world, ahead_s=30.0)


async def connect(port, **kw):
    conn = await websocket_connect(HTTPRequest(f"ws://127.0.0.1:{port}/ws", **kw))
    hello = json.loads(await conn.read_message())
    assert hello["type"] == "world"
    return conn, hello


async def ask(conn, msg):
    await conn.write_message(msg if isinstance(msg, (str, bytes)) else json.dumps(msg), binary=isinstance(msg, bytes))
    reply = await conn.read_message()
    assert reply is not None, "the server closed the connection"
    return json.loads(reply)


def test_page_and_plate_are_served(port, world):
    page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read().decode()
    assert 'id="tank"' in page and "/static/player.js" in page
    js = urllib.request.urlopen(f"http://127.0.0.1:{port}/static/player.js", timeout=5).read().decode()
    assert "fishflowState" in js
    png = urllib.request.urlopen(f"http://127.0.0.1:{port}/plate.png", timeout=5).read()
    assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), world.plate)


def test_frames_follow_the_planner_and_each_sprite_is_sent_once(plain_port, plain_world):
    port, world = plain_port, plain_world
    goal = (330.0, 90.0)

    async def run():
        conn, hello = await connect(port)
        assert hello["fps"] == FPS and hello["legal"] == list(LEGAL) and hello["width"] == 400
        assert (await ask(conn, {"type": "goal", "x": goal[0], "y": goal[1]}))["goals"] == [list(goal)]
        replies = [await ask(conn, {"type": "next", "n": 30}) for _ in range(12)]
        conn.close()
        return replies

    replies = asyncio.run(run())
    ref = world.make_planner()  # the same planner, run directly, is the ground truth
    ref.reset(world.start_node, world.start_xy)
    ref.set_goals([goal])
    rows = [r for rep in replies for r in rep["frames"]]
    assert len(rows) == 360
    for k, row in enumerate(rows):
        want = ref.next_frame()
        assert row["frame"] == k and row["node"] == want["node"] and row["mode"] == want["mode"]
        assert row["x"] == pytest.approx(want["x"], abs=0.006) and row["y"] == pytest.approx(want["y"], abs=0.006)
    reached = [k for k, r in enumerate(rows) if "goals" in r]
    assert len(reached) == 1 and rows[reached[0]]["goals"] == []
    assert np.hypot(rows[reached[0]]["x"] - goal[0], rows[reached[0]]["y"] - goal[1]) <= BODY
    assert all(np.hypot(r["x"] - goal[0], r["y"] - goal[1]) > BODY for r in rows[: reached[0]])

    seen = set()
    for rep in replies:
        new = {r["node"] for r in rep["frames"]} - seen
        assert set(rep["sprites"]) == new  # exactly the nodes not sent before, each once
        for node, b64 in rep["sprites"].items():
            img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(img, world.sprite(node))
        seen |= new
    print(f"\n360 frames used {len(seen)} distinct sprites; goal reached at frame {reached[0]}")


def http_get(port, path):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        return r.read(), dict(r.headers)


def test_the_atlas_holds_every_sprite_and_frames_carry_none(port, world):
    async def run():
        conn, hello = await connect(port)
        replies = [await ask(conn, {"type": "next", "n": 30}) for _ in range(6)]
        conn.close()
        return hello, replies

    hello, replies = asyncio.run(run())
    assert hello["atlas"].startswith("/atlas.json?v=")
    body, headers = http_get(port, hello["atlas"])
    assert "immutable" in headers["Cache-Control"]
    doc = json.loads(body)
    names = set()
    for tex in doc["textures"]:
        png, headers = http_get(port, tex["image"])
        assert "immutable" in headers["Cache-Control"]
        page = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert (page.shape[1], page.shape[0]) == (tex["size"]["w"], tex["size"]["h"])
        for f in tex["frames"]:
            r, t = f["frame"], f["spriteSourceSize"]
            want = np.zeros((S, S, 4), np.uint8)
            want[t["y"]:t["y"] + r["h"], t["x"]:t["x"] + r["w"]] = page[r["y"]:r["y"] + r["h"], r["x"]:r["x"] + r["w"]]
            assert np.array_equal(want, world.sprite(f["filename"]))  # trimmed, nothing visible lost
            names.add(f["filename"])
    ix = world.make_planner().ix
    assert names == set(ix.names) | set(ix.db_names)
    assert all(rep["sprites"] == {} for rep in replies)
    sizes = [len(json.dumps(rep, separators=(",", ":"))) / len(rep["frames"]) for rep in replies]
    print(f"\natlas of {len(names)} sprites; bytes per frame on the websocket: median {statistics.median(sizes):.0f}")
    assert statistics.median(sizes) <= 1000


BAD = [
    ("{not json", "malformed JSON"),
    ("[1, 2]", "must be a JSON object"),
    ('{"x": 1}', "unknown message type None"),
    ('{"type": ["goal"]}', r"unknown message type \['goal'\]"),
    ("[" * 2000 + "]" * 2000, "malformed JSON"),
    ('{"type": "gaol", "x": 100, "y": 100}', "did you mean 'goal'"),
    ('{"type": "goal", "x": 5000, "y": 100}', "outside the legal area"),
    ('{"type": "goal", "x": 10, "y": 100}', "outside the legal area"),
    ('{"type": "goal", "x": "left", "y": 100}', "'x' must be a finite number"),
    ('{"type": "goal", "x": 100, "y": NaN}', "'y' must be a finite number"),
    ('{"type": "goal", "x": true, "y": 100}', "'x' must be a finite number"),
    ('{"type": "goal", "x": 1' + "0" * 400 + ', "y": 100}', "'x' must be a finite number"),
    ('{"type": "goal", "x": 100}', "'y' must be a finite number"),
    ('{"type": "goal", "x": 100, "y": 100, "queue": "yes"}', "'queue' must be true or false"),
    ('{"type": "next", "n": 0}', "'n' must be an integer in 1..64"),
    ('{"type": "next", "n": 100000}', "'n' must be an integer"),
    ('{"type": "next", "n": 2.5}', "'n' must be an integer"),
    ('{"type": "next", "n": "3"}', "'n' must be an integer"),
    ('{"type": "next", "n": 3, "speed": 9}', r"unknown key\(s\) \['speed'\]"),
    ('{"type": "next", "n": 3, "buffered": -1}', "'buffered' must be an integer in 0..100000"),
    ('{"type": "next", "n": 3, "buffered": 2.5}', "'buffered' must be an integer"),
    (b"\x00\x01binary", "binary messages are not accepted"),
]


@pytest.mark.parametrize("bad, match", BAD)
def test_a_bad_message_is_refused_and_the_next_good_one_answered(port, bad, match):
    async def run():
        conn, _ = await connect(port)
        goals = (await ask(conn, {"type": "goal", "x": 300, "y": 100}))["goals"]
        err = await ask(conn, bad)
        after = await ask(conn, {"type": "goal", "x": 100, "y": 200, "queue": True})
        frames = await ask(conn, {"type": "next", "n": 2})
        conn.close()
        return goals, err, after, frames

    goals, err, after, frames = asyncio.run(run())
    assert err["type"] == "error"
    assert re.search(match, err["message"]), err["message"]
    assert after["goals"] == goals + [[100, 200]]  # the refused message changed nothing
    assert frames["type"] == "frames" and [r["frame"] for r in frames["frames"]] == [0, 1]


def test_too_many_goals_are_refused(port):
    async def run():
        conn, hello = await connect(port)
        replies = [await ask(conn, {"type": "goal", "x": 40 + 30 * k, "y": 60, "queue": True})
                   for k in range(hello["max_goals"] + 1)]
        replies.append(await ask(conn, {"type": "goal", "x": 200, "y": 200}))  # replacing is fine
        conn.close()
        return hello["max_goals"], replies

    m, replies = asyncio.run(run())
    assert [len(r["goals"]) for r in replies[:m]] == list(range(1, m + 1))
    assert replies[m]["type"] == "error" and "too many goals: at most 8" in replies[m]["message"]
    assert replies[m + 1]["goals"] == [[200, 200]]


def test_a_flood_is_rate_limited_and_the_connection_recovers(port):
    async def run():
        conn, hello = await connect(port)
        for _ in range(300):
            await conn.write_message('{"type": "clear"}')
        replies = [json.loads(await conn.read_message()) for _ in range(300)]
        await asyncio.sleep(0.5)
        later = await ask(conn, {"type": "next", "n": 1})
        conn.close()
        return replies, later

    replies, later = asyncio.run(run())
    answered = [r for r in replies if r["type"] == "goals"]
    refused = [r for r in replies if r["type"] == "error"]
    print(f"\nflood of 300 messages: {len(answered)} answered, {len(refused)} refused")
    assert len(answered) + len(refused) == 300 and len(answered) >= 60 and len(refused) >= 100
    assert all("too many messages: at most 30 per second" in r["message"] for r in refused)
    assert [r["gv"] for r in answered] == list(range(1, len(answered) + 1))  # refused ones did nothing
    assert later["type"] == "frames" and later["frames"][0]["frame"] == 0


def test_oversized_message_closes_only_that_connection(port):
    async def run():
        conn, _ = await connect(port)
        await conn.write_message(json.dumps({"type": "clear", "pad": "x" * 10000}))
        closed = await conn.read_message()
        other, _ = await connect(port)
        frames = await ask(other, {"type": "next", "n": 1})
        other.close()
        return closed, frames

    closed, frames = asyncio.run(run())
    assert closed is None and frames["type"] == "frames"


def test_cross_origin_websocket_is_refused(port):
    with pytest.raises(HTTPClientError, match="403"):
        asyncio.run(connect(port, headers={"Origin": "http://elsewhere.example"}))


# ---- headless Chromium --------------------------------------------------------------------

@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    with headless_chromium(tmp_path_factory.mktemp("chromium"), (900, 700)) as driver:
        yield driver


def page_state(driver):
    return driver.execute_script("return Object.assign({now: performance.now()}, window.fishflowState)")


def wait_for(driver, test, timeout=60.0):
    """The page's state once ``test(state)`` holds, polled; a failure showing the state after ``timeout``
    seconds (generous: a loaded machine is slow, not wrong)."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        WebDriverWait(driver, timeout, 0.05).until(lambda d: test(page_state(d) or {}))
    except TimeoutException:
        st = page_state(driver) or {}
        pytest.fail(f"the page did not get there in {timeout:.0f} s: " + json.dumps(
            {k: st.get(k) for k in ("connected", "drawn", "played", "stalls", "x", "y", "goals", "reached", "errors",
                                    "fish", "note")})[:1500])
    return page_state(driver)


def played_for(driver, seconds):
    """The page's state at its own clock ``seconds`` on from now, and its drawn fps over that time."""
    t0 = page_state(driver)
    st = wait_for(driver, lambda s: s["now"] - t0["now"] >= 1000 * seconds, timeout=seconds + 60)
    return st, 1000 * (st["drawn"] - t0["drawn"]) / (st["now"] - t0["now"])


def open_page(driver, port):
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(f"http://127.0.0.1:{port}/")
    WebDriverWait(driver, 15, 0.05).until(lambda d: (page_state(d) or {}).get("played", 0) > 5)
    return driver.find_element("id", "tank")


def click_at(driver, canvas, x, y, shift=False):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    size = canvas.size
    chain = ActionChains(driver).move_to_element_with_offset(canvas, int(x - size["width"] / 2),
                                                             int(y - size["height"] / 2))
    if shift:
        chain = chain.key_down(Keys.SHIFT).click().key_up(Keys.SHIFT)
    else:
        chain = chain.click()
    chain.perform()


@pytest.mark.slow
@pytest.mark.browser
def test_page_fish_chases_a_clicked_goal_at_the_source_frame_rate(port, browser, tmp_path):
    from selenium.webdriver.common.keys import Keys

    canvas = open_page(browser, port)
    assert canvas.size == {"width": 400, "height": 300}
    goal = (80.0, 80.0)
    start = page_state(browser)
    click_at(browser, canvas, *goal)
    st = wait_for(browser, lambda s: s["goal"] is not None)
    assert st["goal"] == pytest.approx(goal, abs=1.5)
    d0 = np.hypot(st["x"] - goal[0], st["y"] - goal[1])
    st = wait_for(browser, lambda s: s["reached"] > start["reached"], timeout=120)
    secs = (st["now"] - start["now"]) / 1000
    rate = 1000 * (st["drawn"] - start["drawn"]) / (st["now"] - start["now"])
    mode_text = browser.find_element("id", "mode").text
    at = st["reachedAt"]
    print(f"\nbrowser: goal {d0:.0f} px away reached after {secs:.1f} s at {np.hypot(at[0] - goal[0], at[1] - goal[1]):.1f} "
          f"px; drawn {rate:.1f} fps meanwhile; stalls {st['stalls'] - start['stalls']}; {st['sprites']} sprites "
          f"cached; mode shown '{mode_text}'; pull round trip max "
          f"{max(ms for t, ms in st['pulls'] if t > start['now']):.1f} ms (frame rates: bench/player.py)")
    assert np.hypot(at[0] - goal[0], at[1] - goal[1]) <= BODY + 0.01  # the frame that reached it, within a body length
    assert not st["goals"] and st["goal"] is None  # reached, and the page knows it
    assert mode_text in ("video loop", "neural network") and st["mode"] in ("video", "nn")

    gv = st["gv"]
    click_at(browser, canvas, 100, 220)
    click_at(browser, canvas, 300, 240, shift=True)
    st = wait_for(browser, lambda s: s["answered"] and s["answered"][0] >= gv + 2)
    assert np.allclose(st["answered"][1], [[100, 220], [300, 240]], atol=1.5)

    before = page_state(browser)
    canvas.send_keys(Keys.ARROW_UP)
    st = wait_for(browser, lambda s: s["answered"][0] > before["answered"][0])
    assert len(st["answered"][1]) == 1  # steering replaces the goals
    # two body lengths from where the fish was when the key went down, up unless a wall is nearer; the
    # fish swims on between the read before the key and the key, at most 3 px a frame of the page's clock
    fx, fy = st["steer"]["from"]
    frames = (st["now"] - before["now"]) / 1000 * FPS + 2
    assert np.hypot(fx - before["x"], fy - before["y"]) <= 3.0 * frames + 1e-6  # where the fish was meanwhile
    gx, gy = st["steer"]["goal"]
    assert np.hypot(gx - fx, gy - fy) == pytest.approx(2 * BODY, abs=1e-6)
    assert LEGAL[0] <= gx <= LEGAL[2] and LEGAL[1] <= gy <= LEGAL[3]
    if fy - 2 * BODY >= LEGAL[1]:
        assert (gx, gy) == pytest.approx((fx, fy - 2 * BODY), abs=1e-6) and st["steer"]["turn"] == 0
    assert st["answered"][1][0] == pytest.approx(st["steer"]["goal"], abs=1.5)  # the server took the page's goal

    # bytes a viewer receives per frame once the atlas is in (the rows only)
    end = wait_for(browser, lambda s: sum(t > s["atlasReady"] + 1000 for _, _, t in s["replies"]) >= 10, timeout=120)
    after = [b / n for b, n, t in end["replies"] if t > end["atlasReady"] + 1000]
    print(f"  page bytes per frame after warm-up: median {statistics.median(after):.0f} B over {len(after)} replies "
          f"(atlas {end['atlasBytes'] / 1e3:.0f} kB once); frames carried sprites: "
          f"{sum(1 for e in end['errors'] if 'sprite' in e)} errors")
    assert statistics.median(after) <= 1000 and len(after) >= 10

    gv = end["answered"][0]
    click_at(browser, canvas, 5, 150)  # outside the legal area: moved to its edge, and the page says so
    st = wait_for(browser, lambda s: s["answered"][0] > gv)
    assert st["answered"][1] == [pytest.approx([LEGAL[0], 150], abs=1.5)]
    assert "outside the legal area: goal moved to its edge" in st["note"]
    assert browser.find_element("id", "note").text == st["note"]
    browser.save_screenshot(str(tmp_path / "player_page.png"))


@pytest.mark.browser
def test_the_hud_keeps_its_place_and_a_refused_goal_says_so(port, browser):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    canvas = open_page(browser, port)
    where = lambda: [browser.find_element("id", i).rect["x"] for i in ("mode", "fps", "goals", "status")]  # noqa: E731
    shown = lambda n: lambda d: d.find_element("id", "goals").text.count("(") == n  # noqa: E731
    st = page_state(browser)
    far = max(((x, y) for x in (LEGAL[0] + 5, LEGAL[2] - 5) for y in (LEGAL[1] + 5, LEGAL[3] - 5)),
              key=lambda g: np.hypot(g[0] - st["x"], g[1] - st["y"]))  # not reached before the clicks are done
    click_at(browser, canvas, *far)
    WebDriverWait(browser, 60, 0.05).until(shown(1))
    before = where()
    size, chain = canvas.size, ActionChains(browser).key_down(Keys.SHIFT)
    for k in range(9):  # nine more goals at once: the goals text grows far past its column, and one is too many
        chain = chain.move_to_element_with_offset(canvas, int(40 + 35 * k - size["width"] / 2),
                                                  int(60 + 20 * k - size["height"] / 2)).click()
    chain.key_up(Keys.SHIFT).perform()
    st = wait_for(browser, lambda s: any("too many goals" in e for e in s["errors"]))
    WebDriverWait(browser, 60, 0.05).until(lambda d: shown(len(page_state(d)["goals"]))(d))
    st = page_state(browser)
    note = browser.find_element("id", "note").text
    after = where()
    legend = browser.find_element("css selector", ".legend").text
    print(f"\nHUD x positions with 1 goal {before}, with {len(st['goals'])}: {after}; note '{note}'")
    assert after == before
    assert len(st["answered"][1]) == 8 and "goal refused: too many goals: at most 8 queued" in note
    for words in ("legal area", "reach", "video loop", "neural network"):
        assert words in legend or words == "reach" and "reached within one body length" in legend
    canvas.send_keys(Keys.ESCAPE)
    st = wait_for(browser, lambda s: s["answered"][0] > st["answered"][0])
    assert st["answered"][1] == [] and st["goals"] == []


@pytest.mark.browser
def test_an_arrow_toward_a_near_wall_sets_a_goal_that_leads_away(port, browser):
    """Near the top wall, arrow up: the goal is turned along the wall, two body lengths from the fish,
    and is not reached at once (the old page clamped it onto the fish and the fish wandered off)."""
    from selenium.webdriver.common.keys import Keys

    canvas = open_page(browser, port)
    click_at(browser, canvas, 200, LEGAL[1] + 2)  # the fish swims to the top wall
    st = wait_for(browser, lambda s: s["y"] < LEGAL[1] + BODY and not s["goals"], timeout=120)
    canvas.send_keys(Keys.ARROW_UP)
    st = wait_for(browser, lambda s: s["answered"] and s["answered"][1] == [s["steer"]["goal"]])
    fx, fy = st["steer"]["from"]
    gx, gy = st["steer"]["goal"]
    note = st["note"]
    print(f"\narrow up {fy - LEGAL[1]:.0f} px from the top wall: goal turned {st['steer']['turn']} deg to ({gx:.0f}, {gy:.0f}); "
          f"note '{note}'")
    assert abs(st["steer"]["turn"]) >= 45 and "wall ahead" in note
    assert np.hypot(gx - fx, gy - fy) == pytest.approx(2 * BODY, abs=1e-6) and LEGAL[1] <= gy
    given, reached = st["answered"][2], st["reached"]
    st = wait_for(browser, lambda s: s["reached"] > reached, timeout=120)  # reached ...
    # ... but not at once: from two body lengths away, a fish of 3 px a frame needs 5 frames to come within one
    assert st["reachedAt"][2] - given >= 4 and not st["goals"]


@pytest.mark.browser
def test_the_page_reconnects_after_the_server_restarts(world, browser):
    server = Server(world)
    port = server.port
    try:
        open_page(browser, port)
        click_at(browser, browser.find_element("id", "tank"), 300, 220)
        wait_for(browser, lambda s: s["answered"] and s["answered"][1] == [[300, 220]])
        server.stop()
        gone = wait_for(browser, lambda s: not s["connected"])
        status = browser.find_element("id", "status").text
        assert "reconnecting" in status
        time.sleep(1.0)  # the server stays away a while (the page's retries back off meanwhile)
        server = Server(world, port=port)  # the same address, a new server
        st = wait_for(browser, lambda s: s["connected"] and s["played"] > gone["played"] + 10, timeout=120)
        print(f"\nserver stopped: page showed '{status}'; restarted after 1 s: reconnected "
              f"{st['reconnects']} time(s), {st['played'] - gone['played']} frames played since, goals {st['goals']}")
        assert st["reconnects"] == 1
        assert st["goals"] == [[300, 220]] or st["goals"] == []  # the page's goal was set again (or reached)
        assert "reconnected" in browser.find_element("id", "note").text
    finally:
        server.stop()


FAST_CLIENTS = r"""
import asyncio, json, sys, time
from tornado.websocket import websocket_connect

async def one(port, secs, k):
    conn = await websocket_connect(f"ws://127.0.0.1:{port}/ws")
    hello = json.loads(await conn.read_message())
    await conn.write_message(json.dumps({"type": "goal", "x": 60 + 35 * k, "y": 60 + 20 * k}))
    await conn.read_message()
    got, refused, t0 = 0, 0, time.monotonic()
    while time.monotonic() - t0 < secs:  # as fast as the answers come, the most frames a message may ask for
        await conn.write_message(json.dumps({"type": "next", "n": hello["max_frames"]}))
        msg = json.loads(await conn.read_message())
        if msg["type"] == "frames":
            got += len(msg["frames"])
        else:
            refused += 1
    conn.close()
    return {"frames": got, "refused": refused, "seconds": time.monotonic() - t0}

async def main(port, n, secs):
    print(json.dumps(await asyncio.gather(*(one(port, secs, k) for k in range(n)))))

asyncio.run(main(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])))
"""


@pytest.mark.browser
def test_eight_fast_clients_do_not_starve_an_open_page(port, browser):
    """The page's frame rate with 8 clients pulling as fast as they are answered, against its rate alone just
    before (a ratio in the same minute, not a wall-clock figure: bench/player.py prints the figures); the
    clients are held to real time (plus ``ahead_s``), and none is refused."""
    import subprocess
    import sys

    open_page(browser, port)
    click_at(browser, browser.find_element("id", "tank"), 330, 240)
    _, alone = played_for(browser, 2.0)
    seconds = 6.0
    # the clients run in a process of their own, as real ones would: not on this process's interpreter lock
    proc = subprocess.Popen([sys.executable, "-c", FAST_CLIENTS, str(port), "8", str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)  # they have connected
    start, samples = page_state(browser), []
    while proc.poll() is None:
        time.sleep(0.25)
        samples.append(page_state(browser)["fps"])
    end = page_state(browser)
    clients = json.loads(proc.stdout.read())
    rate = 1000 * (end["drawn"] - start["drawn"]) / (end["now"] - start["now"])
    rtt = [ms for t, ms in end["pulls"] if t > start["now"]]
    each = ", ".join(f"{c['frames'] / c['seconds']:.0f}" for c in clients)
    print(f"\n8 clients pulling 64 frames a message as fast as answered, {seconds:.0f} s: "
          f"{each} frames/s each; the open page meanwhile: "
          f"drawn {rate:.1f} fps ({alone:.1f} alone just before), in-page fps median "
          f"{statistics.median(samples[2:]):.0f} min {min(samples[2:])}, stalls {end['stalls'] - start['stalls']}, "
          f"pull round trip median {statistics.median(rtt):.1f} ms max {max(rtt):.1f} ms")
    assert rate >= 0.5 * alone  # a loose bound: the fast clients do not take the page's turns
    ahead = 3.0 + 64 / FPS  # make_app's default ahead_s, and one more full message
    for c in clients:  # none refused, none served past real time, each served
        assert c["refused"] == 0 and 0 < c["frames"] <= FPS * (c["seconds"] + ahead) + 64


async def realtime_viewer(port, goal, seconds):
    """A scripted viewer that plays at the source rate and pulls with the page's rule (player.js)."""
    conn, hello = await connect(port)
    await ask(conn, {"type": "goal", "x": goal[0], "y": goal[1]})
    lead, fps, most = hello["lead_frames"], hello["fps"], hello["max_frames"]
    step = -(-lead // 3)
    received, rtts, underruns, last, best = 0, [], 0, None, math.inf
    t0 = start = time.perf_counter()  # t0: its frame clock, which waits where it ran out; start: the wall clock
    while time.perf_counter() - start < seconds:
        played = int((time.perf_counter() - t0) * fps)
        if received < played:  # the frame clock waits, as the page's does
            underruns += 1
            t0 = time.perf_counter() - received / fps
            played = received
        low = min(most - step, max(lead - step, math.ceil(1.5 * max(rtts[-20:], default=0) * fps / 1000)))
        if received - played <= low:
            t = time.perf_counter()
            rep = await ask(conn, {"type": "next", "n": min(most, low + step - (received - played)),
                                   "buffered": received - played})  # what it holds, as the page says
            rtts.append(1000 * (time.perf_counter() - t))
            received += len(rep["frames"])
            last = rep["frames"][-1]
            best = min([best] + [math.hypot(f["x"] - goal[0], f["y"] - goal[1]) for f in rep["frames"]])
        else:
            await asyncio.sleep(0.5 / fps)
    conn.close()
    return {"fps": received / (time.perf_counter() - start), "frames": received, "rtt": rtts, "underruns": underruns,
            "last": last,
            "best": best}


@pytest.mark.browser
def test_four_viewers_at_once(port, browser, world):
    open_page(browser, port)
    click_at(browser, browser.find_element("id", "tank"), 60, 60)
    goals = [(350, 60), (50, 250), (350, 250), (60, 60)]
    out = {}
    seconds = 4.0

    def clients():
        async def all4():
            return await asyncio.gather(*(realtime_viewer(port, g, seconds) for g in goals))
        out["viewers"] = asyncio.run(all4())

    thread = threading.Thread(target=clients)
    start, cpu = page_state(browser), time.process_time()
    thread.start()
    samples = []
    while thread.is_alive():
        time.sleep(0.25)
        samples.append(page_state(browser)["fps"])
    thread.join()
    end, cpu = page_state(browser), time.process_time() - cpu
    browser_rate = 1000 * (end["drawn"] - start["drawn"]) / (end["now"] - start["now"])
    rtt = [ms for t, ms in end["pulls"] if t > start["now"]]
    served = sum(v["frames"] for v in out["viewers"]) + end["played"] - start["played"]

    # What streaming rendered frames instead would cost the server per frame and viewer.
    plate, spr = world.plate, world.sprite("v:0")
    t = time.perf_counter()
    jpegs = [cv2.imencode(".jpg", composite(plate, spr, 200 + k, 150), [cv2.IMWRITE_JPEG_QUALITY, 85])[1]
             for k in range(50)]
    render_ms = 1000 * (time.perf_counter() - t) / 50
    row_bytes = len(json.dumps(out["viewers"][0]["last"], separators=(",", ":")))

    print(f"\n4 websocket viewers + 1 browser tab, {seconds:.0f} s:")
    for g, v in zip(goals, out["viewers"]):
        r = v["rtt"]
        print(f"  viewer goal {g}: {v['fps']:.1f} frames/s delivered, pull round trip median "
              f"{statistics.median(r):.1f} ms, p95 {np.percentile(r, 95):.1f} ms, max {max(r):.1f} ms, "
              f"underruns {v['underruns']}, fish at ({v['last']['x']:.0f}, {v['last']['y']:.0f})")
    print(f"  browser tab meanwhile: drawn {browser_rate:.1f} fps, in-page fps median "
          f"{statistics.median(samples):.0f} min {min(samples)}; stalls (a frame due but not there yet) "
          f"{end['stalls'] - start['stalls']}, of which waiting for a sprite to decode "
          f"{end['spriteStalls'] - start['spriteStalls']}; its pull round trip median "
          f"{statistics.median(rtt):.1f} ms, max {max(rtt):.1f} ms")
    print(f"  CPU of this process (server + the 4 scripted clients): {1000 * cpu / served:.2f} ms per served "
          f"frame, {cpu / seconds:.0%} of one core for {served} frames")
    print(f"  per frame: play-list row ~{row_bytes} B; a rendered 400x300 JPEG would be "
          f"{np.mean([len(j) for j in jpegs]) / 1000:.1f} kB and {render_ms:.2f} ms of server CPU")
    # Timings on a shared machine are printed, not asserted; what must hold is that every
    # viewer was served in real time and chased its own goal with its own fish.
    for g, v in zip(goals, out["viewers"]):
        assert v["frames"] >= 20  # a loose bound: served (the rates are printed above, and by bench/player.py)
        d0 = np.hypot(g[0] - world.start_xy[0], g[1] - world.start_xy[1])
        assert v["best"] < d0 - 2 * BODY  # it came closer (after reaching a goal it swims on)
    ends = np.array([[v["last"]["x"], v["last"]["y"]] for v in out["viewers"]])
    assert len({tuple(np.round(e)) for e in ends}) == 4
    assert end["played"] > start["played"] + 10


async def pull_like_a_page(port, goal, seconds):
    """A new viewer pulling in real time (lead_frames ahead); returns hello and (bytes, frames, t) per reply."""
    conn, hello = await connect(port)
    await ask(conn, {"type": "goal", "x": goal[0], "y": goal[1]})
    per, n, t0 = [], 0, time.perf_counter()
    while (el := time.perf_counter() - t0) < seconds:
        need = int(el * hello["fps"]) + hello["lead_frames"] - n
        if need <= 0:
            await asyncio.sleep(0.01)
            continue
        await conn.write_message(json.dumps({"type": "next", "n": min(need, hello["max_frames"])}))
        text = await conn.read_message()
        rep = json.loads(text)
        assert rep["type"] == "frames", rep
        n += len(rep["frames"])
        per.append((len(text), len(rep["frames"]), time.perf_counter() - t0))
    conn.close()
    return hello, per


@pytest.mark.slow
def test_a_new_viewer_of_the_real_clip_gets_about_a_row_per_frame(real_store):
    """The shared clip's library: a fish shows a new row nearly every frame, so per-node sprites cost a
    PNG a frame; with the atlas fetched once, a frame is its row."""
    import dataclasses

    from conftest import REAL_CLIP
    from fishflow.app.cli import build_parser
    from fishflow.app.setup import _setup
    from fishflow.app.world import load_world

    args = build_parser().parse_args(["play", "--params", "flows/idtracker.params.yaml", "-S",
                                      f"source.path={REAL_CLIP}", "--store", str(real_store)])
    flow, _, params, store = _setup(args, store="e")
    world = load_world(store, flow, params)
    figures = {}
    for label, w in (("sprites with the frames", dataclasses.replace(world, nodes=[])), ("atlas", world)):
        server = Server(w)
        try:
            hello, per = asyncio.run(pull_like_a_page(server.port, (800.0, 200.0), 8.0))
            atlas = 0
            if hello["atlas"]:
                doc, _ = http_get(server.port, hello["atlas"])
                atlas = len(doc) + sum(len(http_get(server.port, t["image"])[0]) for t in json.loads(doc)["textures"])
        finally:
            server.stop()
        after = [(b, f) for b, f, t in per if t > 2.0]  # after two seconds of warm-up
        figures[label] = (statistics.median(b / f for b, f in after), sum(b for b, _ in after) / sum(f for _, f in after),
                          atlas)
    print("\nreal clip, a new viewer's bytes per frame after 2 s of warm-up: " + "; ".join(
        f"{k}: median {m:.0f} B, mean {mean:.0f} B" + (f" (atlas {a / 1e6:.1f} MB once)" if a else "")
        for k, (m, mean, a) in figures.items()))
    assert figures["atlas"][0] <= 1000 and figures["atlas"][1] <= 1000
    assert figures["sprites with the frames"][0] > 1000  # what the atlas saves: the measure sees the difference


class _FakeViewer:
    """A viewer for the planner scheduler alone: its slices are logged, its frames are numbers."""

    def __init__(self, name, log, runout):
        from types import SimpleNamespace

        self.name, self.log, self.runout, self.closed = name, log, runout, False
        self.world = SimpleNamespace(fish=0)

    def step_rows(self, k):
        self.log.append(self.name)
        return list(range(k))


def _slices(*asks):
    """The order in which ``_Fair`` (2 frames a slice at 25 fps) plays the slices of ``asks``: (viewer, n,
    buffered), asked in that order."""
    from fishflow.app.player import _Fair

    async def run():
        fair = _Fair(2, 25.0)
        await asyncio.gather(*(fair.play(v, n, b) for v, n, b in asks))
        fair.pool.shutdown()

    asyncio.run(run())
    return asks[0][0].log


def test_a_page_that_says_what_it_holds_goes_before_a_client_that_pulls_without_playing():
    log, now = [], time.monotonic()
    bulk, page = _FakeViewer("bulk", log, now - 5.0), _FakeViewer("page", log, now)  # the client fell behind
    assert _slices((bulk, 8, None), (page, 4, 0)) == ["page", "page", "bulk", "bulk", "bulk", "bulk"]


def test_a_viewer_that_fell_behind_once_takes_turns_with_the_others():
    """Its lag is not a debt the viewers after it pay: the two interleave, slice by slice."""
    log, now = [], time.monotonic()
    old, new = _FakeViewer("old", log, now - 30.0), _FakeViewer("new", log, now)
    assert _slices((old, 8, None), (new, 8, None)) == ["old", "new"] * 4
