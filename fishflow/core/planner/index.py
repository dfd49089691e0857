"""The play graph as arrays for search: built once per run, read by every viewer's planner."""
from __future__ import annotations

import numpy as np

from ..geometry import angle_diff
from ..graph import video_node

__all__ = ["PlayIndex", "turn_vectors", "PACE_WINDOW"]

PACE_WINDOW = 25  # frames over which the source's paces are measured (about a second of swimming)


def turn_vectors(v, deg):
    """Turn displacements ``v`` (..., 2) by ``deg`` degrees counter-clockwise on screen (y down).

    >>> np.round(turn_vectors(np.array([1.0, 0.0]), 90.0), 9).tolist()   # +x turned to point up
    [0.0, -1.0]
    """
    v = np.asarray(v)
    v = v if v.dtype in (np.float32, np.float64) else v.astype(float)
    r = np.radians(np.asarray(deg, float)).astype(v.dtype)
    c, s = np.cos(r), np.sin(r)
    out = np.empty(np.broadcast_shapes(v.shape, c.shape + (2,)), v.dtype)
    out[..., 0] = v[..., 0] * c + v[..., 1] * s
    out[..., 1] = v[..., 1] * c - v[..., 0] * s
    return out


class PlayIndex:
    """The video part of a play graph, its gateways and the database images, as arrays.

    Parameters
    ----------
    G : networkx.DiGraph
        Play graph from :func:`fishflow.graph.build_graph` (usually after
        :func:`fishflow.graph.largest_scc`), built from ``motion``.
    motion : table
        ``posture.motion``: the source positions and headings of the library rows.
    loops : table
        ``loops.loops`` (start, end): transition endpoints are segment entries.
    position_table : table
        ``position_table.table`` (from): its ``from`` rows are segment entries too.
    db_table : table, optional
        ``synth_db.table`` (image, orientation_bin, mode, heading_deg): every database image the
        neural-network mode may show, gateway or not; default the graph's database nodes.
    horizon : int
        Most frames of a segment.
    max_turn_deg : float
        A jump that turns the fish on screen by more than this is left out (``refused_jumps``), and
        a segment that turns it by more is not ``calm``.
    rotation : bool
        Transitions may turn what follows (rotation-invariant library): a switch from the
        neural-network mode onto a gateway frame then turns that frame to the fish's heading.

    Attributes
    ----------
    names, vid : the video nodes in row order and their indices.
    pos, heading, step : (n, 2), (n,), (n, 2): source position, heading and displacement to the next frame.
    speed : float
        Median source displacement per played frame, px.
    turn_rate : float
        95th percentile of the heading change per played frame (at least 1), deg.
    refused_jumps : list of (str, str)
    """

    def __init__(self, G, motion, loops, position_table, *, db_table=None, horizon=150, max_turn_deg=135.0,
                 rotation=False):

        self.G, self.rotation = G, bool(rotation)
        self.horizon, self.max_turn_deg = max(1, int(horizon)), float(max_turn_deg)
        video = sorted((a["index"], n) for n, a in G.nodes(data=True) if a["kind"] == "video")
        self.names = [n for _, n in video]
        self.vid = {n: i for i, n in enumerate(self.names)}
        n = self.n = len(video)
        row_of = {int(f): r for r, f in enumerate(np.asarray(motion["frame"], np.int64).tolist())}
        rows = np.array([row_of[int(f)] for f, _ in video], np.int64)
        self.pos = (np.column_stack([np.asarray(motion["x"], float)[rows], np.asarray(motion["y"], float)[rows]])
                    if n else np.zeros((0, 2)))
        self.heading = np.array([G.nodes[m]["heading_deg"] for m in self.names], float)
        self.step = np.array([[G.nodes[m]["dx"], G.nodes[m]["dy"]] for m in self.names], float).reshape(n, 2)
        self._edges(G)
        self._motion_stats()
        self._index_db(G, db_table)
        self.entries = self._entry_nodes(loops, position_table)
        self.segments = self.segments_from(self.entries)

    def _edges(self, G):
        from scipy.sparse import csr_matrix

        n = self.n
        nxt = np.full(n, -1, np.int64)
        src, dst, cost, jumps, self.refused_jumps = [], [], [], {}, []
        self.gw_in, gw_out = {}, {}
        for u, v, a in G.edges(data=True):
            kind, iu, iv = a["kind"], self.vid.get(u), self.vid.get(v)
            if kind == "play" and iu is not None and iv is not None:
                if iv != iu + 1:
                    raise ValueError(f"play edge {u} -> {v} does not lead to the next frame")
                nxt[iu] = iv
            elif kind == "jump" and iu is not None and iv is not None:
                rot = float(a.get("rot", 0.0))
                if abs(float(angle_diff(self.heading[iv] + rot, self.heading[iu]))) > self.max_turn_deg:
                    self.refused_jumps.append((u, v))
                    continue
                jumps[iu * n + iv] = rot
            elif kind == "gateway" and iu is None and iv is not None:
                self.gw_in.setdefault(u, []).append((a["cost"], iv))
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
        for lst in self.gw_in.values():
            lst.sort()
        self.csr = csr_matrix((np.array(cost, float), (np.array(src, np.int64), np.array(dst, np.int64))),
                              shape=(n, n))
        keys = np.array(sorted(jumps), np.int64)
        self._jump_key, self._jump_rot = keys, np.array([jumps[k] for k in keys.tolist()], float)
        self.nxt = nxt
        self.gw_v = np.array(sorted(gw_out), np.int64)
        self.gw_cost = np.array([gw_out[i][0] for i in self.gw_v], float)
        self.gw_db = [gw_out[i][1] for i in self.gw_v]

    def _motion_stats(self):
        n, nxt = self.n, self.nxt
        # last frame of each play run, and the heading unwrapped along runs (cumulative turn)
        self.run_end = np.arange(n)
        for i in range(n - 2, -1, -1):
            if nxt[i] == i + 1:
                self.run_end[i] = self.run_end[i + 1]
        step_turn = np.zeros(n)
        has = nxt[:-1] == np.arange(1, n) if n else np.zeros(0, bool)
        step_turn[1:][has] = angle_diff(self.heading[1:][has], self.heading[:-1][has])
        self.unwrapped = np.cumsum(step_turn)
        steps = np.flatnonzero(has)
        d = np.hypot(*(self.pos[steps + 1] - self.pos[steps]).T) if len(steps) else np.zeros(0)
        self.speed = float(np.median(d)) if len(d) and np.median(d) > 0 else 1.0
        turns = np.abs(step_turn[1:][has])
        self.turn_rate = max(float(np.percentile(turns, 95)) if len(turns) else 0.0, 1.0)
        # distance swum along each run up to each row, and the paces (mean speeds) of the source's
        # windows of PACE_WINDOW frames: what a lifelike plan's pace is drawn from
        length = np.where(nxt == np.arange(n) + 1, np.hypot(*self.step.T), 0.0) if n else np.zeros(0)
        self.swum = np.concatenate([[0.0], np.cumsum(length)])[:n]
        w = PACE_WINDOW
        r = np.arange(max(n - w, 0))
        whole = self.run_end[r] >= r + w
        self.paces = np.sort((self.swum[r + w][whole] - self.swum[r][whole]) / w) if len(r) else np.zeros(0)

    def _index_db(self, G, db_table):
        if db_table is not None and len(db_table["image"]):
            self.db_names = [f"d:{int(i)}" for i in db_table["image"]]
            self.db_bins = np.asarray(db_table["orientation_bin"], np.int64)
            self.db_modes = np.asarray(db_table["mode"], np.int64)
            self.db_heading = np.asarray(db_table["heading_deg"], float)
            self.db_area = np.asarray(db_table["motion_area"], float)
        else:
            db = [m for m, k in G.nodes(data="kind") if k == "db"]
            self.db_names = db
            self.db_bins = np.array([G.nodes[m]["orientation_bin"] for m in db], np.int64)
            self.db_modes = np.array([G.nodes[m]["mode"] for m in db], np.int64)
            self.db_heading = np.array([G.nodes[m]["heading_deg"] for m in db], float)
            self.db_area = np.array([G.nodes[m]["motion_area"] for m in db], float)
        self._db_of = {name: k for k, name in enumerate(self.db_names)}

    def db_heading_of(self, name):
        """Heading (deg) of database image node ``name``, as drawn before any turn."""
        k = self._db_of.get(name)
        return float(self.db_heading[k]) if k is not None else float(self.G.nodes[name]["heading_deg"])

    def jump_rotation(self, u, v):
        """Rotation (deg) that the step ``u -> v`` (video indices) applies: a jump's, else 0."""
        u, v = np.asarray(u, np.int64), np.asarray(v, np.int64)
        key = u * self.n + v
        k = np.searchsorted(self._jump_key, key)
        k = np.minimum(k, max(len(self._jump_key) - 1, 0))
        hit = (self._jump_key[k] == key) if len(self._jump_key) else np.zeros(key.shape, bool)
        return np.where(hit, self._jump_rot[k] if len(self._jump_rot) else 0.0, 0.0)

    def _entry_nodes(self, loops, position_table):
        frames = np.concatenate([np.asarray(position_table["from"], np.int64).ravel(),
                                 np.asarray(loops["start"], np.int64).ravel(),
                                 np.asarray(loops["end"], np.int64).ravel()])
        idx = [self.vid.get(video_node(f)) for f in np.unique(frames).tolist()]
        return np.array(sorted(i for i in idx if i is not None), np.int64)

    def segments_from(self, entries):
        """Play-on segments from each entry, for lengths k = 0..horizon (arrays over (entry, k)):
        ``rel`` the fish's source displacement (E, K, 2), ``valid`` within the play run, ``calm`` valid
        and turning the fish by at most ``max_turn_deg``, ``swum`` the distance swum (E, K)."""
        entries = np.asarray(entries, np.int64)
        k = np.arange(self.horizon + 1)
        end = entries[:, None] + k[None, :]
        valid = end <= self.run_end[entries][:, None]
        end = np.minimum(end, self.run_end[entries][:, None])
        rel = (self.pos[end] - self.pos[entries][:, None, :]).astype(np.float32)
        turn = np.abs(self.unwrapped[end] - self.unwrapped[entries][:, None])
        swum = (self.swum[end] - self.swum[entries][:, None]).astype(np.float32)
        return rel, valid, valid & (turn <= self.max_turn_deg), swum
