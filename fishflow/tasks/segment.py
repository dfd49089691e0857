"""Task ``segment``: every fish blob of every frame; the block segmenter the one pass shares."""
from __future__ import annotations

import numpy as np

from ..core import polarity as pol
from ..core import segment as seg
from ..engine.registry import task
from ..errors import FishflowError
from ..store import iter_row_blocks, read_rows, write_behind
from .background import sample_index


class BlockSegmenter:
    """Segments consecutive blocks of frames (chunks of the frames array, in order) into the labels array
    at ``labels_loc``: each block's labels are written (:func:`store.write_behind`) while the next block
    is segmented, and its blobs kept for :meth:`table`. Used inside one chunk task, by ``segment`` on
    frames read back from the store and by ``source`` on frames as they are decoded (one pass, see
    ``tasks.one_pass``); both give the same labels and blobs.

    Two label buffers are used in turn, each zeroed again only where its last blobs were
    (``seg.clear_labels``): a buffer's write has finished by the time the next write is asked for."""

    def __init__(self, plate, labels_loc, kw, chunk, write):
        self.plate, self.labels_loc, self.kw, self.chunk, self.write = plate, labels_loc, kw, chunk, write
        self.bufs, self.tables, self.i = [], [], 0

    def __call__(self, start, frames):
        """Segment ``frames``, the frames ``start:start + len(frames)``."""
        if len(self.bufs) < 2:
            self.bufs.append([np.zeros((self.chunk, *frames.shape[1:3]), np.uint16), None])
        buf = self.bufs[self.i % 2]
        self.i += 1
        if buf[1] is not None:
            seg.clear_labels(*buf[1])
        out = buf[0][:len(frames)]  # the last block may be shorter
        labels, blobs = seg.segment_frames(frames, self.plate, first_frame=start, out=out, **self.kw)
        buf[1] = (out, blobs, start)
        self.tables.append(blobs)
        self.write(self.labels_loc, start, labels)

    def table(self):
        return concat_tables(self.tables)


def _segment_span(start, stop, frames_loc, plate, labels_loc, kw, chunk):
    """Segment frames ``start:stop``, a chunk at a time: the next chunk is read
    (:func:`store.iter_row_blocks`) and the last labels written by other threads while this chunk is
    segmented (:class:`BlockSegmenter`)."""
    with write_behind() as write:
        segmenter = BlockSegmenter(plate, labels_loc, kw, chunk, write)
        for i, frames in enumerate(iter_row_blocks(frames_loc, start, stop, chunk)):
            segmenter(start + i * chunk, frames)
    return segmenter.table()


def concat_tables(tables):
    """Blob tables (dicts of columns) one after another, as one table."""
    return {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}


def segment_options(p, w, h):
    """The keyword arguments of ``seg.segment_frames`` from the ``segment`` params, checked against the
    ``w`` x ``h`` frame."""
    if p.roi is not None:
        if len(p.roi) != 4 or not (0 <= p.roi[0] < p.roi[2] and 0 <= p.roi[1] < p.roi[3]):
            raise FishflowError(f"segment.roi = {p.roi!r}: expected [x0, y0, x1, y1] with x0 < x1, y0 < y1 "
                                f"inside the {w}x{h} frame")
    return dict(polarity=p.polarity, threshold=p.threshold, edge_fraction=p.edge_fraction,
                open_radius=p.open_radius, close_radius=p.close_radius, min_area=p.min_area, roi=p.roi,
                wall_margin=p.wall_margin)


def create_labels(ctx, n, h, w, chunk):
    return ctx.out.create_array("labels", (n, h, w), "uint16", (chunk, h, w), kind="frames")


def choose_polarity(evidence, min_area):
    """``pol.choose_polarity`` of the evidence of every part (:func:`pol.polarity_evidence`), in order."""
    return pol.choose_polarity(np.concatenate(evidence), min_area=min_area)


def report_polarity(ctx, choice, plate):
    """Log the ``auto`` decision (``choice``, a ``pol.PolarityChoice``) with its evidence and keep it as
    metrics; returns the polarity."""
    p = ctx.params["segment"]
    ctx.note(f"polarity auto -> {choice.explain(float(np.mean(plate)), p.threshold)}")
    ctx.metric("polarity_votes_light", choice.light_frames)
    ctx.metric("polarity_votes_dark", choice.dark_frames)
    return choice.polarity


def _polarity_rows(frames_loc, idx, plate, kw):
    """``pol.polarity_evidence`` of the stored frames ``idx``."""
    return pol.polarity_evidence(read_rows(frames_loc, idx), plate, threshold=kw["threshold"], roi=kw["roi"])


def finish_segment(ctx, blobs, n, polarity):
    """Write the blobs table and the metrics, or refuse a clip in which no fish was ever found;
    ``polarity`` is the one the frames were segmented with."""
    p = ctx.params["segment"]
    found = len(np.unique(blobs["frame"]))
    if found == 0:
        used = p.polarity if p.polarity == polarity else f"{p.polarity} -> {polarity}"
        raise FishflowError(f"no fish found in any of the {n} frames (segment.polarity={used}, "
                            f"segment.threshold={p.threshold}, segment.min_area={p.min_area}): try the other "
                            "polarity, a lower threshold or a smaller min_area")
    ctx.out.write_table("blobs", blobs)
    ctx.metric("polarity_light", polarity == "light")
    ctx.metric("frames_with_fish", found / n)
    ctx.metric("blobs_per_frame", len(blobs["frame"]) / n)


@task("segment", inputs=("frames", "plate"), outputs={"labels": "frames", "blobs": "table"},
      sections=("segment", "background"))
def segment(ctx):
    """Background subtraction, clean-up and connected components: every fish blob of every frame.

    ``segment.polarity: auto`` is decided from the frames the plate was made of
    (``background.samples``), counted where they are read, a part per task."""
    frames = ctx.input("frames")
    n, h, w = frames.shape[:3]
    kw = segment_options(ctx.params["segment"], w, h)
    chunk = frames.chunks[0]
    loc = create_labels(ctx, n, h, w, chunk)
    plate_array = np.asarray(ctx.input("plate"))
    plate = ctx.share(plate_array, "plate")
    frames_loc = ctx.input_location("frames")
    if kw["polarity"] == "auto":
        idx = sample_index(n, ctx.params["background"].samples)
        parts = np.array_split(np.asarray(idx), min(len(idx), max(1, ctx.runner.parallelism)))
        evidence = ctx.compute([ctx.delayed(_polarity_rows, frames_loc, part.tolist(), plate, kw, part="polarity")
                                for part in parts])
        kw["polarity"] = report_polarity(ctx, choose_polarity(evidence, kw["min_area"]), plate_array)
    blobs = concat_tables(ctx.map_chunks(_segment_span, n, ctx.span(n, chunk), frames_loc, plate, loc, kw, chunk))
    finish_segment(ctx, blobs, n, kw["polarity"])
