"""Task ``features``: one vector per valid library row (paper section 4.1)."""
from __future__ import annotations

import numpy as np

from ..core import distance, features
from ..engine.registry import task
from ..errors import FishflowError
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
    # uncompressed: every distance tile reads its rows, and decompressing noisy floats would cost more
    # than reading them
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


def gate_of(motion, frames, area_threshold, rotation):
    """Eq. 6 per feature row; with rotation-invariant features the orientation condition is dropped (one bin
    for all) and the rotation limit applies to each transition instead (``loops``)."""
    bins = np.asarray(motion["orientation_bin"])[frames]
    return distance.Gate(np.zeros_like(bins) if rotation else bins, np.asarray(motion["mode"])[frames],
                         np.asarray(motion["motion_area"])[frames], float(area_threshold))
