"""Task ``track``: blobs tracked over time into the source library (every fish's runs, or one fish)."""
from __future__ import annotations

import numpy as np

from ..core import tracking
from ..engine.registry import task
from ..errors import FishflowError
from ..store import read_block
from .chunks import row_columns, source_chunks


def _truth_chunk(start, stop, labels_loc, truth_loc, rows, cols, truth_xy):
    labels = read_block(labels_loc, start, stop)
    truth = read_block(truth_loc, start, stop)
    idx = cols["source_frame"] - start
    iou, err = np.full(len(rows), np.nan), np.full(len(rows), np.nan)
    for k, (f, lab) in enumerate(zip(idx, cols["label"])):
        m = labels[f] == lab
        union = np.count_nonzero(m | truth[f])
        iou[k] = np.count_nonzero(m & truth[f]) / union if union else np.nan
        rr, cc = np.nonzero(m)
        if len(rr):
            sf = start + f
            err[k] = np.hypot(cc.mean() - truth_xy[0][sf], rr.mean() - truth_xy[1][sf])
    return rows, iou, err


@task("track", inputs=("labels", "blobs", "truth", "truth_mask"),
      outputs={"fish": "table", "tracks": "table"},
      sections=("track",))
def track(ctx):
    """Track blobs over time and make the source library: every fish's runs of frames, or one fish."""
    p = ctx.params["track"]
    labels = ctx.input("labels")
    n = labels.shape[0]
    blobs = ctx.input("blobs")
    tracks = tracking.track_blobs(blobs, gate_px=p.gate_px, max_gap=p.max_gap,
                                   merge_area_factor=p.merge_area_factor)
    choice = p.fish
    if not isinstance(choice, str) and choice not in set(tracks["track"].tolist()):
        raise FishflowError(f"track.fish = {choice}: no such track (there are "
                            f"{len(np.unique(tracks['track'][tracks['track'] >= 0]))} tracks, ids 0 to "
                            f"{int(tracks['track'].max(initial=-1))})")
    fish = tracking.library(tracks, blobs, n, choice=choice, min_frames=p.min_frames)
    valid = np.asarray(fish["valid"], bool)
    if not valid.any():
        raise FishflowError(f"no fish frame to animate: of {len(np.unique(tracks['track'][tracks['track'] >= 0]))} "
                            f"tracks none is usable with track.fish={choice!r}, track.min_frames={p.min_frames} "
                            "(every blob merged, touching the wall, or in too short a track)")
    truth = ctx.input("truth")
    has_truth = len(truth.get("x", ())) == n and n > 0
    res = []
    if has_truth:
        txy = ctx.share((truth["x"], truth["y"]), "truth_xy")
        labels_loc, truth_loc = ctx.input_location("labels"), ctx.input_location("truth_mask")
        res = ctx.compute([ctx.delayed(_truth_chunk, s, e, labels_loc, truth_loc, rows,
                                       row_columns(fish, rows, ("source_frame", "label")), txy)
                           for s, e, rows in source_chunks(fish, n, labels.chunks[0])])
    ctx.out.write_table("fish", fish)
    ctx.out.write_table("tracks", tracks)
    ctx.metric("valid_fraction", valid.mean())
    ctx.metric("library_rows", int(valid.sum()))
    ctx.metric("runs", int(fish["run"].max(initial=-1)) + 1)
    ctx.metric("tracks", len(np.unique(tracks["track"])))
    ctx.metric("fish_in_library", len(np.unique(fish["track"][valid])))
    if choice == "all":
        ctx.note(f"library of {int(valid.sum())} fish images in {int(fish['run'].max(initial=-1)) + 1} runs "
                 f"from {len(np.unique(fish['track'][valid]))} tracks")
    if res:
        iou = np.concatenate([r[1] for r in res])
        err = np.concatenate([r[2] for r in res])
        ctx.metric("mask_iou_median", np.nanmedian(iou) if np.isfinite(iou).any() else np.nan)
        ctx.metric("centroid_err_median", np.nanmedian(err) if np.isfinite(err).any() else np.nan)
