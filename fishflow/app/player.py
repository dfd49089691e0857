"""Interactive real-time player: a fish (or a tank of them) in the browser that a person steers, as in games.

The server keeps one :class:`fishflow.planner.HybridPlanner` per viewer and streams the
*play list*, not pixels: each frame is a small row (node, mode, x, y, heading_deg, seam).
The sprites of every node the fish can show are packed once per server into atlas pages
(:func:`fishflow.core.bundle.pack_atlas`), which a page fetches over HTTP when it connects (the
browser caches them: a reconnect fetches nothing); a node outside the atlas has its sprite
sent as a PNG the first time that viewer needs it. The page composites plate + sprite in a
canvas at the source frame rate. After the atlas, a frame costs the server one planner step
and the wire ~120 bytes, instead of a full-frame render and JPEG encode per viewer.

The page pulls: it asks for the next ``n`` frames whenever fewer than ``lead_s`` seconds
are buffered, so it never falls behind and the server is never flooded. A goal therefore
takes effect after the frames already buffered (at most ``lead_s`` seconds) have played.

Fairness: the planners of all viewers run on one worker thread, a slice of at most
``slice_frames`` frames of one fish at a time, the viewer whose served frames run out first (played in
real time, the clock waiting where they ran out, as the page's does) first, so a page playing along waits
for at most one slice of another viewer, never for a long request of a fast one, and a page that fell
behind once is not then served before everyone else. A page that says how many frames it holds
(``buffered``, as player.js does) is due when those run out, and is served before the viewers that do not
say: when the server cannot keep up with everyone (a loaded machine), the pages being watched keep their
frame rate and the clients that pull without playing take what is left. And no viewer holds more than
``ahead_s`` seconds of frames not yet played: a client pulling as fast as it can is answered at the pace of
a page playing in real time.

Protocol (JSON text messages on ``/ws``)
---------------------------------------
server -> page, on connect:
    ``{"type": "world", "width", "height", "fps", "legal", "body_length", "max_goals",
    "max_frames", "lead_frames", "atlas"}``; ``atlas`` is the URL of the atlas index
    (``/atlas.json?v=<hash>``, Phaser 3 multi-page layout: frames named by node, on pages
    ``/atlas/<k>.png?v=<hash>``), or null when no node is packed
page -> server:
    ``{"type": "next", "n": int, "buffered": int}``: the next ``n`` (1..max_frames) frames; ``buffered``
    (optional) says how many frames the page holds not yet played (see Fairness);
    ``{"type": "goal", "x", "y", "queue": bool}``: replace the goals by (x, y), or append it
    when ``queue`` is true; ``{"type": "clear"}``: drop every goal.
server -> page, answers:
    ``{"type": "frames", "frames": [row, ...], "sprites": {node: base64 PNG}}`` (sprites: of the
    nodes outside the atlas, each once per viewer); a row is
    frame, node, mode ("video"/"nn"), x, y, heading_deg, seam, rotation_deg (the turn the sprite is
    drawn with, counter-clockwise on screen), and, on the frame where
    the remaining goals change (one is reached), ``goals`` (list of [x, y]) and ``gv``;
    ``{"type": "goals", "goals", "gv"}`` after a goal/clear message; ``gv`` numbers the
    goal lists of a viewer so the page never shows an older list over a newer one;
    ``{"type": "error", "message", "request"}`` for a refused message (bad JSON, unknown
    type or key, non-numeric or non-finite value, goal outside the legal area, too many
    goals, more than ``rate`` messages per second after a burst of ``burst``). The
    connection stays open and the next good message is answered.

A tank (``World.fish`` > 0, :mod:`fishflow.app.tank_world`): each viewer gets its own tank of N fish.
The hello also has ``"fish": N`` and ``"feed_k"``; a frame row is ``{"frame", "fish": [[node, mode, x, y,
heading_deg, rotation_deg, seam], ...]}``, fish 0 first (drawn first, at the bottom: the depth order is
fixed), with ``goals`` (list of [x, y, fish]) and ``gv`` on the frame where one is reached. Page messages:
``{"type": "goal", "x", "y", "to": "nearest" | "all"}`` hands a goal to the fish nearest to it or to every
fish (each fish chases its goals in the order given, then wanders again); ``{"type": "feed", "x", "y"}``
draws the ``feed_k`` nearest fish toward the point; ``next`` as above. Goals cannot be withdrawn.

The server binds 127.0.0.1 unless told otherwise, refuses cross-origin websockets
(tornado's default origin check) and closes a connection that sends a message larger
than 4 KiB.
"""
from __future__ import annotations

