"""The game-engine bundle: sprite atlas, node-link graph, policy tables and the motion model as ONNX.

Everything here is pure (numpy in, plain dicts and bytes out); :mod:`fishflow.app.export_bundle` reads a run
from the store and writes the files.

Steering with tables (Schödl & Essa's cost-to-go tables)
--------------------------------------------------------
Transitions are rotation-invariant (:mod:`fishflow.core.graph`, :mod:`fishflow.core.planner`): a video step
(play edge ``r -> r + 1`` or jump ``i -> j``) moves the fish by the source displacement of the node it
leaves, turned by the fish's accumulated rotation ``theta``, and a jump then adds its ``rot`` to
``theta``. The fish's heading in the world is the node's ``heading_deg + theta``. A fixed world goal
direction is therefore not a property of a node, but the goal direction *relative to the fish's heading*
is: the tables are indexed by (node, relative direction bin). With ``rho`` the goal's bearing minus the
fish's world heading,

- a video edge ``u -> v`` makes progress ``step_u . unit(heading_u + rho)`` toward the goal (the same in
  every frame the fish may be turned to) and leaves the fish with ``rho' = rho - turn``, ``turn`` the
  edge's ``turn_deg`` (heading change plus ``rot``);
- a gateway (video <-> database image) keeps position and world heading: ``rho' = rho``;
- on a database node the fish may *swim* (the neural-network mode's fallback: the image turned toward
  the goal by at most ``turn_rate_deg`` and moved ``speed_px`` along its new heading).

Value iteration (Video Textures' future cost; Schödl & Essa's cost-to-go) gives
``V(n, b) = min_e [cost_e - progress_e(b) / speed + gamma * V(dst_e, b')]`` where ``b'`` falls between
two bins and the value is interpolated linearly between them (small turns add up instead of rounding
away). The swim costs ``nn_cost`` per frame, so the graph's video is preferred wherever it leads the
right way. A client needs the tables and the edge list only: it bins ``rho`` to the nearest of ``K``
directions and plays ``best_edge[node][bin]`` (:class:`TableClient`, and ``player.js`` of the bundle).
"""
from __future__ import annotations

import json
import math

import numpy as np

from .geometry import angle_diff, screen_angle, unit_vector

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "SWIM",
    "TableClient",
    "atlas_json",
    "graph_json",
    "onnx_check",
    "onnx_model",
    "pack_atlas",
    "policy_json",
    "policy_tables",
]

FORMAT, FORMAT_VERSION = "fishflow-bundle", 1
SWIM = -1  # best_edge of a database node that swims on (no graph edge)
PAGE = 2048  # atlas page side: what every WebGL and game-engine texture takes
PAD = 2  # transparent pixels around each sprite against bleeding when a texture is filtered


# ---- atlas ------------------------------------------------------------------------------------------

