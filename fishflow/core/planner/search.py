"""Cost-bounded search over the play graph and the scoring of candidate segments."""
from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache

import numpy as np

from ..geometry import angle_diff, orientation_bin, screen_angle
from .index import turn_vectors

__all__ = ["Search", "MEETS"]

_EPS = 1e-6  # plans keep this far inside the legal area, against rounding of summed steps
PACE_BAND = 1.15  # a plan's mean speed within this factor of the drawn pace counts as that pace
MEETS = "every segment meets another fish"  # why video_plan found nothing, when avoid kept every candidate out


def _climb(par, values, fold):
    """``fold`` of ``values`` over each node and all its ancestors in the tree ``par`` (pointer jumping)."""
    out, anc = values.copy(), par.copy()
    while True:
        out = fold(out, out[anc])
        if np.array_equal(anc, par[anc]):
            return out
        anc = anc[anc]


@lru_cache(maxsize=None)
def scored_lengths(horizon, stride, dense):
    """The segment lengths scored: every ``stride`` frames, the horizon, and every frame up to ``dense`` (one
    read-only array per setting, shared)."""
    ks = np.unique(np.concatenate([np.arange(0, horizon + 1, stride), [horizon], np.arange(min(dense, horizon) + 1)]))
    ks.setflags(write=False)
    return ks


def way_legal(R, inside, xy, theta, v):
    """Whether the way of search ``R`` (:meth:`Search.reach`) to each of nodes ``v`` (reached) keeps the fish,
    at ``xy`` with rotation ``theta`` where it starts, ``inside`` the legal area at every frame of it."""
    ok = _climb(R["tree_par"], inside(xy + turn_vectors(R["off"][R["tree"]], theta)), np.minimum)
    return ok[R["at"][v]]


def first_meeting(ix, R, avoid, xy, theta, idx, ks, frames, disp, ok, dense):
    """For :meth:`Search.video_plan`'s candidates (entry ``idx``, scored length ``ks``; ``frames`` from now and
    ``disp`` from ``xy`` at each), the first frame that meets what ``avoid`` keeps clear of (inf: none): on the
    way to the entry (every node of the search tree, then its ancestors), then along the segment. Only the
    frames that decide are looked at: up to ``dense`` when set, of the entries with a candidate left in ``ok``."""
    reached = np.flatnonzero(np.isfinite(R["dist"]) & ((R["steps"] <= dense) | (dense <= 0)))
    met = np.full(ix.n, np.inf)
    met[reached] = np.where(avoid(R["steps"][reached], xy + turn_vectors(R["off"][reached], theta),
                                  np.mod(ix.heading[reached] + theta + R["phi"][reached], 360.0),
                                  reached), np.inf, R["steps"][reached])
    met_seg = np.full(frames.shape, np.inf)
    e, k = np.nonzero(ok.any(axis=1)[:, None] & ((frames <= dense) | (dense <= 0)))
    if len(e):
        node = np.minimum(idx[e] + ks[k], ix.run_end[idx[e]])
        heading = np.mod(ix.heading[node] + theta + R["phi"][idx[e]], 360.0)
        met_seg[e, k] = np.where(avoid(frames[e, k], xy + disp[e, k], heading, node), np.inf, frames[e, k])
    met_way = _climb(R["tree_par"], met[R["tree"]], np.minimum)[R["at"][idx]]
    return np.minimum(met_way[:, None], np.minimum.accumulate(met_seg, axis=1))


