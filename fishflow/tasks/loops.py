"""Tasks ``features``, ``distance_map``, ``loops``, ``position_table`` (paper section 4.1-4.2)."""
from __future__ import annotations

import numpy as np

from ..core import distance, features, loops as lp, plots
from ..runtime import tiling
from ..errors import FishflowError
from ..engine.registry import task
from ..store import read_block


def _features_chunk(start, stop, rgba_loc, valid, heading, size, channels):
    rows = np.flatnonzero(valid[start:stop])
    if not len(rows):
        return rows, None
    rgba = read_block(rgba_loc, start, stop)[rows]
    turn = None if heading is None else heading[start:stop][rows]
    return rows + start, features.sprite_features(rgba, size=size, channels=channels, heading_deg=turn)


def rotation_invariant(ctx):
    """Whether this run's transitions may turn the fish (``loops.max_rotation_deg`` > 0): features are
    then taken with every fish turned to a canonical heading, and Eq. 6's orientation condition is off."""
    return ctx.params["loops"].max_rotation_deg > 0


@task("features", inputs=("rgba", "motion"),
      outputs={"x": "array", "frames": "array", "mean": "array", "sq_norms": "array"},
      sections=("features", "loops"))
def features_task(ctx):
    """One float32 vector per valid library row: the alpha-masked sprite, downsampled (section 4.1), with
    the fish turned to face +x where transitions are rotation-invariant."""
    p = ctx.params["features"]
    motion = ctx.input("motion")
    valid = np.asarray(motion["valid"], bool)
    if valid.sum() < 2:
        raise FishflowError(f"only {int(valid.sum())} measurable fish frames: too few for video loops")
    rgba = ctx.input("rgba")
    heading = np.asarray(motion["heading_deg"], float) if rotation_invariant(ctx) else None
    parts = ctx.map_chunks(_features_chunk, len(valid), rgba.chunks[0], ctx.input_location("rgba"),
                           ctx.share(valid, "valid"), ctx.share(heading, "heading"), p.size, p.channels)
    frames = np.concatenate([r[0] for r in parts])
    X = np.concatenate([r[1] for r in parts if r[1] is not None])
    # uncompressed: every distance tile reads its rows straight from the chunk files (store.row_pieces),
    # with no decompression of noisy floats, which would cost more than reading them
    ctx.out.write_array("x", X, chunks=(min(len(X), 512), X.shape[1]), compress=False)
    ctx.out.write_array("frames", frames.astype(np.int64))
    # the vector every distance-map tile subtracts (precision of the GEMM form), taken here where X is
    # in memory, so that no distance task has to read all the features before its tiles start
    centre = distance.column_mean(X)
    ctx.out.write_array("mean", centre)
    # and the squared norms of the centred rows, which every tile of every map over these features uses
    ctx.out.write_array("sq_norms", distance.centred_sq_norms(X, centre))
    ctx.metric("n_rows", len(frames))
    ctx.metric("feature_size", X.shape[1])


def _gate(motion, frames, area_threshold, rotation):
    """Eq. 6 per feature row; with rotation-invariant features the orientation condition is dropped (one bin
    for all) and the rotation limit applies to each transition instead (``loops``)."""
    bins = np.asarray(motion["orientation_bin"])[frames]
    return distance.Gate(np.zeros_like(bins) if rotation else bins, np.asarray(motion["mode"])[frames],
                         np.asarray(motion["motion_area"])[frames], float(area_threshold))


def consecutive_scale(D, frames, motion, *, log=None, what="thresholds"):
    """The typical consecutive-frame distance of map ``D`` (rows ``frames``) where the fish moves
    (:func:`loops.threshold_scale`), logged with ``log`` when given."""
    frames = np.asarray(frames)
    r = np.flatnonzero(np.diff(frames) == 1) + 1
    cons = np.asarray(D[r, r - 1], float)
    scale, how = lp.threshold_scale(cons, moving_steps(motion, frames[r - 1]), _spread(D))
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


