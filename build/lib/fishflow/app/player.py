"""Interactive real-time player: a fish in the browser that a person steers, as in computer games.

The server keeps one :class:`fishflow.planner.HybridPlanner` per viewer and streams the
*play list*, not pixels: each frame is a small row (node, mode, x, y, heading_deg, seam),
and the sprite of a node is sent as a PNG the first time that viewer needs it; the page
caches sprites by node and composites plate + sprite in a canvas at the source frame rate.
The plate (clean tank) is fetched once over HTTP. A frame costs the server one planner
step and the wire ~100 bytes, instead of a full-frame render and JPEG encode per viewer.

The page pulls: it asks for the next ``n`` frames whenever fewer than ``lead_s`` seconds
are buffered, so it never falls behind and the server is never flooded. A goal therefore
takes effect after the frames already buffered (at most ``lead_s`` seconds) have played.

Protocol (JSON text messages on ``/ws``)
---------------------------------------
server -> page, on connect:
    ``{"type": "world", "width", "height", "fps", "legal", "body_length", "max_goals",
    "max_frames", "lead_frames"}``
page -> server:
    ``{"type": "next", "n": int}``: the next ``n`` (1..max_frames) frames;
    ``{"type": "goal", "x", "y", "queue": bool}``: replace the goals by (x, y), or append it
    when ``queue`` is true; ``{"type": "clear"}``: drop every goal.
server -> page, answers:
    ``{"type": "frames", "frames": [row, ...], "sprites": {node: base64 PNG}}``; a row is
    frame, node, mode ("video"/"nn"), x, y, heading_deg, seam, rotation_deg (the turn the sprite is
    drawn with, counter-clockwise on screen), and, on the frame where
    the remaining goals change (one is reached), ``goals`` (list of [x, y]) and ``gv``;
    ``{"type": "goals", "goals", "gv"}`` after a goal/clear message; ``gv`` numbers the
    goal lists of a viewer so the page never shows an older list over a newer one;
    ``{"type": "error", "message", "request"}`` for a refused message (bad JSON, unknown
    type or key, non-numeric or non-finite value, goal outside the legal area, too many
    goals, more than ``rate`` messages per second after a burst of ``burst``). The
    connection stays open and the next good message is answered.

The server binds 127.0.0.1 unless told otherwise, refuses cross-origin websockets
(tornado's default origin check) and closes a connection that sends a message larger
than 4 KiB.
"""
from __future__ import annotations

import asyncio
import base64
import difflib
import errno
import json
import logging
import math
import time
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
    """

    plate: np.ndarray
    fps: float
    legal: tuple
    body_length: float
    sprite: Callable[[str], np.ndarray]
    make_planner: Callable[[], object]
    start_node: str
    start_xy: tuple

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


_KEYS = {"next": {"n"}, "goal": {"x", "y", "queue"}, "clear": set()}


def _parse(text):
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
    if not isinstance(kind, str) or kind not in _KEYS:
        near = difflib.get_close_matches(str(kind), list(_KEYS), n=1)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise BadMessage(f"unknown message type {kind!r}; expected one of {', '.join(sorted(_KEYS))}{hint}")
    extra = set(msg) - _KEYS[kind] - {"type"}
    if extra:
        raise BadMessage(f"unknown key(s) {sorted(extra)} in a '{kind}' message; allowed: {sorted(_KEYS[kind])}")
    return msg


class _Viewer(tornado.websocket.WebSocketHandler):
    """One viewer: its own planner, goals, sprite set and rate limit."""

    def initialize(self, world, opts, encode, viewers):
        self.world, self.opts, self.encode, self.viewers = world, opts, encode, viewers
        self.planner = None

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
            planner.reset(w.start_node, w.start_xy)
        except Exception as e:
            log.exception("player: could not start a planner")
            self._send({"type": "error", "request": None, "message": f"could not start the fish: {e}"})
            self.close(1011, "planner failed")
            return
        self.planner = planner
        H, W = np.asarray(w.plate).shape[:2]
        self._send({"type": "world", "width": W, "height": H, "fps": w.fps, "legal": list(w.legal),
                    "body_length": w.body_length, "max_goals": self.opts["max_goals"],
                    "max_frames": self.opts["max_frames"],
                    "lead_frames": max(2, math.ceil(self.opts["lead_s"] * w.fps))})

    def on_close(self):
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
            msg = _parse(text)
            kind = msg["type"]
            if kind == "next":
                n = msg.get("n")
                if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.opts["max_frames"]:
                    raise BadMessage(f"'n' must be an integer in 1..{self.opts['max_frames']}; got {n!r}")
                reply = await IOLoop.current().run_in_executor(None, self._play, n)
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

    def _goal(self, x, y, queue):
        x0, y0, x1, y1 = self.world.legal
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise BadMessage(f"goal ({x:g}, {y:g}) is outside the legal area {self.world.legal}")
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

    def _play(self, n):
        """The next ``n`` frames and the sprites this viewer has not been sent yet."""
        frames, sprites = [], {}
        body = self.world.body_length
        for _ in range(n):
            r = self.planner.next_frame()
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
                sprites[row["node"]] = self.encode(row["node"])
            frames.append(row)
        return {"type": "frames", "frames": frames, "sprites": sprites}


class _Index(tornado.web.RequestHandler):
    def get(self):
        self.set_header("Content-Type", "text/html; charset=utf-8")
        self.write((STATIC / "index.html").read_bytes())


class _Plate(tornado.web.RequestHandler):
    def initialize(self, png):
        self.png = png

    def get(self):
        self.set_header("Content-Type", "image/png")
        self.set_header("Cache-Control", "no-cache")
        self.write(self.png)


def make_app(world, *, max_goals=8, max_frames=64, rate=30.0, burst=60, lead_s=0.35, max_viewers=32):
    """The player's tornado application (page, static files, plate and websocket).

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

    Returns
    -------
    tornado.web.Application
        Routes: ``/`` (page), ``/static/...``, ``/plate.png``, ``/ws`` (websocket).
    """
    ok, png = cv2.imencode(".png", np.asarray(world.plate, np.uint8))
    if not ok:
        raise ValueError("the plate could not be encoded as PNG")
    cache = {}

    def encode(node):
        # Shared by all viewers: each sprite is encoded once per server, sent once per viewer.
        if node not in cache:
            sprite = np.asarray(world.sprite(node), np.uint8)
            if sprite.ndim != 3 or sprite.shape[2] != 4:
                raise ValueError(f"sprite({node!r}) must be (S, S, 4) uint8 BGRA; got {sprite.shape}")
            cache[node] = base64.b64encode(cv2.imencode(".png", sprite)[1].tobytes()).decode("ascii")
        return cache[node]

    opts = {"max_goals": int(max_goals), "max_frames": int(max_frames), "rate": float(rate),
            "burst": int(burst), "lead_s": float(lead_s), "max_viewers": int(max_viewers)}
    viewers = set()
    return tornado.web.Application(
        [(r"/", _Index),
         (r"/plate.png", _Plate, {"png": png.tobytes()}),
         (r"/ws", _Viewer, {"world": world, "opts": opts, "encode": encode, "viewers": viewers})],
        static_path=str(STATIC), websocket_max_message_size=4096, websocket_ping_interval=20)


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
