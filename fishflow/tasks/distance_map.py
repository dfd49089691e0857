"""Task ``distance_map``: Eq. 5 and the gated Eq. 6 in parallel tiles, or the kNN table past the dense size."""
from __future__ import annotations

import numpy as np

from ..core import distance, dynfilter, loops as lp, plots, tileplan
from ..engine.registry import task
from ..errors import FishflowError
from ..runtime import tiling
from .features import gate_of, rotation_invariant
from .loops import consecutive_scale, scale_of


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
    motion = ctx.input("motion")  # read from the store once: the gate and the threshold's scale use it
    gate = gate_of(motion, frames, p.area_threshold, rotation_invariant(ctx))
    gtile = min(p.gated_tile, n)
    order, tiles, saved = tileplan.tile_plan(n, tile=gtile, gate=gate)
    gated = ctx.out.create_array("gated", (n, n), "float32", (gtile, gtile), fill_value=np.inf, compress=False,
                                 kind="symmetric")
    # the tiles read their rows from a copy of the features in gate order (an extra output of this attempt,
    # read by nothing downstream), whole chunks of contiguous rows rather than rows scattered over every chunk
    gf = ctx.out.adopt("gate_features")
    ctx.compute(tiling.tiled_distance(ctx.input_location("x"), gated, tile=gtile, name=f"{ctx.name}_gated",
                                     gate=gate, gate_features=gf, centre=centre, norms=norms,
                                     workers=ctx.runner.parallelism))
    ctx.out.write_array("gate_order", order.astype(np.int64))
    D = ctx.out_array("full")
    G = distance.from_gate_order(ctx.out_array("gated"), order)
    pair_pass = np.isfinite(G).mean()
    ctx.metric("work_saved", saved)
    ctx.metric("pairs_passing_gate", pair_pass)
    scale, _ = consecutive_scale(D, frames, motion)
    ctx.metric("typical_consecutive", scale)
    ctx.out.write_bytes("png_full", plots.map_png(D, title="Distance map D, Eq. 5 (Fig. 5a)"))
    ctx.out.write_bytes("png_gated", plots.map_png(G, title=f"Gated map, Eq. 6 (Fig. 5b): {saved:.0%} work saved"))


def _knn_map(ctx, p, n, tile, frames):
    """The distance_map task past ``distance.dense_max_rows`` rows: the kNN table of the filtered map
    (gated where ``loops.use_gate``), and the cells the threshold's scale reads; no N x N array. The
    full and gated maps are left empty; their figures show a map of every s-th row."""
    lpar, motion = ctx.params["loops"], ctx.input("motion")
    contiguous = np.diff(frames) == 1
    gate = gate_of(motion, frames, p.area_threshold, rotation_invariant(ctx))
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