def _spread(D, samples=4000, seed=0):
    """Median distance between random pairs of rows of ``D`` (finite ones)."""
    n = len(D)
    if n < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, n, samples), rng.integers(0, n, samples)
    d = np.asarray(D[a, b], float)[a != b]
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else float("nan")


@task("distance_map", inputs=("x", "mean", "sq_norms", "frames", "motion"),
      outputs={"full": "symmetric", "gated": "symmetric", "gate_order": "array", "png_full": "png",
               "png_gated": "png"},
      sections=("distance", "loops"))
def distance_map(ctx):
    """D_ij (Eq. 5) and the gated map (Eq. 6) as parallel GEMM tiles written straight into zarr."""
    p = ctx.params["distance"]
    X = ctx.input("x")
    n = X.shape[0]
    if 0 < p.tile < 16:
        raise FishflowError(f"distance.tile = {p.tile}: use 0 (auto) or a tile side of at least 16 rows")
    tile = min(p.tile, n) if p.tile else distance.auto_tile(n, ctx.runner.parallelism)
    ctx.metric("tile", tile)
    frames = np.asarray(ctx.input("frames")[...])
    full = ctx.out.create_array("full", (n, n), "float32", (tile, tile), fill_value=np.inf, compress=False,
                                kind="symmetric")
    centre, norms = np.asarray(ctx.input("mean")[...]), np.asarray(ctx.input("sq_norms")[...])
    ctx.compute(tiling.tiled_distance(ctx.input_location("x"), full, tile=tile, name=ctx.name, centre=centre,
                                     norms=norms, workers=ctx.runner.parallelism))
    gate = _gate(ctx.input("motion"), frames, p.area_threshold, rotation_invariant(ctx))
    gtile = min(p.gated_tile, n)
    order, tiles, saved = distance.tile_plan(n, tile=gtile, gate=gate)
    gated = ctx.out.create_array("gated", (n, n), "float32", (gtile, gtile), fill_value=np.inf, compress=False,
                                 kind="symmetric")
    # the tiles gather their rows in gate order from the features' chunk files; only compressed or remote
    # features get a sorted copy first (an extra output of this attempt, read by nothing downstream)
    gf = None if tiling.gathers_in_gate_order(ctx.input_location("x")) else ctx.out.adopt("gate_features")
    ctx.compute(tiling.tiled_distance(ctx.input_location("x"), gated, tile=gtile, name=f"{ctx.name}_gated",
                                     gate=gate, gate_features=gf, centre=centre, norms=norms,
                                     workers=ctx.runner.parallelism))
    ctx.out.write_array("gate_order", order.astype(np.int64))
    D = ctx.out_array("full")
    G = distance.from_gate_order(ctx.out_array("gated"), order)
    pair_pass = np.isfinite(G).mean()
    ctx.metric("work_saved", saved)
    ctx.metric("pairs_passing_gate", pair_pass)
    scale, _ = consecutive_scale(D, frames, ctx.input("motion"))
    ctx.metric("typical_consecutive", scale)
    ctx.out.write_bytes("png_full", plots.map_png(D, title="Distance map D, Eq. 5 (Fig. 5a)"))
    ctx.out.write_bytes("png_gated", plots.map_png(G, title=f"Gated map, Eq. 6 (Fig. 5b): {saved:.0%} work saved"))


@task("loops", inputs=("full", "gated", "gate_order", "frames", "motion"),
      outputs={"loops": "table", "plot_map": "png", "plot_full": "png", "plot_gated": "png", "plot_arrows": "png"},
      sections=("loops", "distance"))
