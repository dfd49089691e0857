"""Goals and the legal area of the play modes (pure functions)."""
from __future__ import annotations

import numpy as np

__all__ = ["legal_area", "make_goals", "motion_limits"]


def legal_area(width, height, *, roi=None, legal=None, margin=0.0):
    """The rectangle (x0, y0, x1, y1) the fish must stay in: ``legal``, else the ROI or frame minus
    ``margin`` px."""
    if legal is not None:
        x0, y0, x1, y1 = (float(v) for v in legal)
    else:
        x0, y0, x1, y1 = (0.0, 0.0, float(width), float(height)) if roi is None else (float(v) for v in roi)
        x0, y0, x1, y1 = x0 + margin, y0 + margin, x1 - margin, y1 - margin
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"the legal area {(x0, y0, x1, y1)} is empty")
    return (x0, y0, x1, y1)


def make_goals(legal, *, goals=None, random_goals=0, seed=0):
    """Goal points (g, 2): random ones, the given ones, or the scenario A-B-C spread over the area."""
    x0, y0, x1, y1 = legal
    if random_goals:
        rng = np.random.default_rng(seed)
        return np.column_stack([rng.uniform(x0, x1, random_goals), rng.uniform(y0, y1, random_goals)])
    if goals is not None:
        return np.asarray(goals, float).reshape(-1, 2)
    w, h = x1 - x0, y1 - y0
    return np.array([[x0 + 0.15 * w, y0 + 0.2 * h], [x0 + 0.85 * w, y0 + 0.45 * h],
                     [x0 + 0.3 * w, y0 + 0.85 * h]])


def motion_limits(motion):
    """Body length (median), speeds over delta, and the 95th-percentile turn over delta, from valid frames."""
    v = np.asarray(motion["valid"], bool)
    length = float(np.nanmedian(np.asarray(motion["length"], float)[v]))
    disp = np.asarray(motion["displacement"], float)
    speeds = disp[np.isfinite(disp)]
    turn = np.abs(np.asarray(motion["turn_deg"], float))
    turn = turn[np.isfinite(turn)]
    return length, speeds, float(np.percentile(turn, 95)) if turn.size else 30.0
