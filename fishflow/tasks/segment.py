"""Tasks ``segment``, ``track`` and ``sprites``: fish blobs per frame, the chosen fish, its sprites."""
from __future__ import annotations

import numpy as np

from .. import segment as seg
from .. import tracking
from ..errors import FishflowError
from ..registry import task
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
    """``seg.choose_polarity`` of the evidence of every part (:func:`seg.polarity_evidence`), in order."""
    return seg.choose_polarity(np.concatenate(evidence), min_area=min_area)


def report_polarity(ctx, choice, plate):
    """Log the ``auto`` decision (``choice``, a ``seg.PolarityChoice``) with its evidence and keep it as
    metrics; returns the polarity."""
    p = ctx.params["segment"]
    ctx.note(f"polarity auto -> {choice.explain(float(np.mean(plate)), p.threshold)}")
    ctx.metric("polarity_votes_light", choice.light_frames)
    ctx.metric("polarity_votes_dark", choice.dark_frames)
    return choice.polarity


def _polarity_rows(frames_loc, idx, plate, kw):
    """``seg.polarity_evidence`` of the stored frames ``idx``."""
    return seg.polarity_evidence(read_rows(frames_loc, idx), plate, threshold=kw["threshold"], roi=kw["roi"])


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
      sections=("segment", "background"), stages=("fishflow.segment",))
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


def _mask_chunk(start, stop, labels_loc, label, mask_loc, truth_loc, truth_xy):
    labels = read_block(labels_loc, start, stop)
    lab = label[start:stop]
    masks = (labels == lab[:, None, None].astype(labels.dtype)) & (lab[:, None, None] > 0)
    write_block(mask_loc, start, masks)
    if truth_loc is None:
        return None
    truth = read_block(truth_loc, start, stop)
    inter = np.count_nonzero(masks & truth, axis=(1, 2))
    union = np.count_nonzero(masks | truth, axis=(1, 2))
    iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
    # centroids from the row and column sums (exact integers, as a sum over x/y grids would give, without
    # the int64 frame-sized temporaries that took 60-160 ms per 32-frame 640x480 chunk: now about 18 ms)
    rows, cols = masks.sum(axis=2), masks.sum(axis=1)
    area = rows.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = cols @ np.arange(masks.shape[2]) / area
        cy = rows @ np.arange(masks.shape[1]) / area
    err = np.hypot(cx - truth_xy[0][start:stop], cy - truth_xy[1][start:stop])
    return iou, err


@task("track", inputs=("labels", "blobs", "truth", "truth_mask"),
      outputs={"fish": "table", "tracks": "table", "mask": "frames"},
      sections=("track",), stages=("fishflow.tracking",))
def track(ctx):
    """Track blobs over time and choose the fish: per-frame fish table and its mask."""
    p = ctx.params["track"]
    labels = ctx.input("labels")
    n, h, w = labels.shape
    blobs = ctx.input("blobs")
    tracks = tracking.track_blobs(blobs, gate_px=p.gate_px, max_gap=p.max_gap,
                                   merge_area_factor=p.merge_area_factor)
    choice = p.fish
    if isinstance(choice, str) and choice not in ("largest", "longest"):
        raise FishflowError(f"track.fish = {choice!r}: use 'largest', 'longest' or a track id")
    if not isinstance(choice, str) and choice not in set(tracks["track"].tolist()):
        raise FishflowError(f"track.fish = {choice}: no such track (there are "
                            f"{len(np.unique(tracks['track']))} tracks)")
    fish = tracking.choose_fish(tracks, blobs, n, choice=choice)
    chunk = labels.chunks[0]
    mloc = ctx.out.create_array("mask", (n, h, w), "bool", (chunk, h, w), kind="frames")
    truth = ctx.input("truth")
    has_truth = len(truth.get("x", ())) == n and n > 0
    tloc = ctx.input_location("truth_mask") if has_truth else None
    txy = ctx.share((truth["x"], truth["y"]) if has_truth else None, "truth_xy")
    res = ctx.map_chunks(_mask_chunk, n, chunk, ctx.input_location("labels"),
                         ctx.share(np.asarray(fish["label"]), "label"), mloc, tloc, txy)
    ctx.out.write_table("fish", fish)
    ctx.out.write_table("tracks", tracks)
    valid = np.asarray(fish["valid"], bool)
    ctx.metric("valid_fraction", valid.mean())
    ctx.metric("tracks", len(np.unique(tracks["track"])))
    if has_truth:
        iou = np.concatenate([r[0] for r in res])
        err = np.concatenate([r[1] for r in res])
        ctx.metric("mask_iou_median", np.nanmedian(iou[valid]) if valid.any() else np.nan)
        ctx.metric("centroid_err_median", np.nanmedian(err[valid]) if valid.any() else np.nan)


def _sprite_chunk(start, stop, frames_loc, mask_loc, fish, size, feather, rgba_loc):
    sl = slice(start, stop)
    rgba, x0, y0 = seg.crop_sprites(read_block(frames_loc, start, stop), read_block(mask_loc, start, stop),
                                    fish["x"][sl], fish["y"][sl], fish["valid"][sl], size=size,
                                    feather=feather)
    write_block(rgba_loc, start, rgba)
    return x0, y0


@task("sprites", inputs=("frames", "mask", "fish"), outputs={"rgba": "frames", "offset": "table"},
      sections=("sprites",), stages=("fishflow.segment",))
def sprites(ctx):
    """Fixed-size RGBA crops centred on the fish, the feathered mask as alpha, with their offsets."""
    p = ctx.params["sprites"]
    fish = ctx.input("fish")
    valid = np.asarray(fish["valid"], bool)
    if not valid.any():
        raise FishflowError("no valid fish frame to cut sprites from (see 'fishflow status' / track)")
    n = len(valid)
    extent = np.maximum(fish["x1"] - fish["x0"], fish["y1"] - fish["y0"])[valid]
    size = p.size or seg.sprite_size(float(np.percentile(extent, 90)))
    chunk = ctx.input("mask").chunks[0]
    loc = ctx.out.create_array("rgba", (n, size, size, 4), "uint8", (chunk, size, size, 4), kind="frames")
    cols = ctx.share({k: np.asarray(fish[k]) for k in ("x", "y", "valid")}, "fish")
    res = ctx.map_chunks(_sprite_chunk, n, chunk, ctx.input_location("frames"), ctx.input_location("mask"),
                         cols, size, p.feather, loc)
    ctx.out.write_table("offset", {"frame": np.arange(n), "x0": np.concatenate([r[0] for r in res]),
                                   "y0": np.concatenate([r[1] for r in res])})
    ctx.metric("sprite_size", size)
