"""Goal-directed hybrid play: video loops where they serve, the neural network where not.

The fish lives at a world position (x right, y down, pixels). In video mode it plays
source frames along the play graph (:mod:`fishflow.graph`): a play edge moves it by the
source displacement, a jump only changes the image (controlled video sprites). At each
decision point the planner looks at the quadrant of the goal seen from the fish (paper
Fig. 7) and searches the graph (Dijkstra, cost-bounded) for a segment whose displacement
carries the fish into that quadrant. A segment starts at the current frame or at an
entry of the position table (a loop endpoint, reached by playing on and jumping) and is
played for any number of frames up to the horizon. The plan that reaches the goal soonest
(frames spent plus the remaining distance at the typical source speed) is committed up to
the goal or its closest approach, then the planner re-plans (search, commit, re-plan, as
in Motion Graphs). When no segment serves the quadrant, when every one would turn the
fish to the opposite orientation (Fig. 9), leave the legal area or approach the goal too
slowly, the fish switches to the neural-network mode through a gateway and switches back
when a gateway offers a segment heading the right way (section 4.3, Fig. 12).

Speed: the graph is held as a sparse matrix (``scipy.sparse.csgraph.dijkstra`` with the
cost bound as ``limit``); each source frame's search result (cost, fish offset, frames and
the bounding box of the way there, by pointer jumping over the predecessor tree) is
cached; displacements along play runs are differences of the source positions, and the
segments from every table entry are precomputed, so scoring every (entry, length)
candidate is a handful of array operations.
"""
from __future__ import annotations

from collections import OrderedDict, deque

import numpy as np

from .geometry import angle_diff, orientation_bin, screen_angle
from .graph import video_node

__all__ = ["HybridPlanner", "PLAY_COLUMNS"]

PLAY_COLUMNS = ("frame", "node", "mode", "x", "y", "heading_deg", "goal", "seam")
_EPS = 1e-6  # plans keep this far inside the legal area, against rounding of summed steps


