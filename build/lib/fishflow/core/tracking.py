"""Frame-to-frame blob tracking and the choice of the fish to animate.

Input is the blobs table of ``segment.blobs`` (docs/design.md): frame, label, x, y, area, x0, y0,
x1, y1 (bounding box, x1/y1 exclusive), edge. Positions are pixel coordinates (x right, y down).
A track never passes through a merged blob (two fish touching): it ends there and the fish get new
tracks afterwards, so a track id always follows one fish.

The *library* (:func:`library`) is what every later stage works on: one row per fish image that can be
source material, in runs. Each run is one fish's consecutive frames (one track, or the chosen fish of
each frame); runs follow one another, each after an invalid separator row, so "row r + 1 is the frame
after row r" holds exactly inside a run and a run's last row never links to the next run's first. The
library's ``frame`` column is the row number (what downstream tables index by); ``source_frame`` is the
video frame the row shows and ``track`` the fish.
"""
from __future__ import annotations

import numpy as np

__all__ = ["track_blobs", "choose_fish", "library", "REASON_OK", "REASON_NO_FISH", "REASON_EDGE",
           "REASON_MERGED"]

REASON_OK, REASON_NO_FISH, REASON_EDGE, REASON_MERGED = 0, 1, 2, 3


def track_blobs(blobs, *, gate_px, max_gap=0, merge_area_factor=1.6, single_area=None):
    """Link blobs into tracks by gated minimum-cost assignment of centroids between frames.

    Parameters
    ----------
    blobs : dict of ndarray
        ``segment.blobs`` table (frame, label, x, y, area, ...).
    gate_px : float
        Largest distance between a track's predicted position and a blob it may take.
    max_gap : int
        Frames a track may miss and still be continued.
    merge_area_factor : float
        A blob larger than this times the single-fish area is a merge of several fish.
    single_area : float, optional
        Area of one fish; default the median blob area (most blobs are single fish).

    Returns
    -------
    tracks : dict of ndarray
        One row per blob, ordered like ``blobs``: frame, track (-1 for merged blobs), label, x, y,
        area, merged (bool).

    Notes
    -----
    Each frame the active tracks (seen within ``max_gap + 1`` frames) predict their position with
    constant velocity, and ``scipy.optimize.linear_sum_assignment`` matches them to the single-fish
    blobs on centroid distance; pairs farther than ``gate_px`` are not linked. A blob is merged when
    its area exceeds ``merge_area_factor * single_area``, or when a track left unmatched has it as
    its nearest blob within the gate while another track took it (two tracks claim one blob). A
    track near a merged blob ends there; unmatched blobs start new tracks.
    """
    frame = np.asarray(blobs["frame"], np.int64)
    xy = np.stack([np.asarray(blobs["x"], float), np.asarray(blobs["y"], float)], 1)
    area = np.asarray(blobs["area"], float)
    n = len(frame)
    track = np.full(n, -1, np.int64)
    if n == 0:
        return _tracks_table(blobs, track, np.zeros(0, bool))
    if single_area is None:
        single_area = float(np.median(area))
    merged = area > merge_area_factor * single_area
    from scipy.optimize import linear_sum_assignment  # here: scipy is slow to import

    active = {}  # track id -> (last frame, last position, velocity)
    next_id = 0
    for f in np.unique(frame):
        rows = np.flatnonzero(frame == f)
        active = {k: v for k, v in active.items() if f - v[0] <= max_gap + 1}
        ids = list(active)
        pred = np.array([active[k][1] + active[k][2] * (f - active[k][0]) for k in ids]).reshape(-1, 2)
        dist = np.linalg.norm(pred[:, None, :] - xy[rows][None, :, :], axis=2)
        single = ~merged[rows]
        cost = np.where((dist <= gate_px) & single[None, :], dist, 1e9)
        taken = {}
        if ids and rows.size:
            for i, j in zip(*linear_sum_assignment(cost)):
                if cost[i, j] < 1e9:
                    taken[i] = j
        # An unmatched track whose nearest blob (within the gate) was taken: two fish, one blob.
        for i in set(range(len(ids))) - set(taken):
            if rows.size and dist[i].min() <= gate_px and int(np.argmin(dist[i])) in taken.values():
                merged[rows[int(np.argmin(dist[i]))]] = True
        new_active = {}
        for i, k in enumerate(ids):
            j = taken.get(i)
            if j is not None and not merged[rows[j]]:
                r = rows[j]
                last_f, last_p, _ = active[k]
                vel = (xy[r] - last_p) / (f - last_f)
                track[r] = k
                new_active[k] = (f, xy[r], vel)
            elif j is None and not (rows.size and (dist[i][merged[rows]] <= gate_px).any()):
                new_active[k] = active[k]  # missed this frame; may continue within max_gap
        for r in rows:
            if track[r] < 0 and not merged[r]:
                track[r] = next_id
                new_active[next_id] = (f, xy[r], np.zeros(2))
                next_id += 1
        active = new_active
    return _tracks_table(blobs, track, merged)


