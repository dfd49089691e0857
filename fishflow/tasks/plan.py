"""Task ``plan``: the hybrid play toward the goals (paper section 5.2, Fig. 12)."""
from __future__ import annotations

import numpy as np

from ..core import graph as gr
from ..core import plots
from ..core.realism import realism
from ..engine.registry import task
from .world import make_planner, start_of, world_of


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
