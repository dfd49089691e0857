"""Fish backbone from a mask crop: skeleton, two-pass branch pruning, extension to the outline (paper 2.2).

Coordinates follow ``docs/design.md``: points are ``(x, y)`` with x right and y down; masks are
indexed ``(row, col)``. A backbone is a polyline of equally spaced points, from one end of the fish
to the other; which end is the head is decided over the whole sequence by
``posture.orient_sequence``.

:func:`skeleton_backbone` thins one mask (holes filled, the largest blob kept), walks the skeleton's
longest path, cuts the fork branches near its ends (:func:`prune_branches`), extends both ends to the
outline along the body's direction and resamples the path; :func:`crop_backbones` runs it on each
fish's box in the label images of a block of frames, with each end's thickness and darkness (the
head-vs-tail evidence).
"""
from __future__ import annotations

import functools
from collections import deque

import cv2
import numpy as np

# scipy and scikit-image are imported where they are used: they take most of a second to import,
# which every fishflow command would pay (the registry imports every task's stages).

__all__ = ["REASONS", "along", "arclength", "crop_backbones", "prune_branches", "skeleton_backbone"]

#: Reasons a mask crop does not make a fish; ``crop_backbones`` reports their index (0 = ok).
REASONS = ("", "empty", "too small", "too round", "too short")

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))


# ----------------------------------------------------------------------------- polylines


def arclength(points):
    """Cumulative arc length (..., n) at each point of the polyline(s) ``points`` (..., n, 2), 0 at the first.

    >>> arclength(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])).tolist()
    [0.0, 5.0, 6.0]
    """
    seg = np.linalg.norm(np.diff(points, axis=-2), axis=-1)
    return np.concatenate([np.zeros((*seg.shape[:-1], 1)), np.cumsum(seg, axis=-1)], axis=-1)


def along(points, fractions):
    """Points at the given fractions of the arc length of the polyline ``points`` (n, 2)."""
    s = arclength(points)
    target = np.asarray(fractions, float) * s[-1]
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], -1)


def _resample(points, n):
    return along(points, np.linspace(0.0, 1.0, n))


# ----------------------------------------------------------------------------- skeleton


class _Skeleton:
    """A one-pixel-wide skeleton as a graph: its pixels in raster order (``rows``, ``cols``) and, for
    each, the index of its neighbour in each direction of ``_NEIGHBOURS`` (-1 for none), built once per
    skeleton with numpy; the breadth-first passes then walk integer lists (a third of the time of sets
    and dicts of pixel tuples)."""

    def __init__(self, skeleton):
        skeleton = np.asarray(skeleton, bool)
        self.rows, self.cols = np.nonzero(skeleton)
        index = np.full((skeleton.shape[0] + 2, skeleton.shape[1] + 2), -1, np.int64)
        index[self.rows + 1, self.cols + 1] = np.arange(len(self.rows))
        off = np.array(_NEIGHBOURS)
        self.nbr = index[self.rows[:, None] + 1 + off[:, 0], self.cols[:, None] + 1 + off[:, 1]]
        self.lists = [[q for q in row if q >= 0] for row in self.nbr.tolist()]

    def index_of(self, pixel):
        hit = np.flatnonzero((self.rows == pixel[0]) & (self.cols == pixel[1]))
        return int(hit[0]) if len(hit) else -1

    def numbers(self, start):
        """Pass 1 of the paper's pruning: the breadth-first number of every pixel from pixel ``start``
        (1 there; 0 where not connected to it)."""
        num = [0] * len(self.lists)
        num[start] = 1
        queue = deque([start])
        lists = self.lists
        while queue:
            p = queue.popleft()
            n = num[p] + 1
            for q in lists[p]:
                if not num[q]:
                    num[q] = n
                    queue.append(q)
        return np.array(num, np.int64)

    @staticmethod
    def farthest(num):
        """The pixel with the highest number; among ties the first in raster order."""
        return int(np.argmax(num))

    def trace(self, num):
        """Pass 2: the path back from the highest number to 1, each step to the first neighbour in
        ``_NEIGHBOURS`` order whose number is one less; ``(row, col)`` from the start."""
        nb = self.nbr
        below = np.where(nb >= 0, num[np.maximum(nb, 0)], -1) == (num - 1)[:, None]
        step = nb[np.arange(len(nb)), np.argmax(below, axis=1)]  # first neighbour one number lower
        p = self.farthest(num)
        path = [p]
        while num[p] > 1:
            p = int(step[p])
            path.append(p)
        return np.array(path[::-1], np.int64)

    def pixels(self, nodes):
        """``(row, col)`` of the pixels ``nodes``."""
        return np.stack([self.rows[nodes], self.cols[nodes]], axis=1)

    def branches(self, path):
        """The skeleton less ``path`` (pixel indices) as 8-connected branches: the branch of each pixel
        (0 on the path) and each branch's size (index 0 unused)."""
        lab = [0] * len(self.lists)
        for p in path:
            lab[p] = -1
        sizes = [0]
        for s in range(len(lab)):
            if lab[s]:
                continue
            label = len(sizes)
            lab[s], queue, size = label, [s], 1
            while queue:
                p = queue.pop()
                for q in self.lists[p]:
                    if not lab[q]:
                        lab[q] = label
                        queue.append(q)
                        size += 1
            sizes.append(size)
        lab = np.array(lab, np.int64)
        lab[lab < 0] = 0
        return lab, np.array(sizes, np.int64)


