"""The per-frame, per-crop segmentation that fishflow used before the batched one (commit 9503843; since
then the refinement keeps the pixels inside the outline): the oracle of ``tests/test_segment.py``, which
checks that :func:`fishflow.core.segment.segment_frames` gives the same labels and blob table, bit for bit."""
import cv2
import numpy as np

from fishflow.core.segment import BLOB_COLUMNS, _disk, _percentile, difference

_CELL = 8  # coarse cell side: full-frame work is one threshold; the rest runs on crops around fish


class _Frame:
    """Buffers for the full-frame steps of :func:`_blobs_in_frame`, reused frame after frame."""

    def __init__(self, h, w):
        ch, cw = -(-h // _CELL), -(-w // _CELL)
        self.fg = np.empty((h, w), np.uint8)
        self.padded = None if (ch * _CELL, cw * _CELL) == (h, w) else np.zeros((ch * _CELL, cw * _CELL), np.uint8)
        self.coarse = np.empty((ch, cw), bool)


def _blobs_in_frame(d, *, threshold, edge_fraction, k_open, k_close, min_area, pad, work=None):
    """Blob masks (mask crop, x, y) of one difference image ``d`` (row, col) uint8."""
    h, w = d.shape
    work = work or _Frame(h, w)
    fg = work.fg
    cv2.threshold(d, threshold - 1, 255, cv2.THRESH_BINARY, dst=fg)
    ch, cw = work.coarse.shape
    padded = fg
    if work.padded is not None:  # whole cells: the frame, then zeros to the next multiple of a cell
        padded = work.padded
        padded[:h, :w] = fg
    # a cell is foreground if any of its 8 x 8 pixels is: each cell row of 8 bytes read as one uint64,
    # then any over the cell's 8 rows (exactly what an area-average above 0 says, at a fraction of its cost)
    np.any(padded.view(np.uint64).reshape(ch, _CELL, cw), axis=1, out=work.coarse)
    n, clab, stats, _ = cv2.connectedComponentsWithStats(work.coarse.view(np.uint8), connectivity=8)
    found = []
    for k in range(1, n):
        cx, cy, cwk, chk, cells = stats[k]
        if cells * _CELL * _CELL < min_area:
            continue
        # The crop: the coarse component's cells, grown by one cell and the clean-up radius.
        xa, ya = max(0, (cx - 1) * _CELL - pad), max(0, (cy - 1) * _CELL - pad)
        xb, yb = min(w, (cx + cwk + 1) * _CELL + pad), min(h, (cy + chk + 1) * _CELL + pad)
        # this component's cells, upsampled over the crop only (cells ca.., ra.. cover it)
        ca, ra = xa // _CELL, ya // _CELL
        cells_k = clab[ra:-(-yb // _CELL), ca:-(-xb // _CELL)] == k
        own = np.repeat(np.repeat(cells_k, _CELL, 0), _CELL, 1)[ya - ra * _CELL:yb - ra * _CELL,
                                                                xa - ca * _CELL:xb - ca * _CELL]
        m = fg[ya:yb, xa:xb] & (own.astype(np.uint8) * 255)
        if k_open is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k_open)
        if k_close is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k_close)
        nb, lab, bstats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        dc = d[ya:yb, xa:xb]
        for j in range(1, nb):
            if bstats[j, cv2.CC_STAT_AREA] < min_area:
                continue
            blob = lab == j
            if edge_fraction > 0:
                # Refine the outline at a fraction of this blob's own contrast, within a 1-px ring;
                # inside it, the pixels found at the threshold stay.
                contrast = _percentile(dc[blob], 90)
                cut = max(threshold * 0.5, edge_fraction * contrast)
                b8 = blob.astype(np.uint8)
                inner = cv2.erode(b8, _disk(1)).astype(bool) & (dc >= threshold)
                blob = (cv2.dilate(b8, _disk(1)).astype(bool) & (dc >= cut)) | inner
                if blob.sum() < min_area:
                    continue
            found.append((blob, xa, ya))
    return found


def reference_segment_frames(frames, plate, *, polarity="dark", threshold=25, edge_fraction=0.5, open_radius=1,
                   close_radius=1, min_area=60, roi=None, wall_margin=2, first_frame=0):
    """:func:`fishflow.core.segment.segment_frames` (the same parameters and results), one frame and one crop at a time."""
    frames = np.asarray(frames)
    t, h, w = frames.shape[:3]
    x0r, y0r, x1r, y1r = (0, 0, w, h) if roi is None else [int(v) for v in roi]
    x0r, y0r, x1r, y1r = max(0, x0r), max(0, y0r), min(w, x1r), min(h, y1r)
    diff = difference(frames, plate, polarity)
    if roi is not None:
        keep = np.zeros((h, w), np.uint8)
        keep[y0r:y1r, x0r:x1r] = 255
        diff = np.stack([cv2.bitwise_and(d, keep) for d in diff])
    labels = np.zeros((t, h, w), np.uint16)
    rows = {c: [] for c in BLOB_COLUMNS}
    k_open = _disk(open_radius) if open_radius else None
    k_close = _disk(close_radius) if close_radius else None
    pad = 2 * max(open_radius, close_radius, 1)
    work = _Frame(h, w)
    for i in range(t):
        blobs = _blobs_in_frame(diff[i], threshold=threshold, edge_fraction=edge_fraction, k_open=k_open,
                                k_close=k_close, min_area=min_area, pad=pad, work=work)
        blobs.sort(key=lambda b: -int(b[0].sum()))
        for lbl, (m, bx, by) in enumerate(blobs, start=1):
            ys, xs = np.nonzero(m)
            view = labels[i, by:by + m.shape[0], bx:bx + m.shape[1]]
            view[m & (view == 0)] = lbl
            gx, gy = xs + bx, ys + by
            bx0, by0, bx1, by1 = gx.min(), gy.min(), gx.max() + 1, gy.max() + 1
            edge = (bx0 - x0r < wall_margin + 1 or by0 - y0r < wall_margin + 1
                    or x1r - bx1 < wall_margin + 1 or y1r - by1 < wall_margin + 1)
            for c, v in zip(BLOB_COLUMNS, (first_frame + i, lbl, gx.mean(), gy.mean(), len(gx),
                                           bx0, by0, bx1, by1, edge)):
                rows[c].append(v)
    dtypes = dict(frame=np.int64, label=np.int64, x=np.float64, y=np.float64, area=np.int64, x0=np.int64,
                  y0=np.int64, x1=np.int64, y1=np.int64, edge=bool)
    return labels, {c: np.asarray(rows[c], dtypes[c]) for c in BLOB_COLUMNS}
