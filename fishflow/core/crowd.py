"""The room between the fish of a tank: what every fish will do over a look-ahead, and what keeps clear.

See :mod:`fishflow.core.aquarium`. Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px;
headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import numpy as np

from .bodies import body_reach, disc_centres, disc_gaps, slack
from .geometry import orientation_bin, unit_vector
from .swimmer import pad

__all__ = ["Crowd", "steer_point"]


def steer_point(xy, heading, speed, goal, others, half, legal, reach, gain=4.0):
    """Where a fish in the network mode steers: toward ``goal`` (None: straight on), pushed away from the
    other fish it would come near and from the walls, the more the nearer and the sooner, so it turns away
    well before it meets them (a fish that turns only at contact has nowhere to go but stand still).

    Parameters
    ----------
    xy : ndarray of shape (2,)
    heading, speed : float
        The fish's heading (deg) and speed (px/frame): it is taken to swim straight on.
    goal : ndarray of shape (2,) or None
    others : ndarray of shape (m, L, 2)
        The other fish's known positions over the next ``L`` frames.
    half : ndarray of shape (m,)
        Half the larger body length of the fish and each other one: centroids keep this apart.
    legal : (x0, y0, x1, y1)
    reach : float
        Room (px, beyond ``half``; from a wall, at all) within which another fish or a wall pushes.
    gain : float
        Weight of a full push against the pull of the goal (1).

    Returns
    -------
    ndarray of shape (2,) or None
        A point ``reach`` px away the fish heads for, inside ``legal``; None when nothing pushes.

    A fish ahead, a little below the way to the goal (y down): the point lies above, away from it.

    >>> p = steer_point(np.zeros(2), 0.0, 3.0, np.array([100.0, 0.0]), np.array([[[60.0, 8.0]] * 10]),
    ...                 np.array([20.0]), (-200, -200, 200, 200), 50.0)
    >>> bool(p[1] < 0)
    True

    Nothing near: no push, no point (the fish swims at its goal).

    >>> steer_point(np.zeros(2), 0.0, 3.0, np.array([100.0, 0.0]), np.zeros((0, 10, 2)), np.zeros(0),
    ...             (-200, -200, 200, 200), 50.0) is None
    True
    """
    L = others.shape[1] if len(others) else 1
    k = np.arange(1, L + 1)
    mine = np.asarray(xy, float) + k[:, None] * speed * unit_vector(heading)  # (L, 2), straight on
    push = np.zeros(2)
    if len(others):
        rel = mine[None] - others
        d = np.maximum(np.hypot(rel[..., 0], rel[..., 1]), 1e-6)
        w = np.clip(1.0 - (d - half[:, None]) / reach, 0.0, 1.0) ** 2 * (1.0 - 0.5 * k / L)
        j, at = np.arange(len(others)), np.argmax(w, axis=1)  # each other fish's nearest, soonest approach
        push += (w[j, at][:, None] * rel[j, at] / d[j, at][:, None]).sum(axis=0)
        # a crowd pushes no harder than the nearest fish of it would: summed, the pushes of a crowd drive a
        # fish out of it, to the walls, where it is pinned
        size = np.hypot(*push)
        push *= min(1.0, float(w[j, at].max()) / max(size, 1e-12))
    x0, y0, x1, y1 = legal
    walls = np.stack([mine[:, 0] - x0, x1 - mine[:, 0], mine[:, 1] - y0, y1 - mine[:, 1]])  # (4, L)
    w = (np.clip(1.0 - walls / reach, 0.0, 1.0) ** 2 * (1.0 - 0.5 * k / L)).max(axis=1)
    # and no fish pushes it into a wall it is near: the push turns along the wall
    if push[0] < 0:
        push[0] *= 1.0 - w[0]
    elif push[0] > 0:
        push[0] *= 1.0 - w[1]
    if push[1] < 0:
        push[1] *= 1.0 - w[2]
    elif push[1] > 0:
        push[1] *= 1.0 - w[3]
    push += np.array([w[0] - w[1], w[2] - w[3]])
    if not push.any():
        return None
    to_goal = np.zeros(2) if goal is None else np.asarray(goal, float) - xy
    far = np.hypot(*to_goal)
    pull = to_goal / far if far > 1e-6 else unit_vector(heading)
    way = pull + gain * push
    norm = np.hypot(*way)
    way = way / norm if norm > 1e-6 else push / np.hypot(*push)
    return np.clip(xy + reach * way, [x0, y0], [x1, y1])


class Crowd:
    """The fish of a tank seen together: every fish's known frames over ``lookahead`` (``P`` positions
    (N, L, 2), ``W`` world disc centres (N, L, discs, 2), ``R`` radii, ``Q`` reach), where each
    is as the frame is played (``S``), and the room between every two as the frame started (``room``): plans
    keep ``margin`` of room, or no less than that; a frame played need only not touch, or come no nearer.

    Parameters
    ----------
    fish : list of Swimmer
    body_lengths : ndarray of shape (N,)
        Centroids keep half the larger body length apart.
    lookahead : int
    margin : float
    """

    UNSURE = 0.15  # widening of a body per frame ahead that no plan knows, in its speed

    def __init__(self, fish, body_lengths, lookahead, margin):
        self.fish = fish
        n = len(fish)
        body = np.asarray(body_lengths, float)
        self.lookahead, self.margin = int(lookahead), float(margin)
        self.half = np.maximum.outer(body, body) / 2
        self.others = [np.flatnonzero(np.arange(n) != i) for i in range(n)]
        self.room = np.full((n, n), np.inf)
        self.still = np.zeros(n, np.int64)  # frames each fish has not moved
        self.P = self.S = None

    def set_needs(self):
        """The room between the fish as this frame starts, which what they need of each other is measured on
        (:meth:`blocked`)."""
        self.room = self.now()

    def _need(self, a, b, keep):
        """How far below ``keep`` px the room between fish ``a`` and ``b`` (column) may fall: none, or, for two
        already nearer, down to where they are now."""
        return np.minimum(self.room[a, b] - keep, 0.0)[:, None] - 1e-6

    def snapshot(self):
        """Where every fish is as a frame starts to be played."""
        poses = [f.pose() for f in self.fish]
        self.S = (np.array([p[0] for p in poses]), np.array([disc_centres(*p) for p in poses]),
                  np.array([p[2][:, 2] for p in poses]), np.array([body_reach(p[2]) for p in poses]))

    def moved(self, i):
        """Fish ``i`` has played its frame: the fish after it see where it is now."""
        xy, h, body = self.fish[i].pose()
        self.still[i] = self.still[i] + 1 if np.array_equal(xy, self.S[0][i]) else 0
        self.S[0][i], self.S[1][i], self.S[2][i], self.S[3][i] = xy, disc_centres(xy, h, body), body[:, 2], body_reach(body)

    def blocked(self, i, k, p, h, body, *, now=False, keep=None):
        """Which of fish ``i``'s candidate frames (``k`` frames ahead less one, at positions ``p`` (M, 2),
        headings ``h`` (M,) with bodies ``body`` (M, discs, 3)) have less room from another fish's known frame
        than they need: ``keep`` px (default: ``margin`` in plans, 0 in a frame played, i.e. no touching), or,
        from a fish already nearer, no less than now. With ``now``, the others are where they are this moment of
        the frame being played (``k`` is not read).

        Between the two, a fish held at the margin may still turn and move: plans keep the margin, and a frame
        played need only not touch."""
        others = self.others[i]
        margin = (0.0 if now else self.margin) if keep is None else float(keep)
        need = self._need(i, others, margin)
        if now:
            P, W, R = self.S[0][others][:, None], self.S[1][others], self.S[2][others]
            at = lambda A, o, m: A[o]  # noqa: E731
        else:
            P, W, R = self.P[others][:, k], self.W[others], self.R[others]
            at = lambda A, o, m: A[o, k[m]]  # noqa: E731
        d = np.hypot(*np.moveaxis(p[None] - P, -1, 0))  # (others, candidates)
        bad = d - self.half[i, others][:, None] - margin < need
        reach = body_reach(body)[None] + (self.S[3][others][:, None] if now else self.Q[others][:, k])
        o, m = np.nonzero(~bad & (d < reach + margin))
        if len(o):  # only bodies within reach of each other are measured disc by disc
            g = disc_gaps(disc_centres(p[m], h[m], body[m]), body[m][..., 2], at(W, o, m), at(R, o, m))
            hit = g - margin < need[o, 0]
            bad[o[hit], m[hit]] = True
        return bad.any(axis=0)

    def blocked_now(self, i, xy, heading, body):
        """Whether fish ``i`` shown at ``xy``, ``heading`` with ``body`` has too little room from where the
        others are as this frame is played."""
        return bool(self.blocked(i, None, np.asarray(xy, float)[None], np.array([heading], float), body[None],
                                  now=True)[0])

    def avoider(self, i):
        """What fish ``i``'s video searches keep clear of (:meth:`blocked`) over the look-ahead."""
        f = self.fish[i]

        def clear(frames, pos, heading, node):
            out = np.ones(frames.shape, bool)
            sel = (frames >= 1) & (frames <= self.lookahead)
            if sel.any() and len(self.others[i]):
                out[sel] = ~self.blocked(i, frames[sel] - 1, pos[sel], heading[sel], f.video_bodies[node[sel]])
            return out

        return clear

    def nn_clearer(self, i):
        """Where fish ``i``'s moves in the network mode keep clear (:meth:`blocked`), with the body it shows
        now; beyond the look-ahead, the last known frames stand."""
        f = self.fish[i]

        def clear(x, y, heading, frames, image=None, keep=0.0):
            x, y, heading, frames = np.broadcast_arrays(x, y, heading, frames)
            if not len(self.others[i]):
                return np.ones(x.shape, bool)
            k = np.clip(frames.ravel().astype(np.int64) - 1, 0, self.lookahead - 1)
            shown = f.pose()[2][None] if image is None else f.bodies_d[np.broadcast_to(image, x.shape).ravel()]
            body = np.broadcast_to(shown, (k.size, *shown.shape[1:]))
            p, h = np.column_stack([x.ravel(), y.ravel()]), heading.ravel().astype(float)
            # the next frame against where the others are as this frame is played (the fish after it keep
            # clear of it in turn), keeping ``keep`` of the margin (1 for a snippet chosen or a move tried first;
            # less, down to 0, only not touching, where the network mode swims round a fish it met: see
            # nnroom.clear_frame); the later ones against the others' known frames, keeping the margin
            first = k == 0
            out = np.ones(k.shape, bool)
            for sel, now in ((first, True), (~first, False)):
                if sel.any():
                    out[sel] = ~self.blocked(i, k[sel], p[sel], h[sel], body[sel], now=now,
                                             keep=self.margin * (float(keep) if now else 1.0))
            return out.reshape(x.shape)

        return clear

    def predict_one(self, i):
        """Fish ``i``'s known frames: its plan, carried on where it is short; in the network mode, its expected
        way (:meth:`Swimmer.guess`), its body widened with every frame ahead by ``UNSURE`` of its speed, as the
        network's way is not known."""
        f, L = self.fish[i], self.lookahead
        p, h, b = f.ahead(L)
        known = len(p)
        if self.still[i]:  # held up: the others plan round it where it is
            p, h, b = (np.repeat(np.asarray(a)[None], L, axis=0) for a in f.pose())
            known = L
        elif known < L and (f._mode == "nn" or f._pending is not None):
            xy, hh = f.guess(L)
            p, h = xy, hh
            b = np.repeat(f.pose()[2][None], L, axis=0)
            known = 0
        p, h, b = pad(p, h, b, f.pose(), L, f.speed)
        r = b[..., 2] + np.maximum(np.arange(1, L + 1) - known, 0)[:, None] * self.UNSURE * f.speed
        self.P[i], self.W[i], self.R[i] = p, disc_centres(p, h, b), r
        self.Q[i] = body_reach(b) + (r - b[..., 2]).max(axis=-1)

    def predict(self):
        """Every fish's next ``lookahead`` frames (planning now where a plan ran out, clear of the others)."""
        n, L = len(self.fish), self.lookahead
        k = self.fish[0].video_bodies.shape[1] if n else 1
        if self.P is None:
            self.P = np.zeros((n, L, 2))
            self.W, self.R, self.Q = np.zeros((n, L, k, 2)), np.zeros((n, L, k)), np.zeros((n, L))
            for i, f in enumerate(self.fish):
                xy, h, b = f.pose()
                self.P[i], self.W[i], self.R[i] = xy, disc_centres(xy, h, b), b[:, 2]
                self.Q[i] = body_reach(b)
        else:  # last frame's predictions, one frame on, until each fish's own is made
            for a in (self.P, self.W, self.R, self.Q):
                a[:, :-1] = a[:, 1:]
        for i in range(n):
            self.predict_one(i)

    def now(self):
        """Room between every two fish now, beyond touching (N, N; inf on the diagonal)."""
        poses = [f.pose() for f in self.fish]
        xy, h = np.array([p[0] for p in poses]), np.array([p[1] for p in poses])
        body = np.array([p[2] for p in poses])
        room = slack(xy[:, None], h[:, None], body[:, None], xy[None], h[None], body[None], self.half, 0.0)
        room[np.diag_indices(len(self.fish))] = np.inf
        return room

    def meetings(self, a, b):
        """For pairs (a, b): the first frame ahead (1-based) in which they have less room than they need
        (0: never)."""
        d = np.hypot(*np.moveaxis(self.P[a] - self.P[b], -1, 0))
        room = np.minimum(disc_gaps(self.W[a], self.R[a], self.W[b], self.R[b]), d - self.half[a, b][:, None])
        bad = room - self.margin < self._need(a, b, self.margin)
        return np.where(bad.any(axis=1), np.argmax(bad, axis=1) + 1, 0)

    def steer(self, i):
        """Where fish ``i`` (in the network mode) steers now (:func:`steer_point`, within a body length of the
        others' known frames and of the walls), or None: at its goal."""
        f = self.fish[i]
        xy, h, _ = f.pose()
        o = self.others[i]
        return steer_point(xy, h, f.speed, f.goal(), self.P[o], self.half[i, o], f.legal, f.body_length)

    def clear_entry(self, i):
        """Where fish ``i`` (in video mode) may leave for the network mode, clear of the others now: ``(node, xy)``,
        a database image of its heading's bin or the bins beside it (any mode), shown where it is, a stride
        on along its heading (a fish held with another at its tail swims off it), or a stride back or aside, or
        None."""
        f = self.fish[i]
        node, xy, heading, _ = f.network_entry()
        bins = np.abs((f.ix.db_bins - int(orientation_bin(heading)) + 12) % 24 - 12) <= 1
        cand = [node] + [f.ix.db_names[k] for k in np.flatnonzero(bins)]
        bodies = np.array([f.body(m) for m in cand])
        m = len(cand)
        # where it is, a stride on, then a stride back or aside: two fish held touching, each waiting for the
        # other, may have no image at all that shows either where it is without coming nearer
        ways = np.r_[0.0, 0.0, 180.0, 90.0, -90.0, 135.0, -135.0, 45.0, -45.0]
        steps = np.r_[0.0, np.full(len(ways) - 1, f.speed)][:, None] * unit_vector(heading + ways)
        at = np.repeat(xy[None] + steps, m, axis=0)  # each place with every image
        ok = f.search.inside(at) & ~self.blocked(i, None, at, np.full(len(at), heading),
                                                 np.tile(bodies, (len(ways), 1, 1)), now=True)
        if not ok.any():
            return None
        k = int(np.argmax(ok))
        return cand[k % m], at[k]
