"""Tasks ``aquarium`` and ``tank_render``: many fish in one tank, from one source or several (a fan-in)."""
from __future__ import annotations

import numpy as np

from ..core import aquarium as aq
from ..core import goals as gl
from ..core import graph as gr
from ..core import plots, render as rd
from ..core.nnplay import motion_snippets
from ..core.planner import PlayIndex
from ..core.realism import realism, rest
from ..engine.registry import task
from ..errors import FishflowError
from ..store import open_array
from .render import encode, video_outputs
from .world import make_planner, sprite_lookup

SOURCE_INPUTS = ("graph", "motion", "loops", "table", "weights", "db_table", "info", "rgba", "db")


def load_source_input(committed, name, out):
    """Output ``out`` of a committed task, as the aquarium takes its input ``name``: the sprite stacks (``rgba``,
    ``db``) as arrays in memory, the rest as the store loads them."""
    return np.asarray(open_array(committed.location(out), "r")[...]) if name in ("rgba", "db") else committed.load(out)


def fish_per_source(fish, n_sources):
    """How many fish each source gives: the list as given (one number per source), or a number dealt to the
    sources in turn.

    >>> fish_per_source(5, 2), fish_per_source([3, 1], 2)
    ([3, 2], [3, 1])
    """
    if isinstance(fish, int):
        return [fish // n_sources + (k < fish % n_sources) for k in range(n_sources)]
    if len(fish) != n_sources:
        raise FishflowError(f"aquarium.fish: {len(fish)} numbers for {n_sources} sources; give one per source "
                            "(or one number for the whole tank)")
    return list(fish)


def _events(ap, legal, frames):
    """The goals and feeds handed out during the play: ``(frame, kind, (x, y), k)``."""
    x0, y0, x1, y1 = legal
    events = []
    if ap.random_goals:
        rng = np.random.default_rng(ap.seed + 1)
        at = np.linspace(0.05 * frames, 0.75 * frames, ap.random_goals).astype(int)
        events += [(int(t), "goal", (rng.uniform(x0, x1), rng.uniform(y0, y1)), 1) for t in at]
    events += [(int(t), "goal", (float(x), float(y)), 1) for t, x, y in (ap.goals or [])]
    events += [(int(t), "feed", (float(x), float(y)), int(k)) for t, x, y, k in (ap.feeds or [])]
    for t, kind, (x, y), _ in events:
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise FishflowError(f"aquarium.{'feeds' if kind == 'feed' else 'goals'}: ({x:.0f}, {y:.0f}) lies outside "
                                f"the tank's legal area [{x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f}]")
    return events


def build_tank(sources, ap, pp, *, delta, rotation, roi=None, shared=None):
    """The tank's swimmers, wanders, body lengths and rests from each source's loaded inputs (``SOURCE_INPUTS``;
    ``rgba`` and ``db`` as arrays): one play index per source, shared by its fish. The tank is the first
    source's frame (its ``roi``) less ``legal_margin`` body lengths of the largest fish. ``shared``: a dict
    that keeps each source's graph, index and body discs for the next tank built from the same sources
    (the player builds one per viewer).

    Returns
    -------
    fish, wanders, body_lengths, legal, rests
        Each fish's source is ``fish[i].source``; ``rests[i]`` when it rests as it wanders (:class:`Rests`, of
        its source's bouts of rest; None where the source never rests).
    """
    counts = fish_per_source(ap.fish, len(sources))
    lengths = [gl.motion_limits(s["motion"])[0] for s in sources]
    info = sources[0]["info"]
    try:
        legal = gl.legal_area(info["width"], info["height"], roi=roi, margin=ap.legal_margin * max(lengths))
    except ValueError as e:
        raise FishflowError(f"aquarium.legal_margin: {e}") from None
    fish, wanders, body, rests = [], [], [], []
    for k, (s, n) in enumerate(zip(sources, counts)):
        motion, db_table = s["motion"], s["db_table"]
        length, speeds, turn = gl.motion_limits(motion)
        if shared is None or k not in shared:
            G = gr.from_arrays(s["graph"])
            index = PlayIndex(G, motion, s["loops"], s["table"], db_table=db_table, horizon=pp.horizon,
                              max_turn_deg=pp.max_turn_deg, rotation=rotation)
            made = (G, index, aq.body_discs(s["rgba"], np.asarray(motion["heading_deg"], float)),
                    aq.body_discs(s["db"], np.asarray(db_table["heading_deg"], float)))
            if shared is not None:
                shared[k] = made
        G, index, bodies_v, bodies_d = shared[k] if shared is not None else made
        valid = np.asarray(motion["valid"], bool)
        mx, my = np.asarray(motion["x"], float)[valid], np.asarray(motion["y"], float)[valid]
        box = aq.source_box(mx, my)
        bouts = aq.rest_bouts_of(motion_snippets(motion, delta=delta), float(s["info"]["fps"]))
        # the network mode rests in whole bouts (aq.Rests), and swims between them from the other steps
        resting = np.concatenate([np.arange(a, a + m) for a, m in zip(*bouts[:2])]) if len(bouts[0]) else None
        for _ in range(n):
            i = len(fish)
            f = make_planner(G, motion, s["loops"], s["table"], s["weights"], db_table, legal=legal, length=length,
                             speeds=speeds, turn=turn, delta=delta, pp=pp, seed=ap.seed * 1000 + i,
                             rotation=rotation, index=index, cls=aq.Swimmer, bodies_v=bodies_v, bodies_d=bodies_d)
            f.source = k
            if resting is not None:
                player = f.nn_step.__self__  # the fish's NNPlayer
                player.starts = np.setdiff1d(player.starts, resting)
            fish.append(f)
            wanders.append(aq.Wander(mx, my, box, legal, np.random.default_rng([ap.seed, i]),
                                     frames=np.asarray(motion["frame"], np.int64)[valid]))
            body.append(length)
            rests.append(aq.Rests(bouts, np.random.default_rng([ap.seed, i, 1])) if resting is not None else None)
    return fish, wanders, np.array(body), legal, rests


def make_tank(sources, ap, pp, *, delta, rotation, roi=None, shared=None):
    """The tank the aquarium task plays: the sources' fish (:func:`build_tank`) placed at their starts with the
    seed ``ap.seed``, kept apart with ``ap.lookahead`` and ``ap.margin``. Returns ``(tank, legal)``."""
    fish, wanders, body, legal, rests = build_tank(sources, ap, pp, delta=delta, rotation=rotation, roi=roi,
                                                   shared=shared)
    try:
        aq.place(fish, wanders, np.random.default_rng(ap.seed), clearance=0.0)
    except ValueError as e:
        raise FishflowError(f"aquarium.fish: {e}") from None
    return aq.Tank(fish, wanders, body, lookahead=ap.lookahead, margin=ap.margin, rests=rests), legal


def committed_run(store):
    """What the last ``aquarium`` run of ``store`` (a store, or its path or URL) ran on, to
    play its tank again: each source's committed inputs (``SOURCE_INPUTS``; ``rgba`` and ``db`` as arrays),
    its params sections ``aquarium`` and ``plan`` (objects a caller may change), and the keyword arguments
    of :func:`make_tank` (``delta``, ``rotation``, ``roi``)."""
    from types import SimpleNamespace

    from ..store import BaseStore, open_store

    st = store if isinstance(store, BaseStore) else open_store(str(store), "e")  # it only reads
    ref = st.read_ref("aquarium")
    if ref is None:
        raise FishflowError(f"{st.url_root}: no aquarium run; run 'fishflow run aquarium --flow flows/aquarium.yaml' "
                            "first")
    inputs, params = ref["material"]["inputs"], ref["material"]["params"]

    def load(name, spec):
        task_id, key, out = spec.split("/")
        c = st.committed(task_id, key)
        if c is None:
            raise FishflowError(f"{st.url_root}: the aquarium's input {task_id}/{key} is not committed (collected?)")
        return load_source_input(c, name, out)

    n = sum(name.startswith("motion[") for name in inputs)
    sources = [{name: load(name, inputs[f"{name}[{j}]"]) for name in SOURCE_INPUTS} for j in range(n)]
    ap, pp = (SimpleNamespace(**{k.split(".", 1)[1]: v for k, v in params.items() if k.startswith(f"{sec}.")})
              for sec in ("aquarium", "plan"))
    kw = dict(delta=int(params["posture.delta"]), rotation=params["loops.max_rotation_deg"] > 0,
              roi=params["segment.roi"])
    return sources, ap, pp, kw


def _mask_of(play, sprites, n_fish):
    """``masks(t, i)`` for :func:`fishflow.core.aquarium.overlap_frames`: fish i's turned sprite mask in frame t
    (``sprites``: each source's :func:`~fishflow.tasks.world.sprite_lookup`)."""

    def masks(t, i):
        k = t * n_fish + i
        sprite = rd.turn_sprite(sprites[int(play["source"][k])](str(play["node"][k])), float(play["rotation_deg"][k]))
        s = sprite.shape[0]
        return (sprite[..., 3] > 0, int(np.floor(play["y"][k] + 0.5)) - s // 2,
                int(np.floor(play["x"][k] + 0.5)) - s // 2)

    return masks


def tank_quality(play, fish, sources, body):
    """What a tank's play is worth: per frame, whether two fish overlap (sprite masks meet, or centroids
    nearer than half a body length: :func:`fishflow.core.aquarium.overlap_frames`), and each fish's
    :func:`~fishflow.core.realism.realism` and :func:`~fishflow.core.realism.rest` against its own source's
    motion."""
    n = len(fish)
    poses = np.column_stack([play["x"], play["y"]]).reshape(-1, n, 2)
    sprites = [sprite_lookup(s["rgba"], s["db"]) for s in sources]
    bad = aq.overlap_frames(poses, _mask_of(play, sprites, n), np.asarray(body) / 2,
                            np.array([f.reach for f in fish]))
    per = []
    for i in range(n):
        own = {k: np.asarray(play[k])[play["fish"] == i] for k in ("x", "y", "heading_deg", "mode")}
        src = sources[fish[i].source]
        per.append({**realism(own, src["motion"]), **rest(own, src["motion"], float(src["info"]["fps"]))})
    return bad, per


@task("aquarium", inputs=SOURCE_INPUTS, many=SOURCE_INPUTS,
      outputs={"play": "table", "goals": "table", "plot": "png"},
      sections=("aquarium", "plan", "posture", "segment", "loops"))
def aquarium(ctx):
    """N fish in one tank over each source's play graph: wandering as the source fish did, chasing the goals
    handed to the nearest, kept apart by steering."""
    ap, pp = ctx.params["aquarium"], ctx.params["plan"]
    lists = {name: ctx.inputs(name) for name in SOURCE_INPUTS if name not in ("rgba", "db")}
    lists["rgba"] = [np.asarray(open_array(loc, "r")[...]) for loc in ctx.input_locations("rgba")]
    lists["db"] = [np.asarray(open_array(loc, "r")[...]) for loc in ctx.input_locations("db")]
    n = {len(v) for v in lists.values()}
    if len(n) != 1:
        raise FishflowError("aquarium: every input must list the same sources in the same order; got "
                            + ", ".join(f"{k}: {len(v)}" for k, v in lists.items()))
    sources = [{k: v[j] for k, v in lists.items()} for j in range(n.pop())]
    tank, legal = make_tank(sources, ap, pp, delta=ctx.params["posture"].delta,
                            rotation=ctx.params["loops"].max_rotation_deg > 0, roi=ctx.params["segment"].roi)
    fish, body = tank.fish, tank.body
    play = tank.run(ap.frames, _events(ap, legal, ap.frames))
    N = len(fish)
    play["source"] = np.array([fish[i].source for i in play["fish"]], np.int64)
    ctx.out.write_table("play", play)
    goals = tank.goals
    ctx.out.write_table("goals", {
        "id": np.arange(len(goals)), "x": np.array([g["xy"][0] for g in goals], float),
        "y": np.array([g["xy"][1] for g in goals], float), "fish": np.array([g["fish"] for g in goals], np.int64),
        "given": np.array([g["given"] for g in goals], np.int64),
        "reached": np.array([-1 if g["reached"] is None else g["reached"] for g in goals], np.int64)})
    info = sources[0]["info"]
    ctx.out.write_bytes("plot", plots.tank_png(play["x"], play["y"], play["fish"], legal=legal,
                                               size=(info["width"], info["height"]),
                                               goals=[g["xy"] for g in goals]))
    T = len(play["x"]) // N
    bad, per = tank_quality(play, fish, sources, body)
    ctx.metric("fish", N)
    ctx.metric("frames", T)
    ctx.metric("overlap_frames", int(bad.sum()))
    ctx.metric("goals", len(goals))
    ctx.metric("goals_reached", np.mean([g["reached"] is not None for g in goals]) if goals else 1.0)
    ctx.metric("ks_speed_max", max(r["ks_speed"] for r in per))
    ctx.metric("ks_turn_max", max(r["ks_turn"] for r in per))
    ctx.metric("ks_speed_median", float(np.median([r["ks_speed"] for r in per])))
    ctx.metric("ks_turn_median", float(np.median([r["ks_turn"] for r in per])))
    ctx.metric("video_share", float(np.mean(np.asarray(play["mode"]) == "video")))
    ctx.metric("rest_share_median", float(np.median([r["rest_share"] for r in per])))
    ctx.metric("source_rest_share_median", float(np.median([r["source_rest_share"] for r in per])))
    ctx.metric("rest_share_gap_max", max(abs(r["rest_share"] - r["source_rest_share"]) for r in per))
    ctx.metric("detours", tank.detours)
    ctx.metric("unresolved", tank.unresolved)
    ctx.metric("holds", tank.holds)
    x0, y0, x1, y1 = legal
    x, y = np.asarray(play["x"]), np.asarray(play["y"])
    ctx.metric("frames_outside_legal", int(np.sum((x < x0) | (x > x1) | (y < y0) | (y > y1))))


def _render_tank(play, plate, rgba_locs, db_locs, fps, mp4_path, gif_path, crossfade, stride, scale, max_gif):
    lookups = [sprite_lookup(np.asarray(open_array(a, "r")[...]), np.asarray(open_array(b, "r")[...]))
               for a, b in zip(rgba_locs, db_locs)]
    source_of = dict(zip(np.asarray(play["fish"]).tolist(), np.asarray(play["source"]).tolist()))

    def get_sprite(fish, node):
        return lookups[source_of[fish]](node)

    return sum(1 for _ in encode(rd.render_tank(plate, play, get_sprite, crossfade=crossfade), plate.shape, fps,
                                 mp4_path, gif_path, stride=stride, scale=scale, max_gif=max_gif))


@task("tank_render", inputs=("play", "plate", "rgba", "db", "info"), many=("rgba", "db"),
      outputs={"mp4": "mp4", "gif": "gif"}, sections=("render",))
def tank_render(ctx):
    """Composite every fish of the tank on the clean plate of the first source, in a stable depth order."""
    p, play, info, mp4, gif = video_outputs(ctx, "tank's play list")
    frames, = ctx.compute([ctx.delayed(
        _render_tank, play, np.asarray(ctx.input("plate")), ctx.input_locations("rgba"), ctx.input_locations("db"),
        float(info["fps"]), mp4, gif, p.crossfade, p.gif_stride, p.gif_scale, p.gif_max_frames,
        part="frames")], progress=False)
    ctx.metric("frames", frames)