def prune_branches(skeleton, start):
    """The paper's two-pass branch pruning (section 2.2.1).

    Parameters
    ----------
    skeleton : ndarray of shape (h, w), bool
        One-pixel-wide skeleton (8-connected).
    start : tuple of int
        ``(row, col)`` of the skeleton pixel where numbering starts (the paper's fish head, A).

    Returns
    -------
    path : ndarray of shape (k, 2), int
        ``(row, col)`` of the backbone from ``start`` to the end with the highest number.

    Notes
    -----
    Pass 1 numbers the pixels from ``start`` (1) with increasing numbers; where the skeleton
    branches every branch receives the same next number, i.e. the number is the breadth-first
    distance in pixels. The pixel with the highest number ends the backbone (D in Fig. 2; ties go
    to the first in raster order). Pass 2 traces back from it to ``start``, always stepping to a
    neighbour whose number is one less (4-neighbours before diagonals).
    """
    sk = _Skeleton(skeleton)
    s = sk.index_of((int(start[0]), int(start[1])))
    if s < 0:
        raise ValueError(f"start {(int(start[0]), int(start[1]))} is not a skeleton pixel")
    return sk.pixels(sk.trace(sk.numbers(s)))


@functools.cache
def _skeletonize():
    from skimage.morphology import skeletonize

    return skeletonize


def _thin(mask, method):
    if method == "skimage":
        return _skeletonize()(mask)
    if method == "opencv":
        return cv2.ximgproc.thinning(mask.astype(np.uint8) * 255) > 0
    raise ValueError(f"unknown thinning method {method!r}; allowed: 'skimage', 'opencv'")


def _march(mask, p, direction, max_len, step=0.1):
    """Walk from ``p`` (x, y) along ``direction`` while inside ``mask``; the boundary point."""
    d = direction / (np.linalg.norm(direction) + 1e-12)
    q = p + np.arange(1, int(max_len / step) + 1)[:, None] * step * d
    c, r = np.floor(q + 0.5).astype(int).T
    inside = (r >= 0) & (r < mask.shape[0]) & (c >= 0) & (c < mask.shape[1])
    inside[inside] = mask[r[inside], c[inside]]
    if inside.all():
        return q[-1]
    k = int(np.argmin(inside))  # first sample outside the mask
    return (q[k - 1] if k else p) + 0.5 * step * d


