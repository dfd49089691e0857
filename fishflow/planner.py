"""Goal-directed hybrid play: video loops where they serve, the neural network where not.

The fish lives at a world position (x right, y down, pixels). In video mode it plays
source frames along the play graph (:mod:`fishflow.graph`): a play edge moves it by the
source displacement, a jump only changes the image (controlled video sprites). At each
decision point the planner looks at the quadrant of the goal seen from the fish
(paper Fig. 7), searches the graph (Dijkstra, cost-bounded) for a segment or loop whose
displacement carries the fish into that quadrant, and commits the way there up to the
closest approach to the goal (search, commit, re-plan, as in Motion Graphs). When no
such segment is reachable, when it would turn the fish to the opposite orientation
(Fig. 9) or leave the legal area, the fish switches to the neural-network mode through
the nearest gateway and switches back when a gateway offers a segment heading the right
way (section 4.3, Fig. 12).
"""
from __future__ import annotations

from collections import OrderedDict, deque

import networkx as nx
import numpy as np

from .geometry import angle_diff, orientation_bin, quadrant, screen_angle
from .graph import video_node

__all__ = ["HybridPlanner", "PLAY_COLUMNS"]

PLAY_COLUMNS = ("frame", "node", "mode", "x", "y", "heading_deg", "goal", "seam")


