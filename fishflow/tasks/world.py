"""What the play tasks (and the player, the bundle) share: the world of a run and its planner."""
from __future__ import annotations

import numpy as np

from ..core import goals as gl
from ..core import graph as gr
from ..core import nnplay
from ..core.planner import HybridPlanner
from ..errors import FishflowError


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


def sprite_lookup(sprites, db):
    """``node -> sprite``: "v:<frame>" from the source sprites, "d:<image>" from the database."""

    def get_sprite(node):
        kind, idx = node.split(":")
        return sprites[int(idx)] if kind == "v" else db[int(idx)]

    return get_sprite
