"""Many fish in one tank: one frozen play index per source, one planner cursor per fish, kept apart by steering.

Each fish is a :class:`Swimmer`, a :class:`~fishflow.core.planner.HybridPlanner` over the
:class:`~fishflow.core.planner.PlayIndex` of its source (built once and shared by every fish of that source,
with its searches), with its own start, seed and goals. A :class:`Tank` plays all of them frame by frame:

- **Wandering.** A fish with no goal of its own swims to targets drawn from where the source fish was
  (:class:`Wander`: the source's positions, mapped from the source's frame onto the tank), so over time its
  occupancy of the tank follows the source's; its paces are the source's own (each plan swims at the mean
  speed of a random window of the source, as a single fish does).
- **Goals.** A goal handed to the tank goes to the nearest fish (or to all); a feed draws the k nearest fish
  to places around a point. A fish chases its goals in turn, then wanders again.
- **No overlaps, by steering.** Each fish's body is a chain of discs fitted to its sprites
  (:func:`~fishflow.core.bodies.body_discs`: every pixel of its mask lies inside them). Every frame the tank
  knows ``lookahead`` frames of every fish's committed plan and checks all pairs at once (discs, and centroids
  at least half a body length apart). A plan is made clear of the others' known frames (a candidate that meets
  one is left out of the search); where two fish's ways still meet, the one that yields (a wanderer before a
  fish with a goal, a fish in video mode before one in the network mode, then the later fish) re-plans from
  where it is: toward its target if a clear way serves, else a short detour anywhere clear, else, when the
  meeting is near, the way that stays clear longest; a fish in the network mode steers at the clearest
  direction. Every new plan starts from the frame playing, so nothing jumps.

Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px; headings in degrees counter-clockwise
on screen.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from .bodies import body_discs, body_gaps, disc_centres, disc_gaps, overlap_frames
from .geometry import angle_diff, screen_angle, unit_vector
from .planner import PLAY_COLUMNS
from .swimmer import Swimmer, pad

__all__ = ["Swimmer", "Tank", "Wander", "place", "body_discs", "body_gaps", "overlap_frames", "TANK_COLUMNS"]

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
        u = np.clip((x[keep] - sx0) / max(sx1 - sx0, 1e-9), 0, 1)
        v = np.clip((y[keep] - sy0) / max(sy1 - sy0, 1e-9), 0, 1)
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


def slack(xy_a, heading_a, body_a, xy_b, heading_b, body_b, half, margin):
    """How much room (px) two fish have beyond ``margin``: the least of their bodies' clearance and of their
    centroids' distance beyond ``half`` (half the larger body length); negative where they are too close.
    Everything broadcasts as for :func:`~fishflow.core.bodies.body_gaps`."""
    d = np.hypot(*np.moveaxis(np.asarray(xy_a, float) - np.asarray(xy_b, float), -1, 0))
    return np.minimum(body_gaps(xy_a, heading_a, body_a, xy_b, heading_b, body_b), d - half) - margin


def place(fish, wanders, rng, *, clearance, lookahead=8, draws=300):
    """Reset each fish at a start of its own, as far from the fish placed before it as a few hundred draws
    find: a random row of its play graph (turned to a random heading where transitions may rotate) at a
    position drawn from its source's occupancy, scored by its room (:func:`slack` beyond ``clearance``) from
    the others over ``lookahead`` frames of swimming straight on. Raises ValueError when the best draw has no
    room (the tank is too small for the fish)."""
    placed = []
    for i, f in enumerate(fish):
        names = f.ix.names or f.ix.db_names
        x0, y0, x1, y1 = f.legal
        best, best_room = None, -np.inf
        for _ in range(draws):
            node = names[int(rng.integers(len(names)))]
            xy = np.clip(wanders[i].points[int(rng.integers(len(wanders[i].points)))], [x0, y0], [x1, y1])
            heading = float(rng.uniform(0, 360)) if f.ix.rotation else None
            f.reset(node, xy, heading_deg=heading)
            path = _straight(f.pose(), lookahead, f.speed)
            room = min((slack(*path, *other, max(f.body_length, length) / 2, clearance).min()
                        for other, length in placed), default=np.inf)
            if room > best_room:
                best, best_room = (node, xy, heading, path), room
            if not placed:
                break
        if best_room < 0:
            raise ValueError(f"no place for fish {i + 1} of {len(fish)} with {clearance:.0f} px of room from the "
                             f"others (the best of {draws} draws lacks {-best_room:.0f} px): fewer or smaller fish fit")
        node, xy, heading, path = best
        f.reset(node, xy, heading_deg=heading)
        placed.append((path, f.body_length))


def _straight(pose, n, speed):
    """The pose and ``n`` frames of swimming straight on from it: positions, headings, bodies."""
    xy, h, body = pose
    p, hh, b = pad(np.zeros((0, 2)), np.zeros(0), np.zeros((0, *body.shape)), pose, n, speed)
    return np.vstack([xy[None], p]), np.append(h, hh), np.concatenate([body[None], b])




class Tank:
    """N fish played together, chasing goals handed to them, wandering otherwise, kept apart by steering.

    Parameters
    ----------
    fish : list of Swimmer
        Placed at their starts (:func:`place`).
    wanders : list of Wander
        One per fish (fish of one source may share one).
    body_lengths : ndarray of shape (N,)
        Each fish's own body length, px: a goal is reached within it, centroids keep half of it apart.
    lookahead : int
        Frames of every fish's plan known and checked each frame.
    margin : float
        Room (px) kept beyond touching: between the bodies of two fish, and beyond half a body length
        between their centroids.
    detour_frames : int, optional
        Most frames of a detour anywhere clear (default ``2 * lookahead``).
    wander_budget : float
        A wander target not reached after this many times its distance / speed frames (plus a second or so)
        is given up for another.
    steer : bool
        Keep the fish apart (False: each plays as if alone; for comparison).

    Attributes
    ----------
    t : int
        Frames played.
    goals : list of dict
        Every goal handed out: ``xy``, ``fish``, ``given`` (frame), ``reached`` (frame, or None).
    detours, unresolved : int
        Plans re-made to keep clear, and frames on which a pair of fish whose ways meet found no clear way
        (they try again on the next frames, as the meeting comes nearer).

    Notes
    -----
    The tank is stepped frame by frame (:meth:`step`) and goals may be handed to it between any two steps
    (:meth:`give`, :meth:`feed`), as a live player does; :meth:`run` does both from a list of events.
    """

    RETRY = 4  # frames before a fish that found no clear way searches again, unless the meeting is near
    URGENT = 6  # a meeting this many frames ahead (or nearer) is worked on every frame
    UNSURE = 0.15  # widening of a body per frame ahead that no plan knows, in its speed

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
        self._half = np.maximum.outer(self.body, self.body) / 2
        self._reach = np.array([f.reach for f in self.fish])
        self._pairs = np.triu_indices(n, 1)
        self._others = [np.flatnonzero(np.arange(n) != i) for i in range(n)]
        self._need = np.zeros((n, n))
        self._P = None
        self._steer_until = np.zeros(n)
        self._retry = np.zeros(n)
        self.steer = bool(steer)
        for i, f in enumerate(self.fish):
            f.search.avoid = self._avoider(i) if self.steer else None
            f.nn_clear = self._nn_clearer(i) if self.steer else None
            f.search.dense = self.lookahead
            f.detour = self.detour_frames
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
            base = float(screen_angle(*(here - xy))) + 360.0 * j / max(len(who), 1)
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

    # ---- what every fish will do -------------------------------------------------------
    def _blocked(self, i, k, p, h, body):
        """Which of fish ``i``'s candidate frames (``k`` frames ahead less one, at positions ``p`` (M, 2),
        headings ``h`` (M,) with bodies ``body`` (M, discs, 3)) have less room from another fish's known frame
        than they need: ``margin``, or, from a fish already nearer, no less than now."""
        others = self._others[i]
        need = self._need[i, others][:, None]
        d = np.hypot(*np.moveaxis(p[None] - self._P[others][:, k], -1, 0))  # (others, candidates)
        bad = d - self._half[i, others][:, None] - self.margin < need
        o, m = np.nonzero(~bad & (d < self.fish[i].reach + self._reach[others][:, None] + self.margin))
        if len(o):  # only bodies within reach of each other are measured disc by disc
            g = disc_gaps(disc_centres(p[m], h[m], body[m]), body[m][..., 2], self._W[others[o], k[m]],
                          self._R[others[o], k[m]])
            hit = g - self.margin < need[o, 0]
            bad[o[hit], m[hit]] = True
        return bad.any(axis=0)

    def _avoider(self, i):
        """What fish ``i``'s video searches keep clear of (:meth:`_blocked`) over the look-ahead."""
        f = self.fish[i]

        def clear(frames, pos, heading, node):
            out = np.ones(frames.shape, bool)
            sel = (frames >= 1) & (frames <= self.lookahead)
            if sel.any() and len(self._others[i]):
                out[sel] = ~self._blocked(i, frames[sel] - 1, pos[sel], heading[sel], f.video_bodies[node[sel]])
            return out

        return clear

    def _nn_clearer(self, i):
        """Where fish ``i``'s moves in the network mode keep clear (:meth:`_blocked`), with the body it shows
        now; beyond the look-ahead, the last known frames stand."""
        f = self.fish[i]

        def clear(x, y, heading, frames):
            x, y, heading, frames = np.broadcast_arrays(x, y, heading, frames)
            if not len(self._others[i]):
                return np.ones(x.shape, bool)
            k = np.clip(frames.ravel().astype(np.int64) - 1, 0, self.lookahead - 1)
            body = np.broadcast_to(f.pose()[2], (k.size, *f.pose()[2].shape))
            p = np.column_stack([x.ravel(), y.ravel()])
            return ~self._blocked(i, k, p, heading.ravel().astype(float), body).reshape(x.shape)

        return clear

    def _predict_one(self, i):
        """Fish ``i``'s known frames: its plan, carried on where it is short; in the network mode, its expected
        way (:meth:`Swimmer.guess`), its body widened with every frame ahead by ``UNSURE`` of its speed, as the
        network's way is not known."""
        f, L = self.fish[i], self.lookahead
        p, h, b = f.ahead(L)
        known = len(p)
        if known < L and (f._mode == "nn" or f._pending is not None):
            xy, hh = f.guess(L)
            p, h = xy, hh
            b = np.repeat(f.pose()[2][None], L, axis=0)
            known = 0
        p, h, b = pad(p, h, b, f.pose(), L, f.speed)
        r = b[..., 2] + np.maximum(np.arange(1, L + 1) - known, 0)[:, None] * self.UNSURE * f.speed
        self._P[i], self._H[i], self._W[i], self._R[i] = p, h, disc_centres(p, h, b), r

    def _predict(self):
        """Every fish's next ``lookahead`` frames (planning now where a plan ran out, clear of the others)."""
        n, L = len(self.fish), self.lookahead
        k = self.fish[0].video_bodies.shape[1] if n else 1
        if self._P is None:
            self._P, self._H = np.zeros((n, L, 2)), np.zeros((n, L))
            self._W, self._R = np.zeros((n, L, k, 2)), np.zeros((n, L, k))
            for i, f in enumerate(self.fish):
                xy, h, b = f.pose()
                self._P[i], self._H[i], self._W[i], self._R[i] = xy, h, disc_centres(xy, h, b), b[:, 2]
        else:  # last frame's predictions, one frame on, until each fish's own is made
            for a in (self._P, self._H, self._W, self._R):
                a[:, :-1] = a[:, 1:]
        for i in range(n):
            self._predict_one(i)

    def _now(self):
        """Room between every two fish now (N, N; inf on the diagonal)."""
        poses = [f.pose() for f in self.fish]
        xy, h = np.array([p[0] for p in poses]), np.array([p[1] for p in poses])
        body = np.array([p[2] for p in poses])
        room = slack(xy[:, None], h[:, None], body[:, None], xy[None], h[None], body[None], self._half, self.margin)
        room[np.diag_indices(len(self.fish))] = np.inf
        return room

    def _meetings(self, a, b):
        """For pairs (a, b): the first frame ahead (1-based) in which they have less room than they need
        (0: never)."""
        d = np.hypot(*np.moveaxis(self._P[a] - self._P[b], -1, 0))
        room = np.minimum(disc_gaps(self._W[a], self._R[a], self._W[b], self._R[b]), d - self._half[a, b][:, None])
        bad = room - self.margin < self._need[a, b][:, None]
        return np.where(bad.any(axis=1), np.argmax(bad, axis=1) + 1, 0)

    # ---- one frame ---------------------------------------------------------------------
    def _priority(self, i):
        """Who gives way first: the lowest of these."""
        return (self._chasing[i] is not None, self.fish[i]._mode == "nn", -i)

    def step(self):
        """Play one frame of every fish; returns their rows (``TANK_COLUMNS``; ``goal`` is the id of the
        goal being chased, -1 while wandering)."""
        if not self.steer:
            return self._play()
        self._need = np.minimum(self._now(), 0.0) - 1e-6
        self._predict()
        a, b = self._pairs
        first = self._meetings(a, b)
        for p in np.argsort(np.where(first > 0, first, np.inf))[: int(np.count_nonzero(first))]:
            i, j = int(a[p]), int(b[p])
            when = int(self._meetings(np.array([i]), np.array([j]))[0])
            if not when:
                continue  # a plan re-made for another meeting cleared this one
            urgent = when <= self.URGENT
            order = sorted((i, j), key=self._priority)
            if not any(self._replan(y) for y in order if urgent or self.t >= self._retry[y]):
                if not (urgent and any(self._give_way(y, when) for y in order)):
                    self.unresolved += 1
        return self._play()

    def _replan(self, y):
        """Adopt for fish ``y`` a plan clear of every other fish over the look-ahead: toward its target if one
        serves, else a detour anywhere legal (in the network mode: steer at the clearest way); False when none
        does."""
        f = self.fish[y]
        if f._mode == "nn" or f._pending is not None:
            return self._steer_nn(y)
        self._retry[y] = self.t + self.RETRY
        avoid = self._avoider(y)
        for goal, most in ((f.goal(), None), (None, self.detour_frames)):
            prop = f.propose(goal, most, avoid)
            if prop is not None:
                self._adopt(y, prop[0])
                return True
        return False

    def _give_way(self, y, when):
        """No clear way for either fish of a meeting ``when`` frames ahead: fish ``y`` takes the way that
        keeps clear longest, if that is longer than its own (the meeting is then worked on again as it
        comes nearer); in the network mode it steers. Returns whether it changed course."""
        f = self.fish[y]
        if f._mode == "nn" or f._pending is not None:
            return self._steer_nn(y)
        best = None
        for goal in (f.goal(), None):
            prop = f.propose(goal, self.detour_frames if goal is None else None, self._avoider(y), soft=True)
            if prop is not None and prop[-1] >= when and (best is None or prop[-1] > best[-1]):
                best = prop
        if best is None:  # the network steers it clear move by move
            return f.to_network()
        self._adopt(y, best[0])
        return True

    def _adopt(self, y, nodes):
        self.fish[y].adopt(nodes)
        self._predict_one(y)
        self._retry[y] = self.t
        self.detours += 1

    def _steer_nn(self, y):
        """Steer fish ``y`` (in the network mode) for half a look-ahead at the direction whose straight way keeps
        clear of the others longest; among those, the one with the most room over the next few frames, then the
        nearest to its goal's. Returns whether that way keeps clear over the whole look-ahead."""
        f, L = self.fish[y], self.lookahead
        xy, h, body = f.pose()
        goal = f.goal()
        toward = h if goal is None else float(screen_angle(*(goal - xy)))
        dirs = toward + np.arange(0, 360, 22.5)
        others = self._others[y]
        p = xy + np.arange(1, L + 1)[None, :, None] * f.speed * unit_vector(dirs)[:, None, :]  # (dirs, L, 2)
        x0, y0, x1, y1 = f.legal
        inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        room = self._room_along(y, p, np.broadcast_to(dirs[:, None], p.shape[:2]), body, others)
        room = room - self._need[y, others][None, :, None]
        bad = (room < 0).any(axis=1) | ~inside
        clear_for = np.where(bad.any(axis=1), np.argmax(bad, axis=1), L)
        soon = np.where(inside[:, : self.URGENT], room[..., : self.URGENT].min(axis=1), -np.inf).min(axis=1)
        best = np.lexsort((np.abs(angle_diff(dirs, toward)), -soon, -clear_for))[0]
        f.steer = np.clip(xy + 2 * self.body[y] * unit_vector(dirs[best]), [x0, y0], [x1, y1])
        self._steer_until[y] = self.t + L // 2
        return bool(clear_for[best] == L)

    def _room_along(self, y, p, heading, body, others):
        """Room (dirs, others, L) between fish ``y`` swimming ways ``p`` (dirs, L, 2) at ``heading`` with its
        ``body`` and the others' known frames."""
        c = disc_centres(p, heading, body)  # (dirs, L, k, 2)
        g = disc_gaps(c[:, None], body[..., 2], self._W[others][None], self._R[others][None])
        d = np.hypot(*np.moveaxis(p[:, None] - self._P[others][None], -1, 0))
        return np.minimum(g, d - self._half[y, others][None, :, None]) - self.margin

    def _play(self):
        rows = []
        for i, f in enumerate(self.fish):
            if f.steer is not None and (self.t >= self._steer_until[i] or f._mode != "nn"):
                f.steer = None
            row = f.next_frame()
            row["fish"], row["goal"] = i, -1 if self._chasing[i] is None else self._chasing[i]
            if self._P is not None:  # the fish after it see where it is now
                xy, h, body = f.pose()
                self._P[i, 0], self._H[i, 0], self._W[i, 0], self._R[i, 0] = xy, h, disc_centres(xy, h, body), body[:, 2]
            rows.append(row)
            if f.done:
                if self._chasing[i] is not None:
                    self.goals[self._chasing[i]]["reached"] = self.t
                self._retarget(i)
            elif self._chasing[i] is None and self.t >= self._deadline[i]:
                self._retarget(i)
        self.t += 1
        return rows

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