class HybridPlanner:
    """Plan and play a fish chasing goals in the hybrid video / neural-network mode.

    Parameters
    ----------
    G : networkx.DiGraph
        Play graph from :func:`fishflow.graph.build_graph` (usually after
        :func:`fishflow.graph.largest_scc`), built from ``motion``.
    motion : table
        ``posture.motion`` (frame, x, y): source positions, whose differences along a play
        run are the fish's displacements.
    loops : table
        ``loops.loops`` (start, end): loop endpoints are segment entries.
    position_table : table
        ``position_table.table`` (from): its ``from`` frames (the loop endpoints) are the
        segment entries; a segment is scored for every end frame, not only the table's.
    nn_step : callable
        ``nn_step(state, goal) -> state``; state is a dict with x, y, heading_deg,
        motion_area, mode, image (``fishflow.nnplay.NNPlayer.step``).
    legal : (x0, y0, x1, y1)
        Legal area of the fish position; no output frame lies outside it.
    body_length : float
        A goal is reached when the fish comes within one body length of it.
    cost_bound : float
        Largest graph cost (:mod:`fishflow.graph` units) of the way to a segment or gateway.
    horizon : int
        Most frames of a plan (the way to a segment plus the segment up to the goal or its
        closest approach); the plan is played in full, then the planner re-plans.
    max_turn_deg : float
        A jump, gateway or played segment that turns the fish by more than this is refused.
    min_progress : float, optional
        A plan must bring the fish this much closer to the goal (default a quarter body
        length) unless it reaches it.
    min_nn_frames : int
        Frames played in neural-network mode before switching back is considered.
    max_gateways : int
        Cheapest gateways of the current database image tried when switching back.
    quadrant_slack_deg : float
        A segment serves a quadrant when its displacement angle lies in the quadrant
        widened by this much on each side, so a segment straight along an axis serves
        both quadrants it borders.
    min_rate : float
        A plan must approach the goal at no less than this fraction of the median source
        speed (per frame, counting the way to the segment and the jumps), or be expected
        to arrive (its frames plus the remaining distance at that speed) no later than the
        neural-network mode would (turning toward the goal at ``turn_rate``, then swimming
        straight); slower video gives way to the neural-network mode.
    check_every : int
        In neural-network mode, switching back is tried on every ``check_every``-th frame.
    nn_lookahead : float, optional
        The network is steered at a point this far along the straight line to the goal
        (pure pursuit; default a quarter body length), which keeps its wall look-ahead short
        so it can turn toward a goal that lies near a wall.

    Attributes
    ----------
    switches : list of dict
        Mode switches of the current run: frame, to ("nn"/"video"), via (node), reason.
    refused_jumps : list of (str, str)
        Jump edges refused for turning the fish by more than ``max_turn_deg``.
    clamped_frames : int
        Neural-network frames of the current run whose stepped position left the legal
        area and was clamped back onto its border.
    speed : float
        Median fish displacement per played source frame, px.
    turn_rate : float
        95th percentile of the fish's heading change per played source frame (at least 1),
        deg: the pace at which the neural-network mode is assumed to turn around.
    decisions : int
        Video searches run in the current run (a diagnostic of the planning cost).

    Notes
    -----
    The play table has the columns of ``plan.play`` in docs/design.md; ``goal`` is the
    index of the goal being chased (-1 once all goals are reached) and ``seam`` marks a
    jump, gateway or mode switch into the frame.
    """

    def __init__(self, G, motion, loops, position_table, nn_step, *, legal, body_length, cost_bound,
                 horizon=150, max_turn_deg=135.0, min_progress=None, min_nn_frames=8, max_gateways=4,
                 quadrant_slack_deg=15.0, min_rate=0.5, check_every=2, nn_lookahead=None):
        x0, y0, x1, y1 = (float(v) for v in legal)
        if G.number_of_nodes() == 0:
            raise ValueError("the play graph has no nodes")
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"legal must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1; got {legal}")
        self.G, self.nn_step = G, nn_step
        self.legal = (x0, y0, x1, y1)
        self._lo, self._hi = np.array([x0, y0]) + _EPS, np.array([x1, y1]) - _EPS
        self.body_length, self.cost_bound = float(body_length), float(cost_bound)
        self.horizon, self.max_turn_deg = max(1, int(horizon)), float(max_turn_deg)
        self.min_progress = 0.25 * self.body_length if min_progress is None else float(min_progress)
        self.min_nn_frames, self.max_gateways = int(min_nn_frames), int(max_gateways)
        self.quadrant_slack_deg, self.min_rate = float(quadrant_slack_deg), float(min_rate)
        self.check_every = max(1, int(check_every))
        self._index_graph(G, motion)
        # Pure pursuit needs a look-ahead beyond the turning circle, or the fish orbits its target.
        radius = self.speed / np.radians(self.turn_rate)
        self.nn_lookahead = (max(0.25 * self.body_length, 3.0 * radius) if nn_lookahead is None
                             else float(nn_lookahead))
        self._entries = self._entry_nodes(loops, position_table)
        self._ent = self._segments(self._entries)
        self._cache = OrderedDict()
        start = self._names[0] if self._names else next(n for n, k in G.nodes(data="kind") if k == "db")
        self.reset(start, ((x0 + x1) / 2, (y0 + y1) / 2))

    # ---- static data -------------------------------------------------------------------
    def _index_graph(self, G, motion):
        video = sorted((a["index"], n) for n, a in G.nodes(data=True) if a["kind"] == "video")
        self._names = [n for _, n in video]
        self._vid = {n: i for i, n in enumerate(self._names)}
        n = len(video)
        frame = np.array([f for f, _ in video], np.int64)
        row_of = {int(f): r for r, f in enumerate(np.asarray(motion["frame"], np.int64).tolist())}
        rows = np.array([row_of[int(f)] for f in frame], np.int64)
        self._pos = np.column_stack([np.asarray(motion["x"], float)[rows], np.asarray(motion["y"], float)[rows]]
                                    ) if n else np.zeros((0, 2))
        self._heading = np.array([G.nodes[m]["heading_deg"] for m in self._names], float)
        nxt = np.full(n, -1, np.int64)
        src, dst, cost, self.refused_jumps = [], [], [], []
        self._gw_in, gw_out = {}, {}
        for u, v, a in G.edges(data=True):
            kind, iu, iv = a["kind"], self._vid.get(u), self._vid.get(v)
            if kind == "play" and iu is not None and iv is not None:
                if iv != iu + 1:
                    raise ValueError(f"play edge {u} -> {v} does not lead to the next frame")
                nxt[iu] = iv
            elif kind == "jump" and iu is not None and iv is not None:
                if abs(float(angle_diff(self._heading[iv], self._heading[iu]))) > self.max_turn_deg:
                    self.refused_jumps.append((u, v))
                    continue
            elif kind == "gateway" and iu is None and iv is not None:
                self._gw_in.setdefault(u, []).append((a["cost"], v))
                continue
            elif kind == "gateway" and iu is not None and iv is None:
                if a["cost"] < gw_out.get(iu, (np.inf,))[0]:
                    gw_out[iu] = (a["cost"], v)
                continue
            else:
                continue
            src.append(iu)
            dst.append(iv)
            cost.append(max(float(a["cost"]), 1e-12))  # csgraph reads an explicit 0 as "no edge"
        for lst in self._gw_in.values():
            lst.sort()
        from scipy.sparse import csr_matrix  # here: scipy is slow to import

        self._csr = csr_matrix((np.array(cost, float), (np.array(src, np.int64), np.array(dst, np.int64))),
                               shape=(n, n))
        self._nxt = nxt
        # Last frame of each play run, and the heading unwrapped along runs (cumulative turn).
        self._run_end = np.arange(n)
        for i in range(n - 2, -1, -1):
            if nxt[i] == i + 1:
                self._run_end[i] = self._run_end[i + 1]
        step_turn = np.zeros(n)
        has = nxt[:-1] == np.arange(1, n)
        step_turn[1:][has] = angle_diff(self._heading[1:][has], self._heading[:-1][has])
        self._unwrapped = np.cumsum(step_turn)
        steps = np.flatnonzero(has)
        d = np.hypot(*(self._pos[steps + 1] - self._pos[steps]).T)
        self.speed = float(np.median(d)) if len(d) and np.median(d) > 0 else 1.0
        turns = np.abs(step_turn[1:][has])
        self.turn_rate = max(float(np.percentile(turns, 95)) if len(turns) else 0.0, 1.0)
        self._gw_v = np.array(sorted(gw_out), np.int64)
        self._gw_cost = np.array([gw_out[i][0] for i in self._gw_v], float)
        self._gw_db = [gw_out[i][1] for i in self._gw_v]
        db = [m for m, k in G.nodes(data="kind") if k == "db"]
        self._db = (db, np.array([G.nodes[m]["orientation_bin"] for m in db], np.int64),
                    np.array([G.nodes[m]["mode"] for m in db], np.int64))

    def _entry_nodes(self, loops, position_table):
        frames = np.concatenate([np.asarray(position_table["from"], np.int64).ravel(),
                                 np.asarray(loops["start"], np.int64).ravel(),
                                 np.asarray(loops["end"], np.int64).ravel()])
        idx = [self._vid.get(video_node(f)) for f in np.unique(frames).tolist()]
        return np.array(sorted(i for i in idx if i is not None), np.int64)

    def _segments(self, entries):
        """Play-on segments from each entry, for lengths k = 0..horizon (arrays over (entry, k)):
        ``rel`` fish displacement (E, K, 2); ``box`` running bounding box of it (E, K, 4: min x, min y,
        max x, max y); ``valid`` within the play run; ``calm`` valid and turning the fish by at most
        ``max_turn_deg``."""
        k = np.arange(self.horizon + 1)
        end = entries[:, None] + k[None, :]
        valid = end <= self._run_end[entries][:, None]
        end = np.minimum(end, self._run_end[entries][:, None])
        rel = self._pos[end] - self._pos[entries][:, None, :]
        turn = np.abs(self._unwrapped[end] - self._unwrapped[entries][:, None])
        box = np.concatenate([np.minimum.accumulate(rel, axis=1), np.maximum.accumulate(rel, axis=1)], axis=2)
        return rel, box, valid, valid & (turn <= self.max_turn_deg)

    def _reach(self, s):
        """Cost-bounded Dijkstra from video node ``s``, with the fish offset, frames and bounding box
        of the way to every reached node (cached per source)."""
        if s in self._cache:
            self._cache.move_to_end(s)
            return self._cache[s]
        n = len(self._names)
        from scipy.sparse.csgraph import dijkstra

        dist, pred = dijkstra(self._csr, directed=True, indices=s, limit=self.cost_bound,
                              return_predecessors=True)
        me = np.arange(n)
        par = np.where(pred >= 0, pred, me)
        play = (par == me - 1) & (self._nxt[par] == me)
        off = np.where(play[:, None], self._pos - self._pos[par], 0.0)
        steps = (par != me).astype(np.int64)
        anc = par.copy()
        while not np.array_equal(anc, par[anc]):  # pointer jumping up the predecessor tree
            off, steps = off + off[anc], steps + steps[anc]
            anc = anc[anc]
        anc = par.copy()
        lo, hi = off.copy(), off.copy()
        while True:
            lo, hi = np.minimum(lo, lo[anc]), np.maximum(hi, hi[anc])
            if np.array_equal(anc, par[anc]):
                break
            anc = anc[anc]
        out = {"dist": dist, "pred": pred, "off": off, "steps": steps, "lo": lo, "hi": hi}
        self._cache[s] = out
        if len(self._cache) > 256:
            self._cache.popitem(last=False)
        return out

    def _path(self, R, s, v):
        """Video node indices of the way from ``s`` to ``v`` (excluding ``s``)."""
        path = []
        while v != s:
            path.append(v)
            v = int(R["pred"][v])
        return path[::-1]

    def _inside(self, pts):
        return np.all((pts >= self._lo) & (pts <= self._hi), axis=-1)

    # ---- decisions ---------------------------------------------------------------------
    def _video_plan(self, s, xy, goal):
        """Video node indices to play after ``s`` toward ``goal`` (None: anywhere legal), or (None, reason).

        Candidates are (entry, k): the way to a reached entry, then k frames played on. A
        candidate must serve the goal's quadrant, turn the fish by at most ``max_turn_deg``,
        stay legal and approach the goal at ``min_rate`` of the source speed; the one with
        the least frames plus remaining distance / speed wins and is cut at the goal.
        """
        R = self._reach(s)
        xy = np.asarray(xy, float)
        rows = np.flatnonzero(np.isfinite(R["dist"][self._entries]))
        idx = self._entries[rows]
        rel, box, valid, calm = (a[rows] for a in self._ent)
        if s not in idx:
            one = self._segments(np.array([s]))
            idx = np.append(idx, s)
            rel, box, valid, calm = (np.concatenate([a, b]) for a, b in zip((rel, box, valid, calm), one))
        base = xy + R["off"][idx]  # fish position at each entry
        frames = R["steps"][idx][:, None] + np.arange(self.horizon + 1)[None, :]
        ok = valid & (frames <= self.horizon)
        ok[:, 0] = False
        free = goal is None
        if free:
            goal = np.array(self.legal).reshape(2, 2).mean(0)
        goal = np.asarray(goal, float)
        to_goal = goal - xy
        d0 = max(float(np.hypot(*to_goal)) - self.body_length, 0.0)
        disp = (base - xy)[:, None, :] + rel  # fish displacement of each candidate
        rem = np.maximum(np.hypot(disp[..., 0] - to_goal[0], disp[..., 1] - to_goal[1]) - self.body_length, 0.0)
        progress = d0 - rem
        path_ok = (self._inside(xy + R["lo"][idx]) & self._inside(xy + R["hi"][idx]))[:, None]
        legal = path_ok & np.all(base[:, None, :] + box[..., :2] >= self._lo, -1) \
            & np.all(base[:, None, :] + box[..., 2:] <= self._hi, -1)
        if free:
            ok &= legal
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
            ok &= legal
            if not ok.any():
                return None, "it would leave the legal area"
            # fast enough, or no slower than the network would be after turning toward the goal
            nn_frames = (abs(float(angle_diff(screen_angle(*to_goal), self._heading[s]))) / self.turn_rate
                         + d0 / self.speed)
            ok &= (progress >= self.min_rate * self.speed * frames) | (frames + rem / self.speed <= nn_frames)
            if not ok.any():
                return None, "no segment makes progress within the horizon"
        score = np.where(ok, frames + rem / self.speed, np.inf)
        e, k = np.unravel_index(np.argmin(score), score.shape)
        v = int(idx[e])
        nodes = self._path(R, s, v) + list(range(v + 1, v + int(k) + 1))
        return self._truncate(s, xy, None if free else goal, nodes), ""

    def _truncate(self, s, xy, goal, nodes):
        """Cut a plan at the first frame within a body length of the goal."""
        if goal is None:
            return nodes
        prev = np.array([s] + nodes[:-1])
        cur = np.array(nodes)
        play = (cur == prev + 1) & (self._nxt[prev] == cur)
        step = np.where(play[:, None], self._pos[cur] - self._pos[prev], 0.0)
        pos = xy + np.cumsum(step, axis=0)
        hit = np.flatnonzero(np.hypot(*(pos - goal).T) <= self.body_length)
        return nodes[: hit[0] + 1] if len(hit) else nodes

    def _nn_entry(self, s, xy, goal):
        """Nodes to play to the legal gateway that leaves the fish soonest at the goal, ending on its
        database image."""
        R = self._reach(s)
        xy = np.asarray(xy, float)
        if len(self._gw_v):
            v = self._gw_v
            ok = np.isfinite(R["dist"][v]) & self._inside(xy + R["lo"][v]) & self._inside(xy + R["hi"][v])
            if ok.any():
                target = goal if goal is not None else np.array(self.legal).reshape(2, 2).mean(0)
                rest = np.hypot(*(xy + R["off"][v] - target).T)
                score = np.where(ok, R["steps"][v] + rest / self.speed, np.inf)
                g = int(np.lexsort((self._gw_cost, score))[0])
                names = [self._names[i] for i in self._path(R, s, int(v[g]))]
                return names + [self._gw_db[g]], "gateway"
        names, bins, modes = self._db
        h = self._heading[s]
        bin_gap = np.abs((bins - int(orientation_bin(h)) + 12) % 24 - 12)
        mode = self.G.nodes[self._names[s]]["mode"]
        return [names[np.lexsort((modes != mode, bin_gap))[0]]], "no gateway within the cost bound"

    # ---- interactive API ---------------------------------------------------------------
    def reset(self, start_node, xy):
        """Start a new run at ``start_node`` ("v:<frame>" or "d:<image>") at world position ``xy``."""
        xy = np.asarray(xy, float)
        x0, y0, x1, y1 = self.legal
        if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            raise ValueError(f"start position {tuple(xy)} is outside the legal area {self.legal}")
        if start_node not in self.G:
            raise ValueError(f"start node {start_node!r} is not in the graph")
        self._node, self._xy, self._t = start_node, xy, 0
        self._queue, self._goals, self._goal_idx = deque(), [], 0
        self._nn_frames, self.switches, self.clamped_frames, self.decisions = 0, [], 0, 0
        self._mode = "video" if start_node in self._vid else "nn"
        self._state = self._db_state(start_node) if self._mode == "nn" else None
        self._pending = self._row(seam=False)

    def set_goals(self, goals):
        """Replace the goals (a list of (x, y) chased in turn) and re-plan."""
        self._goals = [np.asarray(g, float) for g in goals]
        self._goal_idx = 0
        self._queue.clear()

    def next_frame(self):
        """Play one output frame; returns a row dict with the ``plan.play`` columns."""
        if self._pending is not None:
            row, self._pending = self._pending, None
        elif self._mode == "video":
            row = self._video_frame()
        else:
            row = self._nn_frame()
        goal = self._goal()
        if goal is not None and np.hypot(*(goal - self._xy)) <= self.body_length:
            row["goal"] = self._goal_idx
            self._goal_idx += 1
            self._queue.clear()
        self._t += 1
        return row

    def plan(self, start_node, start_xy, goals, *, max_frames=5000):
        """Play from ``start_node`` at ``start_xy`` until every goal is reached (or ``max_frames``).

        Returns
        -------
        table
            ``plan.play``: frame, node, mode, x, y, heading_deg, goal, seam.
        """
        self.reset(start_node, start_xy)
        self.set_goals(goals)
        rows = []
        while len(rows) < max_frames:
            rows.append(self.next_frame())
            if self._goal_idx >= len(self._goals):
                break
        return {c: np.array([r[c] for r in rows]) for c in PLAY_COLUMNS}

    # ---- one frame ---------------------------------------------------------------------
    def _goal(self):
        return self._goals[self._goal_idx] if self._goal_idx < len(self._goals) else None

    def _db_state(self, node):
        a = self.G.nodes[node]
        return {"x": float(self._xy[0]), "y": float(self._xy[1]), "heading_deg": a["heading_deg"],
                "motion_area": a["motion_area"], "mode": a["mode"], "image": a["index"]}

    def _row(self, seam):
        if self._mode == "nn":
            heading = self._state["heading_deg"]
        else:
            heading = self._heading[self._vid[self._node]]
        return {"frame": self._t, "node": self._node, "mode": self._mode, "x": float(self._xy[0]),
                "y": float(self._xy[1]), "heading_deg": float(heading),
                "goal": self._goal_idx if self._goal_idx < len(self._goals) else -1, "seam": bool(seam)}

    def _video_frame(self):
        s = self._vid[self._node]
        if not self._queue:
            self.decisions += 1
            nodes, reason = self._video_plan(s, self._xy, self._goal())
            if nodes is None:
                names, how = self._nn_entry(s, self._xy, self._goal())
                self._why_nn = f"{reason}; {how}"
                self._queue.extend(names)
            else:
                self._queue.extend(self._names[i] for i in nodes)
        node = self._queue.popleft()
        v = self._vid.get(node)
        if v is None:
            self._node, self._mode, self._nn_frames = node, "nn", 0
            self._state = self._db_state(node)
            self.switches.append({"frame": self._t, "to": "nn", "via": node, "reason": self._why_nn})
            return self._row(seam=True)
        play = v == s + 1 and self._nxt[s] == v
        if play:
            a = self.G.nodes[self._node]
            self._xy = self._xy + (a["dx"], a["dy"])
        self._node = node
        return self._row(seam=not play)

    def _switch_back(self, goal):
        for _, v in self._gw_in.get(self._node, [])[: self.max_gateways]:
            iv = self._vid.get(v)
            if iv is None or abs(float(angle_diff(self._heading[iv], self._state["heading_deg"]))) > self.max_turn_deg:
                continue
            self.decisions += 1
            nodes, _ = self._video_plan(iv, self._xy, goal)
            if nodes:
                return v, nodes
        return None, None

    def _nn_frame(self):
        goal = self._goal()
        if self._nn_frames >= self.min_nn_frames and (self._nn_frames - self.min_nn_frames) % self.check_every == 0:
            v, nodes = self._switch_back(goal)
            if v is not None:
                self._node, self._mode, self._state = v, "video", None
                self._queue = deque(self._names[i] for i in nodes)
                self.switches.append({"frame": self._t, "to": "video", "via": v,
                                      "reason": "a gateway leads to a segment toward the goal"})
                return self._row(seam=True)
        x0, y0, x1, y1 = self.legal
        target = goal if goal is not None else np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        # Pure pursuit: the network chases a point at most nn_lookahead along the line to the goal, so
        # its wall look-ahead stays short and it can turn toward a goal near a wall.
        ahead = target - self._xy
        dist = float(np.hypot(*ahead))
        if dist > self.nn_lookahead > 0:
            target = self._xy + ahead * (self.nn_lookahead / dist)
        state = dict(self.nn_step(dict(self._state), target))
        # The network steers toward the goal but does not know the tank walls.
        inside = (x0 <= state["x"] <= x1) and (y0 <= state["y"] <= y1)
        self.clamped_frames += not inside
        state["x"], state["y"] = float(np.clip(state["x"], x0, x1)), float(np.clip(state["y"], y0, y1))
        self._state, self._xy = state, np.array([state["x"], state["y"]])
        self._node = f"d:{int(state['image'])}"
        self._nn_frames += 1
        return self._row(seam=False)
