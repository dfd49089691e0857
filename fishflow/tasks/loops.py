"""Task ``loops``: video loops and jumps between runs (paper section 4.1); the threshold's scale."""
from __future__ import annotations

import numpy as np

from ..core import distance, dynfilter, knn as kn, loops as lp, plots, tileplan
from ..engine.registry import task
from ..errors import FishflowError
from ..runtime import tiling
from .features import gate_of, rotation_invariant


def consecutive_scale(D, frames, motion, *, log=None, what="thresholds"):
    """The typical consecutive-frame distance of map ``D`` (rows ``frames``) where the fish moves
    (:func:`loops.threshold_scale`), logged with ``log`` when given."""
    r = np.arange(1, len(D))
    a, b = lp.spread_pairs(len(D))
    return scale_of(np.asarray(D[r, r - 1], float), np.asarray(D[a, b], float), frames, motion, log=log, what=what)


def scale_of(consecutive, spread, frames, motion, *, log=None, what="thresholds"):
    """:func:`consecutive_scale` from the map's cells it reads: ``consecutive`` (n - 1,), the cost of
    row r + 1 against row r, and ``spread``, at ``loops.spread_pairs(n)``. Returns the scale and the
    consecutive costs of contiguous rows."""
    frames = np.asarray(frames)
    r = np.flatnonzero(np.diff(frames) == 1) + 1
    cons = np.asarray(consecutive, float)[r - 1]
    n = len(frames)
    a, b = lp.spread_pairs(n)
    d = np.asarray(spread, float)[a != b] if n >= 2 else np.zeros(0)
    d = d[np.isfinite(d)]
    scale, how = lp.threshold_scale(cons, moving_steps(motion, frames[r - 1]), float(np.median(d)) if d.size
                                    else float("nan"))
    if log is not None:
        log(f"{what} scale {scale:.4g}: {how}")
    return scale, cons


def moving_steps(motion, rows, *, body_fraction=0.02):
    """Whether the fish moves in the step from library row ``rows`` to the next one: at least
    ``body_fraction`` of its (median) body length per frame."""
    rows = np.asarray(rows, np.int64)
    x, y = np.asarray(motion["x"], float), np.asarray(motion["y"], float)
    length = np.asarray(motion["length"], float)
    body = float(np.nanmedian(length)) if np.isfinite(length).any() else 1.0
    nxt = np.minimum(rows + 1, len(x) - 1)
    speed = np.hypot(x[nxt] - x[rows], y[nxt] - y[rows])
    return np.nan_to_num(speed, nan=0.0) >= body_fraction * body


@task("loops", inputs=("full", "gated", "gate_order", "knn", "frames", "motion", "x", "mean", "sq_norms"),
      outputs={"loops": "table", "plot_map": "png", "plot_arrows": "png"},
      sections=("loops", "distance"))