def _extend(xy, mask, dist, fixed=(False, False)):
    """Trim each end of the skeleton path by about half a body width (where thinning forks and
    curls into corners) and extend it along its direction to the mask boundary. Ends flagged in
    ``fixed`` (cut at a caudal fork: already the fork centre) are kept as they are."""
    s = arclength(xy)
    length = s[-1]
    half_width = float(np.median(dist[xy[:, 1].astype(int), xy[:, 0].astype(int)]))
    trim = min(half_width, 0.1 * length)
    lever = max(3.0, 0.15 * length)
    keep = (s >= (0.0 if fixed[0] else trim)) & (s <= length - (0.0 if fixed[1] else trim))
    core = xy[keep] if keep.sum() >= 2 else xy
    ends = []
    for path, keep_tip in ((core, fixed[0]), (core[::-1], fixed[1])):
        tip = path[0]
        if keep_tip:
            ends.append(tip)
            continue
        back = along(path, [min(1.0, lever / max(arclength(path)[-1], 1e-9))])[0]
        ends.append(_march(mask, tip, tip - back, 3 * half_width + trim + 3))
    return np.vstack([ends[0], core, ends[1]])


def _cut_forks(sk, path, dist, ratio, zone):
    """Cut the path (pixel indices of the :class:`_Skeleton` ``sk``) at a fork near either end whose side
    branch is at least ``ratio`` times as long as the path beyond the fork and where the body is thin
    (less than half its largest half-width): a forked caudal fin, whose longest path runs into one
    lobe. Pectoral fins leave the body where it is widest and are kept off the path by the pruning
    alone. Returns the kept path and whether each end was cut."""
    if ratio is None or len(path) < 4:
        return path, (False, False)
    lab, size = sk.branches(path)
    k = len(path) - 1
    lo, hi = 0, k
    d = dist[sk.rows[path], sk.cols[path]]
    thin = d < 0.5 * d.max()
    nb = sk.nbr[path]
    touch = np.where(nb >= 0, lab[np.maximum(nb, 0)], 0)  # the branch each path pixel's 8-neighbours are on
    for label in range(1, len(size)):
        for i in np.flatnonzero((touch == label).any(axis=1) & thin):
            if i <= zone * k and size[label] >= ratio * i:
                lo = max(lo, int(i))
            if i >= (1 - zone) * k and size[label] >= ratio * (k - i):
                hi = min(hi, int(i))
    if hi - lo < 2:
        return path, (False, False)
    return path[lo:hi + 1], (lo > 0, hi < k)


@functools.cache
def _ndimage():
    """``scipy.ndimage``, imported on first use (scipy is slow to import; a ``from scipy import ndimage``
    in each call went through scipy's lazy module attribute every time)."""
    from scipy import ndimage

    return ndimage


