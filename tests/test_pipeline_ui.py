"""The report and the player on a real run of the default flow (not hand-made data)."""
import asyncio
import time

import numpy as np
import pytest

import fishflow.tasks  # noqa: F401
from fishflow.engine.flow import load_flow
from fishflow.engine.params import load_params
from fishflow.store import Store
from fishflow.app.world import load_world

from conftest import ROOT, fishflow
from test_player import ask, browser, click_at, connect, open_page, page_state, serve_in_thread  # noqa: F401
from test_report import _open


@pytest.fixture(scope="module")
def real_world(synthetic_store):
    return load_world(Store(synthetic_store), load_flow(ROOT / "flows" / "fish.yaml"),
                      load_params([ROOT / "params.yaml"]))


@pytest.fixture(scope="module")
def port(real_world):
    yield from serve_in_thread(real_world)


def test_report_of_the_default_run_renders(synthetic_store, browser, tmp_path):  # noqa: F811
    r = fishflow("report", store=synthetic_store, check=0)
    path = r.stdout.split("report:")[-1].strip()
    from pathlib import Path

    imgs, figures = _open(browser, Path(path))
    names = " ".join(src for src, _ in imgs)
    print(r.stdout, names)
    for fig in ("posture_plot_area.png", "posture_plot_mode.png", "distance_map_full.png", "loops_plot_map.png",
                "position_table_plot.png", "train_model_plot_loss.png", "plan_plot.png", "render.gif"):
        assert fig in names.split(), (fig, names)
    assert not any(n.startswith("loops_plot_full") for n in names.split())  # Fig. 5a is distance_map_full.png
    height = browser.execute_script("return document.documentElement.scrollHeight")
    browser.set_window_size(1280, min(int(height) + 200, 8000))
    browser.save_screenshot(str(tmp_path / "report_default_run.png"))
    browser.set_window_size(900, 700)


def test_websocket_viewer_chases_a_goal_in_the_real_world(port, real_world):
    async def go():
        conn, hello = await connect(port)
        x0, y0, x1, y1 = real_world.legal
        goal = (x0 + 0.1 * (x1 - x0), y0 + 0.1 * (y1 - y0))
        await ask(conn, {"type": "goal", "x": goal[0], "y": goal[1]})
        dist, t0, n = [], time.perf_counter(), 0
        while n < 900 and (not dist or dist[-1] > real_world.body_length):
            rep = await ask(conn, {"type": "next", "n": 30})
            for f in rep["frames"]:
                dist.append(np.hypot(f["x"] - goal[0], f["y"] - goal[1]))
            n += len(rep["frames"])
        conn.close()
        return dist, n / (time.perf_counter() - t0)

    dist, rate = asyncio.run(go())
    print(f"real world: distance {dist[0]:.0f} -> {min(dist):.0f} px in {len(dist)} frames; served {rate:.0f} "
          f"frames/s")
    assert min(dist) <= real_world.body_length  # the serving rate is bench/player.py's figure, not a test's


@pytest.mark.browser
def test_browser_page_on_the_real_world(port, real_world, browser):  # noqa: F811
    canvas = open_page(browser, port)
    x0, y0, x1, y1 = real_world.legal
    goal = (x1 - 0.1 * (x1 - x0), y1 - 0.1 * (y1 - y0))
    scale = canvas.size["width"] / real_world.plate.shape[1]
    click_at(browser, canvas, goal[0] * scale, goal[1] * scale)
    time.sleep(0.2)
    st0 = page_state(browser)
    d0 = np.hypot(st0["x"] - goal[0], st0["y"] - goal[1])
    best = d0
    for _ in range(40):
        time.sleep(0.25)
        st = page_state(browser)
        best = min(best, np.hypot(st["x"] - goal[0], st["y"] - goal[1]))
    rate = 1000 * (st["drawn"] - st0["drawn"]) / (st["now"] - st0["now"])
    print(f"browser, real world: distance {d0:.0f} -> {best:.0f} px; drawn {rate:.1f} fps "
          f"(source {real_world.fps:g} fps)")
    # the page plays and the fish comes nearer; its frame rate is a benchmark's figure, not a test's
    assert best < d0 and st["drawn"] - st0["drawn"] >= 10