def loops_task(ctx):
    """Video loops: local minima of the filtered jump cost under a threshold, with the future cost."""
    p, dp = ctx.params["loops"], ctx.params["distance"]
    frames = np.asarray(ctx.input("frames")[...])
    contiguous = np.diff(frames) == 1
    knn = ctx.input("knn")
    if len(knn["index"]):
        return _knn_loops(ctx, p, dp, knn, frames)
    D = ctx.input("full")
    Dp_full = dynfilter.filter_dynamics(D, m=dp.filter_m, contiguous=contiguous) if dp.filter_m else D
    motion = ctx.input("motion")
    typical, cons = consecutive_scale(Dp_full, frames, motion, log=ctx.note, what="loop threshold")
    cons = cons[np.isfinite(cons)]
    if not cons.size or not np.isfinite(typical):
        raise FishflowError("no two consecutive measurable frames: cannot find video loops")
    heading = np.asarray(motion["heading_deg"], float)[frames]
    kw = dict(min_length=p.min_length, threshold_factor=p.threshold_factor, neighbourhood=p.neighbourhood,
              typical=typical, alpha=p.alpha, p=p.p, heading=heading, max_rotation_deg=p.max_rotation_deg)
    G = distance.from_gate_order(ctx.input("gated"), np.asarray(ctx.input("gate_order")[...]))
    Dp_gated = dynfilter.filter_dynamics(G, m=dp.filter_m, contiguous=contiguous) if dp.filter_m else G
    from_full = lp.find_loops(Dp_full, frames, future=not p.use_gate, **kw)
    # a candidate of the gated map whose window holds gated-out cells is compared with their ungated
    # costs, read from the full map for those cells alone: the gated map's loops are then exactly the
    # full map's loops whose cost passes the gate, not also minima that the gate left alone
    filled = {}

    def fill(rows, cols):
        filled["cells"] = filled.get("cells", 0) + len(rows)
        return Dp_full[rows, cols]

    from_gated = lp.find_loops(Dp_gated, frames, fill=fill, **kw)
    at = lambda t: np.searchsorted(frames, np.asarray(t, np.int64))  # feature row of library rows
    fs, fe = np.asarray(from_full["start"]), np.asarray(from_full["end"])
    ok = np.isfinite(Dp_gated[at(fe) + 1, at(fs)])
    passing = set(zip(fs[ok].tolist(), fe[ok].tolist()))
    found = set(zip(from_gated["start"].tolist(), from_gated["end"].tolist()))
    ctx.metric("loops_full", len(from_full["id"]))
    ctx.metric("loops_full_passing_gate", len(passing))
    ctx.metric("gated_recall_of_full_passing", len(passing & found) / len(passing) if passing else 1.0)
    ctx.metric("gated_extra", len(found - passing))
    ctx.metric("gated_cells_filled", filled.get("cells", 0))
    table = from_gated if p.use_gate else from_full
    Dp = Dp_gated if p.use_gate else Dp_full
    table, dx, dy, loop = _write_transitions(ctx, table, motion, typical, cons)
    n = len(table["id"])
    marks = np.stack([at(table["end"]) + 1, at(table["start"])], axis=1)
    ctx.out.write_bytes("plot_map", plots.map_png(Dp, title=f"Filtered map with the {n} loops kept (Fig. 5c)",
                                                  marks=marks))
    ctx.out.write_bytes("plot_arrows", plots.arrows_png(dx[loop], dy[loop], title="Loop displacements (Fig. 7a)"))


def _write_transitions(ctx, table, motion, typical, cons):
    """Add each loop's motion to the transitions table, write it, and publish its metrics."""
    dx, dy, turn = lp.loop_motion(table, motion["x"], motion["y"], motion["heading_deg"])
    loop = np.asarray(table["length"]) > 0
    table = dict(table, dx=np.where(loop, dx, np.nan), dy=np.where(loop, dy, np.nan),
                 turn_deg=np.where(loop, turn, np.nan))
    ctx.out.write_table("loops", table)
    n = len(table["id"])
    ctx.metric("n_loops", int(loop.sum()))
    ctx.metric("n_transitions", n)
    ctx.metric("transitions_between_runs", int((~loop).sum()))
    if n:
        ctx.metric("rotation_abs_median", float(np.median(np.abs(table["rotation_deg"]))))
    ctx.metric("typical_consecutive", typical)
    if n:
        ctx.metric("cost_in_consecutive_range", float(np.mean((table["cost"] >= cons.min())
                                                              & (table["cost"] <= cons.max()))))
    return table, dx, dy, loop