class HybridPlanner:
    """Plan and play a fish chasing goals in the hybrid video / neural-network mode.

    Parameters
    ----------
    G : networkx.DiGraph
        Play graph from :func:`fishflow.graph.build_graph` (usually after
        :func:`fishflow.graph.largest_scc`), built from ``motion``.
    motion : table
        ``posture.motion`` (frame, x, y, heading_deg): positions and headings of the
        candidate segments.
    loops : table
        ``loops.loops`` (start, end): every loop j..i is a candidate segment.
    position_table : table
        ``position_table.table`` (from, to): every row ``from < to`` is a candidate segment
        played from frame ``from`` to frame ``to``.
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
        Most frames of a plan (the way to a segment plus the segment up to its closest
        approach to the goal); the plan is played in full, then the planner re-plans.
    max_turn_deg : float
        A jump, gateway or segment that turns the fish by more than this is refused.
    min_progress : float, optional
        A segment must bring the fish this much closer to the goal (default a quarter body length).
    min_nn_frames : int
        Frames played in neural-network mode before switching back is considered.
    max_gateways : int
        Cheapest gateways of the current database image tried when switching back.
    quadrant_slack_deg : float
        A segment serves a quadrant when its displacement angle lies in the quadrant
        widened by this much on each side, so a segment straight along an axis serves
        both quadrants it borders.

    Attributes
    ----------
    switches : list of dict
        Mode switches of the current run: frame, to ("nn"/"video"), via (node), reason.
    refused_jumps : list of (str, str)
        Jump edges refused for turning the fish by more than ``max_turn_deg``.
    clamped_frames : int
        Neural-network frames of the current run whose stepped position left the legal
        area and was clamped back onto its border.

    Notes
    -----
    The play table has the columns of ``plan.play`` in docs/design.md; ``goal`` is the
    index of the goal being chased (-1 once all goals are reached) and ``seam`` marks a
    jump, gateway or mode switch into the frame.
    """

    def __init__(self, G, motion, loops, position_table, nn_step, *, legal, body_length, cost_bound,
                 horizon=150, max_turn_deg=135.0, min_progress=None, min_nn_frames=8, max_gateways=4,
                 quadrant_slack_deg=15.0):
        x0, y0, x1, y1 = (float(v) for v in legal)
        if G.number_of_nodes() == 0:
            raise ValueError("the play graph has no nodes")
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"legal must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1; got {legal}")
        self.G, self.nn_step = G, nn_step
        self.legal = (x0, y0, x1, y1)
        self.body_length, self.cost_bound = float(body_length), float(cost_bound)
        self.horizon, self.max_turn_deg = int(horizon), float(max_turn_deg)
        self.min_progress = 0.25 * self.body_length if min_progress is None else float(min_progress)
        self.min_nn_frames, self.max_gateways = int(min_nn_frames), int(max_gateways)
        self.quadrant_slack_deg = float(quadrant_slack_deg)

        video = [n for n, k in G.nodes(data="kind") if k == "video"]
        self._vid = {n: k for k, n in enumerate(video)}
        self._Gv = G.subgraph(video).copy()
        self.refused_jumps = [(u, v) for u, v, a in self._Gv.edges(data=True)
                              if a["kind"] == "jump" and self._turn(u, v) > self.max_turn_deg]
        self._Gv.remove_edges_from(self.refused_jumps)
        self._gw_in = {}
        best_out = {}
        for u, v, a in G.edges(data=True):
            if a["kind"] == "gateway" and G.nodes[u]["kind"] == "db":
                self._gw_in.setdefault(u, []).append((a["cost"], v))
            elif a["kind"] == "gateway" and u in self._vid and a["cost"] < best_out.get(u, (np.inf,))[0]:
                best_out[u] = (a["cost"], v)
        for lst in self._gw_in.values():
            lst.sort()
        self._gw_v = np.array([self._vid[u] for u in best_out], np.int64)
        self._gw_cost = np.array([c for c, _ in best_out.values()], float)
        self._gw_pairs = list(best_out.items())
        db = [n for n, k in G.nodes(data="kind") if k == "db"]
        self._db = (db, np.array([G.nodes[n]["orientation_bin"] for n in db], np.int64),
                    np.array([G.nodes[n]["mode"] for n in db], np.int64))
        self._build_segments(motion, loops, position_table)
        self._cache = OrderedDict()
        self.reset(video[0] if video else db[0], ((x0 + x1) / 2, (y0 + y1) / 2))

    # ---- static data -------------------------------------------------------------------
    def _turn(self, u, v):
        return abs(float(angle_diff(self.G.nodes[v]["heading_deg"], self.G.nodes[u]["heading_deg"])))

    def _build_segments(self, motion, loops, position_table):
        frame = np.asarray(motion["frame"], np.int64)
        row_of = {int(f): r for r, f in enumerate(frame)}
        x, y, h = (np.asarray(motion[k], float) for k in ("x", "y", "heading_deg"))
        pairs = list(zip(np.asarray(position_table["from"]).tolist(), np.asarray(position_table["to"]).tolist()))
        pairs += list(zip(np.asarray(loops["start"]).tolist(), np.asarray(loops["end"]).tolist()))
        seen, segs = set(), []
        for f, t in pairs:
            f, t = int(f), int(t)
            if t <= f or (f, t) in seen:
                continue
            seen.add((f, t))
            if not all(self._Gv.has_edge(video_node(n), video_node(n + 1)) for n in range(f, t)):
                continue
            rows = np.array([row_of[n] for n in range(f, t + 1)])
            rel = np.stack([x[rows] - x[rows[0]], y[rows] - y[rows[0]]], axis=1)
            if not np.any(rel[-1]):
                continue
            cost = sum(self._Gv.edges[video_node(n), video_node(n + 1)]["cost"] for n in range(f, t))
            turn = float(np.sum(angle_diff(h[rows[1:]], h[rows[:-1]])))
            segs.append((f, t, rel, cost, turn, float(screen_angle(*rel[-1]))))
        n_max = max((t - f for f, t, *_ in segs), default=0)
        self._seg_rel = np.full((len(segs), n_max + 1, 2), np.nan)
        for k, (f, t, rel, *_) in enumerate(segs):
            self._seg_rel[k, : t - f + 1] = rel
        self._seg_from = np.array([s[0] for s in segs], np.int64)
        self._seg_start = np.array([self._vid[video_node(s[0])] for s in segs], np.int64)
        self._seg_len = np.array([s[1] - s[0] for s in segs], np.int64)
        self._seg_cost = np.array([s[3] for s in segs], float)
        self._seg_turn = np.array([s[4] for s in segs], float)
        self._seg_angle = np.array([s[5] for s in segs], float)

    def _reach(self, source):
        """Cost-bounded Dijkstra from ``source``: costs, fish offsets and paths (cached)."""
        if source in self._cache:
            self._cache.move_to_end(source)
            return self._cache[source]
        dist, paths = nx.single_source_dijkstra(self._Gv, source, cutoff=self.cost_bound, weight="cost")
        cost = np.full(len(self._vid), np.inf)
        off = np.zeros((len(self._vid), 2))
        n_steps = np.zeros(len(self._vid), np.int64)
        for v, d in dist.items():  # finalisation order: a node's predecessor comes first
            cost[self._vid[v]] = d
            n_steps[self._vid[v]] = len(paths[v]) - 1
            if len(paths[v]) > 1:
                e = self._Gv.edges[paths[v][-2], v]
                off[self._vid[v]] = off[self._vid[paths[v][-2]]] + (e["dx"], e["dy"])
        self._cache[source] = (cost, off, n_steps, paths)
        if len(self._cache) > 64:
            self._cache.popitem(last=False)
        return self._cache[source]

    def _inside(self, pts):
        x0, y0, x1, y1 = self.legal
        return (pts[..., 0] >= x0) & (pts[..., 0] <= x1) & (pts[..., 1] >= y0) & (pts[..., 1] <= y1)

    # ---- decisions ---------------------------------------------------------------------
    def _video_plan(self, source, xy, goal):
        """Nodes to play after ``source`` toward ``goal`` (None: any legal segment), or (None, reason).

        Among the segments that serve the goal's quadrant, the one that brings the fish
        closer to the goal fastest (progress per played frame, counting the way there)
        wins; it is played up to its closest approach.
        """
        cost, off, n_steps, paths = self._reach(source)
        xy = np.asarray(xy, float)
        ok = np.isfinite(cost[self._seg_start])
        if goal is not None:
            lo = 90.0 * (int(quadrant(*(goal - xy))) - 1)
            a = np.mod(self._seg_angle - lo + self.quadrant_slack_deg, 360.0)
            ok &= a <= 90.0 + 2 * self.quadrant_slack_deg
        if not ok.any():
            return None, "no segment toward the goal within the cost bound"
        ok &= np.abs(self._seg_turn) <= self.max_turn_deg
        if not ok.any():
            return None, "every segment toward the goal turns the fish around"
        idx = np.flatnonzero(ok)
        pos = xy + off[self._seg_start[idx]][:, None, :] + self._seg_rel[idx]
        rows = np.arange(len(idx))
        if goal is None:
            k = self._seg_len[idx]
            good = np.ones(len(idx), bool)
            score = cost[self._seg_start[idx]] + self._seg_cost[idx]
        else:
            d = np.hypot(*np.moveaxis(pos - goal, -1, 0))
            d[np.isnan(d)] = np.inf
            hit = d <= self.body_length
            k = np.where(hit.any(1), hit.argmax(1), d.argmin(1))
            progress = np.hypot(*(goal - xy)) - d[rows, k]
            good = hit.any(1) | (progress >= self.min_progress)
            score = -progress / (n_steps[self._seg_start[idx]] + np.maximum(k, 1))
        legal_prefix = np.cumprod(self._inside(pos), axis=1).astype(bool)[rows, k]
        good &= (k > 0) & (n_steps[self._seg_start[idx]] + k <= self.horizon)
        cand = good & legal_prefix
        if not cand.any():
            if good.any():
                return None, "it would leave the legal area"
            return None, "no segment makes progress within the horizon"
        for c in np.flatnonzero(cand)[np.argsort(score[cand], kind="stable")]:
            path = paths[video_node(self._seg_from[idx[c]])]
            if not self._inside(xy + off[[self._vid[n] for n in path]]).all():
                continue
            f = int(self._seg_from[idx[c]])
            nodes = path[1:] + [video_node(f + s) for s in range(1, int(k[c]) + 1)]
            return self._truncate(source, xy, goal, nodes), ""
        return None, "the way to every segment leaves the legal area"

    def _truncate(self, source, xy, goal, nodes):
        """Cut a plan at the first frame within a body length of the goal."""
        if goal is not None:
            steps = [self._Gv.edges[u, v] for u, v in zip([source] + nodes[:-1], nodes)]
            pos = xy + np.cumsum([(e["dx"], e["dy"]) for e in steps], axis=0)
            hit = np.flatnonzero(np.hypot(*(pos - goal).T) <= self.body_length)
            if len(hit):
                nodes = nodes[: hit[0] + 1]
        return nodes

    def _nn_entry(self, source, xy):
        """Nodes to play to the nearest legal gateway, ending on its database image."""
        cost, off, _, paths = self._reach(source)
        total = cost[self._gw_v] + self._gw_cost
        for g in np.argsort(total, kind="stable"):
            if not np.isfinite(total[g]):
                break
            (v, (_, d)) = self._gw_pairs[g]
            if self._inside(np.asarray(xy) + off[[self._vid[n] for n in paths[v]]]).all():
                return paths[v][1:] + [d], "gateway"
        names, bins, modes = self._db
        a = self.G.nodes[source]
        bin_gap = np.abs((bins - int(orientation_bin(a["heading_deg"])) + 12) % 24 - 12)
        return [names[np.lexsort((modes != a["mode"], bin_gap))[0]]], "no gateway within the cost bound"

    # ---- interactive API ---------------------------------------------------------------
    def reset(self, start_node, xy):
        """Start a new run at ``start_node`` ("v:<frame>" or "d:<image>") at world position ``xy``."""
        xy = np.asarray(xy, float)
        if not self._inside(xy):
            raise ValueError(f"start position {tuple(xy)} is outside the legal area {self.legal}")
        if start_node not in self.G:
            raise ValueError(f"start node {start_node!r} is not in the graph")
        self._node, self._xy, self._t = start_node, xy, 0
        self._queue, self._goals, self._goal_idx = deque(), [], 0
        self._nn_frames, self.switches, self.clamped_frames = 0, [], 0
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
        heading = self._state["heading_deg"] if self._mode == "nn" else self.G.nodes[self._node]["heading_deg"]
        return {"frame": self._t, "node": self._node, "mode": self._mode, "x": float(self._xy[0]),
                "y": float(self._xy[1]), "heading_deg": float(heading),
                "goal": self._goal_idx if self._goal_idx < len(self._goals) else -1, "seam": bool(seam)}

    def _video_frame(self):
        if not self._queue:
            nodes, reason = self._video_plan(self._node, self._xy, self._goal())
            if nodes is None:
                nodes, how = self._nn_entry(self._node, self._xy)
                self._why_nn = f"{reason}; {how}"
            self._queue.extend(nodes)
        node = self._queue.popleft()
        if node not in self._vid:
            self._node, self._mode, self._nn_frames = node, "nn", 0
            self._state = self._db_state(node)
            self.switches.append({"frame": self._t, "to": "nn", "via": node, "reason": self._why_nn})
            return self._row(seam=True)
        e = self._Gv.edges[self._node, node]
        self._xy = self._xy + (e["dx"], e["dy"])
        self._node = node
        return self._row(seam=e["kind"] != "play")

    def _nn_frame(self):
        goal = self._goal()
        if self._nn_frames >= self.min_nn_frames:
            for _, v in self._gw_in.get(self._node, [])[: self.max_gateways]:
                if v not in self._vid or abs(float(angle_diff(self.G.nodes[v]["heading_deg"],
                                                              self._state["heading_deg"]))) > self.max_turn_deg:
                    continue
                nodes, _ = self._video_plan(v, self._xy, goal)
                if nodes:
                    self._node, self._mode, self._state = v, "video", None
                    self._queue = deque(nodes)
                    self.switches.append({"frame": self._t, "to": "video", "via": v,
                                          "reason": "a gateway leads to a segment toward the goal"})
                    return self._row(seam=True)
        x0, y0, x1, y1 = self.legal
        target = goal if goal is not None else np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        state = dict(self.nn_step(dict(self._state), target))
        # The network steers toward the goal but does not know the tank walls.
        inside = (x0 <= state["x"] <= x1) and (y0 <= state["y"] <= y1)
        self.clamped_frames += not inside
        state["x"], state["y"] = float(np.clip(state["x"], x0, x1)), float(np.clip(state["y"], y0, y1))
        self._state, self._xy = state, np.array([state["x"], state["y"]])
        self._node = f"d:{int(state['image'])}"
        self._nn_frames += 1
        return self._row(seam=False)
