"""Tasks ``segment``, ``track`` and ``sprites``: fish blobs per frame, the chosen fish, its sprites."""
from __future__ import annotations

import numpy as np

from ..core import polarity as pol
from ..core import segment as seg
from ..core import sprites as sp
from ..core import tracking
from ..errors import FishflowError
from ..engine.registry import task
from ..store import iter_row_blocks, read_block, read_rows, write_behind, write_block


class BlockSegmenter:
    """Segments consecutive blocks of frames (chunks of the frames array, in order) into the labels array
    at ``labels_loc``: each block's labels are written (:func:`store.write_behind`) while the next block
    is segmented, and its blobs kept for :meth:`table`. Used inside one chunk task, by ``segment`` on
    frames read back from the store and by ``source`` on frames as they are decoded (one pass, see
    ``tasks.ingest``); both give the same labels and blobs.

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
    from .ingest import sample_index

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


def source_chunks(fish, n_frames, chunk):
    """``(start, stop, rows)`` for each chunk of video frames that holds valid library rows: the rows
    (sorted by video frame) whose ``source_frame`` lies in ``start:stop``. Tasks that read frames work
    a chunk of the video at a time, so each frame is read once however many fish it shows."""
    sf = np.asarray(fish["source_frame"], np.int64)
    rows = np.flatnonzero(np.asarray(fish["valid"], bool))
    rows = rows[np.argsort(sf[rows], kind="stable")]
    edges = np.searchsorted(sf[rows], np.arange(0, n_frames + chunk, chunk))
    return [(s, min(n_frames, s + chunk), rows[edges[k]:edges[k + 1]])
            for k, s in enumerate(range(0, n_frames, chunk)) if edges[k + 1] > edges[k]]


def row_columns(fish, rows, names):
    """The columns ``names`` of library ``rows`` (what one chunk task needs of the library)."""
    return {k: np.asarray(fish[k])[rows] for k in names}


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
