"""Player benchmark: frames a headless Chromium page draws per second, against the source's frame rate.

Scenarios, each timed in this process on one server at a time:

- ``one fish``: the player tests' circle world, one page (the baseline: planning one fish costs little);
- ``one fish + 8 fast clients``: the same page while 8 websocket clients (a process of their own) pull 64
  frames a message as fast as they are answered (issue 31's fairness: the page must keep >= 24 fps);
- ``tank``: a tank of ``--fish`` fish, one page; then the page and 3 scripted viewers that pull in real time
  (4 viewers), each with its own tank. The tank is test_player_tank's hand-made one, or with ``--store`` the
  aquarium flow's (``fishflow run aquarium --flow flows/aquarium.yaml --store DIR`` first; ``-S
  aquarium.fish=N`` is set from ``--fish``).

Printed per scenario: the page's drawn frames per second (drawn / elapsed, from its own counters), its in-page
fps median and minimum (sampled every 0.25 s), stalls (a frame due but not there), and the ratio of drawn fps
to the source fps (1.00 = real time); the load average before and after.

    python bench/player.py --seconds 8 --fish 4
    python bench/player.py --store /tmp/st/store --fish 4 --only tank
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(HERE, ".."), os.path.join(HERE, "..", "tests")]

from conftest import headless_chromium  # noqa: E402
from test_player import FAST_CLIENTS, Server, page_state, toy_world  # noqa: E402


def load():
    return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def watch(driver, seconds, busy=None):
    """The page's drawn fps over ``seconds`` (or while ``busy()`` holds), its in-page fps samples and stalls."""
    start, samples = page_state(driver), []
    t0 = time.monotonic()
    while (busy() if busy else time.monotonic() - t0 < seconds):
        time.sleep(0.25)
        samples.append(page_state(driver)["fps"])
    end = page_state(driver)
    rate = 1000 * (end["drawn"] - start["drawn"]) / (end["now"] - start["now"])
    return rate, samples[2:] or samples, end["stalls"] - start["stalls"]


def show(label, fps, rate, samples, stalls, extra=""):
    print(f"{label}: drawn {rate:.1f} fps = {rate / fps:.2f}x the source's {fps:g} fps; in-page fps median "
          f"{statistics.median(samples):.0f} min {min(samples)}; stalls {stalls}{extra}", flush=True)


def open_page(driver, port, timeout=120):
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(f"http://127.0.0.1:{port}/")
    WebDriverWait(driver, timeout, 0.1).until(lambda d: (page_state(d) or {}).get("played", 0) > 5)


async def realtime_puller(port, seconds, opened):
    """A viewer that plays at the source rate and keeps ``lead_frames`` buffered for ``seconds`` after its
    hello (appended to ``opened`` then); returns frames/s received and underruns (a frame due, not there)."""
    from tornado.websocket import websocket_connect

    conn = await websocket_connect(f"ws://127.0.0.1:{port}/ws")
    hello = json.loads(await conn.read_message())
    opened.append(time.monotonic())
    fps, lead, most = hello["fps"], hello["lead_frames"], hello["max_frames"]
    got, under, t0 = 0, 0, time.perf_counter()
    start = t0  # t0 is its play clock, which waits where it ran out; start is the wall clock
    while time.perf_counter() - start < seconds:
        if got < int((time.perf_counter() - t0) * fps):
            under += 1
            t0 = time.perf_counter() - got / fps
        need = int((time.perf_counter() - t0) * fps) + lead - got
        if need <= 0:
            await asyncio.sleep(0.5 / fps)
            continue
        held = got - int((time.perf_counter() - t0) * fps)  # and says what it holds, as a page does
        await conn.write_message(json.dumps({"type": "next", "n": min(need, most), "buffered": max(held, 0)}))
        msg = json.loads(await conn.read_message())
        got += len(msg.get("frames", []))
    conn.close()
    return got / (time.perf_counter() - start), under


