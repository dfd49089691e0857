"""Synthetic fish image database (paper section 3.3).

Source sprites of the fish swimming straight, turning left and turning right are rotated
into every one of the 24 orientation bins, so the neural-network player always has an
image for the orientation and swimming mode it needs. Sprites are RGBA (S, S, 4) with the
fish centroid on the centre pixel (S//2, S//2); angles are degrees counter-clockwise as
seen on screen (``fishflow.geometry``).
"""
from __future__ import annotations

import io

import cv2
import numpy as np

from fishflow.core.geometry import BIN_WIDTH, N_BINS, angle_diff

__all__ = ["select_sources", "rotate_sprite", "build_db", "contact_sheet_png", "MODES"]

MODES = (1, 0, -1)  # turning left, straight, turning right


def _usable(motion):
    return (np.asarray(motion["valid"], bool)
            & np.isfinite(np.asarray(motion["motion_area"], float))
            & np.isfinite(np.asarray(motion["heading_deg"], float)))


def _spread(rows, area, k):
    """``k`` of ``rows`` spread over the range of ``area`` (nearest to evenly spaced quantiles)."""
    order = rows[np.argsort(area[rows], kind="stable")]
    if len(order) <= k:
        return order
    pos = np.round((np.arange(k) + 0.5) / k * len(order) - 0.5).astype(np.int64)
    return order[np.unique(pos)]


def select_sources(motion, *, per_cell=4):
    """Source frames for the database: for each swimming mode, frames over its motion-area range.

    Parameters
    ----------
    motion : dict of 1-D ndarray
        ``posture.motion`` table (``frame, valid, heading_deg, motion_area, mode``).
    per_cell : int
        Frames per mode, taken at the ``(k + 0.5) / per_cell`` quantiles of that mode's
        motion area.

    Returns
    -------
    ndarray of int64
        Sorted frame numbers (``motion['frame']``) of valid frames.
    """
    usable = _usable(motion)
    mode = np.asarray(motion["mode"])
    area = np.asarray(motion["motion_area"], float)
    picked = [_spread(np.flatnonzero(usable & (mode == m)), area, per_cell) for m in MODES]
    rows = np.concatenate(picked).astype(np.int64)
    return np.sort(np.asarray(motion["frame"], np.int64)[rows])