def _edt(mask):
    """``scipy.ndimage.distance_transform_edt(mask)`` for a mask with background, the same float64 values:
    OpenCV's exact float32 transform (a sixth of the time), squared and rounded back to the integer
    squared distance, its root taken in float64 as scipy takes it."""
    d = cv2.distanceTransform(np.ascontiguousarray(mask, np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.sqrt(np.rint(np.square(d, dtype=np.float64)))


def _fill_holes(mask):
    """``scipy.ndimage.binary_fill_holes(mask)``: the background 4-connected to the border stays, the rest
    is filled; by one flood fill of the padded background (a tenth of the time on a fish crop)."""
    h, w = mask.shape
    image = np.zeros((h + 2, w + 2), np.uint8)
    image[1:-1, 1:-1] = mask
    reached = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(image, reached, (0, 0), 0, flags=4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
    return reached[2:-2, 2:-2] == 0


def _failed(n_points, reason):
    nan2 = np.full(2, np.nan)
    return dict(points=np.full((n_points, 2), np.nan), thickness=nan2, darkness=nan2.copy(),
                length=np.nan, ok=False, reason=reason)


def skeleton_backbone(mask, *, method="skimage", n_points=16, gray=None, min_area=20,
                      min_length=8.0, min_elongation=1.3, end_fraction=0.2, fork_ratio=0.5,
                      fork_zone=0.35):
    """Backbone of one fish mask crop: thin, prune branches, extend the ends, resample.

    Parameters
    ----------
    mask : ndarray of shape (h, w), bool
        Mask crop of one fish; only its largest 8-connected component is used, holes filled.
    method : {'skimage', 'opencv'}
        Thinning: ``skimage.morphology.skeletonize`` (default, faster on fish crops) or
        ``cv2.ximgproc.thinning`` (Zhang-Suen).
    n_points : int
        Number of equally spaced backbone points returned.
    gray : ndarray of shape (h, w), optional
        Grey levels of the same crop; gives ``darkness`` (the eyes make the head end darker).
    min_area : int
        Smaller masks are rejected ("too small").
    min_length : float
        Shorter backbones (pixels) are rejected ("too short").
    min_elongation : float
        Masks whose ratio of principal axes (square root of the second-moment eigenvalue ratio)
        is lower are rejected ("too round").
    end_fraction : float
        Share of the length at each end over which ``thickness`` and ``darkness`` are averaged.
    fork_ratio : float or None
        A side branch leaving the pruned path within ``fork_zone`` of an end and at least
        ``fork_ratio`` times as long as the path beyond it, where the body is thinner than half
        its largest half-width, is a caudal fin lobe: the path is cut at the fork (None: never
        cut).
    fork_zone : float
        Share of the path length at each end where forks are looked for.

    Returns
    -------
    result : dict
        ``points`` (n_points, 2) float (x, y) crop coordinates from end A to end B; ``thickness``
        (2,) mean distance transform over the last ``end_fraction`` at A and at B; ``darkness``
        (2,) mean grey of the mask pixels nearest those ends (NaN without ``gray``); ``length``
        float; ``ok`` bool; ``reason`` str ("" when ok). Failed crops have NaN values.

    Notes
    -----
    Numbering for :func:`prune_branches` starts at the skeleton pixel farthest (breadth-first)
    from an arbitrary skeleton pixel, which is an end of the longest path, so the pruned path is
    the main body axis. The longest path of a forked caudal fin runs into one lobe; it is cut
    at the fork (``fork_ratio``) and that end is not extended: it sits at the fork centre.
    Thinning eats about half a body width at each end and often forks there,
    so each end is trimmed by the median half-width and extended along its direction to the mask
    boundary. Which end is the head is decided over time by ``posture.orient_sequence``.
    """
    ndi = _ndimage()
    mask = np.asarray(mask, bool)
    if not mask.any():
        return _failed(n_points, "empty")
    if cv2.connectedComponents(np.ascontiguousarray(mask, np.uint8), connectivity=8)[0] > 2:  # keep the largest blob
        lab, n = ndi.label(mask, structure=np.ones((3, 3)))
        mask = lab == 1 + int(np.argmax(ndi.sum_labels(mask, lab, range(1, n + 1))))
    mask = _fill_holes(mask)
    rows, cols = np.nonzero(mask)
    if rows.size < max(min_area, 3):
        return _failed(n_points, "too small")
    pts = np.stack([cols, rows]).astype(float)
    pts -= pts.mean(axis=1)[:, None]  # np.cov's own steps, without its argument checks
    ev = np.linalg.eigvalsh(np.dot(pts, pts.T) * np.true_divide(1, rows.size - 1))
    if ev[1] < min_elongation**2 * max(ev[0], 1e-12):
        return _failed(n_points, "too round")

    padded = np.pad(mask, 1)
    skel = _thin(padded, method)
    if skel.sum() < 2:
        return _failed(n_points, "too short")
    dist = _edt(padded)
    sk = _Skeleton(skel)  # numbered twice: from its first pixel to find an end, then from that end
    start = sk.farthest(sk.numbers(0))
    path, cut = _cut_forks(sk, sk.trace(sk.numbers(start)), dist, fork_ratio, fork_zone)
    xy = _extend(sk.pixels(path)[:, ::-1].astype(float), padded, dist, cut)
    length = float(arclength(xy)[-1])
    if length < min_length:
        return _failed(n_points, "too short")

    dense = _resample(xy, max(2 * n_points, int(np.ceil(length)) + 1))
    s = np.linspace(0.0, 1.0, len(dense))
    end_a, end_b = s <= end_fraction, s >= 1.0 - end_fraction
    d = ndi.map_coordinates(dist, [dense[:, 1], dense[:, 0]], order=1)
    thickness = np.array([d[end_a].mean(), d[end_b].mean()])
    darkness = np.full(2, np.nan)
    if gray is not None:
        g = np.asarray(gray, float)[rows, cols]
        pix = np.stack([cols + 1.0, rows + 1.0], -1)
        nearest = np.argmin((dense**2).sum(1)[None, :] - 2.0 * pix @ dense.T, axis=1)
        darkness = np.array([g[end_a[nearest]].mean(), g[end_b[nearest]].mean()])
    return dict(points=_resample(xy, n_points) - 1.0, thickness=thickness, darkness=darkness,
                length=length, ok=True, reason="")


def crop_backbones(mask, x0, y0, x1, y1, valid, *, gray=None, bgr=None, pad=2, label=None, index=None, **kwargs):
    """:func:`skeleton_backbone` on the fish box of every fish of a block of frames, in world coordinates.

    Parameters
    ----------
    mask : ndarray of shape (t, row, col), bool, or a label image with ``label``
        Mask of the fish in each frame, or the blob labels of which fish ``k`` is ``label[k]``.
    x0, y0, x1, y1 : ndarray of shape (k,)
        Fish bounding boxes (x1, y1 exclusive) from ``track.fish``.
    valid : ndarray of shape (k,), bool
        Fish to measure; others are returned as failed (reason index 1, "empty").
    gray : ndarray of shape (t, row, col), optional
        Grey frames, for the darkness of each end.
    bgr : ndarray of shape (t, row, col, 3), uint8, optional
        Colour frames instead of ``gray``: only each fish's box is turned grey.
    pad : int
        Margin in pixels added around each box.
    label : ndarray of shape (k,), int, optional
        Blob label of each fish in ``mask`` (a label image).
    index : ndarray of shape (k,), int, optional
        Frame each fish is in; default fish ``k`` is in frame ``k``.
    **kwargs
        Passed on to :func:`skeleton_backbone` (``method``, ``n_points`` ...).

    Returns
    -------
    result : dict
        ``points`` (k, n_points, 2), ``thickness`` (k, 2), ``darkness`` (k, 2), ``length`` (k,),
        ``ok`` (k,) bool, ``reason`` (k,) int index into :data:`REASONS`.
    """
    mask = np.asarray(mask)
    rows, cols = mask.shape[1:3]
    out = []
    for i in range(len(valid)):
        if not valid[i]:
            out.append(_failed(kwargs.get("n_points", 16), "empty"))
            continue
        f = i if index is None else int(index[i])
        r0, c0 = max(int(y0[i]) - pad, 0), max(int(x0[i]) - pad, 0)
        r1, c1 = min(int(y1[i]) + pad, rows), min(int(x1[i]) + pad, cols)
        g = None if gray is None else gray[f, r0:r1, c0:c1]
        if bgr is not None:
            g = cv2.cvtColor(np.ascontiguousarray(bgr[f, r0:r1, c0:c1]), cv2.COLOR_BGR2GRAY)
        m = mask[f, r0:r1, c0:c1]
        m = m == label[i] if label is not None else m.astype(bool)
        res = skeleton_backbone(m, gray=g, **kwargs)
        res["points"] = res["points"] + np.array([c0, r0], float)
        out.append(res)
    if not out:
        n_points = kwargs.get("n_points", 16)
        return dict(points=np.zeros((0, n_points, 2)), thickness=np.zeros((0, 2)), darkness=np.zeros((0, 2)),
                    length=np.zeros(0), ok=np.zeros(0, bool), reason=np.zeros(0, np.int64))
    return dict(points=np.stack([o["points"] for o in out]),
                thickness=np.stack([o["thickness"] for o in out]),
                darkness=np.stack([o["darkness"] for o in out]),
                length=np.array([o["length"] for o in out]),
                ok=np.array([o["ok"] for o in out], bool),
                reason=np.array([REASONS.index(o["reason"]) for o in out], np.int64))
