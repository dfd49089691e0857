"""Many fish in one tank: one frozen play index per source, one planner cursor per fish, kept apart by steering.

Each fish is a :class:`Swimmer`, a :class:`~fishflow.core.planner.HybridPlanner` over the
:class:`~fishflow.core.planner.PlayIndex` of its source (built once and shared by every fish of that source),
with its own start, seed and goals. A :class:`Tank` plays all of them frame by frame:

- **Wandering.** A fish with no goal of its own swims to targets drawn from where the source fish was
  (:class:`Wander`: the source's positions, mapped from the source's frame onto the tank), so over time its
  occupancy of the tank follows the source's; its paces are the source's own (each plan swims at the mean
  speed of a random window of the source, as a single fish does).
- **Goals.** A goal handed to the tank goes to the nearest fish (or to all); a feed draws the k nearest fish
  to places around a point. A fish chases its goals in turn, then wanders again.
- **No overlaps, by steering.** Each fish's body is a capsule measured from its sprites (:func:`body_capsules`:
  every pixel of its mask lies inside it). Every frame the tank looks ``lookahead`` frames along every fish's
  committed plan; where two capsules would come closer than ``margin``, the fish that yields (a wanderer
  before a fish with a goal, then the later fish) takes a detour: a short plan toward one of a fan of points
  around it, the one closest to its own way whose frames keep clear of every other fish's. The detour is a
  plan from where the fish is, so nothing jumps; after it the fish plans toward its target again.

Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px; headings in degrees counter-clockwise
on screen.
"""
from __future__ import annotations

from collections import deque
from itertools import islice

import numpy as np

from .bodies import body_capsules, capsule_gaps, overlap_frames
from .geometry import unit_vector
from .planner import PLAY_COLUMNS, HybridPlanner

__all__ = ["Swimmer", "Tank", "Wander", "place", "body_capsules", "capsule_gaps", "overlap_frames", "TANK_COLUMNS"]

TANK_COLUMNS = ("fish", *PLAY_COLUMNS)


class Wander:
    """Targets of a fish with no goal, drawn from where the source fish was.

    Parameters
    ----------
    x, y : ndarray
        Source positions (px, the source's frame) of the frames the fish was measured in.
    source_box, tank_box : (x0, y0, x1, y1)
        The source's legal area and the tank's: a source position is mapped from one onto the other.
    rng : numpy.random.Generator
    """

    def __init__(self, x, y, source_box, tank_box, rng):
        x, y = np.asarray(x, float), np.asarray(y, float)
        keep = np.isfinite(x) & np.isfinite(y)
        sx0, sy0, sx1, sy1 = source_box
        tx0, ty0, tx1, ty1 = tank_box
        u = np.clip((x[keep] - sx0) / (sx1 - sx0), 0, 1)
        v = np.clip((y[keep] - sy0) / (sy1 - sy0), 0, 1)
        self.points = np.column_stack([tx0 + u * (tx1 - tx0), ty0 + v * (ty1 - ty0)])
        if not len(self.points):
            self.points = np.array([[(tx0 + tx1) / 2, (ty0 + ty1) / 2]])
        self.rng = rng

    def target(self, xy, far):
        """A source position (mapped into the tank) at least ``far`` px from ``xy`` where one is drawn
        within a few tries: a fish wanders to places worth a swim."""
        for _ in range(8):
            p = self.points[self.rng.integers(len(self.points))]
            if np.hypot(*(p - xy)) >= far:
                break
        return p.copy()


