"""The play graph: source frames, database images and the ways between them.

Nodes are ``"v:<frame>"`` (a valid source frame, played in video mode) and
``"d:<image>"`` (a synthetic database image, played in neural-network mode). Edges:

- ``play``: frame n -> n + 1; the fish moves by its source displacement ``dx, dy``;
- ``jump``: transition end i -> start j (a loop, Video Textures, or a jump to another run of the
  library): j stands in for frame i + 1, so the fish moves as it would to i + 1 (``dx, dy`` of i),
  and what follows is turned by ``rot`` degrees (0 unless transitions are rotation-invariant);
- ``gateway``: database image <-> source frame, both directions (paper section 4.3).

Every node and edge carries a fixed set of attributes (``NODE_ATTRS``, ``EDGE_ATTRS``) so
the graph can be stored as plain numeric arrays and rebuilt identically.
"""
from __future__ import annotations

import networkx as nx
import numpy as np

__all__ = ["build_graph", "largest_scc", "to_arrays", "from_arrays", "video_node", "db_node",
           "NODE_ATTRS", "EDGE_ATTRS"]

NODE_ATTRS = {"index": int, "orientation_bin": int, "mode": int, "motion_area": float,
              "heading_deg": float, "dx": float, "dy": float}
EDGE_ATTRS = {"cost": float, "dx": float, "dy": float, "loop": int, "rot": float}
NODE_KINDS = ("video", "db")
EDGE_KINDS = ("play", "jump", "gateway")
_PREFIX = {"video": "v", "db": "d"}


def video_node(frame):
    """Node name of a source frame: ``"v:<frame>"``."""
    return f"v:{int(frame)}"


def db_node(image):
    """Node name of a database image: ``"d:<image>"``."""
    return f"d:{int(image)}"


def _add_cheapest(G, u, v, **attrs):
    old = G.get_edge_data(u, v)
    if old is None or (old["kind"] == attrs["kind"] and attrs["cost"] < old["cost"]):
        G.add_edge(u, v, **attrs)