class Search:
    """Where the fish can go from a library row, and which way serves a goal.

    Parameters
    ----------
    index : PlayIndex
    legal : (x0, y0, x1, y1)
        Legal area of the fish position.
    body_length : float
        A goal is reached within one body length.
    cost_bound : float
        Largest graph cost of the way to a segment or gateway.
    min_progress : float, optional
        A plan must bring the fish this much closer to the goal (default a quarter body length)
        unless it reaches it.
    quadrant_slack_deg : float
        A segment serves a quadrant when its displacement angle lies in the quadrant widened by this
        much on each side.
    min_rate : float
        A plan must approach the goal at no less than this fraction of the median source speed, or be
        expected to arrive no later than the neural-network mode would.
    stride : int, optional
        Segment lengths are scored every ``stride`` frames (default about 40 lengths per horizon).
    cache : int
        Searches (:meth:`reach`) kept. They depend on the index and the cost bound alone, so every ``Search``
        of one index with one cost bound shares them (the fish of a tank, the viewers of a player).

    Attributes
    ----------
    avoid : callable or None
        What :meth:`video_plan` keeps clear of when not given one (a tank sets it: the other fish).
    dense : int
        Every frame of a candidate up to this many frames from now is checked by ``avoid``, and no frame
        beyond (scored every ``stride``): the look-ahead over which another fish's way is known (0: every
        scored frame is checked).
    clear_for : float
        Frames the last plan of :meth:`video_plan` stays clear of what it avoided (inf: every frame checked).
    """

    def __init__(self, index, *, legal, body_length, cost_bound, min_progress=None, quadrant_slack_deg=15.0,
                 min_rate=0.5, cache=2048, stride=None):
        self.ix = index
        x0, y0, x1, y1 = (float(v) for v in legal)
        self.legal = (x0, y0, x1, y1)
        self._lo, self._hi = np.array([x0, y0]) + _EPS, np.array([x1, y1]) - _EPS
        self.body_length, self.cost_bound = float(body_length), float(cost_bound)
        self.min_progress = 0.25 * self.body_length if min_progress is None else float(min_progress)
        self.quadrant_slack_deg, self.min_rate = float(quadrant_slack_deg), float(min_rate)
        shared = index.__dict__.setdefault("_reach_caches", {})
        self._cache, self._cache_size = shared.setdefault(self.cost_bound, OrderedDict()), int(cache)
        self.stride = max(1, index.horizon // 40) if stride is None else max(1, int(stride))
        self.avoid, self.dense, self.clear_for = None, 0, np.inf

    def centre(self):
        x0, y0, x1, y1 = self.legal
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def inside(self, pts):
        x, y = pts[..., 0], pts[..., 1]
        return (x >= self._lo[0]) & (x <= self._hi[0]) & (y >= self._lo[1]) & (y <= self._hi[1])

    def reach(self, s):
        """Cost-bounded Dijkstra from video node ``s``: ``dist``, ``pred``, ``steps`` (frames of the way),
        ``phi`` (rotation the way applies, deg) and ``off`` (where it leaves the fish, in the frame of
        ``s``: turn it by the fish's rotation for the world); ``tree`` (the nodes reached), ``tree_par`` (each
        one's parent, as a position in ``tree``) and ``at`` (each node's position in ``tree``, -1 if not
        reached), which the climbs fold over. Cached per source."""
        if s in self._cache:
            self._cache.move_to_end(s)
            return self._cache[s]
        from scipy.sparse.csgraph import dijkstra

        ix = self.ix
        dist, pred = dijkstra(ix.csr, directed=True, indices=s, limit=self.cost_bound, return_predecessors=True)
        me = np.arange(ix.n)
        par = np.where(pred >= 0, pred, me)
        moved = par != me
        # each step moves the fish by its source displacement (a jump shows the stand-in for the next
        # frame), in the frame of the node it leaves, then turns what follows by the jump's rotation
        off = np.where(moved[:, None], ix.step[par], 0.0)
        phi = np.where(moved, ix.jump_rotation(par, me), 0.0)
        steps = moved.astype(np.int64)
        swum = np.hypot(*off.T)
        anc = par.copy()
        while not np.array_equal(anc, par[anc]):  # compose each node's move with its ancestor's
            off = off[anc] + turn_vectors(off, phi[anc])
            phi, steps, swum = phi[anc] + phi, steps + steps[anc], swum + swum[anc]
            anc = anc[anc]
        # the search tree alone (its nodes and each one's parent among them), which the climbs fold over
        tree = np.flatnonzero(np.isfinite(dist))
        where = np.full(ix.n, -1)
        where[tree] = np.arange(len(tree))
        out = {"dist": dist, "pred": pred, "off": off, "phi": phi, "steps": steps, "swum": swum,
               "tree": tree, "tree_par": where[par[tree]], "at": where}
        self._cache[s] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def path(self, R, s, v):
        """Video node indices of the way from ``s`` to ``v`` (excluding ``s``)."""
        path = []
        while v != s:
            path.append(v)
            v = int(R["pred"][v])
        return path[::-1]

    def video_plan(self, s, xy, theta, goal, pace=None, avoid=None, soft=False):
        """Video node indices to play after ``s`` toward ``goal`` (None: anywhere legal), or (None, reason).

        Candidates are (entry, k): the way to a reached entry, then k frames played on, all turned into
        the fish's frame (rotation ``theta`` at ``s``). A candidate must serve the goal's quadrant, turn
        the fish by at most ``max_turn_deg``, stay legal and approach the goal at ``min_rate`` of the
        source speed; the one with the least frames plus remaining distance / speed wins and is cut at
        the goal. With a ``pace`` (px/frame, drawn from the source's paces), only the candidates swimming
        closest to that pace compete, so plans swim at the source's mix of speeds, not always its fastest.
        With ``avoid`` (default ``self.avoid``), ``avoid(frames, pos, heading, node) -> clear`` (arrays over
        the candidates' scored frames: frames from now, world position and heading, video node) keeps out the
        candidates that come too close to something before (or at) any scored frame; with ``soft``, when
        none keeps clear, the ones that keep clear longest compete (``clear_for`` says how long)."""
        ix = self.ix
        R = self.reach(s)
        xy = np.asarray(xy, float)
        rows = np.flatnonzero(np.isfinite(R["dist"][ix.entries]))
        idx = ix.entries[rows]
        # lengths are scored every few frames (the plan is cut at the goal anyway), legality at every frame
        ks = scored_lengths(ix.horizon, self.stride, self.dense)
        if s in idx:
            segs, rel = ix.segments, ix.segments[0][rows]
        else:
            segs = [np.concatenate([a[rows], b]) for a, b in zip(ix.segments, ix.segments_from(np.array([s])))]
            idx, rows, rel = np.append(idx, s), np.arange(len(rows) + 1), segs[0]
        valid, calm, swum = (a[rows[:, None], ks] for a in segs[1:])
        base = xy + turn_vectors(R["off"][idx], theta)  # fish position at each entry
        turn = (theta + R["phi"][idx])[:, None]
        seg = turn_vectors(rel[:, ks], turn)  # segments in the world, at the scored frames

        def legal_of(ok):
            """Whether each candidate stays legal at every frame up to it (only the entries with one in ``ok``)."""
            out = np.zeros(ok.shape, bool)
            e = np.flatnonzero(ok.any(axis=1))
            e = e[way_legal(R, self.inside, xy, theta, idx[e])]
            out_of = ~self.inside(base[e, None, :] + turn_vectors(rel[e], turn[e]))
            first_out = np.where(out_of.any(axis=1), np.argmax(out_of, axis=1), ix.horizon + 1)
            out[e] = ks[None, :] < first_out[:, None]
            return out

        frames = R["steps"][idx][:, None] + ks[None, :]
        ok = valid & (frames <= ix.horizon) & (ks > 0)[None, :]
        free = goal is None
        goal = self.centre() if free else np.asarray(goal, float)
        to_goal = goal - xy
        d0 = max(float(np.hypot(*to_goal)) - self.body_length, 0.0)
        disp = (base - xy)[:, None, :] + seg
        rem = np.maximum(np.hypot(disp[..., 0] - to_goal[0], disp[..., 1] - to_goal[1]) - self.body_length, 0.0)
        progress = d0 - rem
        if free:
            ok &= legal_of(ok)
            if not ok.any():
                return None, "no legal segment within the cost bound"
        else:
            # the position table's test: the displacement lies in the goal's quadrant (widened by the
            # slack), i.e. between the two bounding directions a and b (on-screen angles, b - a < 180)
            a = np.radians(90.0 * (float(screen_angle(*to_goal)) // 90.0) - self.quadrant_slack_deg)
            b = a + np.radians(90.0 + 2 * self.quadrant_slack_deg)
            X, Y = disp[..., 0], -disp[..., 1]
            serves = (np.cos(a) * Y - np.sin(a) * X >= 0) & (X * np.sin(b) - Y * np.cos(b) >= 0)
            hit = rem <= 0.0
            ok &= (serves | hit) & (hit | (progress >= self.min_progress))
            if not ok.any():
                return None, "no segment toward the goal within the cost bound"
            ok &= calm
            if not ok.any():
                return None, "every segment toward the goal turns the fish around"
            ok &= legal_of(ok)
            if not ok.any():
                return None, "it would leave the legal area"
            # fast enough, or no slower than the network would be after turning toward the goal
            nn_frames = (abs(float(angle_diff(screen_angle(*to_goal), ix.heading[s] + theta))) / ix.turn_rate
                         + d0 / ix.speed)
            ok &= (progress >= self.min_rate * ix.speed * frames) | (frames + rem / ix.speed <= nn_frames)
            if not ok.any():
                return None, "no segment makes progress within the horizon"
        avoid = self.avoid if avoid is None else avoid
        self.clear_for = np.inf
        if avoid is not None:
            first = first_meeting(ix, R, avoid, xy, theta, idx, ks, frames, disp, ok, self.dense)
            clear = ok & np.isinf(first)
            if clear.any():
                ok = clear
            elif soft and ok.any():
                self.clear_for = float(first[ok].max()) - 1
                ok &= first > self.clear_for
            else:
                return None, MEETS
        if pace is not None and pace > 0:
            speed = (R["swum"][idx][:, None] + swum) / np.maximum(frames, 1)
            off_pace = np.where(ok, np.abs(np.log(np.maximum(speed, 1e-3) / pace)), np.inf)
            ok &= off_pace <= max(np.log(PACE_BAND), off_pace.min() + 0.05)
        score = np.where(ok, frames + rem / ix.speed, np.inf)
        e, k = np.unravel_index(np.argmin(score), score.shape)
        v, k = int(idx[e]), int(ks[k])
        nodes = self.path(R, s, v) + list(range(v + 1, v + int(k) + 1))
        return (nodes if free else self.truncate(s, xy, theta, goal, nodes)), ""

    def walk(self, s, xy, theta, nodes):
        """Positions and rotations of the fish along ``nodes`` played after ``s``."""
        prev = np.array([s] + list(nodes[:-1]), np.int64)
        rot = self.ix.jump_rotation(prev, np.asarray(nodes, np.int64))
        theta_before = theta + np.concatenate([[0.0], np.cumsum(rot)[:-1]])
        pos = xy + np.cumsum(turn_vectors(self.ix.step[prev], theta_before), axis=0)
        return pos, theta_before + rot

    def truncate(self, s, xy, theta, goal, nodes):
        """Cut a plan at the first frame within a body length of the goal."""
        pos, _ = self.walk(s, xy, theta, nodes)
        hit = np.flatnonzero(np.hypot(*(pos - goal).T) <= self.body_length)
        return nodes[: hit[0] + 1] if len(hit) else nodes

    def nn_entry(self, s, xy, theta, goal):
        """Nodes to play to the legal gateway that leaves the fish soonest at the goal, ending on its
        database image (or, with no gateway within reach, a database image of the fish's heading)."""
        ix = self.ix
        R = self.reach(s)
        xy = np.asarray(xy, float)
        if len(ix.gw_v):
            v = ix.gw_v
            ok = np.isfinite(R["dist"][v])
            ok[ok] = way_legal(R, self.inside, xy, theta, v[ok])
            if ok.any():
                target = self.centre() if goal is None else goal
                rest = np.hypot(*(xy + turn_vectors(R["off"][v], theta) - target).T)
                score = np.where(ok, R["steps"][v] + rest / ix.speed, np.inf)
                g = int(np.lexsort((ix.gw_cost, score))[0])
                return [ix.names[i] for i in self.path(R, s, int(v[g]))] + [ix.gw_db[g]], "gateway"
        return [self.db_image(ix.heading[s] + theta, ix.G.nodes[ix.names[s]]["mode"])], \
            "no gateway within the cost bound"

    def db_image(self, heading, mode):
        """The database image node closest to ``heading`` (deg) in ``mode`` (any mode if none)."""
        ix = self.ix
        if not ix.db_names:
            raise ValueError("the synthetic fish database is empty: no image for the neural-network mode")
        gap = np.abs((ix.db_bins - int(orientation_bin(heading)) + 12) % 24 - 12)
        return ix.db_names[int(np.lexsort((ix.db_modes != mode, gap))[0])]