class Swimmer(HybridPlanner):
    """One fish of a tank: a :class:`HybridPlanner` whose planned frames can be looked at, and replaced by a
    detour, before they play. ``capsules_v`` and ``capsules_d`` (rows of :func:`body_capsules`) are its body
    for each library row and database image; the other arguments are the planner's. Its plans keep clear of
    what ``search.avoid`` says (the tank sets it)."""

    def __init__(self, *args, capsules_v, capsules_d, **kwargs):
        super().__init__(*args, **kwargs)
        self.capsules_v, self.capsules_d = np.asarray(capsules_v, float), np.asarray(capsules_d, float)
        # the body where a capsule is unknown: the largest one of the source
        self.widest = np.nanmax(np.vstack([self.capsules_v, self.capsules_d]), axis=0)
        self.video_capsules = np.array([self.capsule(m) for m in self.ix.names]).reshape(-1, 3)
        self.steer = None  # a point the network mode steers at instead of the goal, while giving way

    @property
    def done(self):
        """Every goal reached (or none given)."""
        return self._goal_idx >= len(self._goals)

    def goal(self):
        """The point the fish is heading for now, or None."""
        return self._goal()

    def capsule(self, node):
        kind, idx = node.split(":")
        cap = (self.capsules_v if kind == "v" else self.capsules_d)[int(idx)]
        return cap if np.isfinite(cap).all() else self.widest

    def pose(self):
        """Position, world heading and capsule of the frame last played (or about to be, after a reset)."""
        row = self._pending or self._row(seam=False)
        return np.array([row["x"], row["y"]]), row["heading_deg"], self.capsule(row["node"])

    def ahead(self, n):
        """Positions (k, 2), world headings (k,) and capsules (k, 3) of the next k <= n frames planned. In video
        mode a plan shorter than ``n`` is carried on now, from where it ends (as the planner would carry it
        on when it ends), so every fish's next ``n`` frames are known. Frames in the network mode are not
        (k = 0)."""
        if self._pending is not None or self._mode != "video":
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3))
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

    def _plan_ahead(self, s):
        self._plan_from(s, self._xy, self._theta, 0)

    def _plan_from(self, s, xy, theta, later):
        """Queue a plan from video node ``s`` at ``xy``, rotation ``theta``, ``later`` frames from now: clear
        of the other fish toward the goal, else clear of them anywhere legal; only when neither exists, the
        plan the fish would make alone (the tank then settles who gives way), or the way to the network.
        Returns whether anything was queued."""
        avoid, goal = self.search.avoid, self._goal()
        self.decisions += 1
        shifted = (lambda frames, *a: avoid(frames + later, *a)) if later and avoid else avoid
        self.search.avoid = None
        try:
            # video plans stay predictable, so the network mode is the last way out
            for g, a in ((goal, shifted), (None, shifted), (goal, None), (None, None)):
                nodes, reason = self.search.video_plan(s, xy, theta, g, pace=self._pace(),
                                                       avoid=a or _nothing)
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
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3))
        pos, rot = self.search.walk(self.ix.vid[self._node], self._xy, self._theta, idx)
        return pos, np.mod(self.ix.heading[idx] + rot, 360.0), self.video_capsules[idx]

    def propose(self, goal, most, avoid):
        """A detour from the frame now playing toward ``goal`` (None: anywhere legal) that ``avoid`` clears
        (see :meth:`Search.video_plan`), not yet adopted: its video node indices (at most ``most``) and their
        positions, headings and capsules; None when there is none (or the fish is in the network mode)."""
        if self._pending is not None or self._mode != "video":
            return None
        nodes, _ = self.search.video_plan(self.ix.vid[self._node], self._xy, self._theta, goal,
                                          pace=self._pace(), avoid=avoid)
        if not nodes:
            return None
        nodes = nodes[:most]
        return (nodes, *self._walk(nodes))

    def adopt(self, nodes):
        """Play ``nodes`` (from :meth:`propose`) next, then plan toward the goals again."""
        self._queue = deque(self.ix.names[i] for i in nodes)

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


def _nothing(frames, *_):
    """An ``avoid`` that keeps clear of nothing."""
    return np.ones(np.shape(frames), bool)


def _video_count(names):
    """How many of the leading node names are video rows."""
    for k, m in enumerate(names):
        if not m.startswith("v:"):
            return k
    return len(names)


def _pad(pos, heading, caps, now, n, speed):
    """A prediction of exactly ``n`` frames: the planned ones, then (or with none planned) the fish going
    on straight at ``speed`` px/frame from its last known pose (what the network mode does on average)."""
    xy, h, cap = now
    if len(pos):
        xy, h, cap = pos[-1], heading[-1], caps[-1]
    k = n - len(pos)
    if k <= 0:
        return pos[:n], heading[:n], caps[:n]
    more = xy + np.arange(1, k + 1)[:, None] * speed * unit_vector(h)
    return (np.vstack([pos, more]), np.concatenate([heading, np.full(k, h)]),
            np.vstack([caps, np.repeat(cap[None], k, axis=0)]))