def build_graph(motion, loops, gateways, db_table, *, play_cost=0.01, jump_cost="cost",
                jump_weight=1.0, gateway_weight=1.0):
    """Build the play graph of one clip.

    Parameters
    ----------
    motion : table
        ``posture.motion``: frame, valid, x, y, heading_deg, orientation_bin, motion_area, mode.
    loops : table
        ``loops.loops``: id, start (j), end (i), cost, future_cost; each row is a jump i -> j.
    gateways : table
        ``gateways.table``: image, frame, distance.
    db_table : table
        ``synth_db.table``: image, orientation_bin, mode, motion_area, heading_deg.
    play_cost : float
        Cost of playing on by one frame; small, so paths prefer the source order.
    jump_cost : {"cost", "future_cost"}
        Which loops column prices a jump.
    jump_weight, gateway_weight : float
        Scale of the jump cost and of the gateway distance (same units as ``play_cost``).

    Returns
    -------
    networkx.DiGraph
        Node attributes: ``kind`` ("video"/"db") and ``NODE_ATTRS`` (``index`` is the frame
        or image number; ``dx, dy`` is the fish's displacement to the next frame when
        playing on, 0 for the last frame of a run and for database images). Edge
        attributes: ``kind`` ("play"/"jump"/"gateway") and ``EDGE_ATTRS`` (``loop`` is the
        loop id of a jump, -1 otherwise). Loops or gateways that touch an invalid frame
        are skipped; of parallel jumps or gateways the cheapest is kept.
    """
    if jump_cost not in ("cost", "future_cost"):
        raise ValueError(f"jump_cost must be 'cost' or 'future_cost'; got {jump_cost!r}")
    frame = np.asarray(motion["frame"], np.int64)
    valid = np.asarray(motion["valid"], bool)
    x, y = (np.asarray(motion[k], float) for k in ("x", "y"))
    row_of = {int(f): r for r, f in enumerate(frame)}
    G = nx.DiGraph()
    for r in np.flatnonzero(valid):
        nxt = row_of.get(int(frame[r]) + 1)
        step = nxt is not None and valid[nxt]
        G.add_node(video_node(frame[r]), kind="video", index=int(frame[r]),
                   orientation_bin=int(motion["orientation_bin"][r]), mode=int(motion["mode"][r]),
                   motion_area=float(motion["motion_area"][r]), heading_deg=float(motion["heading_deg"][r]),
                   dx=float(x[nxt] - x[r]) if step else 0.0, dy=float(y[nxt] - y[r]) if step else 0.0)
    for n in list(G.nodes):
        nxt = video_node(G.nodes[n]["index"] + 1)
        if nxt in G:
            a = G.nodes[n]
            G.add_edge(n, nxt, kind="play", cost=float(play_cost), dx=a["dx"], dy=a["dy"], loop=-1, rot=0.0)
    rot = np.asarray(loops.get("rotation_deg", np.zeros(len(loops["id"]))), float)
    for k in range(len(loops["id"])):
        i, j = video_node(loops["end"][k]), video_node(loops["start"][k])
        c = float(jump_weight) * float(loops[jump_cost][k])
        if i in G and j in G and i != j and np.isfinite(c):
            a = G.nodes[i]
            _add_cheapest(G, i, j, kind="jump", cost=c, dx=a["dx"], dy=a["dy"], loop=int(loops["id"][k]),
                          rot=float(rot[k]))
    for k in range(len(db_table["image"])):
        G.add_node(db_node(db_table["image"][k]), kind="db", index=int(db_table["image"][k]),
                   orientation_bin=int(db_table["orientation_bin"][k]), mode=int(db_table["mode"][k]),
                   motion_area=float(db_table["motion_area"][k]),
                   heading_deg=float(db_table["heading_deg"][k]), dx=0.0, dy=0.0)
    for k in range(len(gateways["image"])):
        d, v = db_node(gateways["image"][k]), video_node(gateways["frame"][k])
        if d not in G:
            raise ValueError(f"gateways row {k}: image {int(gateways['image'][k])} is not in db_table")
        if v in G:
            c = float(gateway_weight) * float(gateways["distance"][k])
            _add_cheapest(G, d, v, kind="gateway", cost=c, dx=0.0, dy=0.0, loop=-1, rot=0.0)
            _add_cheapest(G, v, d, kind="gateway", cost=c, dx=0.0, dy=0.0, loop=-1, rot=0.0)
    return G


def largest_scc(G):
    """Keep the largest strongly connected component of the video part (Motion Graphs).

    Parameters
    ----------
    G : networkx.DiGraph
        A graph from :func:`build_graph`.

    Returns
    -------
    G_kept : networkx.DiGraph
        The kept video nodes, the database nodes with a gateway into them, and the edges
        among those; node and edge order follow ``G``.
    report : dict
        ``component_sizes`` (descending), ``n_video``, ``n_video_kept``, ``cut_frames``
        (sorted int64), ``cut_loops`` (ids of the jumps removed, sorted), ``cut_images``
        (database images without a gateway into the kept part, sorted).

    Notes
    -----
    Inside one strongly connected component every frame can reach every other through
    play and jump edges, so the fish cannot be trapped in a group of loops that never
    leads back (the paper's Fig. 8). Ties between equally large components go to the
    one with the earliest frame.
    """
    video = [n for n, k in G.nodes(data="kind") if k == "video"]
    comps = _video_components(G, video)
    keep = max(comps, key=lambda c: (len(c), -min(G.nodes[n]["index"] for n in c))) if comps else set()
    db_keep = {n for n, k in G.nodes(data="kind")
               if k == "db" and any(v in keep for v in G.successors(n))}
    kept = G.subgraph([n for n in G.nodes if n in keep or n in db_keep]).copy()
    cut_loops = sorted(a["loop"] for u, v, a in G.edges(data=True)
                       if a["kind"] == "jump" and not kept.has_edge(u, v))
    report = {
        "component_sizes": np.array(sorted((len(c) for c in comps), reverse=True), np.int64),
        "n_video": len(video),
        "n_video_kept": len(keep),
        "cut_frames": np.array(sorted(G.nodes[n]["index"] for n in video if n not in keep), np.int64),
        "cut_loops": np.array(cut_loops, np.int64),
        "cut_images": np.array(sorted(G.nodes[n]["index"] for n, k in G.nodes(data="kind")
                                      if k == "db" and n not in db_keep), np.int64),
    }
    return kept, report


