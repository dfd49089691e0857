"""The report's tank section (a run with an ``aquarium`` task): each fish's path, and the tank's occupancy
against each source's.

Two figures, drawn here with matplotlib from the stored play table of the tank and each source's motion table:

- the paths of every fish, one colour each, over the clean tank, with the goals handed out;
- per source, the occupancy of its fish in the tank beside the source fish's own occupancy, mapped onto the
  tank the way a wandering fish draws its targets (:class:`fishflow.core.aquarium.Wander`: the source's
  range of positions onto the tank's legal area), on one grid and one colour scale, with their overlap
  (the sum over cells of the smaller share: 1 when the two are the same, 0 when they never meet).
"""
from __future__ import annotations

import io

import numpy as np

from ..core import aquarium as aq
from ..core import goals as gl

__all__ = ["tank_section", "occupancy", "overlap"]

GRID = (24, 18)  # cells across and down the frame


def occupancy(x, y, size, grid=GRID):
    """Share of positions in each cell of a ``grid`` over a frame of ``size`` = (w, h): (rows, cols)."""
    h, _, _ = np.histogram2d(np.asarray(x, float), np.asarray(y, float), bins=grid,
                             range=((0, size[0]), (0, size[1])))
    return h.T / max(h.sum(), 1.0)


def overlap(a, b) -> float:
    """The shared share of two occupancies: sum over cells of the smaller one (1: the same, 0: apart).

    >>> overlap(np.array([[0.5, 0.5]]), np.array([[1.0, 0.0]]))
    0.5
    """
    return float(np.minimum(a, b).sum())


def _figure(*size):
    from matplotlib.figure import Figure

    return Figure(figsize=size, dpi=100, layout="constrained")


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", pad_inches=0.15)
    return buf.getvalue()


def paths_png(play, size, legal, *, plate=None, names=None, goals=None) -> bytes:
    """Every fish's path in its own colour over ``plate`` (BGR), the legal area dashed, goals as crosses."""
    import matplotlib

    fish, x, y = (np.asarray(play[k]) for k in ("fish", "x", "y"))
    n = int(fish.max()) + 1 if len(fish) else 0
    fig = _figure(11, 11 * size[1] / size[0] * 0.78 + 0.6)
    ax = fig.add_subplot()
    if plate is not None:
        ax.imshow(np.asarray(plate)[..., ::-1], extent=(0, size[0], size[1], 0), alpha=0.55)
    cmap = matplotlib.colormaps["tab20" if n > 10 else "tab10"]
    for i in range(n):
        sel = fish == i
        label = f"fish {i + 1}" + (f": {names[i]}" if names is not None else "")
        ax.plot(x[sel], y[sel], lw=1.3, color=cmap(i % cmap.N), label=label)
        if sel.any():
            ax.plot(x[sel][:1], y[sel][:1], "o", ms=6, color=cmap(i % cmap.N), mec="k")
    x0, y0, x1, y1 = legal
    ax.add_patch(matplotlib.patches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", lw=1.2,
                                              color="0.25", label="legal area"))
    if goals is not None and len(goals["x"]):
        ax.plot(goals["x"], goals["y"], "kx", ms=9, mew=2, label="goals handed out")
    ax.set_xlim(0, size[0])
    ax.set_ylim(size[1], 0)
    ax.set_aspect("equal")
    ax.set_xlabel("x, px", fontsize=12)
    ax.set_ylabel("y, px (down)", fontsize=12)
    ax.tick_params(labelsize=11)
    ax.set_title(f"The tank: {n} fish over {len(x) // max(n, 1):,} frames (a dot where each starts)", fontsize=14)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=11, frameon=False,
              ncol=2 if n > 12 else 1)
    return _png(fig)


def _mapped(motion, tank_box):
    """A source's valid positions mapped from their range onto ``tank_box``, as
    :class:`~fishflow.core.aquarium.Wander` maps them."""
    v = np.asarray(motion["valid"], bool)
    mx, my = np.asarray(motion["x"], float)[v], np.asarray(motion["y"], float)[v]
    keep = np.isfinite(mx) & np.isfinite(my)
    if not keep.any():
        return mx[keep], my[keep]
    xy = aq.map_onto(mx[keep], my[keep], aq.source_box(mx, my), tank_box)
    return xy[:, 0], xy[:, 1]


def occupancy_png(play, sources, size, legal):
    """Per source (a row): its fish's occupancy in the tank beside the source's own, mapped onto the tank.
    Returns the PNG and each source's overlap."""
    import matplotlib
    fish_src = np.asarray(play["source"], np.int64)
    x, y = np.asarray(play["x"], float), np.asarray(play["y"], float)
    rows = len(sources)
    fig = _figure(11, rows * (5.5 * size[1] / size[0] + 0.9))
    axes = fig.subplots(rows, 2, squeeze=False)
    shares = []
    for k, (label, motion) in enumerate(sources):
        sel = fish_src == k
        tank = occupancy(x[sel], y[sel], size)
        src = occupancy(*_mapped(motion, legal), size)
        shares.append(overlap(tank, src))
        top = max(tank.max(), src.max(), 1e-9)
        norm = matplotlib.colors.PowerNorm(0.5, vmin=0, vmax=top)  # square root: a spread-out source stays visible
        n = len(np.unique(np.asarray(play["fish"])[sel]))
        for ax, occ, title in ((axes[k, 0], tank, f"tank: the {n} fish of {label}"),
                               (axes[k, 1], src, f"{label}: its fish, mapped onto the tank")):
            im = ax.imshow(occ, extent=(0, size[0], size[1], 0), cmap="viridis", norm=norm)
            x0, y0, x1, y1 = legal
            ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "w--", lw=1)
            ax.set_title(title, fontsize=12)
            ax.tick_params(labelsize=10)
            ax.set_aspect("equal")
        cb = fig.colorbar(im, ax=axes[k].tolist(), shrink=0.9)
        cb.set_label("share of frames per cell (square-root scale)", fontsize=11)
        axes[k, 0].set_ylabel(f"overlap {shares[-1]:.2f}", fontsize=12)
    fig.suptitle(f"Occupancy on a {GRID[0]} x {GRID[1]} grid: the tank against each source", fontsize=14)
    return _png(fig), shares


