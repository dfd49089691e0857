"""Tasks ``gateways``, ``graph``, ``plan`` and ``render``: the hybrid play (sections 4.3, 5.2)."""
from __future__ import annotations

import cv2
import numpy as np

from ..core import features as ft
from ..core import gateways as gw
from ..core import graph as gr
from ..core import loops as lp
from ..core import nnplay, plots, render as rd
from ..errors import FishflowError
from ..core.planner import HybridPlanner
from ..core.realism import realism
from ..engine.registry import task
from ..store import local_output, open_array, read_rows
from ..io.video import VideoWriter, write_gif
from .model import world_of


def _db_features(db_loc, size, channels, heading):
    return ft.sprite_features(np.asarray(open_array(db_loc, "r")[...]), size=size, channels=channels,
                              heading_deg=heading)


@task("gateways", inputs=("db", "db_table", "x", "frames", "motion"), outputs={"table": "table"},
      sections=("gateways", "features", "loops"))
def gateways(ctx):
    """Source frames that look like each synthetic image (same features and metric): gateways both ways."""
    from .loops import moving_steps, rotation_invariant

    p, fp = ctx.params["gateways"], ctx.params["features"]
    db_table = ctx.input("db_table")
    rotation = rotation_invariant(ctx)
    heading = np.asarray(db_table["heading_deg"], float) if rotation else None
    dbf, = ctx.compute([ctx.delayed(_db_features, ctx.input_location("db"), fp.size, fp.channels, heading,
                                    part="features")], progress=False)
    X = np.asarray(ctx.input("x")[...])
    frames = np.asarray(ctx.input("frames")[...])
    motion = ctx.input("motion")
    r = np.flatnonzero(np.diff(frames) == 1)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(X), 2000), rng.integers(0, len(X), 2000)
    spread = float(np.median(np.linalg.norm(X[a] - X[b], axis=1))) if len(X) else float("nan")
    # the consecutive steps' distances a block of rows at a time (no difference array of all the features)
    steps = np.concatenate([np.linalg.norm(X[q + 1] - X[q], axis=1) for q in np.array_split(r, max(1, len(r) // 4096))])
    typical, how = lp.threshold_scale(steps, moving_steps(motion, frames[r]), spread)
    ctx.note(f"gateway threshold scale {typical:.4g}: {how}")
    bins = np.asarray(motion["orientation_bin"])[frames]
    rows = {"orientation_bin": np.zeros_like(bins) if rotation else bins, "mode": np.asarray(motion["mode"])[frames]}
    db_rows = dict(db_table, orientation_bin=np.zeros_like(db_table["orientation_bin"]) if rotation
                   else db_table["orientation_bin"])
    table = gw.find_gateways(dbf, db_rows, X, rows, frames, threshold=p.threshold_factor * typical,
                             max_per_image=p.max_per_image)
    ctx.out.write_table("table", table)
    ctx.metric("gateways", len(table["image"]))
    ctx.metric("images_with_gateway", len(np.unique(table["image"])) / max(1, len(db_table["image"])))
    ctx.metric("threshold", p.threshold_factor * typical)


@task("graph", inputs=("motion", "loops", "gateways", "db_table"), outputs={"graph": "arrays", "report": "json"},
      sections=("graph",))
def graph(ctx):
    """The networkx transition graph, cut to the largest strongly connected video component."""
    p = ctx.params["graph"]
    G = gr.build_graph(ctx.input("motion"), ctx.input("loops"), ctx.input("gateways"), ctx.input("db_table"),
                       play_cost=p.play_cost, jump_cost=p.jump_cost)
    kept, report = gr.largest_scc(G)
    if report["n_video_kept"] < 2:
        ctx.note("no two frames of the video are joined by loops (the strongly connected part has "
                 f"{report['n_video_kept']}): the animation plays in the neural-network mode only; a larger "
                 "loops.threshold_factor finds more loops")
        kept = G.subgraph([n for n, k in G.nodes(data="kind") if k == "db"]).copy()
        report["n_video_kept"] = 0
    ctx.out.write_arrays("graph", gr.to_arrays(kept))
    ctx.out.write_json("report", report)
    ctx.metric("video_nodes_kept", report["n_video_kept"])
    ctx.metric("video_nodes_cut", report["n_video"] - report["n_video_kept"])
    ctx.metric("loops_cut", len(report["cut_loops"]))
    ctx.metric("edges", kept.number_of_edges())


def make_planner(G, motion, loops, table, weights, db_table, *, legal, length, speeds, turn, delta, pp, seed,
                 rotation, index=None, cls=HybridPlanner, **extra):
    """A hybrid planner (``cls``: HybridPlanner or a subclass, given ``extra`` too) over graph ``G`` with the
    neural-network mode stepped by the motion model."""
    player = nnplay.NNPlayer(weights, db_table, motion, legal=legal, body_length=length, delta=delta,
                             rng=np.random.default_rng(seed))
    return cls(G, motion, loops, table, player.step, legal=legal, body_length=length,
               cost_bound=pp.cost_bound, horizon=pp.horizon, max_turn_deg=pp.max_turn_deg,
               min_nn_frames=pp.min_nn_frames, rotation=rotation, db_table=db_table, index=index,
               seed=seed, **extra)


def start_of(G, motion, legal, db_table=None):
    """The earliest kept video frame, placed at its own position (or the legal area's centre); with no
    video frame, the first database image at the centre."""
    frames = sorted(int(n[2:]) for n, k in G.nodes(data="kind") if k == "video")
    x0, y0, x1, y1 = legal
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    if not frames:
        images = db_table["image"] if db_table is not None else [int(n[2:]) for n, k in G.nodes(data="kind")
                                                                   if k == "db"]
        return gr.db_node(int(images[0])), centre
    f = frames[0]
    x, y = float(motion["x"][f]), float(motion["y"][f])
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        x, y = centre
    return gr.video_node(f), (x, y)


def goal_report(play, goals, length):
    """Per goal: reached (within one body length) and frames spent on it."""
    gi = np.asarray(play["goal"])
    x, y = np.asarray(play["x"], float), np.asarray(play["y"], float)
    reached, spent = [], []
    for g, (gx, gy) in enumerate(goals):
        sel = gi == g
        d = np.hypot(x[sel] - gx, y[sel] - gy)
        nxt = np.flatnonzero(gi == (g + 1 if g + 1 < len(goals) else -1))
        if len(nxt):
            d = np.append(d, np.hypot(x[nxt[0]] - gx, y[nxt[0]] - gy))
        reached.append(bool(d.size and d.min() <= length * 1.001))
        spent.append(int(sel.sum()))
    return np.array(reached), np.array(spent)


@task("plan", inputs=("graph", "motion", "loops", "table", "weights", "db_table", "info"),
      outputs={"play": "table", "plot": "png", "switches": "table"},
      sections=("plan", "posture", "segment", "loops"))
def plan(ctx):
    """Hybrid play toward the goals: video loops where they lead the right way, the NN mode where not."""
    pp = ctx.params["plan"]
    motion, info = ctx.input("motion"), ctx.input("info")
    length, speeds, turn, legal, goals = world_of(pp, motion, info, ctx.params["segment"].roi)
    G = gr.from_arrays(ctx.input("graph"))
    db_table = ctx.input("db_table")
    planner = make_planner(G, motion, ctx.input("loops"), ctx.input("table"), ctx.input("weights"),
                           db_table, legal=legal, length=length, speeds=speeds, turn=turn,
                           delta=ctx.params["posture"].delta, pp=pp, seed=pp.seed,
                           rotation=ctx.params["loops"].max_rotation_deg > 0)
    node, xy = start_of(G, motion, legal, db_table)
    play = planner.plan(node, xy, goals, max_frames=pp.max_frames)
    play["goal_x"] = np.array([goals[g][0] if g >= 0 else np.nan for g in play["goal"]])
    play["goal_y"] = np.array([goals[g][1] if g >= 0 else np.nan for g in play["goal"]])
    ctx.out.write_table("play", play)
    sw = planner.switches
    ctx.out.write_table("switches", {k: np.array([s[k] for s in sw], dtype=object if k in ("to", "via", "reason")
                                                  else np.int64) for k in ("frame", "to", "via", "reason")})
    ctx.out.write_bytes("plot", plots.trajectory_png(play["x"], play["y"], goals=goals, legal=legal,
                                                     mode=np.asarray(play["mode"]),
                                                     title="Hybrid play (Fig. 12): video loops and neural network",
                                                     size=(info["width"], info["height"]), reach=length))
    reached, spent = goal_report(play, goals, length)
    x0, y0, x1, y1 = legal
    x, y = np.asarray(play["x"]), np.asarray(play["y"])
    ctx.metric("goals", len(goals))
    ctx.metric("goals_reached", reached.mean())
    ctx.metric("frames", len(x))
    ctx.metric("frames_outside_legal", int(np.sum((x < x0) | (x > x1) | (y < y0) | (y > y1))))
    for k, v in realism(play, motion).items():
        ctx.metric(k, v)
    ctx.metric("mode_switches", len(sw))
    ctx.metric("seams", int(np.sum(play["seam"])))
    ctx.metric("body_length", length)


def sprite_lookup(sprites, db):
    """``node -> sprite``: "v:<frame>" from the source sprites, "d:<image>" from the database."""

    def get_sprite(node):
        kind, idx = node.split(":")
        return sprites[int(idx)] if kind == "v" else db[int(idx)]

    return get_sprite


def _render(play, plate, rgba_loc, db_loc, fps, mp4_path, gif_path, crossfade, stride, scale, max_gif, source):
    x, y, rows = source
    # only the sprites the play list and the seam scale show: a library's are 0.45 GB at 36,000 rows
    shown = {int(n[2:]) for n in play["node"] if n.startswith("v:")}
    need = np.array(sorted(shown | set(np.asarray(rows).tolist()) | set((np.asarray(rows) + 1).tolist())), np.int64)
    have = {r: k for k, r in enumerate(need.tolist())}
    picked = read_rows(rgba_loc, need)
    rgba = _Rows(picked, have)
    get_sprite = sprite_lookup(rgba, np.asarray(open_array(db_loc, "r")[...]))

    seams = np.asarray(play["seam"], bool)
    diffs, gif = [], []
    prev = None
    h, w = plate.shape[:2]
    with local_output(mp4_path) as mp4_file, VideoWriter(mp4_file, fps, (w, h)) as out:
        for k, frame in enumerate(rd.render_play(plate, play, get_sprite, crossfade=crossfade)):
            out.write(frame)
            if prev is not None:
                diffs.append(float(cv2.absdiff(frame, prev).mean()))
            if k % stride == 0 and len(gif) < max_gif:
                small = cv2.resize(frame, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_AREA)
                gif.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
            prev = frame
    with local_output(gif_path) as gif_file:
        write_gif(gif_file, gif, 1.0 / fps * stride * 1000)
    diffs = np.array(diffs)
    base = rd.consecutive_differences(plate, lambda r: rgba[r], x, y, rows)
    return diffs, base, seams[1:]


class _Rows:
    """Rows of an array read by row number: ``rows[r]`` is row ``r`` of the rows ``index`` holds."""

    def __init__(self, data, index):
        self.data, self.index = data, index

    def __getitem__(self, r):
        return self.data[self.index[int(r)]]


def consecutive_rows(motion, most=300):
    """Up to ``most`` rows ``r``, evenly spread, whose next row is the fish's next frame (both valid)."""
    frame, valid = np.asarray(motion["frame"], np.int64), np.asarray(motion["valid"], bool)
    rows = np.flatnonzero(valid[:-1] & valid[1:] & (np.diff(frame) == 1))
    return rows[np.linspace(0, len(rows) - 1, min(most, len(rows))).astype(np.int64)] if len(rows) else rows


@task("render", inputs=("play", "plate", "rgba", "db", "info", "motion"), outputs={"mp4": "mp4", "gif": "gif"},
      sections=("render",))
def render(ctx):
    """Composite every frame's sprite on the clean tank, crossfading at seams; mp4 and a GIF preview."""
    p = ctx.params["render"]
    play, info = ctx.input("play"), ctx.input("info")
    if not len(play["frame"]):
        raise FishflowError("the play list is empty: nothing to render")
    mp4, gif = ctx.out.file("mp4", "mp4"), ctx.out.file("gif", "gif")
    motion = ctx.input("motion")
    source = (np.asarray(motion["x"], float), np.asarray(motion["y"], float), consecutive_rows(motion))
    (diffs, cons, seams), = ctx.compute([ctx.delayed(
        _render, play, np.asarray(ctx.input("plate")), ctx.input_location("rgba"), ctx.input_location("db"),
        float(info["fps"]), mp4, gif, p.crossfade, p.gif_stride, p.gif_scale, p.gif_max_frames, source,
        part="frames")], progress=False)
    # the scale of a seam: how much the frame changes when the source video simply plays on
    base = float(np.percentile(cons, 95)) if cons.size else float("nan")
    at_seams = diffs[seams]
    ctx.metric("frames", len(play["frame"]))
    ctx.metric("consecutive_p95", base)
    ctx.metric("seam_worst", float(at_seams.max()) if at_seams.size else 0.0)
    ctx.metric("seams_within_p95", float(np.mean(at_seams <= base)) if at_seams.size else 1.0)