def _video_components(G, video):
    """The strongly connected components (sets of node names) of the subgraph of ``G`` on ``video``, by
    scipy's csgraph on the edge arrays (networkx's walk of a subgraph view costs seconds at 36,000
    frames); the components are unique, so the sets are networkx's."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    at = {n: i for i, n in enumerate(video)}
    pairs = np.array([(at[u], at[v]) for u, v in G.edges if u in at and v in at], np.int64).reshape(-1, 2)
    adjacency = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(video),) * 2)
    _, label = connected_components(adjacency.tocsr(), directed=True, connection="strong")
    order = np.argsort(label, kind="stable")
    names = np.array(video, dtype=object)[order]
    return [set(c) for c in np.split(names, np.flatnonzero(np.diff(label[order])) + 1)] if len(video) else []


def to_arrays(G):
    """The graph as a dict of plain numeric 1-D arrays (storable in zarr, no pickles).

    Returns
    -------
    dict
        ``node_kind`` (int8 code into ``NODE_KINDS``) and ``node_<attr>`` for each of
        ``NODE_ATTRS``; ``edge_src``/``edge_dst`` (int64 positions in the node arrays),
        ``edge_kind`` (int8 code into ``EDGE_KINDS``) and ``edge_<attr>`` for each of
        ``EDGE_ATTRS``. Node names are rebuilt from kind and index.
    """
    names = list(G.nodes)
    pos = {n: k for k, n in enumerate(names)}
    nodes = [G.nodes[n] for n in names]
    edges = list(G.edges(data=True))
    dtype = {int: np.int64, float: np.float64}
    out = {"node_kind": np.array([NODE_KINDS.index(a["kind"]) for a in nodes], np.int8)}
    for name, typ in NODE_ATTRS.items():
        out[f"node_{name}"] = np.array([a[name] for a in nodes], dtype[typ])
    out["edge_src"] = np.array([pos[u] for u, _, _ in edges], np.int64)
    out["edge_dst"] = np.array([pos[v] for _, v, _ in edges], np.int64)
    out["edge_kind"] = np.array([EDGE_KINDS.index(a["kind"]) for _, _, a in edges], np.int8)
    for name, typ in EDGE_ATTRS.items():
        out[f"edge_{name}"] = np.array([a[name] for _, _, a in edges], dtype[typ])
    for n, a in zip(names, nodes):
        if n != f"{_PREFIX[a['kind']]}:{a['index']}":
            raise ValueError(f"node {n!r} does not match its kind {a['kind']!r} and index {a['index']}")
    return out


def from_arrays(arrays):
    """Rebuild the graph written by :func:`to_arrays` (same node and edge order and attributes)."""
    kinds = [NODE_KINDS[k] for k in np.asarray(arrays["node_kind"]).tolist()]
    cols = [(name, typ, np.asarray(arrays[f"node_{name}"]).tolist()) for name, typ in NODE_ATTRS.items()]
    nodes = []
    for k, kind in enumerate(kinds):
        attrs = {name: typ(col[k]) for name, typ, col in cols}
        nodes.append((f"{_PREFIX[kind]}:{attrs['index']}", {"kind": kind, **attrs}))
    names = [n for n, _ in nodes]
    ecols = [(name, typ, np.asarray(arrays[f"edge_{name}"]).tolist()) for name, typ in EDGE_ATTRS.items()]
    src, dst = (np.asarray(arrays[k]).tolist() for k in ("edge_src", "edge_dst"))
    G = nx.DiGraph()
    G.add_nodes_from(nodes)
    G.add_edges_from((names[src[k]], names[dst[k]],
                      {"kind": EDGE_KINDS[code], **{name: typ(col[k]) for name, typ, col in ecols}})
                     for k, code in enumerate(np.asarray(arrays["edge_kind"]).tolist()))
    return G