def tank_section(record, flow, committed, out, escape):
    """The report's HTML for the tank of this run (``[]`` when it has none): two figures written into
    ``out``. ``committed``: the run's committed outputs by task id; ``escape``: the report's HTML escape."""
    tid = next((t for t in committed if flow is not None and t in flow.tasks and flow.tasks[t].run == "aquarium"),
               None)
    if tid is None:
        return []
    obj = committed[tid]
    play = obj.table("play")
    goals = obj.table("goals") if "goals" in obj.meta.get("outputs", {}) else None
    refs = flow.tasks[tid].inputs.get("motion")
    refs = [refs] if isinstance(refs, str) else list(refs or [])
    infos = flow.tasks[tid].inputs.get("info")
    infos = [infos] if isinstance(infos, str) else list(infos or [])

    def load(ref, name):
        up = ref.partition(".")[0]
        c = committed.get(up)
        return None if c is None else c.load(name)

    motions = [load(r, "motion") for r in refs]
    info = load(infos[0], "info") if infos else None
    if info is None or any(m is None for m in motions):
        why = "The run has a tank, but its sources' motion tables or frame size are not in this store: no tank figures."
        return ["<h2 id=\"tank\">The tank</h2>", f"<p class=\"missing\">{escape(why)}</p>"]
    size = (int(info["width"]), int(info["height"]))
    params = record.get("params") or {}
    legal, how = _legal(size, motions, params, play)
    plate = _plate(flow, committed)
    labels = [f"source {k + 1} ({r.partition('.')[0]})" for k, r in enumerate(refs)]
    src = np.asarray(play["source"], np.int64)
    fish = np.asarray(play["fish"], np.int64)
    names = {int(i): labels[int(s)] for i, s in zip(fish, src)}
    (out / "tank_paths.png").write_bytes(
        paths_png(play, size, legal, plate=plate, names=[names[i] for i in sorted(names)], goals=goals))
    occ, shares = occupancy_png(play, list(zip(labels, motions)), size, legal)
    (out / "tank_occupancy.png").write_bytes(occ)
    n_goals = len(goals["x"]) if goals is not None else 0
    reached = int(np.sum(np.asarray(goals["reached"]) >= 0)) if n_goals else 0
    said = "; ".join(f"{lab}: {s:.2f}" for lab, s in zip(labels, shares))
    return ["<h2 id=\"tank\">The tank</h2>",
            "<figure class=\"wide\"><a href=\"tank_paths.png\" title=\"full size\"><img src=\"tank_paths.png\" "
            "alt=\"the tank: each fish's path\"></a><figcaption>"
            + escape(f"Each fish's path in its own colour over the clean tank ({len(set(fish.tolist()))} fish; "
                     f"goals handed out: {n_goals}, reached: {reached}); the dashed box is the legal area{how}.")
            + f" <span class=\"src\">{escape(tid)}.play</span></figcaption></figure>",
            "<figure class=\"wide\"><a href=\"tank_occupancy.png\" title=\"full size\"><img src=\"tank_occupancy.png\" "
            "alt=\"the tank's occupancy against each source's\"></a><figcaption>"
            + escape("Where the fish spend their time: per source, its fish in the tank (left) and the source "
                     "fish in their clip (right), the clip's range of positions mapped onto the tank's legal area "
                     "as wandering fish draw their targets; one colour scale per row. Overlap (1: the same "
                     f"occupancy, 0: never the same cells): {said}.")
            + f" <span class=\"src\">{escape(tid)}.play</span></figcaption></figure>"]


def _legal(size, motions, params, play):
    """The tank's legal area as the aquarium task set it (the frame less ``aquarium.legal_margin`` body
    lengths of the largest fish, inside ``segment.roi``), else the range of the play's positions."""
    try:
        margin = float(params["aquarium"]["legal_margin"]) * max(gl.motion_limits(m)[0] for m in motions)
        roi = (params.get("segment") or {}).get("roi")
        return gl.legal_area(size[0], size[1], roi=roi, margin=margin), ""
    except (KeyError, TypeError, ValueError):
        x, y = np.asarray(play["x"], float), np.asarray(play["y"], float)
        return (float(x.min()), float(y.min()), float(x.max()), float(y.max())), \
            " (the range of the fish's positions: the run record holds no aquarium.legal_margin)"


def _plate(flow, committed):
    render = next((t for t in flow.tasks.values() if t.run == "tank_render"), None)
    ref = render.inputs.get("plate") if render is not None else None
    up = ref.partition(".")[0] if isinstance(ref, str) else None
    c = committed.get(up) if up else None
    if c is None:
        c = next((committed[t] for t in committed if flow.tasks.get(t) is not None
                  and flow.tasks[t].run == "background"), None)
    try:
        return None if c is None else np.asarray(c.array("plate")[...])
    except (KeyError, FileNotFoundError):
        return None