def loops_task(ctx):
    """Video loops: local minima of the filtered jump cost under a threshold, with the future cost."""
    p, dp = ctx.params["loops"], ctx.params["distance"]
    frames = np.asarray(ctx.input("frames")[...])
    contiguous = np.diff(frames) == 1
    D = ctx.input("full")
    Dp_full = distance.filter_dynamics(D, m=dp.filter_m, contiguous=contiguous) if dp.filter_m else D
    motion = ctx.input("motion")
    typical, cons = consecutive_scale(Dp_full, frames, motion, log=ctx.note, what="loop threshold")
    cons = cons[np.isfinite(cons)]
    if not cons.size or not np.isfinite(typical):
        raise FishflowError("no two consecutive measurable frames: cannot find video loops")
    heading = np.asarray(motion["heading_deg"], float)[frames]
    kw = dict(min_length=p.min_length, threshold_factor=p.threshold_factor, neighbourhood=p.neighbourhood,
              typical=typical, alpha=p.alpha, p=p.p, heading=heading, max_rotation_deg=p.max_rotation_deg)
    G = distance.from_gate_order(ctx.input("gated"), np.asarray(ctx.input("gate_order")[...]))
    Dp_gated = distance.filter_dynamics(G, m=dp.filter_m, contiguous=contiguous) if dp.filter_m else G
    from_full = lp.find_loops(Dp_full, frames, future=not p.use_gate, **kw)
    # a candidate of the gated map whose window holds gated-out cells is compared with their ungated
    # costs, read from the full map for those cells alone: the gated map's loops are then exactly the
    # full map's loops whose cost passes the gate, not also minima that the gate left alone
    filled = {}

    def fill(rows, cols):
        filled["cells"] = filled.get("cells", 0) + len(rows)
        return Dp_full[rows, cols]

    from_gated = lp.find_loops(Dp_gated, frames, fill=fill, **kw)
    row = {f: k for k, f in enumerate(frames)}
    passing = {(s, e) for s, e in zip(from_full["start"], from_full["end"])
               if np.isfinite(Dp_gated[row[e] + 1, row[s]])}
    found = set(zip(from_gated["start"], from_gated["end"]))
    ctx.metric("loops_full", len(from_full["id"]))
    ctx.metric("loops_full_passing_gate", len(passing))
    ctx.metric("gated_recall_of_full_passing", len(passing & found) / len(passing) if passing else 1.0)
    ctx.metric("gated_extra", len(found - passing))
    ctx.metric("gated_cells_filled", filled.get("cells", 0))
    table = from_gated if p.use_gate else from_full
    Dp = Dp_gated if p.use_gate else Dp_full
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
    marks = np.array([[row[e] + 1, row[s]] for s, e in zip(table["start"], table["end"])]).reshape(-1, 2)
    ctx.out.write_bytes("plot_map", plots.map_png(Dp, title=f"Filtered map with the {n} loops kept (Fig. 5c)",
                                                  marks=marks))
    ctx.out.write_bytes("plot_full", plots.map_png(D, title=f"Distance map, Eq. 5, with {n} loops (Fig. 5a)",
                                                   marks=marks))
    ctx.out.write_bytes("plot_gated", plots.map_png(G, title=f"Gated map, Eq. 6, with {n} loops (Fig. 5b)",
                                                    marks=marks))
    ctx.out.write_bytes("plot_arrows", plots.arrows_png(dx[loop], dy[loop], title="Loop displacements (Fig. 7a)"))


@task("position_table", inputs=("loops", "motion"), outputs={"table": "table", "plot": "png"},
      sections=("loops",))
def position_table(ctx):
    """The video loop position table (Fig. 7): quadrant of the later position relative to the earlier."""
    p = ctx.params["loops"]
    motion = ctx.input("motion")
    table = lp.position_table(ctx.input("loops"), motion["x"], motion["y"], valid=np.asarray(motion["valid"]),
                              max_frames=p.table_max_frames, heading=np.asarray(motion["heading_deg"], float))
    ctx.out.write_table("table", table)
    counts = np.bincount(np.asarray(table["quadrant"], np.int64), minlength=5)[1:]
    for q in range(4):
        ctx.metric(f"quadrant_{q + 1}", int(counts[q]))
    ctx.metric("quadrants_covered", int((counts > 0).sum()))
    ctx.out.write_bytes("plot", plots.arrows_png(table["dx"], table["dy"],
                                                 title="Position table displacements (Fig. 7)"))
