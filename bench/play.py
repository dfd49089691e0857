"""Hybrid play benchmark: plan + render frames per second against a bare alpha blend.

Reads the world the ``plan`` and ``render`` tasks last ran on from a finished store (their
refs name the committed inputs), chases random goals inside the legal area with the
hybrid planner and renders every frame at the clip's size (640x480 for the synthetic
default). The baseline, timed in the same process on the same positions, is the least any
renderer must do per frame: copy the plate and alpha-blend one sprite. Also prints the goal
criteria (reached, frame budget, legal area, video share) and the seam check of the render
task (image difference at every jump and mode switch against the 95th percentile of
differences between consecutive source frames).

    python bench/play.py --store /tmp/st1 --random-goals 50 --seed 0
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from types import SimpleNamespace

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from fishflow.core import goals as gl  # noqa: E402
from fishflow.core import graph as gr  # noqa: E402
from fishflow.core import render as rd  # noqa: E402
from fishflow.store import Store, open_array  # noqa: E402
from fishflow.tasks.plan import goal_report  # noqa: E402
from fishflow.tasks.world import make_planner, start_of  # noqa: E402

BUDGET_K, BUDGET_C = 2.0, 25.0  # frames per goal <= K * distance / median speed + C


def load_world(store):
    """The committed inputs of the store's last ``plan`` and ``render`` runs, and the plan params."""
    st = Store(store)
    refs = {t: st.read_ref(t) for t in ("plan", "render")}
    if None in refs.values():
        raise SystemExit(f"{store}: run `python -m fishflow run render --store {store}` first")

    def committed(spec):
        task, key, name = spec.split("/")
        c = st.committed(task, key)
        if c is None:
            raise SystemExit(f"{store}: {task}/{key} is not committed")
        return c, name

    world = {}
    for name, spec in refs["plan"]["material"]["inputs"].items():
        c, out = committed(spec)
        world[name] = c.load(out)
    for name in ("plate", "rgba", "db"):
        c, out = committed(refs["render"]["material"]["inputs"][name])
        world[name] = np.asarray(c.load(out)) if name == "plate" else np.asarray(open_array(c.location(out), "r")[...])
    params = refs["plan"]["material"]["params"]
    pp = SimpleNamespace(**{k.split(".", 1)[1]: v for k, v in params.items() if k.startswith("plan.")})
    return world, pp, int(params["posture.delta"])


def budget_table(play, goals, start_xy, speed):
    """Per goal: straight-line distance from where the chase began, frames spent, budget."""
    gi, x, y = np.asarray(play["goal"]), np.asarray(play["x"]), np.asarray(play["y"])
    prev, rows = np.asarray(start_xy, float), []
    for g, goal in enumerate(goals):
        sel = np.flatnonzero(gi == g)
        d = float(np.hypot(*(goal - prev)))
        rows.append((d, len(sel), BUDGET_K * d / speed + BUDGET_C))
        if len(sel):
            prev = np.array([x[sel[-1]], y[sel[-1]]])
    return np.array(rows)


