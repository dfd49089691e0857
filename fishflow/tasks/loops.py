"""Tasks ``features``, ``distance_map``, ``loops``, ``position_table`` (paper section 4.1-4.2)."""
from __future__ import annotations

import numpy as np

from ..core import distance, dynfilter, features, knn as kn, loops as lp, plots, tileplan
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
    X = np.empty((len(frames), next((r[1].shape[1] for r in parts if r[1] is not None), 0)), np.float32)
    at = 0
    for k, (_, x) in enumerate(parts):  # into one array, each chunk's rows let go as they are copied
        parts[k] = None
        if x is not None:
            X[at:at + len(x)] = x
            at += len(x)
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


@task("distance_map", inputs=("x", "mean", "sq_norms", "frames", "motion"),
      outputs={"full": "symmetric", "gated": "symmetric", "gate_order": "array", "knn": "arrays", "png_full": "png",
               "png_gated": "png"},
      sections=("distance", "loops"))
def distance_map(ctx):
    """D_ij (Eq. 5) and the gated map (Eq. 6) as parallel GEMM tiles written straight into zarr; past
    ``distance.dense_max_rows`` rows (``distance.method: auto``), the kNN table of the filtered map instead."""
    p = ctx.params["distance"]
    X = ctx.input("x")
    n = X.shape[0]
    if 0 < p.tile < 16:
        raise FishflowError(f"distance.tile = {p.tile}: use 0 (auto) or a tile side of at least 16 rows")
    tile = min(p.tile, n) if p.tile else tileplan.auto_tile(n, ctx.runner.parallelism)
    ctx.metric("tile", tile)
    frames = np.asarray(ctx.input("frames")[...])
    method = distance.choose_method(n, p.method, p.dense_max_rows)
    ctx.metric("knn", method == "knn")
    if method == "knn":
        return _knn_map(ctx, p, n, min(tile, 8192), frames)
    ctx.out.write_arrays("knn", {"index": np.zeros((0, 0), np.int32), "cost": np.zeros((0, 0), np.float32)})
    full = ctx.out.create_array("full", (n, n), "float32", (tile, tile), fill_value=np.inf, compress=False,
                                kind="symmetric")
    centre, norms = np.asarray(ctx.input("mean")[...]), np.asarray(ctx.input("sq_norms")[...])
    ctx.compute(tiling.tiled_distance(ctx.input_location("x"), full, tile=tile, name=ctx.name, centre=centre,
                                     norms=norms, workers=ctx.runner.parallelism))
    gate = _gate(ctx.input("motion"), frames, p.area_threshold, rotation_invariant(ctx))
    gtile = min(p.gated_tile, n)
    order, tiles, saved = tileplan.tile_plan(n, tile=gtile, gate=gate)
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