def _trim(alpha):
    """Bounding box (x0, y0, x1, y1) of the visible pixels (a 1 x 1 box for an empty sprite)."""
    rows, cols = np.flatnonzero(alpha.any(axis=1)), np.flatnonzero(alpha.any(axis=0))
    if not len(rows):
        return 0, 0, 1, 1
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def pack_atlas(sprites, *, page=PAGE, pad=PAD):
    """Pack trimmed sprites onto pages by shelves (tallest first).

    Parameters
    ----------
    sprites : sequence of ndarray of shape (S, S, 4), uint8
        BGRA sprites (OpenCV channel order), fish position on the centre pixel ``(S // 2, S // 2)``.
    page : int
        Largest page side, px.
    pad : int
        Transparent margin kept around each sprite, px.

    Returns
    -------
    pages : list of ndarray of shape (h, w, 4), uint8
        BGRA pages; the last one cropped to what it holds.
    places : list of dict
        Per sprite: ``page``, ``frame`` (x, y, w, h on its page), ``trim`` (x, y of the trimmed box in
        the untrimmed sprite) and ``source`` (w, h of the untrimmed sprite).

    Examples
    --------
    >>> s = np.zeros((9, 9, 4), np.uint8); s[3:6, 2:8] = 255
    >>> pages, places = pack_atlas([s, s], page=64, pad=1)
    >>> places[1]["frame"], places[1]["trim"], len(pages)
    ({'x': 9, 'y': 1, 'w': 6, 'h': 3}, {'x': 2, 'y': 3}, 1)
    """
    boxes = [_trim(np.asarray(s)[..., 3] > 0) for s in sprites]
    sizes = [(x1 - x0, y1 - y0) for x0, y0, x1, y1 in boxes]
    if any(w + 2 * pad > page or h + 2 * pad > page for w, h in sizes):
        raise ValueError(f"a sprite is larger than an atlas page of {page} px")
    order = sorted(range(len(sprites)), key=lambda k: (-sizes[k][1], k))
    places, used = [None] * len(sprites), []
    p, x, y, shelf = 0, 0, 0, 0
    for k in order:
        w, h = sizes[k][0] + 2 * pad, sizes[k][1] + 2 * pad
        if x + w > page:  # next shelf
            x, y, shelf = 0, y + shelf, 0
        if y + h > page:  # next page
            used.append((p, page, y))
            p, x, y, shelf = p + 1, 0, 0, 0
        places[k] = {"page": p, "frame": {"x": x + pad, "y": y + pad, "w": sizes[k][0], "h": sizes[k][1]},
                     "trim": {"x": boxes[k][0], "y": boxes[k][1]},
                     "source": {"w": int(np.asarray(sprites[k]).shape[1]), "h": int(np.asarray(sprites[k]).shape[0])}}
        x, shelf = x + w, max(shelf, h)
    n_pages = p + 1 if sprites else 0
    extent = {q: (page, page) for q in range(n_pages)}
    if sprites:
        last = [places[k] for k in range(len(sprites)) if places[k]["page"] == p]
        extent[p] = (max(pl["frame"]["x"] + pl["frame"]["w"] + pad for pl in last),
                     max(pl["frame"]["y"] + pl["frame"]["h"] + pad for pl in last))
    pages = [np.zeros((extent[q][1], extent[q][0], 4), np.uint8) for q in range(n_pages)]
    for k, pl in enumerate(places):
        f, t = pl["frame"], pl["trim"]
        pages[pl["page"]][f["y"]:f["y"] + f["h"], f["x"]:f["x"] + f["w"]] = \
            np.asarray(sprites[k])[t["y"]:t["y"] + f["h"], t["x"]:t["x"] + f["w"]]
    return pages, places