import asyncio
import base64
import difflib
import errno
import hashlib
import json
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import tornado.web
import tornado.websocket
from tornado.httpserver import HTTPServer
from tornado.ioloop import IOLoop
from tornado.netutil import bind_sockets

from ..errors import FishflowError

__all__ = ["World", "make_app", "serve"]

STATIC = Path(__file__).with_name("player_static")
log = logging.getLogger(__name__)


@dataclass
class World:
    """Everything the player needs of one clip.

    Attributes
    ----------
    plate : ndarray of shape (H, W, 3), uint8
        Clean tank, BGR.
    fps : float
        Source frame rate; the page plays at this rate.
    legal : (x0, y0, x1, y1)
        Legal area of the fish position; goals outside it are refused.
    body_length : float
        A goal is reached when the fish comes within one body length (pixels).
    sprite : callable
        ``sprite(node) -> (S, S, 4) uint8`` BGRA for a node ("v:<frame>" or "d:<image>");
        the centre pixel ``(S // 2, S // 2)`` is the fish position.
    make_planner : callable
        ``make_planner() -> planner`` with ``reset(node, xy)``, ``set_goals(goals)`` and
        ``next_frame() -> row`` (:class:`fishflow.planner.HybridPlanner`); called once per viewer.
    start_node : str
    start_xy : (float, float)
    nodes : list of str, optional
        Every node the fish can show: their sprites are packed into the atlas the page fetches
        once; others are sent with the frames that first show them. Default: the video rows and
        database images of a planner's index (``planner.ix.names`` and ``planner.ix.db_names``, as
        :class:`fishflow.planner.PlayIndex` has them); ``[]``: no atlas.
    fish : int
        0: one fish, ``make_planner`` makes a planner. N > 0: a tank of N fish, ``make_planner`` makes a
        :class:`fishflow.app.tank_play.TankShow` (``step``, ``give``, ``feed``, ``goals``, ``feed_k``);
        ``start_node`` and ``start_xy`` are not used (the tank places its fish).
    """

    plate: np.ndarray
    fps: float
    legal: tuple
    body_length: float
    sprite: Callable[[str], np.ndarray]
    make_planner: Callable[[], object]
    start_node: str
    start_xy: tuple
    nodes: list | None = None
    fish: int = 0

    def __post_init__(self):
        plate = np.asarray(self.plate)
        if plate.ndim != 3 or plate.shape[2] != 3 or plate.dtype != np.uint8:
            raise ValueError(f"plate must be (H, W, 3) uint8; got {plate.shape} {plate.dtype}")
        x0, y0, x1, y1 = (float(v) for v in self.legal)
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"legal must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1; got {self.legal}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number; got {self.fps}")
        self.legal = (x0, y0, x1, y1)


class BadMessage(ValueError):
    """A message from a page that the server refuses (answered with an error message)."""


def _number(msg, key):
    v = msg.get(key)
    try:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise OverflowError
    except OverflowError:  # also an integer too large for a float
        raise BadMessage(f"'{key}' must be a finite number; got {repr(v)[:20]}") from None
    return float(v)


_KEYS = {"next": {"n", "buffered"}, "goal": {"x", "y", "queue"}, "clear": set()}
_TANK_KEYS = {"next": {"n", "buffered"}, "goal": {"x", "y", "to"}, "feed": {"x", "y"}}


def _parse(text, keys=_KEYS):
    """Decode and check one page message; returns the dict or raises BadMessage."""
    if isinstance(text, bytes):
        raise BadMessage("binary messages are not accepted; send JSON text")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise BadMessage(f"malformed JSON: {e}") from None
    if not isinstance(msg, dict):
        raise BadMessage(f"a message must be a JSON object with a 'type'; got {type(msg).__name__}")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in keys:
        near = difflib.get_close_matches(str(kind), list(keys), n=1)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise BadMessage(f"unknown message type {kind!r}; expected one of {', '.join(sorted(keys))}{hint}")
    extra = set(msg) - keys[kind] - {"type"}
    if extra:
        raise BadMessage(f"unknown key(s) {sorted(extra)} in a '{kind}' message; allowed: {sorted(keys[kind])}")
    return msg


