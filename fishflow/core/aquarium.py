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
  one is left out of the search); where two fish's ways still meet, a fish in video mode yields (a wanderer
  before a fish with a goal, then the later fish) and re-plans from where it is: toward its target if a clear
  way serves, else a short detour anywhere clear, else, when the meeting is near, the way that stays clear
  longest. A fish in the network mode steers every frame at its goal pushed away from the fish it would come
  near and from the walls (:func:`~fishflow.core.crowd.steer_point`), so it turns away a body length before
  a meeting rather than at it, where a fish that cannot swim backwards is pinned; a move that would still come
  too near is replaced by a stride round the other fish, a turn about its head or tail, a slow drift, or a
  turn on the spot (:func:`~fishflow.core.nnroom.clear_frame`). A fish in video mode whose next frame would touch holds it, and
  after a few frames leaves for the network mode where it is or a stride on. Every new plan starts from the
  frame playing, so nothing jumps.

Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px; headings in degrees counter-clockwise
on screen.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from .bodies import body_discs, body_gaps, overlap_frames, slack
from .geometry import angle_diff, screen_angle, unit_vector
from .planner import PLAY_COLUMNS, turn_vectors
from .realism import rest_limits, slow_runs
from .crowd import Crowd
from .swimmer import Swimmer, pad

__all__ = ["Rests", "Swimmer", "Tank", "Wander", "rest_bouts_of", "place", "map_onto", "source_box", "slack", "body_discs", "body_gaps", "overlap_frames", "TANK_COLUMNS"]

TANK_COLUMNS = ("fish", *PLAY_COLUMNS)


