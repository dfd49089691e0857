"""The player's world from a finished run: the stored outputs a viewer's planner and page need."""
from __future__ import annotations

import numpy as np

from ..core import graph as gr
from ..engine.run import plan as engine_plan
from ..errors import FishflowError
from ..tasks.world import world_of
from ..tasks.world import make_planner, sprite_lookup, start_of
from .player import World

__all__ = ["load_world"]


def load_world(store, flow, params):
    """The interactive player's :class:`World` from a finished run in the store: the tank's fish when the
    flow has an ``aquarium`` task (flows/aquarium.yaml), else the one fish of ``plan``."""
    if any(t.run == "aquarium" for t in flow.tasks.values()):
        from .tank_world import load_tank_world

        return load_tank_world(store, flow, params)
    inst = engine_plan(flow, params, ["plan"])
    need = ("background", "source", "sprites", "posture", "loops", "position_table", "train_model", "synth_db",
            "graph")
    with store.reading([(t, inst[t].key) for t in need], "play"):  # gc keeps them while they load
        return _world(store, inst, need, params, World)


def committed_outputs(store, keys: dict, need) -> dict:
    """The committed outputs of the tasks ``need`` at ``keys`` (task -> key), or one error naming the
    first task that has not run with these parameters."""
    got = {}
    for tid in need:
        c = store.committed(tid, keys[tid])
        if c is None:
            raise FishflowError(f"task '{tid}' has not run with these parameters: run 'fishflow run plan' "
                                "(with the same -S/--params) first")
        got[tid] = c
    return got


def _world(store, inst, need, params, World):
    got = committed_outputs(store, {t: i.key for t, i in inst.items()}, need)
    pp = params["plan"]
    motion, info = got["posture"].table("motion"), got["source"].json("info")
    length, speeds, turn, legal, _ = world_of(pp, motion, info, params["segment"].roi)
    G = gr.from_arrays(got["graph"].arrays("graph"))
    loops, table = got["loops"].table("loops"), got["position_table"].table("table")
    weights, db_table = got["train_model"].arrays("weights"), got["synth_db"].table("table")
    sprite = sprite_lookup(np.asarray(got["sprites"].array("rgba")[...]),
                           np.asarray(got["synth_db"].array("rgba")[...]))
    delta = params["posture"].delta
    seeds = iter(range(pp.seed, pp.seed + 1_000_000))
    rotation = params["loops"].max_rotation_deg > 0
    shared = {}

    def new_planner():  # every viewer's planner searches one frozen index of the graph
        planner = make_planner(G, motion, loops, table, weights, db_table, legal=legal, length=length,
                               speeds=speeds, turn=turn, delta=delta, pp=pp, seed=next(seeds), rotation=rotation,
                               index=shared.get("index"))
        shared.setdefault("index", planner.ix)
        return planner

    node, xy = start_of(G, motion, legal, db_table)
    # the atlas a page fetches once: the graph's video rows and every database image (the network shows any)
    nodes = [n for n, k in G.nodes(data="kind") if k == "video"] + [gr.db_node(i) for i in db_table["image"]]
    return World(plate=np.asarray(got["background"].array("plate")[...]), fps=float(info["fps"]),
                 legal=legal, body_length=length, sprite=sprite, make_planner=new_planner,
                 start_node=node, start_xy=xy, nodes=nodes)
