"""Tasks ``train_model``, ``synth_db`` and ``nn_play`` (paper section 3, Figs. 10-11)."""
from __future__ import annotations

import time

import numpy as np

from ..core import goals as gl
from ..core import model, nnplay, plots, synthdb
from ..errors import FishflowError
from ..core.realism import realism
from ..engine.registry import task
from ..store import open_array


def _train(X, Y, train_idx, val_idx, kw):
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        w = model.train(X, Y, train_idx=train_idx, val_idx=val_idx, **kw)
    except ValueError as e:  # training diverged: the parameters, not a bug
        raise FishflowError(f"train_model: {e} (model.lr={kw['lr']}, model.momentum={kw['momentum']}, "
                            f"model.batch_size={kw['batch_size']})") from None
    return w, time.perf_counter() - t0


@task("train_model", inputs=("motion",), outputs={"weights": "arrays", "plot_loss": "png"},
      sections=("model", "posture"))
def train_model(ctx):
    """The fish's motion model: State(t+delta) from State(t) and Control(t) (Eqs. 2-4), by back-propagation."""
    p, delta = ctx.params["model"], ctx.params["posture"].delta
    X, Y, t = model.make_samples(ctx.input("motion"), delta=delta)
    if len(X) < 20:
        raise FishflowError(f"only {len(X)} training samples (valid frame pairs delta={delta} apart): too few "
                            "to train the motion model")
    train_idx, val_idx = model.split_blocks(t, val_fraction=p.val_fraction, n_blocks=p.n_blocks, seed=p.seed,
                                            gap=delta)
    kw = dict(hidden=p.hidden, epochs=p.epochs, lr=p.lr, momentum=p.momentum, batch_size=p.batch_size,
              seed=p.seed, anneal=p.anneal)
    (w, secs), = ctx.compute([ctx.delayed(_train, X, Y, train_idx, val_idx, kw, part="fit")], progress=False)
    ctx.out.write_arrays("weights", w)
    ctx.out.write_bytes("plot_loss", model.loss_plot_png(w["loss_train"], w["loss_val"]))
    ctx.metric("train_seconds", secs)
    ctx.metric("samples", len(X))
    for k, v in model.evaluate(w, X, Y, val_idx, train_idx).items():
        ctx.metric(k, v)
    if len(w["loss_train"]) >= 20:  # Fig. 10: the error has flattened after about 20 epochs
        ctx.metric("loss_epoch20_over_final", float(w["loss_train"][19] / w["loss_train"][-1]))


def _build_db(rgba_loc, motion, frames, min_per_cell):
    return synthdb.build_db(open_array(rgba_loc, "r"), motion, frames, min_per_cell=min_per_cell)


@task("synth_db", inputs=("rgba", "motion"), outputs={"rgba": "frames", "table": "table", "sheet": "png"},
      sections=("synth_db",))
def synth_db(ctx):
    """Source images straight / left / right, rotated to all 24 orientations (section 3.3)."""
    p = ctx.params["synth_db"]
    motion = ctx.input("motion")
    frames = synthdb.select_sources(motion, per_cell=p.per_cell)
    (db, table), = ctx.compute([ctx.delayed(_build_db, ctx.input_location("rgba"), motion, frames,
                                            p.min_per_cell, part="rotate")], progress=False)
    if not len(db):
        raise FishflowError("no measurable fish frame to build the synthetic fish database from")
    ctx.out.write_array("rgba", db, chunks=(min(len(db), 64), *db.shape[1:]), kind="frames")
    ctx.out.write_table("table", table)
    ctx.out.write_bytes("sheet", synthdb.contact_sheet_png(db, table))
    cells = {(b, m) for b, m in zip(table["orientation_bin"], table["mode"])}
    modes = sorted(set(int(m) for m in table["mode"]))
    ctx.metric("images", len(db))
    ctx.metric("modes", len(modes))
    ctx.metric("orientation_coverage", len(cells) / (24 * len(modes)))


N_TRIALS = 20  # random start -> random goal chases scored by nn_play


def world_of(pp, motion, info, roi=None):
    """Body length, speeds, turn limit, legal area and goals shared by the play tasks (``pp``: plan params;
    ``roi``: the segmentation's region of interest, which bounds the default legal area)."""
    length, speeds, turn = gl.motion_limits(motion)
    try:
        legal = gl.legal_area(info["width"], info["height"], roi=roi, legal=pp.legal,
                              margin=pp.legal_margin * length)
    except ValueError as e:
        raise FishflowError(f"plan.legal / plan.legal_margin: {e}") from None
    goals = gl.make_goals(legal, goals=pp.goals, random_goals=pp.random_goals, seed=pp.seed)
    x0, y0, x1, y1 = legal
    bad = [g for g in goals if not (x0 <= g[0] <= x1 and y0 <= g[1] <= y1)]
    if bad:
        raise FishflowError(f"plan.goals: {bad[0].tolist()} lies outside the legal area "
                            f"[{x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f}]")
    return length, speeds, turn, legal, goals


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
