"""The player's world for a tank (a flow with an ``aquarium`` task): each viewer gets a tank of its own fish.

The sources' stored inputs of the aquarium task are loaded once; each viewer's tank is built from them as the
task builds it (:func:`fishflow.tasks.aquarium.make_tank`), placed with a seed of its own, and played through
:class:`~fishflow.app.tank_play.TankShow`. What the tank needs of the run is the aquarium's inputs, so
``fishflow play --flow flows/aquarium.yaml -S aquarium.fish=4`` plays four fish over a run of sixteen.
"""
from __future__ import annotations

import itertools

import numpy as np

from ..core import graph as gr
from ..engine.run import plan as engine_plan
from ..errors import FishflowError
from ..tasks.aquarium import SOURCE_INPUTS, load_source_input, make_tank
from ..tasks.world import sprite_lookup
from .player import World
from .tank_play import TankShow

__all__ = ["load_tank_world", "tank_world"]


class _Seeded:
    """A params section with another seed (each viewer's tank starts its own way)."""

    def __init__(self, section, seed):
        self._section, self.seed = section, seed

    def __getattr__(self, name):
        return getattr(self._section, name)


def load_tank_world(store, flow, params):
    """The player's :class:`~fishflow.app.player.World` of the tank of a finished run of ``flow``."""
    tid = next(t.id for t in flow.tasks.values() if t.run == "aquarium")
    inst = engine_plan(flow, params, [tid])
    ups = inst[tid].inputs  # "motion[0]" -> (task id, key, output)
    keys = sorted({(t, k) for t, k, _ in ups.values()})
    with store.reading(keys, "play"):
        got = {}
        for t, k in keys:
            c = store.committed(t, k)
            if c is None:
                raise FishflowError(f"task '{t}' has not run with these parameters: run 'fishflow run {tid} "
                                    f"--flow {flow.path}' (with the same -S/--params) first")
            got[t] = c
        n = sum(name.startswith("motion[") for name in ups) or 1  # sources: a list input has one per source
        sources = []
        for j in range(n):
            src = {}
            for name in SOURCE_INPUTS:
                t, _, out = ups[f"{name}[{j}]"] if f"{name}[{j}]" in ups else ups[name]
                src[name] = load_source_input(got[t], name, out)
            sources.append(src)
        plate = _plate(flow, tid, inst, got, store)
    own = inst[tid].params
    return tank_world(sources, plate, params["aquarium"], params["plan"], delta=own["posture"].delta,
                      rotation=own["loops"].max_rotation_deg > 0, roi=own["segment"].roi)


def _plate(flow, tid, inst, got, store):
    """The clean tank the fish swim on: the tank render's plate, else the first source's background."""
    render = next((t for t in flow.tasks.values() if t.run == "tank_render"), None)
    ref = render.inputs.get("plate") if render is not None else None
    up = ref.partition(".")[0] if isinstance(ref, str) else next(
        (t.id for t in flow.tasks.values() if t.run == "background"), None)
    if up is None:
        raise FishflowError(f"{flow.path}: no background task gives the tank's plate")
    c = got.get(up)
    if c is None and up in inst:
        c = store.committed(up, inst[up].key)
    if c is None:
        raise FishflowError(f"task '{up}' (the tank's plate) has not run with these parameters: run "
                            f"'fishflow run {tid} --flow {flow.path}' first")
    return np.asarray(c.array("plate")[...])


def tank_world(sources, plate, ap, pp, *, delta, rotation, roi=None, feed_k=3):
    """A :class:`~fishflow.app.player.World` whose viewers each get a tank of the sources' fish.

    Parameters
    ----------
    sources : list of dict
        Each source's inputs of the aquarium task (``SOURCE_INPUTS``; ``rgba`` and ``db`` as arrays).
    plate : ndarray (H, W, 3) uint8
    ap, pp : params sections ``aquarium`` and ``plan`` (or objects with their attributes)
    delta, rotation, roi : as :func:`fishflow.tasks.aquarium.make_tank` takes them
    feed_k : int
        Fish a feed draws.
    """
    seeds = itertools.count(int(ap.seed))
    first, shared = {}, {}  # shared: each source's graph, index and body discs, for every viewer's tank

    def build(seed):
        tank, legal = make_tank(sources, _Seeded(ap, seed), pp, delta=delta, rotation=rotation, roi=roi,
                                shared=shared)
        return TankShow(tank, [f"{f.source}/" for f in tank.fish], feed_k=feed_k), tank.body, legal

    def make_planner():
        return first.pop("show", None) or build(next(seeds))[0]

    show, body, legal = build(next(seeds))
    first["show"] = show  # the first viewer plays the tank built here
    lookups = [sprite_lookup(s["rgba"], s["db"]) for s in sources]

    def sprite(name):
        k, _, node = name.partition("/")
        return lookups[int(k)](node)

    nodes = []
    for k, s in enumerate(sources):
        G = shared[k][0]  # built once per source with the first tank
        nodes += [f"{k}/{m}" for m, kind in G.nodes(data="kind") if kind == "video"]
        nodes += [f"{k}/{gr.db_node(i)}" for i in s["db_table"]["image"]]
    return World(plate=np.asarray(plate, np.uint8), fps=float(sources[0]["info"]["fps"]), legal=legal,
                 body_length=float(np.max(body)), sprite=sprite, make_planner=make_planner, start_node="",
                 start_xy=(0.0, 0.0), nodes=nodes, fish=show.n_fish)