def seam_check(frames_diff, play):
    """The render task's seam metrics from the per-frame differences of the rendered frames."""
    mode, nodes, seams = np.asarray(play["mode"]), list(play["node"]), np.asarray(play["seam"], bool)
    plain = np.array([mode[k] == "video" and mode[k - 1] == "video" and not seams[k]
                      and int(nodes[k][2:]) == int(nodes[k - 1][2:]) + 1 for k in range(1, len(nodes))], bool)
    base = float(np.percentile(frames_diff[plain], 95))
    at = frames_diff[seams[1:]]
    return base, float(at.max()) if at.size else 0.0, float(np.mean(at <= base)) if at.size else 1.0, at.size


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="/tmp/st1")
    ap.add_argument("--random-goals", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timings are the best of this many runs")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    w, pp, delta = load_world(a.store)
    info, motion = w["info"], w["motion"]
    length, speeds, turn = gl.motion_limits(motion)
    legal = gl.legal_area(info["width"], info["height"], legal=pp.legal, margin=pp.legal_margin * length)
    goals = gl.make_goals(legal, random_goals=a.random_goals, seed=a.seed)

    t_graph, t_build, t_plan, t_render, t_base = (np.inf,) * 5
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        G = gr.from_arrays(w["graph"])
        t1 = time.perf_counter()
        planner = make_planner(G, motion, w["loops"], w["table"], w["weights"], w["db_table"], legal=legal,
                               length=length, speeds=speeds, turn=turn, delta=delta, pp=pp, seed=a.seed)
        t2 = time.perf_counter()
        node, xy = start_of(G, motion, legal)
        play = planner.plan(node, xy, goals, max_frames=pp.max_frames)
        t3 = time.perf_counter()
        t_graph, t_build, t_plan = min(t_graph, t1 - t0), min(t_build, t2 - t1), min(t_plan, t3 - t2)

    def sprite(name):
        kind, idx = name.split(":")
        return w["rgba"][int(idx)] if kind == "v" else w["db"][int(idx)]

    n = len(play["node"])
    one = w["rgba"][len(w["rgba"]) // 2]
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        for frame in rd.render_play(w["plate"], play, sprite, crossfade=3):
            pass
        t_render = min(t_render, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for k in range(n):
            rd.composite(w["plate"], one, play["x"][k], play["y"][k])
        t_base = min(t_base, time.perf_counter() - t0)
    diffs, prev = np.empty(n - 1), None  # untimed: the render task's per-frame differences
    for k, frame in enumerate(rd.render_play(w["plate"], play, sprite, crossfade=3)):
        if prev is not None:
            diffs[k - 1] = cv2.absdiff(frame, prev).mean()
        prev = frame

    reached, _ = goal_report(play, goals, length)
    bt = budget_table(play, goals, xy, planner.speed)
    x0, y0, x1, y1 = legal
    x, y = np.asarray(play["x"]), np.asarray(play["y"])
    outside = int(np.sum((x < x0) | (x > x1) | (y < y0) | (y > y1)))
    base, worst, within, n_seams = seam_check(diffs, play)
    h, wd = w["plate"].shape[:2]
    n_video = sum(1 for _, k in G.nodes(data="kind") if k == "video")
    print(f"world: {info['source']}, {wd}x{h}, {n_video} video nodes, {G.number_of_edges()} edges, "
          f"body length {length:.1f} px, median speed {planner.speed:.2f} px/frame")
    kind = f"random (seed {a.seed})" if a.random_goals else "(scenario A-B-C)"
    print(f"goals: {len(goals)} {kind}; reached {reached.mean():.0%}; frames {n}; "
          f"outside legal {outside}; video share {np.mean(np.asarray(play['mode']) == 'video'):.1%}; "
          f"mode switches {len(planner.switches)}")
    print(f"budget frames <= {BUDGET_K:g} x distance / speed + {BUDGET_C:g}: "
          f"within {np.mean(bt[:, 1] <= bt[:, 2]):.0%}; "
          f"frames / budget max {np.max(bt[:, 1] / bt[:, 2]):.2f}, median {np.median(bt[:, 1] / bt[:, 2]):.2f}; "
          f"frames / (distance / speed) median {np.median(bt[:, 1] / (bt[:, 0] / planner.speed)):.2f}")
    print(f"seams: {n_seams}, worst difference {worst:.4f}, consecutive p95 {base:.4f}, within p95 {within:.0%}")
    print(f"timing (best of {a.repeat}): graph from arrays {t_graph * 1e3:.1f} ms, "
          f"planner build {t_build * 1e3:.1f} ms, "
          f"plan {t_plan / n * 1e3:.3f} ms/frame, render {t_render / n * 1e3:.3f} ms/frame")
    fps = n / (t_plan + t_build + t_render)
    print(f"plan (incl. build) {n / (t_plan + t_build):.0f} frames/s, render {n / t_render:.0f} frames/s, "
          f"plan + render {fps:.0f} frames/s; bare alpha blend of one sprite {n / t_base:.0f} frames/s; "
          f"plan + render = {fps / (n / t_base):.2f} x bare blend; {fps / float(info['fps']):.0f} x real time")


if __name__ == "__main__":
    main()
