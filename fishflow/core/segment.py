"""Segmentation stages (paper section 2.1): clean tank plate, background subtraction, fish blobs.

Pure functions of arrays. Frames are uint8 (t, row, col, 3) BGR; masks bool (t, row, col).
"""
from __future__ import annotations


import cv2
import numpy as np

__all__ = ["background_plate", "difference", "segment_frames", "clear_labels", "BLOB_COLUMNS"]

BLOB_COLUMNS = ("frame", "label", "x", "y", "area", "x0", "y0", "x1", "y1", "edge")


def background_plate(frames: np.ndarray) -> np.ndarray:
    """Median of sampled frames (k, row, col, 3) -> the clean tank plate (row, col, 3) uint8.

    The value of ``np.median(frames, axis=0).round()``: for an even k the mean of the two middle
    samples, a half rounded to even. uint8 samples are selected bit by bit (:func:`_lower_median`)
    on blocks of pixels that stay in cache, without sorting: for 50 frames of 640x480, 0.11 s against
    0.76-0.91 s for the partial sort this replaced and about 1 s for ``np.median``.
    """
    f = np.asarray(frames)
    k = len(f)
    if k == 0 or f.dtype != np.uint8:
        return np.median(f, axis=0).round().astype(np.uint8)
    return _lower_median(f.reshape(k, -1), upper_too=k % 2 == 0).reshape(f.shape[1:])


_PIXEL_BLOCK = 1 << 14  # pixels per block of the median: its k samples (and two k-row temporaries) stay in cache


def _lower_median(x, *, upper_too):
    """Per column of the uint8 (k, pixels) ``x``: its lower middle value (sorted position (k - 1) // 2);
    ``upper_too`` (an even k): the mean of the two middle values, a half rounded to even.

    The r-th smallest of a column is the largest v with fewer than r + 1 samples below v, found bit by
    bit from the top: eight compares and counts of the k samples. The upper middle is then the lower
    one if more than k / 2 samples are at most it, else the least sample above it.
    """
    k, n = x.shape
    r = (k - 1) // 2
    count = np.uint8 if k < 1 << 8 else np.uint16 if k < 1 << 16 else np.uint32
    out = np.empty(n, np.uint8)
    m = min(n, _PIXEL_BLOCK)
    below = np.empty((k, m), bool)
    wrapped = np.empty((k, m), np.uint8)
    cnt, cand = np.empty(m, count), np.empty(m, np.uint8)
    for p0 in range(0, n, _PIXEL_BLOCK):
        xb = x[:, p0:p0 + _PIXEL_BLOCK]
        b = xb.shape[1]
        v, c, lt, nb = out[p0:p0 + b], cand[:b], below[:, :b], cnt[:b]
        v[:] = 0
        for bit in (128, 64, 32, 16, 8, 4, 2, 1):
            np.bitwise_or(v, bit, out=c)
            np.less(xb, c, out=lt)
            np.add.reduce(lt.view(np.uint8), axis=0, dtype=count, out=nb)
            np.copyto(v, c, where=nb <= r)
        if not upper_too:
            continue
        np.less_equal(xb, v, out=lt)
        np.add.reduce(lt.view(np.uint8), axis=0, dtype=count, out=nb)
        np.add(v, 1, out=c)
        y = wrapped[:, :b]
        np.subtract(xb, c, out=y)  # uint8 wraps: samples above v become 0..254 - v, the others 255 - v..255
        hi = np.where(nb > k // 2, v, np.minimum.reduce(y, axis=0) + c)
        twice = v.astype(np.uint16) + hi
        half = twice >> 1
        v[:] = half + (twice & half & 1)  # .5 rounds to even
    return out


def _one_sided(frame, plate, polarity, dst):
    """``dst`` = plate - frame (``dark``) or frame - plate (``light``), per channel, saturated at 0."""
    if polarity == "dark":
        cv2.subtract(plate, frame, dst=dst)
    else:
        cv2.subtract(frame, plate, dst=dst)


def difference(frames: np.ndarray, plate: np.ndarray, polarity: str = "dark") -> np.ndarray:
    """One-sided difference from the plate, the largest over colour channels: uint8 (t, row, col).

    ``dark``: the fish is darker than the tank (plate - frame); ``light``: lighter (frame - plate).
    """
    f = np.asarray(frames)
    out = np.empty(f.shape[:3], np.uint8)
    if not len(f):
        return out
    # one set of buffers for the whole block: fresh arrays per frame cost more than the arithmetic
    # (measured 0.32 against 0.14 ms per 640x480 frame)
    d = np.empty(f.shape[1:], np.uint8)
    ch = [np.empty(f.shape[1:3], np.uint8) for _ in range(3)]
    for i in range(len(f)):
        _one_sided(f[i], plate, polarity, d)
        cv2.split(d, ch)
        cv2.max(ch[0], ch[1], dst=out[i])
        cv2.max(out[i], ch[2], dst=out[i])
    return out


def _disk(r):
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _percentile(values, q):
    """``np.percentile(values, q)`` (linear method) by partial sort: the same value, bit for bit, with
    less overhead; numpy's own interpolation formula is kept, since the cut it feeds is compared exactly."""
    v = np.asarray(values).ravel()
    pos = (len(v) - 1) * (q / 100)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(v) - 1)
    part = np.partition(v, (lo, hi))
    a, b = float(part[lo]), float(part[hi])
    t = pos - lo
    return b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t


