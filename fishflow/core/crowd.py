"""The room between the fish of a tank: what every fish will do over a look-ahead, and what keeps clear.

See :mod:`fishflow.core.aquarium`. Coordinates follow :mod:`fishflow.core.geometry`: x right, y down, px;
headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import numpy as np

from .bodies import body_reach, disc_centres, disc_gaps, slack
from .geometry import angle_diff, orientation_bin, screen_angle, unit_vector
from .swimmer import pad

__all__ = ["Crowd"]


class Crowd:
    """The fish of a tank seen together: every fish's known frames over ``lookahead`` (``P`` positions
    (N, L, 2), ``W`` world disc centres (N, L, discs, 2), ``R`` radii, ``Q`` reach), where each
    is as the frame is played (``S``), and the room each needs from each other (``need`` in plans: ``margin``,
    or no less than now; ``need0`` in a frame played: no touching, or no nearer than now).

    Parameters
    ----------
    fish : list of Swimmer
    body_lengths : ndarray of shape (N,)
        Centroids keep half the larger body length apart.
    lookahead : int
    margin : float
    """

    UNSURE = 0.15  # widening of a body per frame ahead that no plan knows, in its speed
    SOON = 6  # frames ahead over which a fish steering in the network mode looks for the most room

    def __init__(self, fish, body_lengths, lookahead, margin):
        self.fish = fish
        n = len(fish)
        body = np.asarray(body_lengths, float)
        self.lookahead, self.margin = int(lookahead), float(margin)
        self.half = np.maximum.outer(body, body) / 2
        self.others = [np.flatnonzero(np.arange(n) != i) for i in range(n)]
        self.need = self.need0 = np.zeros((n, n))
        self.still = np.zeros(n, np.int64)  # frames each fish has not moved
        self.P = self.S = None

    def set_needs(self):
        """The room each fish needs from each other this frame, from where they are."""
        room = self.now()
        # plans keep ``margin`` of room, or no less than now; a frame played keeps the fish from touching, or
        # from coming nearer than now: between the two, a fish held at the margin may still turn and move
        self.need, self.need0 = np.minimum(room - self.margin, 0.0) - 1e-6, np.minimum(room, 0.0) - 1e-6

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

    def blocked(self, i, k, p, h, body, *, now=False):
        """Which of fish ``i``'s candidate frames (``k`` frames ahead less one, at positions ``p`` (M, 2),
        headings ``h`` (M,) with bodies ``body`` (M, discs, 3)) have less room from another fish's known frame
        than they need: ``margin``, or, from a fish already nearer, no less than now. With ``now``, the others
        are where they are this moment of the frame being played (``k`` is not read)."""
        others = self.others[i]
        need = (self.need0 if now else self.need)[i, others][:, None]
        margin = 0.0 if now else self.margin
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

        def clear(x, y, heading, frames, image=None):
            x, y, heading, frames = np.broadcast_arrays(x, y, heading, frames)
            if not len(self.others[i]):
                return np.ones(x.shape, bool)
            k = np.clip(frames.ravel().astype(np.int64) - 1, 0, self.lookahead - 1)
            shown = f.pose()[2][None] if image is None else f.bodies_d[np.broadcast_to(image, x.shape).ravel()]
            body = np.broadcast_to(shown, (k.size, *shown.shape[1:]))
            p, h = np.column_stack([x.ravel(), y.ravel()]), heading.ravel().astype(float)
            # the next frame against where the others are as this frame is played (the fish after it keep
            # clear of it in turn), the later ones against the others' known frames
            first = k == 0
            out = np.ones(k.shape, bool)
            for sel, now in ((first, True), (~first, False)):
                if sel.any():
                    out[sel] = ~self.blocked(i, k[sel], p[sel], h[sel], body[sel], now=now)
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
        bad = room - self.margin < self.need[a, b][:, None]
        return np.where(bad.any(axis=1), np.argmax(bad, axis=1) + 1, 0)

    def clearest_way(self, y):
        """The direction (deg) fish ``y`` best heads for, swimming straight on: the one that keeps clear of the
        others longest; among those, the one with the most room over the next few frames, then the nearest to
        its goal's. Returns it and whether it keeps clear over the whole look-ahead."""
        f, L = self.fish[y], self.lookahead
        xy, h, body = f.pose()
        goal = f.goal()
        toward = h if goal is None else float(screen_angle(*(goal - xy)))
        dirs = toward + np.arange(0, 360, 22.5)
        others = self.others[y]
        if not len(others):
            return toward, True
        p = xy + np.arange(1, L + 1)[None, :, None] * f.speed * unit_vector(dirs)[:, None, :]  # (dirs, L, 2)
        x0, y0, x1, y1 = f.legal
        inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        room = self.room_along(y, p, np.broadcast_to(dirs[:, None], p.shape[:2]), body, others)
        room = room - self.need[y, others][None, :, None]
        bad = (room < 0).any(axis=1) | ~inside
        clear_for = np.where(bad.any(axis=1), np.argmax(bad, axis=1), L)
        soon = np.where(inside[:, : self.SOON], room[..., : self.SOON].min(axis=1), -np.inf).min(axis=1)
        best = np.lexsort((np.abs(angle_diff(dirs, toward)), -soon, -clear_for))[0]
        return float(dirs[best]), bool(clear_for[best] == L)

    def clear_entry(self, i):
        """A database image fish ``i`` (in video mode) may leave for where it is, at its heading, clear of the
        others now (of its heading's bin and the bins beside it, any mode), or None."""
        f = self.fish[i]
        node, xy, heading, _ = f.network_entry()
        bins = np.abs((f.ix.db_bins - int(orientation_bin(heading)) + 12) % 24 - 12) <= 1
        cand = [node] + [f.ix.db_names[k] for k in np.flatnonzero(bins)]
        bodies = np.array([f.body(m) for m in cand])
        ok = ~self.blocked(i, None, np.repeat(xy[None], len(cand), 0), np.full(len(cand), heading), bodies, now=True)
        return cand[int(np.argmax(ok))] if ok.any() else None

    def room_along(self, y, p, heading, body, others):
        """Room (dirs, others, L) between fish ``y`` swimming ways ``p`` (dirs, L, 2) at ``heading`` with its
        ``body`` and the others' known frames."""
        c = disc_centres(p, heading, body)  # (dirs, L, k, 2)
        g = disc_gaps(c[:, None], body[..., 2], self.W[others][None], self.R[others][None])
        d = np.hypot(*np.moveaxis(p[:, None] - self.P[others][None], -1, 0))
        return np.minimum(g, d - self.half[y, others][None, :, None]) - self.margin
