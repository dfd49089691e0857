"""Aquarium benchmark: plan + render of N fish (16 by default) against real time and a bare alpha blend.

Reads the inputs the ``aquarium`` task last ran on from a finished store (``fishflow run tank_render --flow
flows/aquarium.yaml``, its refs name the committed inputs; only the first source is used, so the tank is the
synthetic default's 640x480), plays N fish for F frames with the tank of ``fishflow.core.aquarium`` (starts,
wandering, steering apart), and composites every frame. Printed: plan and render seconds, frames per second
against the clip's frame rate (real time), and the ratio against the baseline timed in the same process on the
same positions: copy the plate and alpha-blend N sprites, the least any renderer of N fish must do per frame.

    python bench/aquarium.py --store /tmp/st1 --fish 16 --frames 200

With ``--goals G --feeds K``, G random goals (handed to the nearest fish) and K feeds (of 3 fish each) are given
at evenly spaced frames, as ``aquarium.random_goals`` does; ``--quality`` then prints what the play is worth:
frames in which two fish overlap (their body discs meet or their centroids are nearer than half a body length,
and their sprite masks meet or their centroids are that near), goals reached, the share of frames in which a fish
did not move and its longest run of them, each fish's KS of per-frame speed and |turn rate| against the source's,
video share, and how far the tank's occupancy lies from the source fish's (total variation distance of 8 x 6 cell
histograms over the tank, the source's mapped onto it).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from fishflow.core import aquarium as aq  # noqa: E402
from fishflow.core import render as rd  # noqa: E402
from fishflow.core.realism import REST_SECONDS, REST_SPEED, still_runs  # noqa: E402
from fishflow.store import Store  # noqa: E402
from fishflow.tasks.aquarium import committed_run, make_tank  # noqa: E402
from fishflow.tasks.world import sprite_lookup  # noqa: E402


def load_plate(store):
    """The plate of the store's last ``tank_render`` run."""
    st = Store(store, "e")
    ref = st.read_ref("tank_render")
    if ref is None:
        raise SystemExit(f"{store}: run `python -m fishflow run tank_render --flow flows/aquarium.yaml --store {store}` first")
    task, key, name = ref["material"]["inputs"]["plate"].split("/")
    return np.asarray(st.committed(task, key).load(name))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--fish", type=int, default=16)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--goals", type=int, default=0)
    ap.add_argument("--feeds", type=int, default=0)
    ap.add_argument("--quality", action="store_true")
    ap.add_argument("--margin", type=float, help="aquarium.margin (default: the one the aquarium ran with)")
    args = ap.parse_args(argv)
    sources, aqp, pp, kw = committed_run(args.store)
    source, plate = sources[0], load_plate(args.store)
    aqp.fish, aqp.seed = args.fish, args.seed
    aqp.margin = aqp.margin if args.margin is None else args.margin
    t0 = time.perf_counter()
    tank, legal = make_tank([source], aqp, pp, **kw)
    fish = tank.fish
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    play = tank.run(args.frames, events(args, legal))
    t_plan = time.perf_counter() - t0
    play["source"] = np.zeros(len(play["fish"]), np.int64)
    rgba = source["rgba"]
    lookup = sprite_lookup(rgba, source["db"])

    def get_sprite(_, node):
        return lookup(node)

    t0 = time.perf_counter()
    for _ in rd.render_tank(plate, play, get_sprite):
        pass
    t_render = time.perf_counter() - t0
    # baseline: the plate copied and N sprites blended at the same positions, nothing else
    n = len(fish)
    xy = np.column_stack([play["x"], play["y"]]).reshape(-1, n, 2)
    sprite = rgba[np.flatnonzero(np.asarray(source["motion"]["valid"]))[0]]
    t0 = time.perf_counter()
    for t in range(len(xy)):
        frame = plate.copy()
        for i in range(n):
            rd._blend_into(frame, sprite, float(xy[t, i, 0]), float(xy[t, i, 1]))
    t_bare = time.perf_counter() - t0
    fps = float(source["info"]["fps"])
    T = len(xy)
    total = t_plan + t_render
    print(f"{n} fish x {T} frames at {plate.shape[1]}x{plate.shape[0]} (clip {fps:g} fps); setup {t_build:.2f} s")
    print(f"plan {t_plan:.2f} s ({T / t_plan:.1f} frames/s), render {t_render:.2f} s ({T / t_render:.1f} frames/s)")
    print(f"plan + render: {T / total:.1f} frames/s = {T / total / fps:.2f}x real time")
    print(f"bare blend of {n} sprites: {t_bare:.3f} s ({T / t_bare:.0f} frames/s); plan + render takes "
          f"{total / t_bare:.1f}x its time")
    print(f"detours {tank.detours}, unresolved {tank.unresolved}, holds {tank.holds}")
    if args.quality:
        quality(tank, play, source, legal)


