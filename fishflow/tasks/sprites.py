"""Task ``sprites``: fixed-size RGBA crops of every library fish, with their offsets."""
from __future__ import annotations

import numpy as np

from ..core import sprites as sp
from ..engine.registry import task
from ..errors import FishflowError
from ..store import read_block, write_block
from .chunks import row_columns, source_chunks


_SPRITE_COLUMNS = ("source_frame", "label", "x", "y")


def _crop_chunk(start, stop, frames_loc, labels_loc, rows, cols, size, feather):
    """Sprites of the library rows in video frames ``start:stop``."""
    ones = np.ones(len(rows), bool)
    rgba, x0, y0 = sp.crop_sprites(read_block(frames_loc, start, stop), read_block(labels_loc, start, stop),
                                    cols["x"], cols["y"], ones, size=size, feather=feather, label=cols["label"],
                                    index=cols["source_frame"] - start)
    return rows, rgba, x0, y0


def _write_sprites(a, b, loc, size, *parts):
    """Library rows ``a:b`` of the sprite array, from the crop tasks that hold them."""
    block = np.zeros((b - a, size, size, 4), np.uint8)
    x0, y0 = np.zeros(b - a, np.int64), np.zeros(b - a, np.int64)
    for rows, rgba, px, py in parts:
        sel = (rows >= a) & (rows < b)
        block[rows[sel] - a], x0[rows[sel] - a], y0[rows[sel] - a] = rgba[sel], px[sel], py[sel]
    write_block(loc, a, block)
    return x0, y0


@task("sprites", inputs=("frames", "labels", "fish"), outputs={"rgba": "frames", "offset": "table"},
      sections=("sprites",))
def sprites(ctx):
    """Fixed-size RGBA crops centred on each library fish, its feathered mask as alpha, with their offsets."""
    p = ctx.params["sprites"]
    fish = ctx.input("fish")
    valid = np.asarray(fish["valid"], bool)
    if not valid.any():
        raise FishflowError("no valid fish frame to cut sprites from (see 'fishflow status' / track)")
    n = len(valid)
    extent = np.maximum(fish["x1"] - fish["x0"], fish["y1"] - fish["y0"])[valid]
    size = p.size or sp.sprite_size(float(np.percentile(extent, 90)))
    frames = ctx.input("frames")
    chunk = frames.chunks[0]
    loc = ctx.out.create_array("rgba", (n, size, size, 4), "uint8", (chunk, size, size, 4), kind="frames")
    frames_loc, labels_loc = ctx.input_location("frames"), ctx.input_location("labels")
    crops = [(rows, ctx.delayed(_crop_chunk, s, e, frames_loc, labels_loc, rows,
                                row_columns(fish, rows, _SPRITE_COLUMNS), size, p.feather, part="crop"))
             for s, e, rows in source_chunks(fish, frames.shape[0], chunk)]
    writes = []
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        deps = [task for rows, task in crops if ((rows >= a) & (rows < b)).any()]
        writes.append(ctx.delayed(_write_sprites, a, b, loc, size, *deps, part="write"))
    res = ctx.compute(writes)
    ctx.out.write_table("offset", {"frame": np.arange(n), "x0": np.concatenate([r[0] for r in res]),
                                   "y0": np.concatenate([r[1] for r in res])})
    ctx.metric("sprite_size", size)
