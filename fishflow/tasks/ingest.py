"""Tasks ``source`` and ``background``: a video (or the synthetic clip) into the store, and the plate."""
from __future__ import annotations

import contextlib

import numpy as np

from .. import segment as seg
from .. import synthetic, video
from ..errors import FishflowError
from ..registry import task
from ..store import raw_rows, read_rows, write_behind, write_block


def _source_fingerprint(p):
    src = p["source"]
    if not src.path:
        return None
    info = video.probe(src.path)  # bad input is reported before anything runs
    return {**video.fingerprint(src.path), "n_frames": info.n_frames}


def _source_key_params(values):
    """A real video's frames depend on its content, which the key holds (its fingerprint), not on where
    it lies nor on the synthetic clip's settings: drop those from the key, so a moved or renamed
    video (a params file's path resolved from another checkout) keeps its cached results."""
    values = {k: v for k, v in values.items() if k != "source.direct_io"}  # how the frames are written, not what
    if values.get("source.path"):
        return {k: v for k, v in values.items() if not k.startswith("synthetic.") and k != "source.path"}
    return values


def _render_chunk(start, stop, traj, color, seed, frames_loc, mask_loc, offset):
    frames, masks = synthetic.render(traj, start + offset, stop + offset, color=color, seed=seed)
    write_block(frames_loc, start, frames)
    write_block(mask_loc, start, masks)


def _decode_span(start, stop, info, frames_loc, offset, chunk):
    """Decode frames ``start:stop`` (several zarr chunks): one open and seek, two chunk buffers, each
    chunk written (:func:`store.write_behind`) while the next one decodes into the other buffer."""
    with write_behind() as write, \
            contextlib.closing(video.iter_blocks(info, start + offset, stop + offset, chunk, buffers=2)) as blocks:
        for i, block in enumerate(blocks):  # closing: a failed write releases the capture at once
            write(frames_loc, start + i * chunk, block)


@task("source", outputs={"frames": "frames", "truth": "table", "truth_midline": "array",
                         "truth_mask": "frames", "info": "json"},
      sections=("source", "synthetic"), stages=("fishflow.video", "fishflow.synthetic"),
      fingerprint=_source_fingerprint, key_params=_source_key_params)
def source(ctx):
    """Read a video, an image folder or the built-in synthetic clip into the store (streaming)."""
    p, s = ctx.params["source"], ctx.params["synthetic"]
    chunk = p.chunk
    if p.path:
        info = video.probe(p.path)
        start, stop = p.start, min(info.n_frames, p.stop if p.stop is not None else info.n_frames)
        n = stop - start
        if n <= 0:
            raise FishflowError(f"source.start={p.start} / source.stop={p.stop} select no frames of "
                                f"{p.path} ({info.n_frames} frames)")
        loc = ctx.out.create_array("frames", (n, info.height, info.width, 3), "uint8",
                                   (chunk, info.height, info.width, 3), kind="frames", compress=p.compress,
                                   direct_io=p.direct_io)
        ctx.map_chunks(_decode_span, n, ctx.span(n, chunk), ctx.share(info, "info"), loc, start, chunk)
        ctx.out.write_table("truth", {"frame": np.zeros(0, np.int64)})
        ctx.out.write_array("truth_midline", np.zeros((0, 16, 2), np.float32))
        ctx.out.create_array("truth_mask", (0, info.height, info.width), "bool", (chunk, 1, 1), kind="frames")
        fps, size, name = info.fps, (info.width, info.height), p.path
    else:
        if s.color not in synthetic.COLORS:
            raise FishflowError(f"synthetic.color = {s.color!r} is not one of {', '.join(synthetic.COLORS)}")
        total = s.frames
        start, stop = p.start, min(total, p.stop if p.stop is not None else total)
        n = stop - start
        if n <= 0:
            raise FishflowError(f"source.start/stop select no frames of the {total}-frame synthetic clip")
        traj = synthetic.simulate(total, width=s.width, height=s.height, fish_length=s.fish_length,
                                  seed=s.seed, fps=s.fps)
        floc = ctx.out.create_array("frames", (n, s.height, s.width, 3), "uint8", (chunk, s.height, s.width, 3),
                                    kind="frames", compress=p.compress, direct_io=p.direct_io)
        mloc = ctx.out.create_array("truth_mask", (n, s.height, s.width), "bool", (chunk, s.height, s.width),
                                    kind="frames")
        ctx.map_chunks(_render_chunk, n, chunk, ctx.share(traj, "traj"), s.color, s.seed, floc, mloc, start)
        truth = synthetic.truth_table(traj)
        truth = {k: np.asarray(v)[start:stop] for k, v in truth.items()}
        truth["frame"] = np.arange(n)
        ctx.out.write_table("truth", truth)
        ctx.out.write_array("truth_midline", np.asarray(traj.midline, np.float32)[start:stop])
        fps, size, name = s.fps, (s.width, s.height), f"synthetic(seed={s.seed}, color={s.color})"
    ctx.out.write_json("info", {"fps": fps, "width": size[0], "height": size[1], "n_frames": n,
                                "source": name, "first_frame": start})
    ctx.note(f"{n} frames {size[0]}x{size[1]} at {fps:g} fps from {name}")


def _plate_band(frames_loc, idx, r0, r1):
    """The plate's image rows ``r0:r1``: those rows of each sampled frame (one read each), their median."""
    return seg.background_plate(read_rows(frames_loc, idx, band=(r0, r1)))


def _sample_chunk(start, stop, frames_loc, idx):
    return read_rows(frames_loc, [i for i in idx if start <= i < stop])


def _median_band(parts, r0, r1):
    return seg.background_plate(np.concatenate([p[:, r0:r1] for p in parts]))


@task("background", inputs=("frames",), outputs={"plate": "array"}, sections=("background",),
      stages=("fishflow.segment",))
def background(ctx):
    """The clean tank plate: the median of evenly sampled frames, one task per band of image rows (as
    many as the workers).

    Frames in plain chunk files on a local disk (uncompressed, as ``source`` stores them): each band
    task reads its own band of every sample, one contiguous read each, so no frame moves between
    workers. Other frames (compressed, or in a remote store) can only be read a chunk at a time: the
    chunks holding a sample are read once each, by tasks of their own, and the band tasks take their
    rows from those.
    """
    frames = ctx.input("frames")
    n, h = frames.shape[:2]
    idx = [int(i) for i in np.unique(np.linspace(0, n - 1, min(n, ctx.params["background"].samples)).round())]
    loc = ctx.input_location("frames")
    edges = np.linspace(0, h, min(h, max(1, ctx.runner.parallelism)) + 1).round().astype(int)
    bands = list(zip(edges[:-1].tolist(), edges[1:].tolist()))
    if raw_rows(frames) is not None:
        tasks = [ctx.delayed(_plate_band, loc, idx, a, b, part="median") for a, b in bands]
    else:
        chunk = frames.chunks[0]
        parts = [ctx.delayed(_sample_chunk, s, min(n, s + chunk), loc, idx, part="sample")
                 for s in sorted({i // chunk * chunk for i in idx})]
        tasks = [ctx.delayed(_median_band, parts, a, b, part="median") for a, b in bands]
    ctx.out.write_array("plate", np.concatenate(ctx.compute(tasks), axis=0))