def place(fish, wanders, rng, *, clearance, lookahead=8, draws=300):
    """Reset each fish at a start of its own, as far from the fish placed before it as a few hundred draws
    find: a random row of its play graph (turned to a random heading where transitions may rotate) at a
    position drawn from its source's occupancy, scored by its clearance from the others over ``lookahead``
    frames of swimming straight on. Raises ValueError when the best draw is less than ``clearance`` px clear
    (the tank is too small for the fish)."""
    placed = []
    for i, f in enumerate(fish):
        names = f.ix.names or f.ix.db_names
        x0, y0, x1, y1 = f.legal
        best, best_gap = None, -np.inf
        for _ in range(draws):
            node = names[int(rng.integers(len(names)))]
            xy = np.clip(wanders[i].points[int(rng.integers(len(wanders[i].points)))], [x0, y0], [x1, y1])
            heading = float(rng.uniform(0, 360)) if f.ix.rotation else None
            f.reset(node, xy, heading_deg=heading)
            path = _straight(f.pose(), lookahead, f.speed)
            gap = min((capsule_gaps(*path, *other).min() for other in placed), default=np.inf)
            if gap > best_gap:
                best, best_gap = (node, xy, heading, path), gap
            if not placed:
                break
        if best_gap < clearance:
            raise ValueError(f"no place for fish {i + 1} of {len(fish)} at least {clearance:.0f} px clear of the "
                             f"others (the best of {draws} draws: {best_gap:.0f} px): fewer or smaller fish fit")
        node, xy, heading, path = best
        f.reset(node, xy, heading_deg=heading)
        placed.append(path)


def _straight(pose, n, speed):
    """The pose and ``n`` frames of swimming straight on from it: positions, headings, capsules."""
    xy, h, cap = pose
    p, hh, c = _pad(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), pose, n, speed)
    return np.vstack([xy[None], p]), np.append(h, hh), np.vstack([cap[None], c])