def rotate_sprite(rgba, angle_deg):
    """Rotate an RGBA sprite about its centre pixel, counter-clockwise on screen for angle > 0.

    Parameters
    ----------
    rgba : ndarray of shape (S, S, 4), uint8
    angle_deg : float

    Returns
    -------
    ndarray of shape (S, S, 4), uint8

    Notes
    -----
    Colour is rotated premultiplied by alpha and divided back afterwards, so the
    transparent surround does not darken the fish's edge.
    """
    rgba = np.asarray(rgba)
    s_row, s_col = rgba.shape[:2]
    centre = (float(s_col // 2), float(s_row // 2))
    # cv2: positive angle is counter-clockwise with the origin at the top-left (as on screen).
    M = cv2.getRotationMatrix2D(centre, float(angle_deg), 1.0)
    alpha = rgba[..., 3:4].astype(np.float32) / 255.0
    premult = np.concatenate([rgba[..., :3].astype(np.float32) * alpha, alpha * 255.0], axis=2)
    out = cv2.warpAffine(premult, M, (s_col, s_row), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    a = out[..., 3:4]
    colour = np.where(a > 0, out[..., :3] * 255.0 / np.maximum(a, 1e-6), 0.0)
    return np.clip(np.round(np.concatenate([colour, a], axis=2)), 0, 255).astype(np.uint8)


def build_db(rgba, motion, frames, *, min_per_cell=1):
    """Rotate each source sprite into all 24 orientation bins.

    Parameters
    ----------
    rgba : ndarray of shape (t, S, S, 4), uint8
        ``sprites.rgba``, row i belonging to motion row i.
    motion : dict of 1-D ndarray
        ``posture.motion`` table.
    frames : ndarray of int
        Source frame numbers (``select_sources``); invalid ones are ignored.
    min_per_cell : int
        Every (orientation bin, mode) cell of a mode the video shows gets at least this
        many images: a mode with too few selected sources is topped up with more of its
        frames, and if the video has fewer such frames the sources are reused at angles
        spread inside the bin.

    Returns
    -------
    db_rgba : ndarray of shape (m, S, S, 4), uint8
    table : dict of 1-D ndarray
        ``image`` (row of db_rgba), ``orientation_bin``, ``mode``, ``motion_area``,
        ``source_frame``, ``rotation_deg`` (applied, counter-clockwise), ``heading_deg``
        (of the rotated image: the bin centre, or inside the bin for reused sources).
    """
    frame = np.asarray(motion["frame"], np.int64)
    usable = _usable(motion)
    mode = np.asarray(motion["mode"])
    area = np.asarray(motion["motion_area"], float)
    heading = np.asarray(motion["heading_deg"], float)
    chosen = np.isin(frame, np.asarray(frames, np.int64)) & usable

    jobs = []  # (row, heading offset inside the bin)
    for m in MODES:
        of_mode = usable & (mode == m)
        rows = np.flatnonzero(chosen & of_mode)
        if len(rows) < min_per_cell:
            extra = _spread(np.flatnonzero(of_mode & ~chosen), area, min_per_cell - len(rows))
            rows = np.concatenate([rows, extra])
        if len(rows) == 0:
            continue
        reps = -(-min_per_cell // len(rows))  # ceil
        offsets = (np.arange(reps) - (reps - 1) / 2) * (BIN_WIDTH / reps)
        jobs += [(r, off) for off in offsets for r in rows][:max(min_per_cell, len(rows))]

    images, cols = [], {k: [] for k in ("orientation_bin", "mode", "motion_area",
                                        "source_frame", "rotation_deg", "heading_deg")}
    for r, off in jobs:
        for b in range(N_BINS):
            target = np.mod(b * BIN_WIDTH + off, 360.0)
            rot = float(angle_diff(target, heading[r]))
            images.append(rotate_sprite(rgba[r], rot))
            for k, v in zip(cols, (b, int(mode[r]), area[r], frame[r], rot, target)):
                cols[k].append(v)
    S = rgba.shape[1:]
    db = np.stack(images) if images else np.zeros((0, *S), np.uint8)
    table = {"image": np.arange(len(images), dtype=np.int64),
             "orientation_bin": np.asarray(cols["orientation_bin"], np.int64),
             "mode": np.asarray(cols["mode"], np.int64),
             "motion_area": np.asarray(cols["motion_area"], np.float64),
             "source_frame": np.asarray(cols["source_frame"], np.int64),
             "rotation_deg": np.asarray(cols["rotation_deg"], np.float64),
             "heading_deg": np.asarray(cols["heading_deg"], np.float64)}
    return db, table


def contact_sheet_png(db_rgba, table, *, per_row=12):
    """PNG bytes: the median-area image of each swimming mode and orientation bin, one band of
    ``per_row`` bins per row (the 24 bins in one row would be too wide to read at page size), a row per
    mode in each band, each band headed by its headings in degrees.

    Sprites are taken as BGR + alpha (OpenCV order) and composited over light grey; a missing cell stays
    grey.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    modes = [m for m in MODES if np.any(table["mode"] == m)] or [0]
    S = db_rgba.shape[1]
    bands = -(-N_BINS // per_row)
    rows = bands * len(modes)
    sheet = np.full((rows * S, per_row * S, 3), 0.85)
    for i, m in enumerate(modes):
        for b in range(N_BINS):
            sel = np.flatnonzero((table["mode"] == m) & (table["orientation_bin"] == b))
            if len(sel) == 0:
                continue
            r = sel[np.argsort(table["motion_area"][sel], kind="stable")[len(sel) // 2]]
            img = db_rgba[table["image"][r]].astype(float) / 255.0
            a = img[..., 3:4]
            row, col = (b // per_row) * len(modes) + i, b % per_row
            cell = sheet[row * S:(row + 1) * S, col * S:(col + 1) * S]
            cell[:] = img[..., 2::-1] * a + cell * (1 - a)
    fig = Figure(figsize=(7, 0.5 * rows + 1.1), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(sheet, interpolation="nearest")
    names = {1: "turning left", 0: "straight", -1: "turning right"}
    ax.set_yticks((np.arange(rows) + 0.5) * S, [names[modes[r % len(modes)]] for r in range(rows)], fontsize=10)
    ax.set_xticks([])
    for k in range(bands):  # each band's headings, so the sheet reads without counting columns
        for c in range(min(per_row, N_BINS - k * per_row)):
            ax.text((c + 0.5) * S, k * len(modes) * S + 1, f"{(k * per_row + c) * 360 // N_BINS}°", ha="center",
                    va="top", fontsize=8, color="#222")
    for k in range(1, bands):
        ax.axhline(k * len(modes) * S - 0.5, color="white", lw=3)
    ax.set_title("Synthetic fish database: one image per mode and heading", fontsize=12)
    ax.set_xlabel("heading (orientation bin x 15°, counter-clockwise from +x)", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", pad_inches=0.05)
    return buf.getvalue()