@task("loops", inputs=("full", "gated", "gate_order", "knn", "frames", "motion", "x", "mean", "sq_norms"),
      outputs={"loops": "table", "plot_map": "png", "plot_full": "png", "plot_gated": "png", "plot_arrows": "png"},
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
    ctx.out.write_bytes("plot_full", plots.map_png(D, title=f"Distance map, Eq. 5, with {n} loops (Fig. 5a)",
                                                   marks=marks))
    ctx.out.write_bytes("plot_gated", plots.map_png(G, title=f"Gated map, Eq. 6, with {n} loops (Fig. 5b)",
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


def _knn_map(ctx, p, n, tile, frames):
    """The distance_map task past ``distance.dense_max_rows`` rows: the kNN table of the filtered map
    (gated where ``loops.use_gate``), and the cells the threshold's scale reads; no N x N array. The
    full and gated maps are left empty; their figures show a map of every s-th row."""
    lpar, motion = ctx.params["loops"], ctx.input("motion")
    contiguous = np.diff(frames) == 1
    gate = _gate(motion, frames, p.area_threshold, rotation_invariant(ctx))
    a, b = lp.spread_pairs(n)
    r = np.arange(1, n)
    probes = (np.concatenate([r, a]), np.concatenate([r - 1, b]))
    blocks, probed = tiling.tiled_knn(ctx.input_location("x"), tile=tile, k=p.knn_k, m=p.filter_m,
                                     contiguous=contiguous, min_length=lpar.min_length, size=lpar.neighbourhood,
                                     gate=gate if lpar.use_gate else None, probes=probes,
                                     centre=np.asarray(ctx.input("mean")[...]),
                                     norms=np.asarray(ctx.input("sq_norms")[...]), name=ctx.name,
                                     workers=ctx.runner.parallelism)
    *parts, (D, Dp) = ctx.compute(blocks + [probed])
    index = np.concatenate([q[0] for q in parts]).astype(np.int32)
    cost = np.concatenate([q[1] for q in parts])
    ctx.out.write_arrays("knn", {"index": index, "cost": cost, "consecutive": Dp[:n - 1], "spread": Dp[n - 1:]})
    for name in ("full", "gated"):
        ctx.out.write_array(name, np.zeros((0, 0), np.float32), kind="symmetric")
    ctx.out.write_array("gate_order", np.zeros(0, np.int64))
    scale, _ = scale_of(D[:n - 1], D[n - 1:], frames, motion)
    ctx.metric("typical_consecutive", scale)
    ctx.metric("knn_k", p.knn_k)
    ctx.metric("knn_rows_full", float(np.mean(np.isfinite(cost[:, -1]))) if p.knn_k else 0.0)
    ctx.note(f"{n} rows (distance.method {p.method}, dense_max_rows {p.dense_max_rows}): the {p.knn_k} cheapest "
             f"{'gated ' if lpar.use_gate else ''}transition candidates of each row (kNN), no dense map")
    # the figures: the maps of every s-th row, as small as the dense ones at 1000 rows
    step = -(-n // 1000)
    rows = np.arange(0, n, step)
    Xs = dynfilter.take_rows(ctx.input("x"), rows)
    sub = distance.Gate(*gate.take(rows), gate.area_threshold)
    ctx.out.write_bytes("png_full", plots.map_png(tileplan.distance_matrix(Xs), extent=n,
                                                  title=f"Distance map, Eq. 5 (Fig. 5a), every {step}th row"))
    ctx.out.write_bytes("png_gated", plots.map_png(tileplan.distance_matrix(Xs, gate=sub), extent=n,
                                                   title=f"Gated map, Eq. 6 (Fig. 5b), every {step}th row"))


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
    full = kn.rows_at_k(cost, p.threshold_factor * typical)
    ctx.metric("knn_rows_searched_again", int(full.sum()) if p.knn_k_max > index.shape[1] else 0)
    if full.any() and p.knn_k_max > index.shape[1]:
        index, cost = _search_again(ctx, p, dp, index, cost, full, p.threshold_factor * typical, frames, motion)
    table = lp.find_loops_knn(index, cost, frames, min_length=p.min_length,
                              threshold=p.threshold_factor * typical, alpha=p.alpha, p=p.p, heading=heading,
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
    img, step = _table_image(knn["index"], knn["cost"])
    what = "gated, filtered" if p.use_gate else "filtered"
    title = f"kNN table ({what}) with {len(table['id'])} transitions (Fig. 5): cheapest per {step} x {step} cells"
    for name in ("plot_map", "plot_full", "plot_gated"):
        ctx.out.write_bytes(name, plots.map_png(img, extent=n, marks=marks / step, title=title))
    ctx.out.write_bytes("plot_arrows", plots.arrows_png(dx[loop], dy[loop], title="Loop displacements (Fig. 7a)"))


def _search_again(ctx, p, dp, index, cost, full, threshold, frames, motion):
    """The table with the rows ``full`` (all their candidates under the loop threshold) searched again
    for every candidate under it, up to ``loops.knn_k_max`` each (``tiling.tiled_knn_again``): their
    row blocks' tiles only, with the first pass's filter, window, eligibility and gate."""
    n = len(frames)
    gate = _gate(motion, frames, dp.area_threshold, rotation_invariant(ctx))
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