def _tracks_table(blobs, track, merged):
    return dict(frame=np.asarray(blobs["frame"], np.int64), track=track,
                label=np.asarray(blobs["label"], np.int64), x=np.asarray(blobs["x"], float),
                y=np.asarray(blobs["y"], float), area=np.asarray(blobs["area"], float),
                merged=np.asarray(merged, bool))


def choose_fish(tracks, blobs, n_frames, *, choice="largest"):
    """The per-frame table of the one fish to animate (``track.fish`` of docs/design.md).

    Parameters
    ----------
    tracks : dict of ndarray
        Output of :func:`track_blobs` (rows aligned with ``blobs``).
    blobs : dict of ndarray
        ``segment.blobs`` table (for bounding boxes and the edge flag).
    n_frames : int
        Number of frames of the clip.
    choice : {'largest', 'longest'} or int
        'largest': the largest non-merged blob of each frame (single-fish clips); 'longest': the
        track with the most frames; an int: that track id.

    Returns
    -------
    fish : dict of ndarray
        Columns frame, valid, label, x, y, area, x0, y0, x1, y1, track, reason (0 ok, 1 no fish,
        2 touches edge, 3 merged with another fish), one row per frame. Frames without a blob
        have label 0, track -1, NaN position, zero box; edge frames keep their blob but are
        invalid.
    """
    frame = np.asarray(blobs["frame"], np.int64)
    area = np.asarray(blobs["area"], float)
    edge = np.asarray(blobs["edge"], bool)
    merged = np.asarray(tracks["merged"], bool)
    tid = np.asarray(tracks["track"], np.int64)
    pick = np.full(n_frames, -1, np.int64)
    reason = np.full(n_frames, REASON_NO_FISH, np.int64)
    if choice == "largest":
        for f in range(n_frames):
            rows = np.flatnonzero(frame == f)
            single = rows[~merged[rows]]
            if single.size:
                pick[f] = single[np.argmax(area[single])]
            elif rows.size:
                reason[f] = REASON_MERGED
    else:
        if choice == "longest":
            ids, counts = np.unique(tid[tid >= 0], return_counts=True)
            if ids.size == 0:
                choice = -1
            else:
                choice = int(ids[np.argmax(counts)])
        elif not isinstance(choice, (int, np.integer)) or isinstance(choice, bool):
            raise ValueError(f"choice must be 'largest', 'longest' or a track id, got {choice!r}")
        for r in np.flatnonzero(tid == choice):
            pick[frame[r]] = r
    has = pick >= 0
    reason[has] = np.where(edge[pick[has]], REASON_EDGE, REASON_OK)
    r = np.where(has, pick, 0)

    def col(name, fill, dtype):
        values = np.asarray(blobs[name])[r] if len(frame) else np.zeros(n_frames)
        return np.where(has, values, fill).astype(dtype)

    return dict(frame=np.arange(n_frames), valid=reason == REASON_OK,
                label=col("label", 0, np.int64), x=col("x", np.nan, float),
                y=col("y", np.nan, float), area=col("area", 0, float),
                x0=col("x0", 0, np.int64), y0=col("y0", 0, np.int64),
                x1=col("x1", 0, np.int64), y1=col("y1", 0, np.int64),
                track=np.where(has, tid[r] if len(frame) else -1, -1).astype(np.int64),
                reason=reason)


LIBRARY_CHOICES = ("all", "largest", "longest")