def source_box(x, y):
    """``(x0, y0, x1, y1)``: the range of a source's finite positions, the box :class:`Wander` maps onto a
    tank."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y)
    return float(x[keep].min()), float(y[keep].min()), float(x[keep].max()), float(y[keep].max())


def map_onto(x, y, source_box, tank_box):
    """Positions ``(n, 2)``: ``x, y`` mapped linearly from ``source_box`` onto ``tank_box``, clipped to it.

    >>> map_onto([0.0, 10.0], [0.0, 5.0], (0, 0, 10, 10), (100, 100, 200, 300)).tolist()
    [[100.0, 100.0], [200.0, 200.0]]
    """
    sx0, sy0, sx1, sy1 = source_box
    tx0, ty0, tx1, ty1 = tank_box
    u = np.clip((np.asarray(x, float) - sx0) / max(sx1 - sx0, 1e-9), 0, 1)
    v = np.clip((np.asarray(y, float) - sy0) / max(sy1 - sy0, 1e-9), 0, 1)
    return np.column_stack([tx0 + u * (tx1 - tx0), ty0 + v * (ty1 - ty0)])


class Wander:
    """Targets of a fish with no goal, drawn from where the source fish was.

    Parameters
    ----------
    x, y : ndarray
        Source positions (px, the source's frame) of the frames the fish was measured in.
    source_box, tank_box : (x0, y0, x1, y1)
        The source's legal area and the tank's: a source position is mapped from one onto the other.
    rng : numpy.random.Generator
    frames : ndarray, optional
        The source frame of each position (default: none known); :func:`place` starts a fish on one.
    """

    def __init__(self, x, y, source_box, tank_box, rng, frames=None):
        x, y = np.asarray(x, float), np.asarray(y, float)
        keep = np.isfinite(x) & np.isfinite(y)
        self.frames = None if frames is None else np.asarray(frames, np.int64)[keep]
        self.points = map_onto(x[keep], y[keep], source_box, tank_box)
        tx0, ty0, tx1, ty1 = tank_box
        if not len(self.points):
            self.points = np.array([[(tx0 + tx1) / 2, (ty0 + ty1) / 2]])
        self.rng = rng

    def target(self, xy, far, crowd=None, around=None, tries=12):
        """A source position (mapped into the tank) at least ``far`` px from ``xy`` (where one is drawn within a
        few tries): a fish wanders to places worth a swim.

        With ``crowd`` (k, 2), of ``tries`` such draws the one farthest from its nearest point of the crowd
        (where the other fish are and are going), so the fish spread over the tank as the source fish did,
        without all crossing one spot; with ``around`` (a point), the draws that lie 30 to 150 degrees on
        counter-clockwise around it come first: fish that all go round one way meet side by side, seldom
        head on."""
        best, key = None, None
        for _ in range(tries):
            p = self.points[self.rng.integers(len(self.points))]
            if np.hypot(*(p - xy)) < far:
                continue
            on = True
            if around is not None:
                turn = float(angle_diff(screen_angle(*(p - around)), screen_angle(*(xy - around))))
                on = 30.0 <= turn <= 150.0
            r = np.inf if crowd is None or not len(crowd) else float(np.hypot(*(np.asarray(crowd) - p).T).min())
            if key is None or (on, r) > key:
                best, key = p, (on, r)
            if crowd is None and around is None:
                break
        return (p if best is None else best).copy()


def rest_bouts_of(steps, fps):
    """The source fish's bouts of rest among the network mode's steps (``nnplay.motion_snippets``): runs of
    steps slower than :func:`~fishflow.core.realism.rest_limits` has it within one run of steps (as
    :func:`fishflow.core.realism.rest` counts them), and the swims between them. Returns ``(starts, lengths,
    swims, slow, share)``: step indices and frames; none where the source never rests; the speed under which a
    step counts as rest (px/frame) and the share of the steps under it.

    >>> steps = {"speed": np.r_[[3.0] * 10, [0.1] * 8, [3.0] * 20, [0.2] * 6], "left": np.arange(44, 0, -1)}
    >>> starts, lengths, swims, slow, share = rest_bouts_of(steps, 25.0)
    >>> starts.tolist(), lengths.tolist(), swims.tolist(), slow, round(share, 3)
    ([10, 38], [8, 6], [20], 0.75, 0.318)
    """
    speed = np.asarray(steps["speed"], float)
    slow, need = rest_limits(speed, fps)
    starts, lengths = slow_runs(speed, slow, need, ends=np.asarray(steps["left"]) == 1)
    swims = starts[1:] - (starts[:-1] + lengths[:-1])
    if len(starts) and not len(swims):
        swims = np.array([len(speed) - int(lengths.sum())], np.int64)
    return starts, lengths, swims, slow, float(np.mean(speed < slow)) if len(speed) else 0.0


class Rests:
    """When a wandering fish rests, and how long: the source's swims and bouts of rest (:func:`rest_bouts_of`)
    drawn in turn, a swim's frames counted while the fish wanders; at a swim's end the fish rests only while it
    has been slow in a smaller share of its frames than the source was (it slows by itself too, in the source's
    own snippets and video, and where the others hem it in), so that over time it rests as much (:meth:`tick`).
    ``bouts`` must hold one bout at least (a source that never rests gives its fish no ``Rests``)."""

    def __init__(self, bouts, rng):
        self.starts, self.lengths, self.swims, self.slow, self.share = bouts
        if not len(self.starts):
            raise ValueError("Rests: the source has no bout of rest")
        self.rng = rng
        # the first swim is part of one drawn, so that the fish of a tank do not rest in step
        self.left = int(self.rng.integers(1, self._swim() + 1))
        self.frames = self.slow_frames = 0
        self._at = None

    def _swim(self):
        return max(int(self.swims[self.rng.integers(len(self.swims))]), 1)

    def tick(self, fish, entry, wandering):
        """Count ``fish``'s frame just played; where a wanderer's swim ends, it rests, playing a bout of the
        source's steps in the network mode (:meth:`Swimmer.rest`). A fish in video mode leaves for it by
        ``entry()`` (:meth:`Crowd.clear_entry`), or, where no way in is clear of the others, tries again next
        frame."""
        xy = fish.pose()[0]
        if self._at is not None:
            self.frames += 1
            self.slow_frames += bool(np.hypot(*(xy - self._at)) < self.slow)
        self._at = xy
        if not wandering or fish.resting:
            return
        self.left -= 1
        if self.left > 0:
            return
        if self.slow_frames >= self.share * self.frames:  # slow enough of late without a rest: swim on
            self.left = self._swim()
            return
        if fish._mode == "video":
            way = entry() if fish._pending is None else None
            if way is None:
                self.left = 1
                return
            fish.to_network(*way)
        j = int(self.rng.integers(len(self.starts)))
        fish.rest(int(self.starts[j]), int(self.lengths[j]))
        self.left = self._swim()


def place(fish, wanders, rng, *, clearance, lookahead=8, draws=300):
    """Reset each fish at a start of its own, as far from the fish placed before it as a few hundred draws
    find: a source frame where the fish was (its wander's), at its place mapped into the tank and its own
    heading, so that its way on is one the source swam from there (with no frames known: a random row of
    its play graph, turned to a random heading where transitions may rotate, at a position drawn from its
    wander's), scored by its room (:func:`slack` beyond ``clearance``) from the others over ``lookahead``
    frames of swimming straight on. Raises ValueError when the best draw has no room (the tank is too small
    for the fish)."""
    placed = []
    for i, f in enumerate(fish):
        names = f.ix.names or f.ix.db_names
        x0, y0, x1, y1 = f.legal
        w = wanders[i]
        tried = []
        for _ in range(draws if placed else 1):
            k = int(rng.integers(len(w.points)))
            xy = np.clip(w.points[k], [x0, y0], [x1, y1])
            node, heading = (f"v:{int(w.frames[k])}", None) if w.frames is not None else (None, None)
            if node not in f.ix.vid:
                node = names[int(rng.integers(len(names)))]
                heading = float(rng.uniform(0, 360)) if f.ix.rotation else None
            f.reset(node, xy, heading_deg=heading)
            tried.append((node, xy, heading, _straight(f.pose(), lookahead, f.speed)))
        rooms = np.full(len(tried), np.inf)
        if placed:  # every draw against every fish placed before, at once
            P, H, B = (np.stack([p[k] for p, _ in placed])[None] for k in range(3))
            half = np.maximum(f.body_length, np.array([length for _, length in placed]))[None, :, None] / 2
            p, h, b = (np.stack([t[3][k] for t in tried])[:, None] for k in range(3))
            rooms = slack(p, h, b, P, H, B, half, clearance).min(axis=(1, 2))
        best, best_room = tried[int(np.argmax(rooms))], float(rooms.max())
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
    wander_budget : float
        A wander target not reached after this many times its distance / speed frames (plus a second or so)
        is given up for another.
    steer : bool
        Keep the fish apart (False: each plays as if alone, for comparison).
    rests : list of Rests or None, optional
        One per fish: when it rests while it wanders (None: never).

    Attributes
    ----------
    t : int
        Frames played.
    goals : list of dict
        Every goal handed out: ``xy``, ``fish``, ``given`` (frame), ``reached`` (frame, or None).
    detours, unresolved, holds : int
        Plans re-made to keep clear; meetings of two fish's ways for which no clear way was found (they try
        again later); frames a fish in video mode held its frame, as the next would have touched another.

    Notes
    -----
    The tank is stepped frame by frame (:meth:`step`) and goals may be handed to it between any two steps
    (:meth:`give`, :meth:`feed`), as a live player does; :meth:`run` does both from a list of events.
    """

    RETRY = 4  # frames before a fish that found no clear way searches again (a fish held clear meanwhile)
    HOLD = 2  # frames a fish in video mode holds its frame before it leaves for the network mode
    STUCK = 3  # frames a wanderer stands held up before it picks another target
    STUCK_AGAIN = 25  # and while it stands, every this many frames after (the way to the last one stays shut)
    SEARCHES = 2  # most searches a frame spends on meetings: the nearest meetings first, the others wait

    def __init__(self, fish, wanders, body_lengths, *, lookahead=25, margin=2.0, wander_budget=3.0,
                 steer=True, rests=None):
        self.fish, self.wanders = list(fish), list(wanders)
        self.rests = list(rests) if rests is not None else [None] * len(self.fish)
        self.body = np.asarray(body_lengths, float)
        self.lookahead, self.margin = int(lookahead), float(margin)
        self.wander_budget = float(wander_budget)
        n = len(self.fish)
        self.t, self.goals, self.detours, self.unresolved, self.holds = 0, [], 0, 0, 0
        self._user = [deque() for _ in range(n)]
        self._chasing = [None] * n
        self._deadline = np.zeros(n)
        self.crowd = Crowd(self.fish, self.body, self.lookahead, self.margin)
        self._pairs = np.triu_indices(n, 1)
        self._retry, self._held = np.zeros(n), np.zeros(n, np.int64)
        self.steer = bool(steer)
        for i, f in enumerate(self.fish):
            f.search.avoid = self.crowd.avoider(i) if self.steer else None
            f.nn_clear = self.crowd.nn_clearer(i) if self.steer else None
            f.shown_clear = (lambda xy, h, body, i=i: not self.crowd.blocked_now(i, xy, h, body)) if self.steer else None
            f.search.dense = self.lookahead
            # a fish in the network mode looks for a way back to the video less often (each look is a search)
            f.check_every, f.max_gateways = max(f.check_every, self.RETRY), min(f.max_gateways, 2)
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
        self.fish[i].rest(None, 0)  # a fish handed a goal leaves at once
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
        crowd = [g for j, o in enumerate(self.fish) if j != i for g in (o.pose()[0], o.goal()) if g is not None]
        target = self.wanders[i].target(here, far=2 * self.body[i], crowd=crowd, around=f.search.centre())
        f.set_goals([target])
        self._deadline[i] = self.t + 25 + self.wander_budget * np.hypot(*(target - here)) / max(f.speed, 1e-6)

    # ---- one frame ---------------------------------------------------------------------
    def _priority(self, i):
        """Who gives way first: the lowest of these."""
        return (self._chasing[i] is not None, -i)

    def step(self):
        """Play one frame of every fish; returns their rows (``TANK_COLUMNS``; ``goal`` is the id of the
        goal being chased, -1 while wandering)."""
        if not self.steer:
            return self._play()
        self.crowd.set_needs()
        self.crowd.predict()
        a, b = self._pairs
        first = self.crowd.meetings(a, b)
        budget = self.SEARCHES
        for p in np.argsort(np.where(first > 0, first, np.inf))[: int(np.count_nonzero(first))]:
            i, j = int(a[p]), int(b[p])
            when = int(self.crowd.meetings(np.array([i]), np.array([j]))[0])
            if not when:
                continue  # a plan re-made for another meeting cleared this one
            done = False
            for y in sorted((i, j), key=self._priority):
                if done or self.t < self._retry[y]:
                    continue
                if self.fish[y]._mode == "nn" or self.fish[y]._pending is not None:
                    continue  # it steers away by itself (:meth:`Crowd.steer`), every frame
                if budget > 0:
                    budget -= 1
                    done = self._replan(y, when)
            self.unresolved += not done
        return self._play()

    def _replan(self, y, when):
        """Fish ``y`` (in video mode) takes the plan toward its target that keeps clear of the others longest, if
        it keeps clear longer than its own (``when`` frames). Returns whether the new plan keeps clear over the
        whole look-ahead."""
        f = self.fish[y]
        self._retry[y] = self.t + self.RETRY
        best = f.propose(f.goal(), None, self.crowd.avoider(y), soft=True)
        if best is None or best[-1] < when:
            return False
        self._adopt(y, best[0])
        return bool(np.isinf(best[-1]))

    def _unblock(self, i):
        """Fish ``i`` (in video mode, held up) takes the plan toward its target, or else anywhere legal, that
        keeps clear of the others longest, if its first frame is clear where they are now. Returns the next
        frame (as :meth:`Swimmer.peek`)."""
        f = self.fish[i]
        # first the frames the graph leads to from here (each shows the fish a little otherwise), no search
        s = f.ix.vid[f._node]
        nxt = f.ix.csr.indices[f.ix.csr.indptr[s]:f.ix.csr.indptr[s + 1]]
        if len(nxt):
            xy = f._xy + turn_vectors(f.ix.step[s], f._theta)
            heading = np.mod(f.ix.heading[nxt] + f._theta + f.ix.jump_rotation(np.full(len(nxt), s), nxt), 360.0)
            ok = ~self.crowd.blocked(i, None, np.repeat(xy[None], len(nxt), 0), heading, f.video_bodies[nxt], now=True)
            if ok.any():
                f.adopt([int(nxt[np.argmax(ok)])])
                return f.peek()
        self._retry[i] = self.t + self.RETRY
        for goal in (f.goal(), None):
            prop = f.propose(goal, self.lookahead if goal is None else None, self.crowd.avoider(i), soft=True)
            if prop is not None and not self.crowd.blocked_now(i, prop[1][0], prop[2][0], prop[3][0]):
                self._adopt(i, prop[0])
                break
        return f.peek()

    def _adopt(self, y, nodes):
        self.fish[y].adopt(nodes)
        self.crowd.predict_one(y)
        self._retry[y], self.detours = self.t, self.detours + 1

    def _play(self):
        """Every fish's next frame, fish by fish: each keeps clear of where the fish before it moved to and of
        where the fish after it are (they keep clear of it in turn). A fish in video mode whose next frame
        would not holds still and leaves the video for the network mode, which then moves it clear."""
        rows = []
        self.crowd.snapshot()
        for i, f in enumerate(self.fish):
            f.steer = self.crowd.steer(i) if self.steer and f._mode == "nn" else None
            nxt = f.peek() if self.steer and len(self.fish) > 1 else None
            blocked = nxt is not None and self.crowd.blocked_now(i, *nxt)
            if blocked and self._held[i] and self.t >= self._retry[i]:
                nxt = self._unblock(i)  # held up: a way on whose first frame is clear, if one is found
                blocked = nxt is not None and self.crowd.blocked_now(i, *nxt)
            if blocked:
                # it holds its frame; held a while, it leaves the video where the network's first frame is clear
                self._held[i] += 1
                entry = self.crowd.clear_entry(i) if self._held[i] > self.HOLD else None
                if entry is not None:
                    f.to_network(*entry)
                else:
                    f.hold()
                self.holds += 1
            else:
                self._held[i] = 0
            row = f.next_frame()
            row["fish"], row["goal"] = i, -1 if self._chasing[i] is None else self._chasing[i]
            self.crowd.moved(i)
            rows.append(row)
            if f.done:
                if self._chasing[i] is not None:
                    self.goals[self._chasing[i]]["reached"] = self.t
                self._retarget(i)
            elif self._chasing[i] is None and (self.t >= self._deadline[i] or self.crowd.still[i] % self.STUCK_AGAIN == self.STUCK):
                self._retarget(i)  # a wanderer held up by the others goes somewhere else
            if self.rests[i] is not None:
                self.rests[i].tick(f, lambda i=i: self.crowd.clear_entry(i), self._chasing[i] is None)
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