class Tank:
    """N fish played together, chasing goals handed to them, wandering otherwise, kept apart by steering.

    Parameters
    ----------
    fish : list of Swimmer
        Placed at their starts (:func:`place`).
    wanders : list of Wander
        One per fish (fish of one source may share one).
    body_lengths : ndarray of shape (N,)
        Each fish's own body length, px: a goal is reached within it, detours reach two of them away.
    lookahead : int
        Frames of every fish's plan checked for a collision each frame.
    margin : float
        Clearance (px) kept between the capsules of two fish.
    detour_frames : int, optional
        Most frames of a detour (default ``2 * lookahead``).
    wander_budget : float
        A wander target not reached after this many times its distance / speed frames (plus a second or so)
        is given up for another.
    steer : bool
        Keep the fish apart (False: each plays as if alone; for comparison).

    Attributes
    ----------
    goals : list of dict
        Every goal handed out: ``xy``, ``fish``, ``given`` (frame), ``reached`` (frame, or None).
    detours, unresolved : int
        Detours taken, and collisions foreseen that no detour avoided.
    """

    RETRY = 5  # frames before a fish that found no detour searches again (the searches are the cost)

    def __init__(self, fish, wanders, body_lengths, *, lookahead=25, margin=2.0, detour_frames=None,
                 wander_budget=3.0, steer=True):
        self.fish, self.wanders = list(fish), list(wanders)
        self.body = np.asarray(body_lengths, float)
        self.lookahead, self.margin = int(lookahead), float(margin)
        self.detour_frames = 2 * self.lookahead if detour_frames is None else int(detour_frames)
        self.wander_budget = float(wander_budget)
        n = len(self.fish)
        self.t, self.goals, self.detours, self.unresolved = 0, [], 0, 0
        self._user = [deque() for _ in range(n)]
        self._chasing = [None] * n
        self._deadline = np.zeros(n)
        self._P = self._H = self._C = None
        self._steer_until = np.zeros(n)
        self._retry = np.zeros(n)  # a fish that found no detour searches again from this frame
        self.steer = bool(steer)
        for i, f in enumerate(self.fish):
            f.search.avoid = self._avoider(i) if self.steer else None
            self._retarget(i)

    # ---- goals -------------------------------------------------------------------------
    def give(self, xy, *, to="nearest"):
        """Hand the goal ``xy`` to the nearest fish (``to="all"``: to every fish; a number: to that fish, as a
        viewer's own); returns the goal ids."""
        xy = np.asarray(xy, float)
        who = (range(len(self.fish)) if to == "all" else self._nearest(xy, 1) if to == "nearest" else [int(to)])
        return [self._hand(i, xy) for i in who]

    def feed(self, xy, k):
        """Draw the ``k`` fish nearest to ``xy`` toward it: each to its own place on a ring of 0.75 body lengths
        around it (they cannot all be at the point), on the side it comes from. Returns the goal ids."""
        xy = np.asarray(xy, float)
        who = self._nearest(xy, k)
        ids = []
        for j, i in enumerate(who):
            here = self.fish[i].pose()[0]
            base = np.degrees(np.arctan2(-(here - xy)[1], (here - xy)[0])) + 360.0 * j / max(len(who), 1)
            x0, y0, x1, y1 = self.fish[i].legal
            spot = np.clip(xy + 0.75 * self.body[i] * unit_vector(base), [x0, y0], [x1, y1])
            ids.append(self._hand(i, spot))
        return ids

    def _nearest(self, xy, k):
        d = [float(np.hypot(*(f.pose()[0] - xy))) for f in self.fish]
        return [int(i) for i in np.argsort(d, kind="stable")[:k]]

    def _hand(self, i, xy):
        self.goals.append({"xy": xy, "fish": i, "given": self.t, "reached": None})
        self._user[i].append(len(self.goals) - 1)
        if self._chasing[i] is None:  # a wanderer leaves its target for the goal at once
            self._retarget(i)
        return len(self.goals) - 1

    def _retarget(self, i):
        f = self.fish[i]
        if self._user[i]:
            g = self._chasing[i] = self._user[i].popleft()
            f.set_goals([self.goals[g]["xy"]])
            return
        self._chasing[i] = None
        here = f.pose()[0]
        target = self.wanders[i].target(here, far=2 * self.body[i])
        f.set_goals([target])
        self._deadline[i] = self.t + 25 + self.wander_budget * np.hypot(*(target - here)) / max(f.speed, 1e-6)

    # ---- one frame ---------------------------------------------------------------------
    def _priority(self, i):
        return (self._chasing[i] is not None, -i)

    def _avoider(self, i):
        """What fish ``i``'s searches keep clear of: the other fish's predicted capsules, frame by frame over
        the look-ahead, by ``margin``."""
        f, others = self.fish[i], np.arange(len(self.fish)) != i
        f.search.stride = 1  # every frame of a candidate is checked: near another fish, frames between count
        slack = self.margin

        def clear(frames, pos, heading, node):
            out = np.ones(frames.shape, bool)
            sel = (frames >= 1) & (frames <= self.lookahead)
            if sel.any():
                k = frames[sel] - 1
                g = capsule_gaps(pos[sel][None], heading[sel][None], f.video_capsules[node[sel]][None],
                                 self._P[others][:, k], self._H[others][:, k], self._C[others][:, k])
                out[sel] = np.all(g >= self._need(i, slack)[:, None], axis=0)
            return out

        return clear

    def _predict(self):
        """Every fish's next ``lookahead`` frames (planning now where a plan ran out, clear of the others)."""
        n = self.lookahead
        if self._P is None:
            poses = [f.pose() for f in self.fish]
            self._P = np.stack([np.repeat(p[0][None], n, 0) for p in poses])
            self._H = np.stack([np.full(n, p[1]) for p in poses])
            self._C = np.stack([np.repeat(p[2][None], n, 0) for p in poses])
        else:  # last frame's predictions, one frame on, until each fish's own is made
            for a in (self._P, self._H, self._C):
                a[:, :-1] = a[:, 1:]
        for i, f in enumerate(self.fish):
            self._P[i], self._H[i], self._C[i] = _pad(*f.ahead(n), f.pose(), n, f.speed)

    def _need(self, i, want):
        """Clearance fish ``i`` must keep from each other fish: ``want``, or where they are nearer than the
        margin already, no nearer than now (so a fish that is too close may still move away)."""
        others = np.arange(len(self.fish)) != i
        xy, h, c = self.fish[i].pose()
        now = np.array([capsule_gaps(xy, h, c, *self.fish[j].pose()) for j in np.flatnonzero(others)])
        return np.where(now >= self.margin, want, now - 1e-6)

    def _clear_of_others(self, y, p, h, c):
        others = np.arange(len(self.fish)) != y
        g = capsule_gaps(p[None], h[None], c[None], self._P[others], self._H[others], self._C[others])
        return bool(np.all(g >= self._need(y, self.margin)[:, None]))

    def step(self):
        """Play one frame of every fish; returns their rows (``TANK_COLUMNS``; ``goal`` is the id of the
        goal being chased, -1 while wandering)."""
        self._predict()
        if not self.steer:
            return self._play()
        P, H, C = self._P, self._H, self._C
        gaps = capsule_gaps(P[:, None], H[:, None], C[:, None], P[None], H[None], C[None])
        gaps[np.arange(len(P)), np.arange(len(P))] = np.inf
        close = gaps.min(axis=2) < self.margin
        pairs = sorted(zip(*np.nonzero(np.triu(close, 1))), key=lambda ij: int(np.argmax(gaps[ij] < self.margin)))
        for i, j in pairs:
            i, j = int(i), int(j)
            if capsule_gaps(P[i], H[i], C[i], P[j], H[j], C[j]).min() >= self.margin:
                continue  # an earlier detour cleared it
            if not any(self._detour(y) for y in sorted((i, j), key=self._priority) if self.t >= self._retry[y]):
                self.unresolved += 1
        return self._play()

    def _play(self):
        rows = []
        for i, f in enumerate(self.fish):
            if f.steer is not None and (self.t >= self._steer_until[i] or f._mode != "nn"):
                f.steer = None
            row = f.next_frame()
            row["fish"], row["goal"] = i, -1 if self._chasing[i] is None else self._chasing[i]
            rows.append(row)
            if f.done:
                if self._chasing[i] is not None:
                    self.goals[self._chasing[i]]["reached"] = self.t
                self._retarget(i)
            elif self._chasing[i] is None and self.t >= self._deadline[i]:
                self._retarget(i)
        self.t += 1
        return rows

    def _detour(self, y):
        """Adopt for fish ``y`` a plan clear of every other fish over the look-ahead: toward its target if one
        serves, else anywhere legal (updating its prediction); False when none does."""
        f, n = self.fish[y], self.lookahead
        if f._mode == "nn":  # steer away from the nearest fish for a look-ahead
            here = f.pose()[0]
            near = min((j for j in range(len(self.fish)) if j != y),
                       key=lambda j: np.hypot(*(self.fish[j].pose()[0] - here)))
            away = here - self.fish[near].pose()[0]
            x0, y0, x1, y1 = f.legal
            f.steer = np.clip(here + 2 * self.body[y] * away / max(np.hypot(*away), 1e-9), [x0, y0], [x1, y1])
            self._steer_until[y] = self.t + n
            return True
        avoid = self._avoider(y)
        self._retry[y] = self.t + self.RETRY
        for goal in (f.goal(), None):
            prop = f.propose(goal, self.detour_frames, avoid)
            if prop is None:
                continue
            nodes, *walked = prop
            p, h, c = _pad(*walked, f.pose(), n, f.speed)
            if self._clear_of_others(y, p, h, c):
                f.adopt(nodes)
                self._P[y], self._H[y], self._C[y] = p, h, c
                self.detours += 1
                self._retry[y] = self.t
                return True
            if goal is None:
                break
        return False

    def run(self, frames, events=()):
        """Play ``frames`` frames; ``events`` are ``(frame, "goal" | "all" | "feed", (x, y), k)`` handed out
        at the start of their frame. Returns the play table (``TANK_COLUMNS``), frame by frame, fish by fish."""
        todo = sorted(events, key=lambda e: e[0])
        rows = []
        for _ in range(int(frames)):
            while todo and todo[0][0] <= self.t:
                _, kind, xy, k = todo.pop(0)
                if kind == "feed":
                    self.feed(xy, int(k))
                else:
                    self.give(xy, to="all" if kind == "all" else "nearest")
            rows.extend(self.step())
        return {c: np.array([r[c] for r in rows]) for c in TANK_COLUMNS}
