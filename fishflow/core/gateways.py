"""Gateways between the synthetic fish database and the source video (paper section 4.3).

A gateway links database image ``m`` and source frame ``n`` when the two look alike; the
planner uses it in both directions to switch between the neural-network and the video
loop play modes without a visible jump.
"""
from __future__ import annotations

import numpy as np

__all__ = ["find_gateways"]


def find_gateways(db_features, db_table, frame_features, frame_rows_motion, frames, *, threshold, max_per_image=0):
    """Source frames that look like each database image, within the same orientation bin and mode.

    Parameters
    ----------
    db_features : ndarray of shape (m, F)
        Features of the database images (``synth_db.rgba`` through the same feature
        function as ``features.x``).
    db_table : table
        ``synth_db.table`` with at least ``image``, ``orientation_bin``, ``mode``; row k
        describes ``db_features[k]``.
    frame_features : ndarray of shape (n, F)
        ``features.x``.
    frame_rows_motion : table
        ``orientation_bin`` and ``mode`` of each row of ``frame_features`` (from
        ``posture.motion`` at ``frames``); rows with ``orientation_bin < 0`` are ignored.
    frames : ndarray of shape (n,), int
        ``features.frames``: the source frame of each feature row.
    threshold : float
        Largest L2 feature distance of a gateway.
    max_per_image : int
        Keep only this many closest frames per image (0 = all within the threshold): with
        rotation-invariant features most frames of a posture match every turned copy of it.

    Returns
    -------
    table
        ``image``, ``frame`` (int64) and ``distance`` (float32), sorted by image, then
        distance, then frame.

    Notes
    -----
    The distance is the distance map's: ``||a - b||_2`` computed as the GEMM
    ``|a|^2 + |b|^2 - 2 a.b`` on float32 features, clamped at 0. Both sets are centred
    on the mean of ``frame_features`` first, which leaves distances unchanged but keeps
    float32 cancellation small. Pairs are only compared inside each (orientation bin,
    mode) group, as Eq. (6-b) gates the distance map.

    Examples
    --------
    >>> db = np.array([[0.0, 0.0], [5.0, 5.0]])
    >>> tab = {"image": np.array([7, 8]), "orientation_bin": np.array([0, 0]), "mode": np.array([0, 1])}
    >>> fx = np.array([[0.0, 0.1], [5.0, 5.0], [0.0, 3.0]])
    >>> mot = {"orientation_bin": np.array([0, 0, 0]), "mode": np.array([0, 0, 0])}
    >>> g = find_gateways(db, tab, fx, mot, np.array([10, 11, 12]), threshold=1.0)
    >>> g["image"].tolist(), g["frame"].tolist()
    ([7], [10])
    """
    a = np.asarray(db_features, np.float32)
    b = np.asarray(frame_features, np.float32)
    frames = np.asarray(frames, np.int64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"features must be (m, F) and (n, F) with the same F; got {a.shape} and {b.shape}")
    db_bin = np.asarray(db_table["orientation_bin"], np.int64)
    db_mode = np.asarray(db_table["mode"], np.int64)
    images = np.asarray(db_table["image"], np.int64)
    fr_bin = np.asarray(frame_rows_motion["orientation_bin"], np.int64)
    fr_mode = np.asarray(frame_rows_motion["mode"], np.int64)
    if not (len(db_bin) == len(db_mode) == len(images) == len(a)):
        raise ValueError(f"db_table has {len(images)} rows but db_features has {len(a)}")
    if not (len(fr_bin) == len(fr_mode) == len(frames) == len(b)):
        raise ValueError(f"frame_rows_motion/frames have {len(frames)} rows but frame_features has {len(b)}")

    # centred on the frames' mean, each group's rows as they are gathered: no centred copy of all frames
    centre = b.mean(axis=0) if len(b) else np.zeros(b.shape[1], np.float32)
    a = a - centre
    a2 = np.einsum("ij,ij->i", a, a)
    out_image, out_frame, out_dist = [], [], []
    for key in sorted(set(zip(db_bin.tolist(), db_mode.tolist()))):
        ia = np.flatnonzero((db_bin == key[0]) & (db_mode == key[1]))
        ib = np.flatnonzero((fr_bin == key[0]) & (fr_mode == key[1]) & (fr_bin >= 0))
        if len(ib) == 0:
            continue
        bg = b[ib]
        bg -= centre
        d2 = a2[ia, None] + np.einsum("ij,ij->i", bg, bg)[None, :] - 2.0 * (a[ia] @ bg.T)
        bg = None
        d = np.sqrt(np.maximum(d2, 0.0))
        if max_per_image and d.shape[1] > max_per_image:
            kth = np.partition(d, max_per_image - 1, axis=1)[:, max_per_image - 1:max_per_image]
            d = np.where(d <= kth, d, np.inf)
        r, c = np.nonzero(d <= threshold)
        out_image.append(images[ia[r]])
        out_frame.append(frames[ib[c]])
        out_dist.append(d[r, c].astype(np.float32))
    if not out_image:
        return {"image": np.zeros(0, np.int64), "frame": np.zeros(0, np.int64),
                "distance": np.zeros(0, np.float32)}
    image, frame, dist = (np.concatenate(v) for v in (out_image, out_frame, out_dist))
    order = np.lexsort((frame, dist, image))
    return {"image": image[order], "frame": frame[order], "distance": dist[order]}
