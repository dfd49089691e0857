"""Which library rows lie in which chunk of video frames: what the tasks that read frames share."""
from __future__ import annotations

import numpy as np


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
