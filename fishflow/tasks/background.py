"""Task ``background``: the clean tank plate, the median of evenly sampled frames."""
from __future__ import annotations

import numpy as np

from ..core import segment as seg
from ..engine.registry import task
from ..store import read_rows


def sample_index(n, samples):
    """The frame numbers whose median is the plate: ``samples`` evenly spaced over ``n`` frames."""
    return [int(i) for i in np.unique(np.linspace(0, n - 1, min(n, samples)).round())]


def _sample_chunk(start, stop, frames_loc, idx):
    return read_rows(frames_loc, [i for i in idx if start <= i < stop])


def _median_band(parts, r0, r1):
    return _median_of([p[:, r0:r1] for p in parts])


_BANDS = 4  # most bands the one pass's median is cut into (50 frames of 640x480: 0.11 s on one core in all)


def _row_bands(h, parallelism, most=None):
    """Image rows ``0:h`` in ``(r0, r1)`` bands, one per task that runs at once (at most ``most``)."""
    k = min(h, max(1, parallelism), most or h)
    edges = np.linspace(0, h, k + 1).round().astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def _band_rows(frames, r0, r1):
    """Image rows ``r0:r1`` of sampled frames (k, row, col, 3), as an array of their own."""
    return np.ascontiguousarray(frames[:, r0:r1])


def _median_of(pieces):
    """The plate's rows from the same rows of every sample task's frames."""
    return seg.background_plate(np.concatenate(pieces))


def _join_bands(bands):
    return np.concatenate(bands, axis=0)


@task("background", inputs=("frames",), outputs={"plate": "array"}, sections=("background",))
def background(ctx):
    """The clean tank plate: the median of evenly sampled frames, one task per band of image rows (as
    many as the workers).

    The chunks holding a sample are read once each, by tasks of their own, and the band tasks take
    their rows from those.
    """
    frames = ctx.input("frames")
    n, h = frames.shape[:2]
    idx = sample_index(n, ctx.params["background"].samples)
    loc = ctx.input_location("frames")
    bands = _row_bands(h, ctx.runner.parallelism)
    chunk = frames.chunks[0]
    parts = [ctx.delayed(_sample_chunk, s, min(n, s + chunk), loc, idx, part="sample")
             for s in sorted({i // chunk * chunk for i in idx})]
    tasks = [ctx.delayed(_median_band, parts, a, b, part="median") for a, b in bands]
    ctx.out.write_array("plate", _join_bands(ctx.compute(tasks)))
