"""Task ``gateways``: source frames that look like each database image, both ways (paper section 5.2)."""
from __future__ import annotations

import numpy as np

from ..core import features as ft
from ..core import gateways as gw
from ..core import loops as lp
from ..engine.registry import task
from ..store import open_array
from .features import rotation_invariant
from .loops import moving_steps


def _db_features(db_loc, size, channels, heading):
    return ft.sprite_features(np.asarray(open_array(db_loc, "r")[...]), size=size, channels=channels,
                              heading_deg=heading)


@task("gateways", inputs=("db", "db_table", "x", "frames", "motion"), outputs={"table": "table"},
      sections=("gateways", "features", "loops"))
def gateways(ctx):
    """Source frames that look like each synthetic image (same features and metric): gateways both ways."""
    p, fp = ctx.params["gateways"], ctx.params["features"]
    db_table = ctx.input("db_table")
    rotation = rotation_invariant(ctx)
    heading = np.asarray(db_table["heading_deg"], float) if rotation else None
    dbf, = ctx.compute([ctx.delayed(_db_features, ctx.input_location("db"), fp.size, fp.channels, heading,
                                    part="features")], progress=False)
    X = np.asarray(ctx.input("x")[...])
    frames = np.asarray(ctx.input("frames")[...])
    motion = ctx.input("motion")
    r = np.flatnonzero(np.diff(frames) == 1)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(X), 2000), rng.integers(0, len(X), 2000)
    spread = float(np.median(np.linalg.norm(X[a] - X[b], axis=1))) if len(X) else float("nan")
    # the consecutive steps' distances a block of rows at a time (no difference array of all the features)
    steps = np.concatenate([np.linalg.norm(X[q + 1] - X[q], axis=1) for q in np.array_split(r, max(1, len(r) // 4096))])
    typical, how = lp.threshold_scale(steps, moving_steps(motion, frames[r]), spread)
    ctx.note(f"gateway threshold scale {typical:.4g}: {how}")
    bins = np.asarray(motion["orientation_bin"])[frames]
    rows = {"orientation_bin": np.zeros_like(bins) if rotation else bins, "mode": np.asarray(motion["mode"])[frames]}
    db_rows = dict(db_table, orientation_bin=np.zeros_like(db_table["orientation_bin"]) if rotation
                   else db_table["orientation_bin"])
    table = gw.find_gateways(dbf, db_rows, X, rows, frames, threshold=p.threshold_factor * typical,
                             max_per_image=p.max_per_image)
    ctx.out.write_table("table", table)
    ctx.metric("gateways", len(table["image"]))
    ctx.metric("images_with_gateway", len(np.unique(table["image"])) / max(1, len(db_table["image"])))
    ctx.metric("threshold", p.threshold_factor * typical)
