"""The one pass: ``source``, ``background`` and ``segment`` fused where a run computes all three."""
from __future__ import annotations

from ..core import polarity as pol
from ..engine.registry import fusion
from ..errors import FishflowError
from .background import _BANDS, _band_rows, _join_bands, _median_of, _row_bands, sample_index
from .segment import (BlockSegmenter, choose_polarity, concat_tables, create_labels, finish_segment, report_polarity,
                      segment_options)
from .source import _digests, _Source


@fusion("source", "background", "segment")
def ingest_one_pass(contexts):
    """``source``, ``background`` and ``segment`` in one pass over the frames, where a run computes all
    three: the sampled frames are decoded first (video.read_frames, by stream copy for Motion JPEG) and
    their median, a band of rows on each worker, is the plate; ``segment.polarity: auto`` is decided from
    the same samples and the plate, counted where the samples were decoded, as ``segment`` decides it
    from the stored frames; then each chunk task decodes its frames,
    writes them and segments them while they are in memory, so ``segment`` never reads the stored frames
    back (3.85 GiB for 4480 frames of 640x480, the most expensive part of an ingest on a slow disk).
    Same outputs as the three tasks run one by one: each chunk task compares the sampled frames it
    decodes with those the plate was made of (by digest); were they to differ (a decoder that gives
    other pixels after a seek), the plate and the labels are dropped, and ``background`` and
    ``segment`` run the usual way on the stored frames.

    Returns how many of the three it finished (``registry.Fusion``): 0 where the segment params are
    wrong (``segment`` reports them, after ``source`` and ``background`` ran, as it always does), 2
    where no fish is found (``segment``, run on its own, says so), else 3.
    """
    src_ctx, bg_ctx, seg_ctx = contexts
    src = _Source(src_ctx)
    n, h, w = src.shape
    try:
        kw = segment_options(seg_ctx.params["segment"], w, h)
    except FishflowError:
        return 0
    # one graph: the sample tasks, the plate's bands (their median, on the workers) and the chunk tasks,
    # which take the bands, the polarity and the samples' digests; the driver waits for none of it and the
    # samples never pass through it (44 MB for 50 frames of 640x480). Each sample task's frames are cut into
    # the bands' rows where they lie, so a band's median fetches its own rows only, however many workers
    # there are; the polarity's counts are taken where the samples lie too (a few numbers per frame).
    idx = sample_index(n, bg_ctx.params["background"].samples)
    parts = src.samples(idx)
    bands = [src_ctx.delayed(_median_of, [src_ctx.delayed(_band_rows, p, a, b, part="rows") for p in parts],
                             part="median") for a, b in _row_bands(h, src_ctx.runner.parallelism, _BANDS)]
    digests = [src_ctx.delayed(_digests, p, part="digest") for p in parts]
    plate = src_ctx.delayed(_join_bands, bands, part="plate")
    choice = None
    if kw["polarity"] == "auto":  # decided from the samples where they were decoded, as segment does
        evidence = [seg_ctx.delayed(pol.polarity_evidence, p, plate, threshold=kw["threshold"], roi=kw["roi"],
                                    part="polarity") for p in parts]
        choice = seg_ctx.delayed(choose_polarity, evidence, kw["min_area"], part="polarity_vote")
    labels = create_labels(seg_ctx, n, h, w, src.chunk)
    chunks = src.tasks((BlockSegmenter, bands, labels, kw, choice, idx, digests))
    done = src_ctx.compute([*chunks, plate] + ([choice] if choice is not None else []))
    results, (plate, *decided) = done[:len(chunks)], done[len(chunks):]
    choice = decided[0] if decided else None
    src.finish()
    if not all(same for _, same in results):
        src_ctx.note("the frames sampled for the plate differ from those the chunk tasks decoded: the plate and "
                     "the labels are made again from the stored frames")
        return 1
    bg_ctx.out.write_array("plate", plate)
    blobs = concat_tables([table for table, _ in results])
    if not len(blobs["frame"]):
        return 2
    polarity = kw["polarity"] if choice is None else report_polarity(seg_ctx, choice, plate)
    finish_segment(seg_ctx, blobs, n, polarity)
    return 3