def library(tracks, blobs, n_frames, *, choice="all", min_frames=10):
    """The source library: every fish image that can be played, in runs of consecutive frames.

    Parameters
    ----------
    tracks : dict of ndarray
        Output of :func:`track_blobs` (rows aligned with ``blobs``).
    blobs : dict of ndarray
        ``segment.blobs`` table.
    n_frames : int
        Frames of the clip.
    choice : {'all', 'largest', 'longest'} or int
        'all': every track of at least ``min_frames`` frames is a run; otherwise one run of
        ``n_frames`` rows holding the fish of :func:`choose_fish` (row = video frame).
    min_frames : int
        With 'all', shorter tracks (fragments, false blobs) are left out.

    Returns
    -------
    dict of ndarray
        :func:`choose_fish`'s columns, one row per library row (``frame`` = row number), plus
        ``source_frame`` (video frame, -1 on separator rows) and ``run`` (run index, -1 on separator
        rows). Frames a track missed or where its blob touches the wall are invalid rows of its run.

    Examples
    --------
    Two fish seen in frames 0-2 and 1-2 make two runs, the second after a separator row:

    >>> blobs = {"frame": np.array([0, 1, 1, 2, 2]), "label": np.array([1, 1, 2, 1, 2]),
    ...          "x": np.array([10., 11, 50, 12, 51]), "y": np.full(5, 20.), "area": np.full(5, 100.),
    ...          "x0": np.zeros(5, int), "y0": np.zeros(5, int), "x1": np.ones(5, int),
    ...          "y1": np.ones(5, int), "edge": np.zeros(5, bool)}
    >>> lib = library(track_blobs(blobs, gate_px=5), blobs, 3, choice="all", min_frames=2)
    >>> lib["source_frame"].tolist(), lib["run"].tolist(), lib["valid"].tolist()
    ([0, 1, 2, -1, 1, 2], [0, 0, 0, -1, 1, 1], [True, True, True, False, True, True])
    """
    if choice != "all":
        fish = choose_fish(tracks, blobs, n_frames, choice=choice)
        fish["source_frame"] = np.arange(n_frames, dtype=np.int64)
        fish["run"] = np.zeros(n_frames, np.int64)
        return fish
    frame = np.asarray(blobs["frame"], np.int64)
    edge = np.asarray(blobs["edge"], bool)
    tid = np.asarray(tracks["track"], np.int64)
    ids, first, counts = [], [], []
    for k in np.unique(tid[tid >= 0]):
        f = frame[tid == k]
        if len(f) >= min_frames:
            ids.append(int(k))
            first.append(int(f.min()))
            counts.append(int(f.max() - f.min() + 1))
    order = np.lexsort((ids, first))
    n = int(sum(counts[i] for i in order) + max(len(order) - 1, 0))
    pick = np.full(n, -1, np.int64)
    source_frame = np.full(n, -1, np.int64)
    run = np.full(n, -1, np.int64)
    at = 0
    for r, i in enumerate(order):
        rows = np.flatnonzero(tid == ids[i])
        span = np.arange(first[i], first[i] + counts[i])
        source_frame[at:at + len(span)] = span
        run[at:at + len(span)] = r
        pick[at + frame[rows] - first[i]] = rows
        at += len(span) + 1
    has = pick >= 0
    reason = np.full(n, REASON_NO_FISH, np.int64)
    reason[has] = np.where(edge[pick[has]], REASON_EDGE, REASON_OK)
    r = np.where(has, pick, 0)

    def col(name, fill, dtype):
        values = np.asarray(blobs[name])[r] if len(frame) else np.zeros(n)
        return np.where(has, values, fill).astype(dtype)

    return dict(frame=np.arange(n, dtype=np.int64), valid=reason == REASON_OK,
                label=col("label", 0, np.int64), x=col("x", np.nan, float), y=col("y", np.nan, float),
                area=col("area", 0, float), x0=col("x0", 0, np.int64), y0=col("y0", 0, np.int64),
                x1=col("x1", 0, np.int64), y1=col("y1", 0, np.int64),
                track=np.where(has, tid[r] if len(frame) else -1, -1).astype(np.int64), reason=reason,
                source_frame=source_frame, run=run)