def fast_clients(driver, port, fps, seconds):
    proc = subprocess.Popen([sys.executable, "-c", FAST_CLIENTS, str(port), "8", str(seconds)],
                            stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    rate, samples, stalls = watch(driver, 0, busy=lambda: proc.poll() is None)
    clients = json.loads(proc.stdout.read())
    each = ", ".join(f"{c['frames'] / c['seconds']:.0f}" for c in clients)
    show("one fish + 8 fast clients", fps, rate, samples, stalls, f"; the clients got {each} frames/s each")


def four_viewers(driver, port, fps, seconds, label):
    out, opened = {}, []

    def run():
        async def three():
            return await asyncio.gather(*(realtime_puller(port, seconds, opened) for _ in range(3)))
        out["v"] = asyncio.run(three())

    t = threading.Thread(target=run)
    t.start()
    # the others' tanks are built as they connect (seconds of the same interpreter's time, so the page
    # stalls meanwhile): that is printed apart from the steady state, timed once every viewer has its first
    # frames
    t0 = time.monotonic()
    rate, samples, stalls = watch(driver, 0, busy=lambda: t.is_alive() and len(opened) < 3)
    ramp = time.monotonic() - t0
    show(f"{label}, while 3 more viewers connect ({ramp:.1f} s)", fps, rate, samples or [0], stalls)
    rate, samples, stalls = watch(driver, 0, busy=t.is_alive)
    t.join()
    each = ", ".join(f"{f:.1f} frames/s ({u} underruns)" for f, u in out["v"])
    show(f"{label}, 4 viewers (the page + 3 scripted)", fps, rate, samples, stalls, f"; the 3 others: {each}")


def tank_world_of(args, n):
    if args.store:
        from fishflow.app.cli import build_parser
        from fishflow.app.setup import _setup
        from fishflow.app.world import load_world

        a = build_parser().parse_args(["play", "--flow", args.flow, "--store", args.store,
                                       "-S", f"aquarium.fish={n}"])
        flow, _, params, store = _setup(a, store="e")
        return load_world(store, flow, params), f"tank of {n} ({args.flow})"
    from test_player_tank import toy_tank_world

    return toy_tank_world(n), f"tank of {n} (hand-made, 400x300)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--fish", default="4", help="fish in the tank; several, comma-separated, are timed in turn")
    ap.add_argument("--store", help="a store where flows/aquarium.yaml ran (default: the hand-made tank)")
    ap.add_argument("--flow", default="flows/aquarium.yaml")
    ap.add_argument("--only", choices=("fish", "fair", "tank"), action="append")
    ap.add_argument("--one-viewer", action="store_true", help="a tank with one viewer only (not also with four)")
    args = ap.parse_args(argv)
    # a kill runs the clean-up (browser and server stop) instead of leaving Chromium behind
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    only = set(args.only or ("fish", "fair", "tank"))
    print(load(), flush=True)
    with tempfile.TemporaryDirectory() as tmp, headless_chromium(tmp, (900, 700)) as driver:
        if only & {"fish", "fair"}:
            world = toy_world()
            server = Server(world)
            try:
                open_page(driver, server.port)
                if "fish" in only:
                    show("one fish (baseline)", world.fps, *watch(driver, args.seconds))
                if "fair" in only:
                    fast_clients(driver, server.port, world.fps, args.seconds)
            finally:
                server.stop()
        for n in (int(v) for v in args.fish.split(",")) if "tank" in only else ():
            t0 = time.perf_counter()
            world, label = tank_world_of(args, n)
            server = Server(world)
            try:
                open_page(driver, server.port)
                print(f"{label}: world and atlas ready in {time.perf_counter() - t0:.1f} s", flush=True)
                show(f"{label}, 1 viewer", world.fps, *watch(driver, args.seconds))
                if not args.one_viewer:
                    four_viewers(driver, server.port, world.fps, args.seconds, label)
            finally:
                server.stop()
    print(load(), flush=True)


if __name__ == "__main__":
    main()