def atlas_json(names, places, pages, page_files, info, *, version="0"):
    """The atlas index in the multi-page layout TexturePacker writes for Phaser 3 (``textures``).

    Parameters
    ----------
    names : list of str
        Frame name of each sprite: the graph node ("v:<row>", "d:<image>").
    places, pages
        From :func:`pack_atlas`.
    page_files : list of str
        File name of each page.
    info : list of dict
        Per sprite: ``kind`` ("video"/"db"), ``heading_deg``, ``mode``, ``dx``, ``dy``, copied into its frame.

    Returns
    -------
    dict
        ``textures``: one entry per page (``image``, ``format``, ``size``, ``scale``, ``frames``); each frame
        has ``filename``, ``frame``, ``rotated``, ``trimmed``, ``spriteSourceSize``, ``sourceSize``,
        ``pivot`` and ``anchor`` (the fish's position, as a fraction of the untrimmed sprite: the centre of
        its centre pixel) and fishflow's ``kind``, ``heading_deg``, ``mode``, ``dx``, ``dy``.
    """
    textures = [{"image": f, "format": "RGBA8888", "size": {"w": int(p.shape[1]), "h": int(p.shape[0])}, "scale": 1,
                 "frames": []} for f, p in zip(page_files, pages)]
    for name, pl, extra in zip(names, places, info):
        f, t, s = pl["frame"], pl["trim"], pl["source"]
        pivot = {"x": round((s["w"] // 2 + 0.5) / s["w"], 6), "y": round((s["h"] // 2 + 0.5) / s["h"], 6)}
        textures[pl["page"]]["frames"].append({
            "filename": name, "frame": dict(f), "rotated": False,
            "trimmed": (f["w"], f["h"]) != (s["w"], s["h"]),
            "spriteSourceSize": {"x": t["x"], "y": t["y"], "w": f["w"], "h": f["h"]},
            "sourceSize": dict(s), "pivot": pivot, "anchor": dict(pivot), **extra})
    return {"textures": textures,
            "meta": {"app": "fishflow", "version": version, "format": "RGBA8888", "scale": "1",
                     "note": "frames are graph nodes; a frame is drawn with its pivot on the fish position "
                             "and turned counter-clockwise on screen by the fish's rotation"}}


# ---- graph ------------------------------------------------------------------------------------------

def _edge_turn(G, u, v, a):
    if a["kind"] == "gateway":
        return 0.0
    return float(angle_diff(G.nodes[v]["heading_deg"] + a["rot"], G.nodes[u]["heading_deg"]))


def graph_json(G, *, max_turn_deg=180.0, start=None):
    """The play graph as node-link JSON (networkx's ``node_link_graph(..., edges="links")`` reads it).

    Parameters
    ----------
    G : networkx.DiGraph
        Play graph (:func:`fishflow.core.graph.build_graph`, after ``largest_scc``).
    max_turn_deg : float
        Jumps that turn the fish on screen by more than this are left out (the planner refuses them).
    start : (str, float, float), optional
        Start node and position, kept in ``graph.start``.

    Returns
    -------
    dict
        ``directed``, ``multigraph``, ``graph`` (counts and ``start``), ``nodes`` (``id``, ``kind``,
        ``index``, ``heading_deg``, ``mode``, ``motion_area``, ``dx``, ``dy``), ``links`` (``id`` = position,
        ``source``, ``target``, ``kind`` play/jump/gateway, ``cost``, ``dx``, ``dy``, ``rot``, ``turn_deg``,
        ``loop``). Video nodes come first, in row order, then database images.
    """
    video = sorted((a["index"], n) for n, a in G.nodes(data=True) if a["kind"] == "video")
    db = sorted((a["index"], n) for n, a in G.nodes(data=True) if a["kind"] == "db")
    names = [n for _, n in video] + [n for _, n in db]
    nodes = []
    for n in names:
        a = G.nodes[n]
        nodes.append({"id": n, "kind": a["kind"], "index": int(a["index"]),
                      "heading_deg": round(float(a["heading_deg"]), 4), "mode": int(a["mode"]),
                      "motion_area": round(float(a["motion_area"]), 6),
                      "dx": round(float(a["dx"]), 4), "dy": round(float(a["dy"]), 4)})
    pos = {n: k for k, n in enumerate(names)}
    order = {"play": 0, "jump": 1, "gateway": 2}
    edges = sorted(G.edges(data=True), key=lambda e: (pos[e[0]], order[e[2]["kind"]], pos[e[1]]))
    links, refused = [], 0
    for u, v, a in edges:
        turn = _edge_turn(G, u, v, a)
        if a["kind"] == "jump" and abs(turn) > max_turn_deg:
            refused += 1
            continue
        links.append({"id": len(links), "source": u, "target": v, "kind": a["kind"],
                      "cost": round(float(a["cost"]), 6), "dx": round(float(a["dx"]), 4),
                      "dy": round(float(a["dy"]), 4), "rot": round(float(a["rot"]), 4),
                      "turn_deg": round(turn, 4), "loop": int(a["loop"])})
    meta = {"video_nodes": len(video), "db_nodes": len(db), "refused_jumps": refused,
            "max_turn_deg": float(max_turn_deg)}
    if start is not None:
        meta["start"] = {"node": start[0], "x": round(float(start[1]), 3), "y": round(float(start[2]), 3)}
    return {"directed": True, "multigraph": False, "graph": meta, "nodes": nodes, "links": links}


# ---- policy tables ----------------------------------------------------------------------------------

def _arrays(graph):
    """Node and edge arrays of a :func:`graph_json` document."""
    nodes, links = graph["nodes"], graph["links"]
    pos = {n["id"]: k for k, n in enumerate(nodes)}
    col = lambda key, seq: np.array([x[key] for x in seq], float)  # noqa: E731
    return {"heading": col("heading_deg", nodes), "dx": col("dx", nodes), "dy": col("dy", nodes),
            "is_db": np.array([n["kind"] == "db" for n in nodes]),
            "src": np.array([pos[e["source"]] for e in links], np.int64),
            "dst": np.array([pos[e["target"]] for e in links], np.int64),
            "cost": col("cost", links), "turn": col("turn_deg", links),
            "video_edge": np.array([e["kind"] != "gateway" for e in links], bool)}


def _progress(dx, dy, heading, rho):
    """Source displacement ``(dx, dy)`` of a node of ``heading`` projected on the direction ``rho`` off
    the fish's heading (turning the whole scene leaves a projection unchanged)."""
    u = unit_vector(np.asarray(heading)[..., None] + rho)
    return np.asarray(dx)[..., None] * u[..., 0] + np.asarray(dy)[..., None] * u[..., 1]


def _interp(V, dst, pos):
    """``V[dst]`` at fractional bins ``pos`` (E, K), linear between neighbouring bins, circular."""
    K = V.shape[1]
    k0 = np.floor(pos).astype(np.int64)
    f = pos - k0
    return (1.0 - f) * V[dst[:, None], k0 % K] + f * V[dst[:, None], (k0 + 1) % K]


def _swim_turn(rho, turn_rate):
    return np.clip(rho, -turn_rate, turn_rate)


def policy_tables(graph, *, speed, turn_rate, directions=16, gamma=0.97, progress_weight=1.0, nn_cost=0.5,
                  tol=1e-6, max_iter=5000):
    """Cost-to-go and best next edge of every (node, relative goal direction) by value iteration.

    Parameters
    ----------
    graph : dict
        :func:`graph_json` document.
    speed : float
        The source's median speed, px/frame: progress is counted in frames swum at it, and the swim
        fallback moves at it.
    turn_rate : float
        Largest heading change of one swim frame, deg (the source's 95th percentile).
    directions : int
        K, the relative goal directions; bin ``b`` is ``b * 360 / K`` deg counter-clockwise of the fish's
        heading (0: straight ahead).
    gamma : float
        Discount per frame (horizon about ``1 / (1 - gamma)`` frames).
    progress_weight : float
        Reward of one frame swum straight toward the goal at ``speed``, in the graph's cost units.
    nn_cost : float
        Cost of one swim frame on a database image (the neural-network mode's fallback).

    Returns
    -------
    dict
        ``cost_to_go`` (N, K) float64, ``best_edge`` (N, K) int64 (link id, or ``SWIM`` on a database node
        that swims on), ``iterations``, ``residual`` and the parameters.
    """
    a = _arrays(graph)
    K, N = int(directions), len(graph["nodes"])
    if K < 4:
        raise ValueError(f"directions must be at least 4; got {K}")
    if not 0 < gamma < 1:
        raise ValueError(f"gamma must be in (0, 1); got {gamma}")
    w = 360.0 / K
    rho = np.arange(K) * w
    rho = np.where(rho > 180.0, rho - 360.0, rho)
    src, dst = a["src"], a["dst"]
    # edge costs (E, K) and where each edge leaves the relative direction (fractional bins)
    prog = np.where(a["video_edge"][:, None], _progress(a["dx"][src], a["dy"][src], a["heading"][src], rho), 0.0)
    c = a["cost"][:, None] - progress_weight * prog / speed
    pos = (np.arange(K)[None, :] - np.where(a["video_edge"], a["turn"], 0.0)[:, None] / w)
    db = np.flatnonzero(a["is_db"])
    after = rho - _swim_turn(rho, turn_rate)
    swim_c = nn_cost - progress_weight * np.cos(np.radians(after))  # moves `speed` along its new heading
    swim_pos = np.broadcast_to(after / w, (len(db), K))
    V = np.zeros((N, K))
    order = np.argsort(src, kind="stable")
    starts = np.searchsorted(src[order], np.arange(N))
    has_out = np.bincount(src, minlength=N) > 0
    if not has_out[~a["is_db"]].all():
        raise ValueError("a video node has no way on: the graph must be a strongly connected component")
    for it in range(1, max_iter + 1):
        Q = c + gamma * _interp(V, dst, pos)
        best = np.full((N, K), np.inf)
        best[has_out] = np.minimum.reduceat(Q[order], starts[has_out], axis=0)
        if len(db):
            best[db] = np.minimum(best[db], swim_c + gamma * _interp(V, db, swim_pos))
        residual = float(np.max(np.abs(best - V))) if N else 0.0
        V = best
        if residual < tol:
            break
    Q = c + gamma * _interp(V, dst, pos)
    choice = np.full((N, K), SWIM, np.int64)
    qbest = np.full((N, K), np.inf)
    if len(db):
        qbest[db] = swim_c + gamma * _interp(V, db, swim_pos)
    for e in np.argsort(Q.min(axis=1), kind="stable"):  # cheapest edge of each source, in link order on ties
        better = Q[e] < qbest[src[e]] - 1e-12
        choice[src[e], better] = e
        qbest[src[e], better] = Q[e, better]
    return {"cost_to_go": V, "best_edge": choice, "iterations": it, "residual": residual, "directions": K,
            "bin_width_deg": w, "gamma": float(gamma), "progress_weight": float(progress_weight),
            "nn_cost": float(nn_cost), "speed_px": float(speed), "turn_rate_deg": float(turn_rate)}


def policy_json(graph, tables):
    """The tables as JSON: per node (in ``graph`` order) its K costs-to-go and best edges."""
    keys = ("directions", "bin_width_deg", "gamma", "progress_weight", "nn_cost", "speed_px", "turn_rate_deg",
            "iterations", "residual")
    return {**{k: tables[k] for k in keys}, "swim": SWIM,
            "bins": "bin b: goal bearing minus the fish's world heading = b * bin_width_deg, counter-clockwise "
                    "on screen; the nearest bin: floor(rho / bin_width_deg + 0.5) mod directions",
            "cost": "Q(e, b) = cost_e - progress_weight * progress_e(b) / speed_px + gamma * V(target_e, b'), "
                    "progress_e(b) = (dx, dy of the source node) . unit(heading_deg + rho_b), b' = b - "
                    "turn_deg_e / bin_width_deg (gateways: b), V linear between neighbouring bins; a swim "
                    "frame costs nn_cost - progress_weight * cos(rho_b - clip(rho_b, +-turn_rate_deg))",
            "nodes": [n["id"] for n in graph["nodes"]],
            "cost_to_go": np.round(tables["cost_to_go"], 4).tolist(),
            "best_edge": tables["best_edge"].tolist()}


# ---- the motion model as ONNX -----------------------------------------------------------------------

def onnx_model(weights, *, opset=17):
    """The motion model (:func:`fishflow.core.model.predict`) as an ONNX graph, float32.

    ``x (n, I) -> (x - in_mean) / in_std -> sigmoid(x W1^T + b1) -> (h W2^T + b2) * out_std + out_mean``;
    input ``x`` is ``(motion_area, mode, displacement, turn_deg)``, output ``y`` is
    ``(motion_area, mode)`` after the model's interval.

    Returns
    -------
    bytes
        The serialised ``ModelProto`` (checked with ``onnx.checker``).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    f32 = lambda k, v=None: numpy_helper.from_array(np.asarray(weights[k] if v is None else v, np.float32), k)  # noqa: E731
    W1, W2 = np.asarray(weights["W1"]), np.asarray(weights["W2"])
    (H, I), O = W1.shape, W2.shape[0]
    inits = [f32("in_mean"), f32("in_std"), f32("W1T", W1.T), f32("b1"), f32("W2T", W2.T), f32("b2"),
             f32("out_std"), f32("out_mean")]
    nodes = [helper.make_node("Sub", ["x", "in_mean"], ["xc"]),
             helper.make_node("Div", ["xc", "in_std"], ["xn"]),
             helper.make_node("MatMul", ["xn", "W1T"], ["z1"]),
             helper.make_node("Add", ["z1", "b1"], ["a1"]),
             helper.make_node("Sigmoid", ["a1"], ["h"]),
             helper.make_node("MatMul", ["h", "W2T"], ["z2"]),
             helper.make_node("Add", ["z2", "b2"], ["yn"]),
             helper.make_node("Mul", ["yn", "out_std"], ["ys"]),
             helper.make_node("Add", ["ys", "out_mean"], ["y"])]
    graph = helper.make_graph(
        nodes, "fishflow_motion_model",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", I])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", O])], initializer=inits)
    model = helper.make_model(graph, producer_name="fishflow", opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8  # readable by onnxruntime >= 1.10 and the engines' importers
    model.doc_string = (f"fishflow motion model, a {I}-{H}-{O} back-propagation network (Lee & Chen 2003, Eq. 4): "
                        "x = (motion_area, mode, displacement_px, turn_deg) at t -> y = (motion_area, mode) at t + delta")
    onnx.checker.check_model(model)
    return model.SerializeToString()


def onnx_check(model_bytes, weights, X):
    """Largest absolute difference between onnxruntime's output and :func:`fishflow.core.model.predict` on X."""
    import onnxruntime as ort

    from .model import predict

    sess = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    X = np.atleast_2d(np.asarray(X, np.float32))
    got = sess.run(["y"], {"x": X})[0]
    want = predict(weights, X.astype(np.float64))
    return float(np.max(np.abs(got.astype(np.float64) - want))) if len(X) else 0.0


# ---- a client of the tables -------------------------------------------------------------------------

class TableClient:
    """Steer a fish with the bundle's tables alone (the reference for ``player.js``).

    Parameters
    ----------
    graph, policy : dict
        The bundle's ``graph.json`` and ``policy.json``.
    legal : (x0, y0, x1, y1)
        The fish stays inside.
    min_swim_frames : int
        After the walls force the fish off the graph, it swims at least this many frames.

    Notes
    -----
    One :meth:`step` plays one frame. On a video node the fish takes ``best_edge`` of its relative goal
    bin; when that step would leave the legal area it takes the best edge that stays (by ``Q`` computed
    from the tables), and with none it leaves the graph through its cheapest gateway, or, without one,
    onto the database image nearest its heading (a seam). On a database image it swims (turns toward the
    goal by at most ``turn_rate_deg``, moves ``speed_px``, kept inside the legal area) or takes a gateway
    back, as the table says. A bundle without database images holds the fish at the legal area's edge.
    """

    def __init__(self, graph, policy, *, legal, min_swim_frames=8):
        self.nodes, self.links = graph["nodes"], graph["links"]
        self.pos = {n["id"]: k for k, n in enumerate(self.nodes)}
        self.out = [[] for _ in self.nodes]
        for e in self.links:
            self.out[self.pos[e["source"]]].append(e)
        self.V = np.asarray(policy["cost_to_go"], float)
        self.best = np.asarray(policy["best_edge"], np.int64)
        self.p = policy
        self.K, self.w = int(policy["directions"]), float(policy["bin_width_deg"])
        self.legal = tuple(float(v) for v in legal)
        self.min_swim = int(min_swim_frames)
        self.db = [k for k, n in enumerate(self.nodes) if n["kind"] == "db"]

    def reset(self, node, xy, heading_deg=None):
        """Start at ``node`` and ``xy``, heading its own way (or turned to ``heading_deg``)."""
        self.k, self.xy = self.pos[node], np.asarray(xy, float)
        own = self.nodes[self.k]["heading_deg"]
        self.H = float(own if heading_deg is None else heading_deg)
        self.swum, self.forced = 0, 0

    def inside(self, xy):
        x0, y0, x1, y1 = self.legal
        return x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1

    def rel(self, goal):
        """The goal's bearing minus the fish's world heading, deg in (-180, 180]."""
        d = np.asarray(goal, float) - self.xy
        return float(angle_diff(screen_angle(d[0], d[1]), self.H))

    def bin(self, rho):
        return math.floor(rho / self.w + 0.5) % self.K  # half up, as player.js rounds

    def q(self, e, rho_b, b):
        """``Q`` of link ``e`` in bin ``b`` (direction ``rho_b``), from the tables."""
        p, u = self.p, self.nodes[self.pos[e["source"]]]
        prog = 0.0
        pos = float(b)
        if e["kind"] != "gateway":
            ux, uy = unit_vector(u["heading_deg"] + rho_b)
            prog = u["dx"] * ux + u["dy"] * uy
            pos = b - e["turn_deg"] / self.w
        k0 = math.floor(pos)
        f = pos - k0
        t = self.pos[e["target"]]
        v = (1 - f) * self.V[t, k0 % self.K] + f * self.V[t, (k0 + 1) % self.K]
        return e["cost"] - p["progress_weight"] * prog / p["speed_px"] + p["gamma"] * v

    def _move(self, e):
        """Where the video step ``e`` leaves the fish (position, and its rotation after the step)."""
        u = self.nodes[self.k]
        theta = self.H - u["heading_deg"]
        r = math.radians(theta)
        c, s = math.cos(r), math.sin(r)
        step = np.array([u["dx"] * c + u["dy"] * s, u["dy"] * c - u["dx"] * s])
        return self.xy + step, theta + e["rot"]

    def step(self, goal):
        """Play one frame toward ``goal`` (x, y); returns the row (node, mode, x, y, heading_deg,
        rotation_deg, seam, how)."""
        rho = self.rel(goal)
        b = self.bin(rho)
        node = self.nodes[self.k]
        if node["kind"] == "video":
            e = self.links[self.best[self.k, b]]
            how = "table"
            if e["kind"] != "gateway" and not self.inside(self._move(e)[0]):
                legal = [x for x in self.out[self.k] if x["kind"] == "gateway" or self.inside(self._move(x)[0])]
                rb = b * self.w
                legal.sort(key=lambda x: self.q(x, rb, b))
                e, how = (legal[0], "wall: best edge that stays inside") if legal else (None, "wall: off the graph")
            if e is None and not self.db:  # nowhere off the graph either: the table's edge, held at the wall
                e, how = self.links[self.best[self.k, b]], "wall: held at the edge"
                xy, theta = self._move(e)
                x0, y0, x1, y1 = self.legal
                self.k, self.xy = self.pos[e["target"]], np.array([min(max(xy[0], x0), x1), min(max(xy[1], y0), y1)])
                self.H = float(np.mod(self.nodes[self.k]["heading_deg"] + theta, 360.0))
                return self._row(seam=e["kind"] == "jump", how=how)
            if e is None:  # no edge stays inside: the database image nearest the fish's heading, turned to it
                k = min(self.db, key=lambda d: abs(float(angle_diff(self.nodes[d]["heading_deg"], self.H))))
                self.k, self.swum, self.forced = k, 0, self.min_swim
                return self._row(seam=True, how=how)
            if e["kind"] == "gateway":
                self.k, self.swum = self.pos[e["target"]], 0
                self.forced = self.min_swim if how != "table" else 0
                return self._row(seam=True, how=how)
            xy, theta = self._move(e)
            self.k, self.xy = self.pos[e["target"]], xy
            self.H = float(np.mod(self.nodes[self.k]["heading_deg"] + theta, 360.0))
            return self._row(seam=e["kind"] == "jump", how=how)
        e = int(self.best[self.k, b])
        if e != SWIM and self.swum >= self.forced:  # back onto the graph, heading kept
            self.k, self.swum = self.pos[self.links[e]["target"]], 0
            return self._row(seam=True, how="table")
        tr = float(self.p["turn_rate_deg"])
        self.H = float(np.mod(self.H + np.clip(rho, -tr, tr), 360.0))
        ux, uy = unit_vector(self.H)
        x0, y0, x1, y1 = self.legal
        self.xy = np.array([min(max(self.xy[0] + self.p["speed_px"] * ux, x0), x1),
                            min(max(self.xy[1] + self.p["speed_px"] * uy, y0), y1)])
        self.swum += 1
        return self._row(seam=False, how="swim")

    def _row(self, seam, how):
        n = self.nodes[self.k]
        return {"node": n["id"], "mode": "video" if n["kind"] == "video" else "nn", "x": float(self.xy[0]),
                "y": float(self.xy[1]), "heading_deg": self.H,
                "rotation_deg": float(angle_diff(self.H, n["heading_deg"])), "seam": bool(seam), "how": how}


def dumps(obj):
    """Compact JSON text of a bundle document."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def png_bytes(bgra, level=6):
    """PNG bytes of a BGRA (or BGR) image at zlib ``level`` (9 is 4x slower than 6 for 3 % less)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.asarray(bgra, np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise ValueError("the image could not be encoded as PNG")
    return buf.tobytes()
