"""One fish of a tank: a hybrid planner whose planned frames the tank can look at, and replace, before they play.

See :mod:`fishflow.core.aquarium`. Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px;
headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import math
from collections import deque
from itertools import islice

import numpy as np

from .bodies import body_reach
from .geometry import unit_vector
from .planner import HybridPlanner, turn_vectors

__all__ = ["Swimmer", "pad"]


class Swimmer(HybridPlanner):
    """One fish of a tank: a :class:`HybridPlanner` whose planned frames can be looked at, and replaced by a
    detour, before they play. ``bodies_v`` and ``bodies_d`` (rows of :func:`body_discs`) are its body for each
    library row and database image; the other arguments are the planner's. Its plans keep clear of what
    ``search.avoid`` says, and its moves in the network mode of what ``nn_clear`` says (the tank sets both)."""

    def __init__(self, *args, bodies_v, bodies_d, **kwargs):
        super().__init__(*args, **kwargs)
        bodies_v, bodies_d = np.asarray(bodies_v, float), np.asarray(bodies_d, float)
        known = np.vstack([bodies_v, bodies_d])
        known = known[np.isfinite(known).all(axis=(1, 2))]
        self.reach = float(body_reach(known).max()) if len(known) else self.body_length
        # where a sprite shows no fish: discs on the centroid as wide as the widest reach of the source
        widest = np.tile([0.0, 0.0, self.reach], (bodies_v.shape[1], 1))
        self.bodies_v, self.bodies_d = (np.where(np.isfinite(b).all(axis=(1, 2))[:, None, None], b, widest)
                                        for b in (bodies_v, bodies_d))
        self.video_bodies = np.array([self.body(m) for m in self.ix.names]).reshape(-1, *widest.shape)
        self.steer = None  # a point the network mode steers at instead of the goal (the tank sets it each frame)
        self.nn_clear = None  # where the network mode's moves keep clear of the others (the tank sets it)
        self.shown_clear = None  # whether a pose (xy, heading, body) is clear of the others now (the tank sets it)
        self._look_at, self._look_wait = 0, 0  # when the network mode next looks for a way back to the video
        self._resting = None  # [step, frames left, first] of a rest in the network mode (:meth:`rest`)

    @property
    def done(self):
        """Every goal reached (or none given)."""
        return self._goal_idx >= len(self._goals)

    def goal(self):
        """The point the fish is heading for now, or None."""
        return self._goal()

    def body(self, node):
        kind, idx = node.split(":")
        return (self.bodies_v if kind == "v" else self.bodies_d)[int(idx)]

    def pose(self):
        """Position, world heading and body of the frame last played (or about to be, after a reset)."""
        row = self._pending or self._row(seam=False)
        return np.array([row["x"], row["y"]]), row["heading_deg"], self.body(row["node"])

    def ahead(self, n):
        """Positions (k, 2), world headings (k,) and bodies (k, discs, 3) of the next k <= n frames planned. In
        video mode a plan shorter than ``n`` is carried on now, from where it ends (as the planner would carry
        it on when it ends), so every fish's next ``n`` frames are known. Frames in the network mode are not
        (k = 0)."""
        if self._pending is not None or self._mode != "video":
            return _none(self.video_bodies.shape[1:])
        while len(self._queue) < n:
            names = list(self._queue)
            if _video_count(names) < len(names):
                break  # the plan ends on the way into the network mode
            s, xy, theta = self.ix.vid[self._node], self._xy, self._theta
            if names:
                pos, rot = self.search.walk(s, xy, theta, [self.ix.vid[m] for m in names])
                s, xy, theta = self.ix.vid[names[-1]], pos[-1], float(rot[-1])
            if not self._plan_from(s, xy, theta, len(names)):
                break
        names = list(islice(self._queue, n))
        return self._walk([self.ix.vid[m] for m in names[: _video_count(names)]])

    def guess(self, n):
        """Positions (n, 2) and world headings (n,) the fish is expected at over the next ``n`` frames in the
        network mode: pure pursuit of the point it steers at (or its goal) at the source's median speed,
        turning at most the source's turn rate a frame, as the network steers on average (resting: where it is)."""
        xy, h, _ = self.pose()
        target = self.steer if self.steer is not None else self._goal()
        # scalar math: this runs for every fish in the network mode every frame, n steps at a time
        x, y, h = float(xy[0]), float(xy[1]), float(h)
        rate, v = float(self.turn_rate), 0.0 if self._resting is not None else float(self.speed)
        out = np.empty((n, 3))
        for k in range(n):
            if target is not None:
                dx, dy = float(target[0]) - x, float(target[1]) - y
                if math.hypot(dx, dy) > 1e-6:
                    turn = (math.degrees(math.atan2(-dy, dx)) - h + 180.0) % 360.0 - 180.0
                    h += min(max(turn, -rate), rate)
            r = math.radians(h)
            x, y = x + v * math.cos(r), y - v * math.sin(r)
            out[k] = x, y, h
        return out[:, :2], np.mod(out[:, 2], 360.0)

    def _plan_ahead(self, s):
        self._plan_from(s, self._xy, self._theta, 0)

    def _plan_from(self, s, xy, theta, later):
        """Queue a plan from video node ``s`` at ``xy``, rotation ``theta``, ``later`` frames from now: clear
        of the other fish toward the goal, or where none is, the way toward the goal that keeps clear longest
        (the tank settles who gives way); only when no video way serves the goal at all, the way to the
        network mode. Returns whether anything was queued."""
        avoid, goal = self.search.avoid, self._goal()
        self.decisions += 1
        shifted = (lambda frames, *a: avoid(frames + later, *a)) if later and avoid else avoid
        self.search.avoid = None
        try:
            nodes, reason = self.search.video_plan(s, xy, theta, goal, pace=self._pace(), avoid=shifted or _nothing,
                                                   soft=True)
            if nodes:
                self._queue.extend(self.ix.names[i] for i in nodes)
                return True
            names, how = self.search.nn_entry(s, xy, theta, goal)
            self._why_nn = f"{reason}; {how}"
            self._queue.extend(names)
            return bool(names)
        finally:
            self.search.avoid = avoid

    def _walk(self, idx):
        if not idx:
            return _none(self.video_bodies.shape[1:])
        pos, rot = self.search.walk(self.ix.vid[self._node], self._xy, self._theta, idx)
        return pos, np.mod(self.ix.heading[idx] + rot, 360.0), self.video_bodies[idx]

    def propose(self, goal, most, avoid, *, soft=False):
        """A plan from the frame now playing toward ``goal`` (None: anywhere legal) that ``avoid`` clears (see
        :meth:`Search.video_plan`; with ``soft``, the one clear longest), not yet adopted: its video node
        indices (at most ``most``), their positions, headings and bodies, and the frames it stays clear
        (inf: all checked); None when there is none (or the fish is in the network mode)."""
        if self._pending is not None or self._mode != "video":
            return None
        nodes, _ = self.search.video_plan(self.ix.vid[self._node], self._xy, self._theta, goal,
                                          pace=self._pace(), avoid=avoid, soft=soft)
        if not nodes:
            return None
        nodes = nodes[:most]
        return (nodes, *self._walk(nodes), self.search.clear_for)

    def adopt(self, nodes):
        """Play ``nodes`` (from :meth:`propose`) next, then plan toward the goals again."""
        self._queue = deque(self.ix.names[i] for i in nodes)

    def peek(self):
        """Position, world heading and body of the next frame as planned, in video mode (the first frame of the
        network mode where the plan leaves for it); None in the network mode or with no frame planned yet."""
        if self._pending is not None or self._mode != "video" or not self._queue:
            return None
        s, m = self.ix.vid[self._node], self._queue[0]
        if not m.startswith("v:"):  # onto a database image, where the fish is, at its heading
            return self._xy, float(np.mod(self.ix.heading[s] + self._theta, 360.0)), self.body(m)
        v = self.ix.vid[m]
        theta = self._theta + float(self.ix.jump_rotation(s, v))
        return (self._xy + turn_vectors(self.ix.step[s], self._theta), float(np.mod(self.ix.heading[v] + theta, 360.0)),
                self.video_bodies[v])

    def hold(self):
        """Show the frame now playing once more, where it is (video mode): the plan goes on after it."""
        if self._pending is None and self._mode == "video":
            self._pending = self._row(seam=False)

    def network_entry(self):
        """The database image the fish would leave the video for now, where it is, and its position, world
        heading and body there; None in the network mode."""
        if self._pending is not None or self._mode != "video":
            return None
        s = self.ix.vid[self._node]
        heading = float(np.mod(self.ix.heading[s] + self._theta, 360.0))
        node = self.search.db_image(heading, self.ix.G.nodes[self._node]["mode"])
        return node, self._xy, heading, self.body(node)

    def to_network(self, node, xy=None):
        """Leave the video now, onto database image ``node`` shown at ``xy`` (default where the fish is; see
        :meth:`Crowd.clear_entry`): the network then steers the fish clear of the others, move by move."""
        self._queue = deque([node])
        self._why_nn = "no way clear of the other fish"
        if xy is not None:
            self._xy = np.asarray(xy, float).copy()

    def rest(self, step, frames):
        """Rest ``frames`` frames in the network mode, playing the source's own steps from ``step`` (a bout of
        rest: :func:`fishflow.core.aquarium.rest_bouts_of`); a fish in video mode must be on its way into the
        network mode (:meth:`to_network`). ``rest(None, 0)`` ends a rest."""
        self._resting = None if step is None or frames < 1 else [int(step), int(frames), True]

    @property
    def resting(self):
        return self._resting is not None

    LOOK_MOST = 16  # most frames between two looks of the network mode for a way back to the video

    def set_goals(self, goals):
        super().set_goals(goals)
        self._look_at = self._look_wait = 0  # a new goal may have a way back the old one had not

    def _switch_back(self, goal):
        if self._resting is not None:  # a resting fish stays in the network mode
            return None, 0.0, None
        # each look is a search; in a tank the crowd that left none seldom clears at once, so after a look that
        # found none the next waits twice as long (up to LOOK_MOST frames)
        if self._t < self._look_at:
            return None, 0.0, None
        found = super()._switch_back(goal)
        self._look_wait = 0 if found[0] is not None else min(max(2 * self._look_wait, self.check_every), self.LOOK_MOST)
        self._look_at = self._t + self._look_wait
        return found

    def _may_show(self, v, theta):
        # a switch back to the video shows the gateway's frame where the fish is: its body must be clear too
        heading = float(np.mod(self.ix.heading[v] + theta, 360.0))
        return self.shown_clear is None or self.shown_clear(self._xy, heading, self.video_bodies[v])

    def _nn_step(self, state, target):
        if self._resting is not None:
            # the rest's steps play on: the snippet is set at its first frame and never re-chosen for its age
            # (a move that would not keep clear of the others still is)
            step, left, first = self._resting
            state = dict(state, age=0, **({"snippet": step, "mirror": 1} if first else {}))
            self._resting = [step, left - 1, False] if left > 1 else None
        if self.nn_clear is None:
            return super()._nn_step(state, target)
        return self.nn_step(state, target, clear=self.nn_clear)

    def _nn_frame(self):
        # in the network mode a fish gives way by steering at a point clear of the others for a while
        if self.steer is None:
            return super()._nn_frame()
        goals, idx = self._goals, self._goal_idx
        self._goals, self._goal_idx = [self.steer], 0
        try:
            return super()._nn_frame()
        finally:
            self._goals, self._goal_idx = goals, idx


def _none(body_shape):
    return np.zeros((0, 2)), np.zeros(0), np.zeros((0, *body_shape))


def _nothing(frames, *_):
    """An ``avoid`` that keeps clear of nothing."""
    return np.ones(np.shape(frames), bool)


def _video_count(names):
    """How many of the leading node names are video rows."""
    for k, m in enumerate(names):
        if not m.startswith("v:"):
            return k
    return len(names)


def pad(pos, heading, bodies, now, n, speed):
    """A prediction of exactly ``n`` frames: the planned ones, then (or with none planned) the fish going
    on straight at ``speed`` px/frame from its last known pose (what the network mode does on average)."""
    xy, h, body = now
    if len(pos):
        xy, h, body = pos[-1], heading[-1], bodies[-1]
    k = n - len(pos)
    if k <= 0:
        return pos[:n], heading[:n], bodies[:n]
    more = xy + np.arange(1, k + 1)[:, None] * speed * unit_vector(h)
    return (np.vstack([pos, more]), np.concatenate([heading, np.full(k, h)]),
            np.concatenate([bodies, np.repeat(body[None], k, axis=0)]))
