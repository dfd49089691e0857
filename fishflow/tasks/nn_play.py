"""Task ``nn_play``: the neural-network play mode chasing the goals (paper section 3, Fig. 11)."""
from __future__ import annotations

import numpy as np

from ..core import nnplay, plots
from ..core.realism import realism
from ..engine.registry import task
from ..errors import FishflowError
from .world import world_of


N_TRIALS = 20  # random start -> random goal chases scored by nn_play


@task("nn_play", inputs=("weights", "db", "motion", "info"), outputs={"play": "table", "plot": "png"},
      sections=("nn_play", "plan", "posture", "segment"))
def nn_play(ctx):
    """Neural-network play mode: the motion model chases the goals A, B, C ... in turn (Fig. 11)."""
    motion, info = ctx.input("motion"), ctx.input("info")
    weights, db = ctx.input("weights"), ctx.input("db")
    length, _, _, legal, goals = world_of(ctx.params["plan"], motion, info, ctx.params["segment"].roi)
    v = np.flatnonzero(motion["valid"])
    i = v[len(v) // 2]
    cx, cy = (legal[0] + legal[2]) / 2, (legal[1] + legal[3]) / 2
    start = {"x": cx, "y": cy, "heading_deg": float(motion["heading_deg"][i]),
             "motion_area": float(motion["motion_area"][i]), "mode": int(motion["mode"][i])}
    delta, factor, seed = ctx.params["posture"].delta, ctx.params["nn_play"].budget_factor, ctx.params["plan"].seed
    try:
        table = nnplay.play(weights, db, start, goals, motion=motion, legal=legal, body_length=length,
                            delta=delta, seed=seed, budget_factor=factor)
    except ValueError as e:  # e.g. no two consecutive valid frames: the footage, not a bug
        raise FishflowError(f"nn_play: {e}") from None
    ctx.out.write_table("play", table)
    ctx.out.write_bytes("plot", plots.trajectory_png(table["x"], table["y"], goals=goals, legal=legal,
                                                     title="Neural-network play (Fig. 11)",
                                                     size=(info["width"], info["height"]), reach=length))
    ctx.metric("goals_reached", _goals_reached(table, goals, start, length) / len(goals))
    ctx.metric("frames", len(table["frame"]))
    x0, y0, x1, y1 = legal
    x, y = np.asarray(table["x"]), np.asarray(table["y"])
    ctx.metric("frames_outside_legal", int(np.sum(~((x >= x0) & (x < x1) & (y >= y0) & (y < y1)))))
    # How the play moves against the source's consecutive valid frames (speed px/frame, |turn| deg/frame).
    r = realism(table, motion)
    for k in ("ks_speed", "ks_turn", "speed_median", "source_speed_median", "turn_median", "source_turn_median"):
        ctx.metric(k, r[k])
    # Independent chases from random starts to random goals (the acceptance test of NN play).
    starts, targets = nnplay.random_trials(motion, legal, N_TRIALS, seed=seed)
    trials = nnplay.goal_trials(weights, db, starts, targets, motion=motion, legal=legal, body_length=length,
                                delta=delta, seed=seed, budget_factor=factor)
    ctx.metric("trials", N_TRIALS)
    ctx.metric("trials_reached", float(np.mean(trials["reached"])))
    ctx.metric("trials_frames_outside_legal", int(trials["outside"].sum()))
    ctx.metric("trials_frames_per_straight_max", float(trials["frames_per_straight"].max()))


def _goals_reached(table, goals, start, length):
    """Goals the play ended within one body length of: at its last frame on the goal, or where the fish
    already was when the goal came up (a goal that close needs no frame)."""
    gi = np.asarray(table["goal"])
    x, y = np.asarray(table["x"], float), np.asarray(table["y"], float)
    at, reached = (float(start["x"]), float(start["y"])), 0
    for g, goal in enumerate(goals):
        sel = np.flatnonzero(gi == g)
        if len(sel):
            at = (x[sel[-1]], y[sel[-1]])
        reached += bool(np.hypot(at[0] - goal[0], at[1] - goal[1]) <= length * 1.01)
    return reached