class _Fair:
    """The viewers' planner work on one thread, a slice at a time, earliest deadline first.

    A viewer's deadline is when the frames it has been served run out if it plays them in real time, its
    clock waiting whenever it ran out (as the page's frame clock does): a page playing along is due soon,
    a client that pulled ahead is not, so a page asking for a few frames waits for at most one slice of
    another viewer's work. A viewer that ran out is due when it asked: a page that stalled once does not
    then take every slice from the viewers that joined after it (its lag is not a debt the others pay).
    """

    def __init__(self, slice_frames, fps):
        self.slice, self.fps = max(1, int(slice_frames)), float(fps)
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="fishflow-planner")
        self.ready = []  # viewers with a job
        self.busy = False

    def _deadline(self, v):
        job = v.job
        if job["buffered"] is not None:  # a page that says what it holds: due when that runs out
            return 0, job["asked"] + (job["buffered"] + len(job["rows"])) / self.fps
        return 1, max(v.runout, job["asked"]) + len(job["rows"]) / self.fps

    async def play(self, viewer, n, buffered=None):
        """The next ``n`` rows of ``viewer``'s planner, played in slices between the other viewers'; ``buffered``:
        the frames the viewer says it holds (None: it does not say)."""
        job = viewer.job = {"n": n, "rows": [], "asked": time.monotonic(), "buffered": buffered,
                            "done": asyncio.get_running_loop().create_future()}
        self.ready.append(viewer)
        if not self.busy:
            self.busy = True
            asyncio.get_running_loop().create_task(self._run())
        return await job["done"]

    async def _run(self):
        loop = asyncio.get_running_loop()
        try:
            while self.ready:
                v = min(self.ready, key=self._deadline)
                job = v.job
                # a slice is slice_frames frames of one fish: a tank's frame costs one per fish
                k = min(max(1, self.slice // max(1, v.world.fish)), job["n"] - len(job["rows"]))
                try:
                    job["rows"] += await loop.run_in_executor(self.pool, v.step_rows, k)
                except Exception as e:  # a planner bug is that viewer's error, not the others'
                    self.ready.remove(v)
                    job["done"].set_exception(e)
                    continue
                if len(job["rows"]) >= job["n"] or v.closed:
                    self.ready.remove(v)
                    job["done"].set_result(job["rows"])
        finally:
            self.busy = False


class _Viewer(tornado.websocket.WebSocketHandler):
    """One viewer: its own planner, goals, sprite set, rate limit and pace."""

    def initialize(self, world, opts, encode, viewers, fair, atlas):
        self.world, self.opts, self.encode, self.viewers = world, opts, encode, viewers
        self.fair, self.atlas = fair, atlas
        self.planner, self.closed = None, False

    async def open(self):
        if len(self.viewers) >= self.opts["max_viewers"]:
            self._send({"type": "error", "request": None,
                        "message": f"the player is full ({self.opts['max_viewers']} viewers); try later"})
            self.close(1013, "too many viewers")
            return
        self.viewers.add(self)
        self.set_nodelay(True)  # small, latency-bound messages: do not wait to coalesce them
        self.tokens, self.stamp = float(self.opts["burst"]), time.monotonic()
        self.goals, self.gv, self.sent = [], 0, set()
        w = self.world
        try:
            # A planner can take a while to build on real data; keep the loop serving the others.
            planner = await IOLoop.current().run_in_executor(None, w.make_planner)
            if not w.fish:
                planner.reset(w.start_node, w.start_xy)
        except Exception as e:
            log.exception("player: could not start a planner")
            self._send({"type": "error", "request": None, "message": f"could not start the fish: {e}"})
            self.close(1011, "planner failed")
            return
        self.planner = planner
        self.served, self.runout = 0, time.monotonic()  # runout: when the frames served run out, played along
        H, W = np.asarray(w.plate).shape[:2]
        self._send({"type": "world", "width": W, "height": H, "fps": w.fps, "legal": list(w.legal),
                    "body_length": w.body_length, "max_goals": self.opts["max_goals"],
                    "max_frames": self.opts["max_frames"],
                    "lead_frames": max(2, math.ceil(self.opts["lead_s"] * w.fps)), "atlas": self.atlas,
                    **({"fish": w.fish, "feed_k": planner.feed_k} if w.fish else {})})

    def on_close(self):
        self.closed = True
        self.viewers.discard(self)

    def _send(self, msg):
        try:
            self.write_message(json.dumps(msg, separators=(",", ":")))
        except tornado.websocket.WebSocketClosedError:
            pass

    def _take_token(self):
        now = time.monotonic()
        self.tokens = min(self.opts["burst"], self.tokens + (now - self.stamp) * self.opts["rate"])
        self.stamp = now
        if self.tokens < 1:
            raise BadMessage(f"too many messages: at most {self.opts['rate']:g} per second "
                             f"(bursts of {self.opts['burst']}); message dropped")
        self.tokens -= 1

    async def on_message(self, text):
        kind = None
        try:
            self._take_token()
            msg = _parse(text, _TANK_KEYS if self.world.fish else _KEYS)
            kind = msg["type"]
            if kind == "next":
                n = msg.get("n")
                if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.opts["max_frames"]:
                    raise BadMessage(f"'n' must be an integer in 1..{self.opts['max_frames']}; got {n!r}")
                b = msg.get("buffered")
                if b is not None and (isinstance(b, bool) or not isinstance(b, int) or not 0 <= b <= 100_000):
                    raise BadMessage(f"'buffered' must be an integer in 0..100000 (frames held); got {b!r}")
                reply = await self._play(n, b)
            elif kind in ("goal", "feed") and self.world.fish:
                reply = await self._tank_goal(kind, _number(msg, "x"), _number(msg, "y"), msg.get("to", "nearest"))
            elif kind == "goal":
                reply = self._goal(_number(msg, "x"), _number(msg, "y"), msg.get("queue", False))
            else:
                reply = self._set_goals([])
        except BadMessage as e:
            reply = {"type": "error", "request": kind, "message": str(e)}
        except Exception as e:  # a planner bug must not take the other viewers down
            log.exception("player: %s message failed", kind)
            reply = {"type": "error", "request": kind, "message": f"internal error: {type(e).__name__}: {e}"}
        self._send(reply)

    def _inside(self, x, y, what="goal"):
        x0, y0, x1, y1 = self.world.legal
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise BadMessage(f"{what} ({x:g}, {y:g}) is outside the legal area {self.world.legal}")

    async def _tank_goal(self, kind, x, y, to):
        """A goal for the nearest fish or all of them, or a feed; answered with the open goals."""
        self._inside(x, y, kind)
        if kind == "goal" and to not in ("nearest", "all"):
            raise BadMessage(f"'to' must be \"nearest\" or \"all\"; got {to!r}")
        most = self.opts["max_goals"] * self.world.fish

        def hand():  # on the planner thread, between two slices: the tank is not mid-step
            add = min(self.planner.feed_k, self.world.fish) if kind == "feed" else self.world.fish if to == "all" else 1
            if len(self.planner.goals()) + add > most:  # a feed opens a goal for each fish it draws
                raise BadMessage(f"too many goals: at most {self.opts['max_goals']} per fish open")
            if kind == "feed":
                self.planner.feed((x, y))
            else:
                self.planner.give((x, y), to)
            return self.planner.goals()

        self.goals = await IOLoop.current().run_in_executor(self.fair.pool, hand)
        self.gv += 1
        return {"type": "goals", "goals": self.goals, "gv": self.gv}

    def _goal(self, x, y, queue):
        self._inside(x, y)
        if not isinstance(queue, bool):
            raise BadMessage(f"'queue' must be true or false; got {queue!r}")
        if queue and len(self.goals) >= self.opts["max_goals"]:
            raise BadMessage(f"too many goals: at most {self.opts['max_goals']} queued")
        return self._set_goals((self.goals if queue else []) + [[x, y]])

    def _set_goals(self, goals):
        self.goals = goals
        self.gv += 1
        self.planner.set_goals([tuple(g) for g in goals])
        return {"type": "goals", "goals": self.goals, "gv": self.gv}

    async def _play(self, n, buffered=None):
        """The next ``n`` frames, no sooner than real time allows, and the sprites this viewer lacks."""
        # a viewer holds at most ahead_s seconds of frames not yet played (played along, from its connection)
        early = max(self.runout - time.monotonic(), 0.0) + n / self.world.fps - self.opts["ahead_s"]
        if early > 0:
            await asyncio.sleep(early)
        rows = await self.fair.play(self, n, buffered)
        self.served += len(rows)
        self.runout = max(self.runout, time.monotonic()) + len(rows) / self.world.fps
        if self.world.fish:
            return self._tank_frames(rows)
        frames, sprites = [], {}
        body = self.world.body_length
        for r in rows:
            row = {"frame": int(r["frame"]), "node": str(r["node"]), "mode": str(r["mode"]),
                   "x": round(float(r["x"]), 2), "y": round(float(r["y"]), 2),
                   "heading_deg": round(float(r["heading_deg"]), 1), "seam": bool(r["seam"]),
                   "rotation_deg": round(float(r.get("rotation_deg", 0.0)), 2)}
            # Same rule as the planner: the goal is reached within one body length.
            if self.goals and math.hypot(self.goals[0][0] - row["x"], self.goals[0][1] - row["y"]) <= body:
                self.goals = self.goals[1:]
                self.gv += 1
                row["goals"], row["gv"] = self.goals, self.gv
            if row["node"] not in self.sent:
                self.sent.add(row["node"])
                if not self.encode.packed(row["node"]):
                    sprites[row["node"]] = self.encode(row["node"])
            frames.append(row)
        return {"type": "frames", "frames": frames, "sprites": sprites}

    def _tank_frames(self, rows):
        frames, sprites = [], {}
        for (fish, changed), t in zip(rows, range(self.served - len(rows), self.served)):
            row = {"frame": t, "fish": [[node, mode, round(x, 2), round(y, 2), round(h, 1), round(r, 2), int(seam)]
                                        for node, mode, x, y, h, r, seam in fish]}
            if changed is not None:
                self.goals = row["goals"] = changed
                self.gv += 1
                row["gv"] = self.gv
            for f in fish:
                if f[0] not in self.sent:
                    self.sent.add(f[0])
                    if not self.encode.packed(f[0]):
                        sprites[f[0]] = self.encode(f[0])
            frames.append(row)
        return {"type": "frames", "frames": frames, "sprites": sprites}

    def step_rows(self, k):
        """``k`` planner frames (on the planner thread); of a tank, each with the open goals where one was
        reached (else None)."""
        if self.world.fish:
            out = []
            for _ in range(k):
                fish, changed = self.planner.step()
                out.append((fish, self.planner.goals() if changed else None))
            return out
        return [self.planner.next_frame() for _ in range(k)]


class _Index(tornado.web.RequestHandler):
    def get(self):
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.write((STATIC / "index.html").read_bytes())


class _Bytes(tornado.web.RequestHandler):
    """Fixed bytes: the plate, and the atlas index and pages (named by their hash, so cached for good)."""

    def initialize(self, files):
        self.files = files

    def get(self, name):
        got = self.files.get(name)
        if got is None:
            raise tornado.web.HTTPError(404)
        data, ctype, cache = got
        self.set_header("Content-Type", ctype)
        self.set_header("Cache-Control", cache)
        self.write(data)


class _Sprites:
    """Sprites by node: the atlas of ``world.nodes`` (built once per server), the rest as PNGs on demand."""

    def __init__(self, world):
        self.world, self.cache = world, {}
        nodes = world.nodes
        if nodes is None:  # what a planner's index can show (load_world's planners share one index)
            ix = getattr(world.make_planner(), "ix", None)
            nodes = list(getattr(ix, "names", [])) + list(getattr(ix, "db_names", []))
        self.names = list(dict.fromkeys(nodes))
        self.files, self.url = {}, None
        if self.names:
            from ..core.bundle import atlas_json, pack_atlas, png_bytes

            imgs = [self._sprite(n) for n in self.names]
            pages, places = pack_atlas(imgs)
            pngs = [png_bytes(p, level=3) for p in pages]  # fast to build at start, 7 % above the smallest
            tag = hashlib.sha1(b"".join(hashlib.sha1(p).digest() for p in pngs)).hexdigest()[:12]
            doc = atlas_json(self.names, places, pages, [f"/atlas/{k}.png?v={tag}" for k in range(len(pages))],
                             [{} for _ in self.names])
            forever = "public, max-age=31536000, immutable"  # the URL changes with the content
            self.files = {f"atlas/{k}.png": (p, "image/png", forever) for k, p in enumerate(pngs)}
            self.files["atlas.json"] = (json.dumps(doc, separators=(",", ":")).encode(), "application/json", forever)
            self.url = f"/atlas.json?v={tag}"
            self.bytes = sum(len(p) for p in pngs) + len(self.files["atlas.json"][0])
            log.info("player: atlas of %d sprites on %d pages, %.1f MB", len(self.names), len(pngs), self.bytes / 1e6)
        self._packed = set(self.names)

    def _sprite(self, node):
        sprite = np.asarray(self.world.sprite(node), np.uint8)
        if sprite.ndim != 3 or sprite.shape[2] != 4:
            raise ValueError(f"sprite({node!r}) must be (S, S, 4) uint8 BGRA; got {sprite.shape}")
        return sprite

    def packed(self, node):
        return node in self._packed

    def __call__(self, node):
        # Shared by all viewers: each sprite is encoded once per server, sent once per viewer.
        if node not in self.cache:
            self.cache[node] = base64.b64encode(cv2.imencode(".png", self._sprite(node))[1].tobytes()).decode("ascii")
        return self.cache[node]


def make_app(world, *, max_goals=8, max_frames=64, rate=30.0, burst=60, lead_s=0.35, max_viewers=32, ahead_s=3.0,
             slice_frames=8):
    """The player's tornado application (page, static files, plate, atlas and websocket).

    Parameters
    ----------
    world : World
    max_goals : int
        Most goals a viewer may queue.
    max_frames : int
        Most frames one ``next`` message may ask for.
    rate, burst : float, int
        Per-connection token bucket: ``burst`` messages at once, then ``rate`` per second.
    lead_s : float
        Seconds of frames the page keeps buffered (the latency of a new goal).
    max_viewers : int
        Connections beyond this are refused.
    ahead_s : float
        Most seconds of frames a viewer is served ahead of real time; a ``next`` beyond is answered
        when the clock catches up. At least what a page buffers plus one full ``next``.
    slice_frames : int
        Frames one viewer's planner plays before the next viewer with work has its turn.

    Returns
    -------
    tornado.web.Application
        Routes: ``/`` (page), ``/static/...``, ``/plate.png``, ``/atlas.json``, ``/atlas/<k>.png``,
        ``/ws`` (websocket); ``settings["viewers"]`` is the set of open viewers.
    """
    ok, png = cv2.imencode(".png", np.asarray(world.plate, np.uint8))
    if not ok:
        raise ValueError("the plate could not be encoded as PNG")
    encode = _Sprites(world)
    files = dict(encode.files, **{"plate.png": (png.tobytes(), "image/png", "no-cache")})
    opts = {"max_goals": int(max_goals), "max_frames": int(max_frames), "rate": float(rate),
            "burst": int(burst), "lead_s": float(lead_s), "max_viewers": int(max_viewers),
            "ahead_s": max(float(ahead_s), (max_frames + 2 * lead_s * world.fps) / world.fps)}
    viewers = set()  # also in the settings: whoever stops the server closes their connections
    return tornado.web.Application(
        [(r"/", _Index),
         (r"/(plate\.png|atlas\.json|atlas/\d+\.png)", _Bytes, {"files": files}),
         (r"/ws", _Viewer, {"world": world, "opts": opts, "encode": encode, "viewers": viewers,
                            "fair": _Fair(slice_frames, world.fps), "atlas": encode.url})],
        static_path=str(STATIC), websocket_max_message_size=4096, websocket_ping_interval=20, viewers=viewers)


def serve(world, *, host="127.0.0.1", port=8765, **options):
    """Serve the player until interrupted (Ctrl-C).

    Parameters
    ----------
    world : World
    host : str
        Address to bind; 127.0.0.1 keeps the player on this machine. Any other address lets
        everyone who can reach it connect.
    port : int
        0 picks a free port.
    **options
        Passed to :func:`make_app`.
    """
    async def main():
        try:
            sockets = bind_sockets(port, address=host)
        except OSError as e:
            if e.errno != errno.EADDRINUSE:
                raise
            raise FishflowError(f"port {port} on {host} is in use: choose another with --port N, or --port 0 "
                                "for any free port") from None
        HTTPServer(make_app(world, **options)).add_sockets(sockets)
        bound = sockets[0].getsockname()[1]
        shown = f"[{host}]" if ":" in host else host
        print(f"fishflow player on http://{shown}:{bound}/  (Ctrl-C to stop)", flush=True)
        if host not in ("127.0.0.1", "localhost", "::1"):
            print(f"warning: bound to {host}; anyone who can reach this address can connect", flush=True)
        await asyncio.Event().wait()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