def _knn_loops(ctx, p, dp, knn, frames):
    """The loops task on the kNN table of transition candidates (:func:`loops.find_loops_knn`)."""
    motion = ctx.input("motion")
    n = len(frames)
    typical, cons = scale_of(knn["consecutive"], knn["spread"], frames, motion, log=ctx.note,
                             what="loop threshold")
    cons = cons[np.isfinite(cons)]
    if not cons.size or not np.isfinite(typical):
        raise FishflowError("no two consecutive measurable frames: cannot find video loops")
    stats = {}
    heading = np.asarray(motion["heading_deg"], float)[frames]
    index, cost = knn["index"], knn["cost"]
    threshold = p.threshold_factor * typical
    full = kn.rows_at_k(cost, threshold) if p.knn_k_max > index.shape[1] else np.zeros(len(index), bool)
    ctx.metric("knn_rows_searched_again", int(full.sum()))
    if full.any():
        index, cost = _search_again(ctx, p, dp, index, cost, full, threshold, frames, motion)
    table = lp.find_loops_knn(index, cost, frames, min_length=p.min_length,
                              threshold=threshold, alpha=p.alpha, p=p.p, heading=heading,
                              max_rotation_deg=p.max_rotation_deg, stats=stats)
    ctx.metric("knn_rows_at_k", stats["rows_at_k"])
    ctx.metric("knn_width", index.shape[1])
    if stats["rows_at_k"]:
        ctx.note(f"{stats['rows_at_k']} of {n} rows have all {index.shape[1]} kNN candidates under the "
                 "threshold: they may have more transitions than the table holds (a larger loops.knn_k_max "
                 "finds them)")
    table, dx, dy, loop = _write_transitions(ctx, table, motion, typical, cons)
    at = lambda t: np.searchsorted(frames, np.asarray(t, np.int64))  # feature row of library rows
    marks = np.stack([at(table["end"]) + 1, at(table["start"])], axis=1)
    img, step = _table_image(index, cost)  # the table the transitions came from, searched again or not
    what = "gated, filtered" if p.use_gate else "filtered"
    title = f"kNN table ({what}) with {len(table['id'])} transitions (Fig. 5): cheapest per {step} x {step} cells"
    ctx.out.write_bytes("plot_map", plots.map_png(img, extent=n, marks=marks / step, title=title))
    ctx.out.write_bytes("plot_arrows", plots.arrows_png(dx[loop], dy[loop], title="Loop displacements (Fig. 7a)"))


def _search_again(ctx, p, dp, index, cost, full, threshold, frames, motion):
    """The table with the rows ``full`` (all their candidates under the loop threshold) searched again
    for every candidate under it, up to ``loops.knn_k_max`` each (``tiling.tiled_knn_again``): their
    row blocks' tiles only, with the first pass's filter, window, eligibility and gate."""
    n = len(frames)
    gate = gate_of(motion, frames, dp.area_threshold, rotation_invariant(ctx))
    tasks = tiling.tiled_knn_again(ctx.input_location("x"), full, threshold, k=p.knn_k_max, m=dp.filter_m,
                                   tile=min(tileplan.auto_tile(n, ctx.runner.parallelism), 8192),
                                   contiguous=np.diff(frames) == 1, min_length=p.min_length, size=p.neighbourhood,
                                   gate=gate if p.use_gate else None, centre=np.asarray(ctx.input("mean")[...]),
                                   norms=np.asarray(ctx.input("sq_norms")[...]), name=f"{ctx.name}_again",
                                   workers=ctx.runner.parallelism)
    wide = kn.widen(index, cost, ctx.compute(tasks))
    ctx.note(f"{int(full.sum())} of {n} rows had all {index.shape[1]} kNN candidates under the loop threshold: "
             f"searched again for up to {p.knn_k_max} each ({len(tasks)} row blocks; the table is now "
             f"{wide[0].shape[1]} wide)")
    return wide


def _table_image(index, cost, side=1000):
    """A kNN table drawn as a map of at most ``side`` x ``side`` cells, each the cheapest table cell in
    its square of rows (+inf where it holds none); returns the image and its square's side."""
    index, cost = np.asarray(index, np.int64), np.asarray(cost, np.float32)
    n, k = index.shape
    step = max(1, -(-n // side))
    s = -(-n // step)
    img = np.full((s, s), np.inf, np.float32)
    r = np.repeat(np.arange(n), k)
    c, v = index.ravel(), cost.ravel()
    keep = c >= 0
    r, c, v = r[keep] // step, c[keep] // step, v[keep]
    np.minimum.at(img, (r, c), v)
    np.minimum.at(img, (c, r), v)
    return img, step