_CELL = 8  # coarse cell side: full-frame work is the difference and a cell map; the rest runs on crops around fish


class _Frame:
    """Buffers for the full-frame steps of one frame, reused frame after frame."""

    def __init__(self, h, w):
        ch, cw = -(-h // _CELL), -(-w // _CELL)
        self.d = np.empty((h, w, 3), np.uint8)  # the one-sided difference, every channel
        # the largest difference over each cell's rows, every pixel and channel; zeros pad it to whole
        # cells, and a row of 8 pixels x 3 channels is three uint64 words
        self.rows = np.zeros((ch, cw * _CELL * 3), np.uint8)
        whole = h // _CELL
        self.halves = [np.empty((whole * _CELL >> k, w * 3), np.uint8) for k in (1, 2)]
        self.hit = np.empty_like(self.rows)
        self.coarse = np.empty((ch, cw), bool)


def _cell_map(d, threshold, work):
    """``work.coarse``: which 8 x 8 cells of the difference ``d`` (row, col, 3) hold a pixel whose
    difference reaches ``threshold`` in some channel, i.e. a foreground pixel.

    The largest value over each cell's rows first (one pass over the frame), then the threshold
    and an any over each cell's 24 bytes (read as three uint64 words) on that eighth of the frame:
    the cell map of the thresholded channel maximum, without a full-frame maximum, threshold
    and split.
    """
    h, w = d.shape[:2]
    ch = work.coarse.shape[0]
    d2 = d.reshape(h, w * 3)
    rows = work.rows[:, :w * 3]
    whole = h // _CELL
    if whole:  # the maximum of row pairs, of pairs of those, and of pairs of those: of 8 rows
        a, b = work.halves
        top = d2[:whole * _CELL]
        cv2.max(top[0::2], top[1::2], dst=a)
        cv2.max(a[0::2], a[1::2], dst=b)
        cv2.max(b[0::2], b[1::2], dst=rows[:whole])
    if whole < ch:  # the last, partial cell row
        np.max(d2[whole * _CELL:], axis=0, out=rows[whole])
    cv2.threshold(work.rows, threshold - 1, 255, cv2.THRESH_BINARY, dst=work.hit)
    u = work.hit.view(np.uint64).reshape(ch, -1, 3)
    np.not_equal(u[:, :, 0] | u[:, :, 1] | u[:, :, 2], 0, out=work.coarse)
    return work.coarse


class _Canvas:
    """The crops around every coarse component of a block of frames, stacked one below the other
    (cell-aligned, a gap of empty cell rows between two), so that clean-up, connected components and
    outline refinement run once per block instead of once per blob.

    Each crop keeps its own channel maximum ``dc`` and its component's cells ``own``; ``inside``
    marks crop pixels. Outside them, erosion reads foreground and dilation background: what OpenCV's
    default border gives a crop processed alone, so every crop's result is what it would be alone.
    """

    def __init__(self, crops, gap_cells):
        # crops: (frame, y0, x0, dc (rows, cols) uint8, own cells (cell rows, cell cols) bool)
        # one empty cell at the left and right, and gap rows above the first crop: every crop pixel's
        # neighbours lie on the canvas
        width = (max(own.shape[1] for *_, own in crops) + 2) * _CELL
        starts, r = [], gap_cells * _CELL
        for *_, own in crops:
            starts.append(r)
            r += (own.shape[0] + gap_cells) * _CELL
        self.dc = np.zeros((r, width), np.uint8)
        own_cells = np.zeros((r // _CELL, width // _CELL), np.uint8)
        self.inside = np.zeros((r, width), np.uint8)  # 255 inside a crop
        self.row_frame = np.full(r, -1, np.int64)  # the frame, frame row and frame column 0 of each canvas row
        self.row_y = np.zeros(r, np.int64)
        self.row_x0 = np.zeros(r, np.int64)
        for (i, y0, x0, dc, own), r0 in zip(crops, starts):
            hc, wc = dc.shape
            self.dc[r0:r0 + hc, _CELL:_CELL + wc] = dc
            own_cells[r0 // _CELL:r0 // _CELL + own.shape[0], 1:1 + own.shape[1]] = own
            self.inside[r0:r0 + hc, _CELL:_CELL + wc] = 255
            self.row_frame[r0:r0 + hc] = i
            self.row_y[r0:r0 + hc] = np.arange(y0, y0 + hc)
            self.row_x0[r0:r0 + hc] = x0 - _CELL
        self.own = np.repeat(np.repeat(own_cells * np.uint8(255), _CELL, 0), _CELL, 1)
        self.outside = cv2.bitwise_not(self.inside)

    def erode(self, m, kernel):
        return cv2.bitwise_and(cv2.erode(cv2.bitwise_or(m, self.outside), kernel), self.inside)

    def dilate(self, m, kernel):
        return cv2.bitwise_and(cv2.dilate(m, kernel), self.inside)


def _nonzero(img):
    """``np.nonzero`` of a uint8 image (the same order, row by row), by OpenCV: several times faster."""
    pts = cv2.findNonZero(img)
    if pts is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pts = pts.reshape(-1, 2)
    return pts[:, 1].astype(np.int64), pts[:, 0].astype(np.int64)


def _blob_percentiles_90(blob, values, n_blobs):
    """:func:`_percentile` (q = 90) of the uint8 ``values`` of each blob 1..n_blobs (each has some),
    bit for bit: from each blob's histogram (few blobs), or from the values sorted blob by blob."""
    n = np.bincount(blob, minlength=n_blobs + 1)[1:]
    pos = (n - 1) * (90 / 100)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    key = blob * 256 + values
    if n_blobs <= 4096:  # a histogram of at most 8 MiB
        cum = np.bincount(key, minlength=(n_blobs + 1) * 256).reshape(n_blobs + 1, 256)[1:].cumsum(axis=1)
        a = (cum > lo[:, None]).argmax(axis=1)  # the lo-th and hi-th smallest values
        b = (cum > hi[:, None]).argmax(axis=1)
    else:
        key = np.sort(key)
        start = np.concatenate([[0], np.cumsum(n)[:-1]])
        a, b = key[start + lo] % 256, key[start + hi] % 256
    a, b = a.astype(np.float64), b.astype(np.float64)
    t = pos - lo
    return np.where(t >= 0.5, b - (b - a) * (1 - t), a + (b - a) * t)


def _refine(canvas, km, lab, remap, n_blobs, ys, xs, blob, threshold, edge_fraction):
    """Each blob's outline at ``edge_fraction`` of its own contrast, within a 1-px ring (its outer
    pixels and the pixels around them), as each blob refined alone (its own dilation, erosion and cut)
    would have it.

    ``km``: the canvas's blob pixels (255); ``lab``, ``remap``: a canvas pixel's blob is
    ``remap[lab]`` (0: none), 1..n_blobs; ``ys, xs, blob``: the blob pixels. Returns the refined blobs' pixels
    (ys, xs, blob): a background pixel between two blobs of one crop, in both rings, once for each.
    """
    dc = canvas.dc
    dv = dc[ys, xs]
    cut = np.zeros(n_blobs + 1)
    cut[1:] = np.maximum(threshold * 0.5, edge_fraction * _blob_percentiles_90(blob, dv, n_blobs))
    cut = np.ceil(cut).astype(np.int64)  # dc >= cut, for whole grey levels dc
    ring = cv2.bitwise_and(cv2.dilate(km, _disk(1)), cv2.bitwise_and(cv2.bitwise_not(km), canvas.inside))
    ry, rx = _nonzero(ring)
    wid = lab.shape[1]
    flat, at = lab.reshape(-1), ry * wid + rx
    # the blob of each ring pixel's 4 neighbours (0: none), all on the canvas (:class:`_Canvas`)
    near = np.stack([remap[flat[at + o]] for o in (-1, 1, -wid, wid)], axis=1)
    top = near.max(axis=1)
    least = np.where(near > 0, near, n_blobs + 1).min(axis=1)
    one = least == top  # next to one blob only
    rv = dc[ry, rx]
    # only the outline moves: a pixel found at the threshold whose 4 neighbours are all of its blob (or
    # off its crop, as a crop's erosion reads its border) stays below the cut, so a fish's own markings
    # of lower contrast (a pale fish's eyes: 98 grey levels against a cut at 100) leave no holes in it
    on_crop, at_blob = canvas.inside.reshape(-1), ys * wid + xs
    inner = dv >= threshold
    for o in (-1, 1, -wid, wid):
        inner &= (remap[flat[at_blob + o]] == blob) | (on_crop[at_blob + o] == 0)
    stay = inner | (dv >= cut[blob])
    grow = one & (rv >= cut[top])
    out = [(ys[stay], xs[stay], blob[stay]), (ry[grow], rx[grow], top[grow])]
    two = ~one
    shared = bool(two.any())
    if shared:  # rare: a background pixel next to two blobs, in each one's ring
        ty, tx, tn, tv = ry[two], rx[two], near[two], rv[two]
        for c in range(4):
            b = tn[:, c]
            use = (b > 0) & ~(tn[:, :c] == b[:, None]).any(axis=1) & (tv >= cut[b])
            out.append((ty[use], tx[use], b[use]))
    return tuple(np.concatenate(a) for a in zip(*out)), shared


def _canvas_blobs(crops, *, threshold, edge_fraction, k_open, k_close, min_area, gap_cells):
    """The blobs of consecutive crops, found on one canvas: per blob (in found order: crop after
    crop, each crop in scan order) its frame, pixel count, coordinate sums and box, and its pixels
    (frame, y, x, blob), a pixel in two blobs once for each."""
    canvas = _Canvas(crops, gap_cells)
    m = cv2.bitwise_and(cv2.threshold(canvas.dc, threshold - 1, 255, cv2.THRESH_BINARY)[1], canvas.own)
    if k_open is not None:
        m = canvas.dilate(canvas.erode(m, k_open), k_open)
    if k_close is not None:
        m = canvas.erode(canvas.dilate(m, k_close), k_close)
    # the labels alone, areas from the pixels gathered anyway: OpenCV's labelling with statistics costs
    # about six times the labels alone on a canvas of a chunk's frames
    nb, lab = cv2.connectedComponents(m, connectivity=8)
    ys, xs = _nonzero(m)
    lab_fg = lab[ys, xs]
    keep = np.bincount(lab_fg, minlength=nb) >= min_area
    keep[0] = False
    n_kept = int(keep.sum())
    remap = np.zeros(nb, np.int64)
    remap[keep] = np.arange(1, n_kept + 1)
    j = remap[lab_fg]
    km = m
    if not keep[1:].all():  # small components dropped
        km = m.copy()
        km[ys[j == 0], xs[j == 0]] = 0
        ys, xs, j = ys[j > 0], xs[j > 0], j[j > 0]
    shared = False
    if edge_fraction > 0 and len(j):
        (ys, xs, j), shared = _refine(canvas, km, lab, remap, n_kept, ys, xs, j, threshold, edge_fraction)
    area = np.bincount(j, minlength=n_kept + 1)
    ok = area >= max(min_area, 1)
    ok[0] = False
    sel = ok[j]
    j, ys, xs = j[sel], ys[sel], xs[sel]
    f, fy, fx = canvas.row_frame[ys], canvas.row_y[ys], canvas.row_x0[ys] + xs
    ids = np.flatnonzero(ok)
    order = np.argsort(j, kind="stable")
    bounds = np.searchsorted(j[order], ids)
    blobs = dict(frame=f[order][bounds], area=area[ids],
                 sx=np.bincount(j, weights=fx, minlength=n_kept + 1)[ids],
                 sy=np.bincount(j, weights=fy, minlength=n_kept + 1)[ids],
                 x0=np.minimum.reduceat(fx[order], bounds), x1=np.maximum.reduceat(fx[order], bounds) + 1,
                 y0=np.minimum.reduceat(fy[order], bounds), y1=np.maximum.reduceat(fy[order], bounds) + 1)
    index = np.zeros(n_kept + 1, np.int64)
    index[ids] = np.arange(len(ids))
    return blobs, (f, fy, fx, index[j], shared)


_CANVAS_PIXELS = 1 << 22  # crops are stacked on canvases of up to about this many pixels


def segment_frames(frames, plate, *, polarity="dark", threshold=25, edge_fraction=0.5, open_radius=1,
                   close_radius=1, min_area=60, roi=None, wall_margin=2, first_frame=0, out=None):
    """Segment fish blobs by background subtraction.

    Parameters
    ----------
    frames : ndarray of shape (t, row, col, 3), uint8
    plate : ndarray of shape (row, col, 3), uint8
        The clean tank (:func:`background_plate`).
    polarity : {'dark', 'light'}
        The fish is darker or lighter than the tank (:func:`auto_polarity` tells which).
    threshold : int
        Grey-level difference that marks a fish pixel (detection).
    edge_fraction : float
        The outline is refined to pixels whose difference reaches this fraction of the blob's own
        contrast (its 90th-percentile difference), so anti-aliased borders are split where the fish
        really ends rather than where faint shading starts: the pixels around the blob and its outer
        pixels are kept or dropped by it; inside, the pixels found at ``threshold`` stay (markings
        of lower contrast, such as a pale fish's eyes, make no holes). 0 turns refinement off.
    open_radius, close_radius : int
        Morphological clean-up radii, px.
    min_area : int
        Smaller blobs are dropped.
    roi : [x0, y0, x1, y1] or None
        Pixels outside are ignored.
    wall_margin : int
        A blob whose box comes within this many px of the ROI or frame border is marked ``edge``.
    first_frame : int
        Frame number of ``frames[0]`` (for the table).
    out : ndarray of shape (t, row, col), uint16, all zeros, optional
        Where to write the labels. A buffer reused block after block needs only the boxes of the
        blobs it got zeroed again (:func:`clear_labels`), not a whole new array.

    Returns
    -------
    labels : ndarray of shape (t, row, col), uint16
        0 background, 1.. blobs, numbered by decreasing area within each frame.
    blobs : dict of 1-D arrays
        One row per blob: frame, label, x, y (centroid), area, x0, y0, x1, y1 (box, x1/y1 exclusive),
        edge.

    Notes
    -----
    Per frame, only the difference and a coarse grid of 8-px cells (where the foreground is) touch
    the whole frame. The channel maximum is taken on a crop around each coarse component (its
    cells, grown), and the crops of the whole block are stacked on a canvas where clean-up,
    connected components and refinement each run once. Each crop's result is what the same steps
    give on the crop alone (``tests/_segment_reference.py``, bit for bit).
    """
    if polarity not in ("dark", "light"):
        raise ValueError(f"polarity {polarity!r}: 'dark' or 'light' (auto_polarity decides 'auto')")
    frames = np.asarray(frames)
    t, h, w = frames.shape[:3]
    x0r, y0r, x1r, y1r = (0, 0, w, h) if roi is None else [int(v) for v in roi]
    x0r, y0r, x1r, y1r = max(0, x0r), max(0, y0r), min(w, x1r), min(h, y1r)
    plate = np.ascontiguousarray(plate)
    labels = np.zeros((t, h, w), np.uint16) if out is None else out
    if labels.shape != (t, h, w) or labels.dtype != np.uint16 or not labels.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous uint16 array of shape {(t, h, w)}")
    pad = 2 * max(open_radius, close_radius, 1)
    grow = -(-pad // _CELL)  # cells around a component: the clean-up's reach (2 x its radius) and the 1-px ring
    gap = max(1, -(-max(open_radius, close_radius) // _CELL))
    work = _Frame(h, w)
    ch, cw = work.coarse.shape
    d = work.d
    groups, crops, stacked, width = [], [], 0, 0  # stacked, width: the canvas so far, in cells
    for i in range(t):
        _one_sided(frames[i], plate, polarity, d)
        if roi is not None:  # pixels outside the ROI are no fish
            d[:y0r], d[y1r:], d[:, :x0r], d[:, x1r:] = 0, 0, 0, 0
        # BBDT: the labels of OpenCV's default algorithm (tests/test_segment.py checks), with statistics
        # in 18 against 45 us for a 640x480 frame's cells
        n, clab, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
            _cell_map(d, threshold, work).view(np.uint8), 8, cv2.CV_32S, cv2.CCL_BBDT)
        for k in range(1, n):
            cx, cy, cwk, chk, cells = stats[k]
            if cells * _CELL * _CELL < min_area:
                continue
            c0, r0 = max(0, cx - grow), max(0, cy - grow)
            c1, r1 = min(cw, cx + cwk + grow), min(ch, cy + chk + grow)
            y0, x0 = r0 * _CELL, c0 * _CELL
            if crops and (stacked + r1 - r0 + gap) * max(width, c1 - c0) * _CELL * _CELL > _CANVAS_PIXELS:
                groups.append(crops)
                crops, stacked, width = [], 0, 0
            c = d[y0:min(h, r1 * _CELL), x0:min(w, c1 * _CELL)]
            crops.append((i, y0, x0, np.maximum(np.maximum(c[..., 0], c[..., 1]), c[..., 2]),
                          clab[r0:r1, c0:c1] == k))
            stacked, width = stacked + r1 - r0 + gap, max(width, c1 - c0)
    if crops:
        groups.append(crops)
    kw = dict(threshold=threshold, edge_fraction=edge_fraction, min_area=min_area, gap_cells=gap,
              k_open=_disk(open_radius) if open_radius else None,
              k_close=_disk(close_radius) if close_radius else None)
    found = [_canvas_blobs(g, **kw) for g in groups]
    dtypes = dict(frame=np.int64, label=np.int64, x=np.float64, y=np.float64, area=np.int64, x0=np.int64,
                  y0=np.int64, x1=np.int64, y1=np.int64, edge=bool)
    if not found or not sum(len(b["frame"]) for b, _ in found):
        return labels, {c: np.zeros(0, dtypes[c]) for c in BLOB_COLUMNS}
    b = {k: np.concatenate([fb[k] for fb, _ in found]) for k in found[0][0]}
    nblob = len(b["frame"])
    # numbered by decreasing area within each frame, ties in found order
    rank = np.lexsort((np.arange(nblob), -b["area"], b["frame"]))
    frame_sorted = b["frame"][rank]
    first = np.r_[True, frame_sorted[1:] != frame_sorted[:-1]]
    lbl = np.empty(nblob, np.int64)
    lbl[rank] = np.arange(nblob) - np.maximum.accumulate(np.where(first, np.arange(nblob), 0)) + 1
    offset = 0
    for fb, (f, fy, fx, j, shared) in found:
        pl = lbl[offset + j]
        offset += len(fb["frame"])
        if shared:  # a pixel in two blobs goes to the larger one (the lower label): written last
            back = np.lexsort((-pl, fx, fy, f))
            f, fy, fx, pl = f[back], fy[back], fx[back], pl[back]
            last = np.r_[(f[1:] != f[:-1]) | (fy[1:] != fy[:-1]) | (fx[1:] != fx[:-1]), True]
            f, fy, fx, pl = f[last], fy[last], fx[last], pl[last]
        labels.reshape(-1)[(f * h + fy) * w + fx] = pl
    x0, y0, x1, y1 = b["x0"], b["y0"], b["x1"], b["y1"]
    edge = ((x0 - x0r < wall_margin + 1) | (y0 - y0r < wall_margin + 1)
            | (x1r - x1 < wall_margin + 1) | (y1r - y1 < wall_margin + 1))
    rows = dict(frame=first_frame + b["frame"], label=lbl, x=b["sx"] / b["area"], y=b["sy"] / b["area"],
                area=b["area"], x0=x0, y0=y0, x1=x1, y1=y1, edge=edge)
    order = np.lexsort((lbl, b["frame"]))
    return labels, {c: np.asarray(rows[c][order], dtypes[c]) for c in BLOB_COLUMNS}


def clear_labels(labels, blobs, first_frame=0):
    """Zero the labels :func:`segment_frames` wrote into ``labels`` (its ``out``), given the blob table
    it returned: every labelled pixel lies in its blob's box."""
    for f, x0, y0, x1, y1 in zip((blobs["frame"] - first_frame).tolist(), blobs["x0"].tolist(),
                                 blobs["y0"].tolist(), blobs["x1"].tolist(), blobs["y1"].tolist()):
        labels[f, y0:y1, x0:x1] = 0
    return labels
