"""One fish's hybrid play, frame by frame: search, commit, re-plan (as in Motion Graphs)."""
from __future__ import annotations

from collections import deque

import numpy as np

from ..geometry import angle_diff
from .index import PlayIndex, turn_vectors
from .search import Search

__all__ = ["HybridPlanner", "PLAY_COLUMNS"]

PLAY_COLUMNS = ("frame", "node", "mode", "x", "y", "heading_deg", "rotation_deg", "goal", "seam")


class HybridPlanner:
    """Plan and play a fish chasing goals in the hybrid video / neural-network mode.

    Parameters
    ----------
    G : networkx.DiGraph
        Play graph (:func:`fishflow.graph.build_graph`, usually after ``largest_scc``).
    motion, loops, position_table, db_table
        As for :class:`PlayIndex`.
    nn_step : callable
        ``nn_step(state, goal) -> state``; state is a dict with x, y, heading_deg, motion_area, mode,
        image (``fishflow.nnplay.NNPlayer.step``).
    legal : (x0, y0, x1, y1)
        Legal area of the fish position; no output frame lies outside it.
    body_length : float
        A goal is reached when the fish comes within one body length of it.
    cost_bound : float
        Largest graph cost of the way to a segment or gateway.
    horizon : int
        Most frames of a plan; the plan is played in full, then the planner re-plans.
    max_turn_deg : float
        A jump, gateway or played segment that turns the fish by more than this is refused (Fig. 9).
    rotation : bool
        Rotation-invariant transitions: jumps turn what follows by their ``rot``, and a gateway from
        the neural-network mode turns its frame to the fish's heading.
    min_nn_frames : int
        Frames played in neural-network mode before switching back is considered.
    max_gateways : int
        Cheapest gateways of the current database image tried when switching back.
    check_every : int
        In neural-network mode, switching back is tried on every ``check_every``-th frame.
    nn_lookahead : float, optional
        The network is steered at a point this far along the line to the goal (pure pursuit;
        default beyond the turning circle), so it can turn toward a goal that lies near a wall.
    index : PlayIndex, optional
        A prebuilt index of ``G`` (shared by the planners of several viewers or fish).
    seed : int
        Seed of the paces drawn for the plans: each plan swims at the mean speed of a random window of
        the source (``PlayIndex.paces``), so the animation has the source's mix of speeds.
    **search
        ``min_progress``, ``quadrant_slack_deg``, ``min_rate``: see :class:`Search`.

    Attributes
    ----------
    switches : list of dict
        Mode switches of the current run: frame, to ("nn"/"video"), via (node), reason.
    refused_jumps : list of (str, str)
    clamped_frames : int
        Neural-network frames whose stepped position left the legal area and was clamped back.
    speed, turn_rate : float
        The source's median speed (px/frame) and 95th-percentile turn rate (deg/frame).
    decisions : int
        Video searches run in the current run.

    Notes
    -----
    The play table has the columns of ``plan.play`` in docs/design.md: ``heading_deg`` is the fish's
    heading in the world, ``rotation_deg`` the turn its sprite is drawn with (the accumulated rotation
    in video mode, the heading less the database image's in neural-network mode).
    """

    def __init__(self, G, motion, loops, position_table, nn_step, *, legal, body_length, cost_bound,
                 horizon=150, max_turn_deg=135.0, rotation=False, db_table=None, min_nn_frames=8, max_gateways=4,
                 check_every=2, nn_lookahead=None, index=None, seed=0, **search):
        x0, y0, x1, y1 = (float(v) for v in legal)
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"legal must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1; got {legal}")
        self.ix = index or PlayIndex(G, motion, loops, position_table, db_table=db_table, horizon=horizon,
                                     max_turn_deg=max_turn_deg, rotation=rotation)
        if self.ix.n == 0 and not self.ix.db_names:
            raise ValueError("the play graph has no video frame and there is no database image")
        self.search = Search(self.ix, legal=legal, body_length=body_length, cost_bound=cost_bound, **search)
        self.G, self.nn_step, self.legal = G, nn_step, self.search.legal
        self.body_length = float(body_length)
        self.max_turn_deg = self.ix.max_turn_deg
        self.min_nn_frames, self.max_gateways = int(min_nn_frames), int(max_gateways)
        self.check_every = max(1, int(check_every))
        self._seed = int(seed)
        self.speed, self.turn_rate, self.refused_jumps = self.ix.speed, self.ix.turn_rate, self.ix.refused_jumps
        # pure pursuit needs a look-ahead beyond the turning circle, or the fish orbits its target
        radius = self.speed / np.radians(self.turn_rate)
        self.nn_lookahead = (max(0.25 * self.body_length, 3.0 * radius) if nn_lookahead is None
                             else float(nn_lookahead))
        start = self.ix.names[0] if self.ix.n else self.ix.db_names[0]
        self.reset(start, tuple(self.search.centre()))

    # ---- interactive API ---------------------------------------------------------------
    def reset(self, start_node, xy, *, heading_deg=None):
        """Start a new run at ``start_node`` ("v:<row>" or "d:<image>") at world position ``xy``, drawn
        at its own heading (or turned to ``heading_deg`` where transitions may rotate)."""
        xy = np.asarray(xy, float)
        x0, y0, x1, y1 = self.legal
        if not (x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1):
            raise ValueError(f"start position {tuple(xy)} is outside the legal area {self.legal}")
        if start_node not in self.ix.vid and start_node not in self.ix._db_of:
            raise ValueError(f"start node {start_node!r} is not in the graph")
        self._node, self._xy, self._t, self._theta = start_node, xy, 0, 0.0
        self._queue, self._goals, self._goal_idx = deque(), [], 0
        self._nn_frames, self.switches, self.clamped_frames, self.decisions = 0, [], 0, 0
        self._rng = np.random.default_rng(self._seed)
        self._mode = "video" if start_node in self.ix.vid else "nn"
        if self._mode == "nn":
            self._state = self._db_state(start_node, heading_deg)
        else:
            self._state = None
            if heading_deg is not None and self.ix.rotation:
                self._theta = float(angle_diff(heading_deg, self.ix.heading[self.ix.vid[start_node]]))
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

    def plan(self, start_node, start_xy, goals, *, max_frames=5000, heading_deg=None):
        """Play from ``start_node`` at ``start_xy`` until every goal is reached (or ``max_frames``).

        Returns
        -------
        table
            ``plan.play``: frame, node, mode, x, y, heading_deg, rotation_deg, goal, seam.
        """
        self.reset(start_node, start_xy, heading_deg=heading_deg)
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

    def _pace(self):
        paces = self.ix.paces
        return float(paces[self._rng.integers(len(paces))]) if len(paces) else None

    def _db_state(self, node, heading_deg=None):
        heading = self.ix.db_heading_of(node) if heading_deg is None else float(heading_deg)
        k = self.ix._db_of[node]
        return {"x": float(self._xy[0]), "y": float(self._xy[1]), "heading_deg": heading,
                "motion_area": float(self.ix.db_area[k]), "mode": int(self.ix.db_modes[k]),
                "image": int(node[2:])}

    def _row(self, seam):
        if self._mode == "nn":
            heading = self._state["heading_deg"]
            rotation = float(angle_diff(heading, self.ix.db_heading_of(self._node)))
        else:
            rotation = self._theta
            heading = float(np.mod(self.ix.heading[self.ix.vid[self._node]] + rotation, 360.0))
        return {"frame": self._t, "node": self._node, "mode": self._mode, "x": float(self._xy[0]),
                "y": float(self._xy[1]), "heading_deg": float(heading), "rotation_deg": float(rotation),
                "goal": self._goal_idx if self._goal_idx < len(self._goals) else -1, "seam": bool(seam)}

    def _plan_ahead(self, s):
        """Fill the empty queue from video node ``s``: a segment toward the goal, else the way to the
        network."""
        self.decisions += 1
        nodes, reason = self.search.video_plan(s, self._xy, self._theta, self._goal(), pace=self._pace())
        if nodes is None:
            names, how = self.search.nn_entry(s, self._xy, self._theta, self._goal())
            self._why_nn = f"{reason}; {how}"
            self._queue.extend(names)
        else:
            self._queue.extend(self.ix.names[i] for i in nodes)

    def _video_frame(self):
        s = self.ix.vid[self._node]
        if not self._queue:
            self._plan_ahead(s)
        node = self._queue.popleft()
        v = self.ix.vid.get(node)
        if v is None:  # onto a database image: the network takes over at the fish's heading
            heading = self.ix.heading[s] + self._theta
            self._node, self._mode, self._nn_frames = node, "nn", 0
            self._state = self._db_state(node, heading_deg=float(np.mod(heading, 360.0)))
            self.switches.append({"frame": self._t, "to": "nn", "via": node, "reason": self._why_nn})
            return self._row(seam=True)
        play = v == s + 1 and self.ix.nxt[s] == v
        self._xy = self._xy + turn_vectors(self.ix.step[s], self._theta)
        self._theta = float(self._theta + self.ix.jump_rotation(s, v))
        self._node = node
        return self._row(seam=not play)

    def _switch_back(self, goal):
        heading = self._state["heading_deg"]
        for _, iv in self.ix.gw_in.get(self._node, [])[: self.max_gateways]:
            theta = float(angle_diff(heading, self.ix.heading[iv])) if self.ix.rotation else 0.0
            if abs(float(angle_diff(self.ix.heading[iv] + theta, heading))) > self.max_turn_deg or not self._may_show(iv, theta):
                continue
            self.decisions += 1
            nodes, _ = self.search.video_plan(iv, self._xy, theta, goal, pace=self._pace())
            if nodes:
                return iv, theta, nodes
        return None, 0.0, None

    def _may_show(self, v, theta):  # whether video row v, turned by theta, may be shown here (a subclass may say no)
        return True

    def _nn_step(self, state, target):
        """The network's next state from ``state`` toward ``target`` (a subclass may tell it more)."""
        return self.nn_step(state, target)

    def _nn_frame(self):
        goal = self._goal()
        if self._nn_frames >= self.min_nn_frames and (self._nn_frames - self.min_nn_frames) % self.check_every == 0:
            v, theta, nodes = self._switch_back(goal)
            if v is not None:
                self._node, self._mode, self._state, self._theta = self.ix.names[v], "video", None, theta
                self._queue = deque(self.ix.names[i] for i in nodes)
                self.switches.append({"frame": self._t, "to": "video", "via": self._node,
                                      "reason": "a gateway leads to a segment toward the goal"})
                return self._row(seam=True)
        x0, y0, x1, y1 = self.legal
        target = goal if goal is not None else self.search.centre()
        # pure pursuit: the network chases a point at most nn_lookahead along the line to the goal, so
        # its wall look-ahead stays short and it can turn toward a goal near a wall
        ahead = target - self._xy
        dist = float(np.hypot(*ahead))
        if dist > self.nn_lookahead > 0:
            target = self._xy + ahead * (self.nn_lookahead / dist)
        state = dict(self._nn_step(dict(self._state), target))
        # the network steers toward the goal but does not know the tank walls
        inside = (x0 <= state["x"] <= x1) and (y0 <= state["y"] <= y1)
        self.clamped_frames += not inside
        state["x"], state["y"] = float(np.clip(state["x"], x0, x1)), float(np.clip(state["y"], y0, y1))
        self._state, self._xy = state, np.array([state["x"], state["y"]])
        self._node = f"d:{int(state['image'])}"
        self._nn_frames += 1
        return self._row(seam=False)