def events(args, legal):
    """``--goals`` random goals and ``--feeds`` feeds of 3 fish, at evenly spaced frames of the first 75%."""
    x0, y0, x1, y1 = legal
    rng = np.random.default_rng(args.seed + 1)
    at = np.linspace(0.05 * args.frames, 0.75 * args.frames, args.goals + args.feeds).astype(int)
    kinds = np.array(["goal"] * args.goals + ["feed"] * args.feeds)[rng.permutation(args.goals + args.feeds)]
    return [(int(t), str(k), (rng.uniform(x0, x1), rng.uniform(y0, y1)), 3) for t, k in zip(at, kinds)]


def quality(tank, play, source, legal):
    from fishflow.tasks.aquarium import tank_quality

    fish = tank.fish
    n = len(fish)
    T = len(play["x"]) // n
    xy = np.column_stack([play["x"], play["y"]]).reshape(T, n, 2)
    h = np.asarray(play["heading_deg"], float).reshape(T, n)
    nodes = np.asarray(play["node"]).reshape(T, n)
    body = np.stack([[fish[i].body(str(m)) for i, m in enumerate(row)] for row in nodes])  # (T, n, discs, 3)
    a, b = np.triu_indices(n, 1)
    room = aq.slack(xy[:, a], h[:, a], body[:, a], xy[:, b], h[:, b], body[:, b],
                    np.maximum(tank.body[a], tank.body[b]) / 2, 0.0)
    by_body = int(np.sum((room < 0).any(axis=1)))
    bad, per = tank_quality(play, fish, [source], tank.body)
    by_mask = int(bad.sum())
    ks_s, ks_t = np.array([r["ks_speed"] for r in per]), np.array([r["ks_turn"] for r in per])
    reached = sum(g["reached"] is not None for g in tank.goals)
    x0, y0, x1, y1 = legal
    grid = dict(bins=(8, 6), range=((x0, x1), (y0, y1)))
    tank_h = np.histogram2d(play["x"], play["y"], **grid)[0]
    src = tank.wanders[0].points
    src_h = np.histogram2d(src[:, 0], src[:, 1], **grid)[0]
    tv = 0.5 * np.abs(tank_h / tank_h.sum() - src_h / src_h.sum()).sum()
    print(f"overlap frames: {by_body} by body discs / centroids, {by_mask} by sprite masks / centroids (of {T}); "
          f"least room {room.min():.1f} px")
    print(f"goals reached {reached} of {len(tank.goals)}")
    still, longest = still_runs(xy)
    print(f"still frames {still.mean():.3f} of all; longest still {int(longest.max())} frames on end")
    print(f"KS speed max {ks_s.max():.3f} median {np.median(ks_s):.3f}; KS |turn rate| max {ks_t.max():.3f} "
          f"median {np.median(ks_t):.3f}; fish over 0.2: {int(np.sum((ks_s > 0.2) | (ks_t > 0.2)))}")
    rs, src_rs = np.array([r["rest_share"] for r in per]), np.array([r["source_rest_share"] for r in per])
    print(f"resting (bouts of {REST_SECONDS} s or more under {REST_SPEED} of the source's median speed): share of "
          f"frames median {np.median(rs):.3f} max {rs.max():.3f}; the source's {src_rs[0]:.3f}")
    print(f"video share {np.mean(np.asarray(play['mode']) == 'video'):.3f}; occupancy vs the source's: total "
          f"variation {tv:.3f}")


if __name__ == "__main__":
    main()
