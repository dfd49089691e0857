"""Neural-network play mode: steer the "artificial fish" toward goals (paper sections 3, 5.2).

Each step is one output frame. The player chooses a control (displacement and turn over
the model's interval ``delta``) that turns the fish toward its goal within the turning
rates seen in the video, asks the motion model (``fishflow.model``) for the resulting
state, and shows the synthetic-database image (``fishflow.synthdb``) of that orientation
and swimming mode with the closest motion area. Pixel coordinates are x right, y down;
angles are degrees counter-clockwise as seen on screen (``fishflow.geometry``).
"""
from __future__ import annotations

import io
import math

import numpy as np

from fishflow.geometry import angle_diff, orientation_bin, screen_angle, unit_vector
from fishflow.model import check_weights, predict

__all__ = ["NNPlayer", "play", "goal_trials", "random_trials", "trajectory_png"]


def _as_state(s):
    """A state dict: position (pixels), heading (deg), model state and database image."""
    return {"x": float(s["x"]), "y": float(s["y"]), "heading_deg": float(s["heading_deg"]),
            "motion_area": float(s["motion_area"]), "mode": int(s["mode"]),
            "image": int(s.get("image", -1))}


class NNPlayer:
    """Step the trained motion model toward a goal, one output frame per step.

    Parameters
    ----------
    weights : mapping of ndarray
        Trained model (``fishflow.model.train``), inputs
        ``(motion_area, mode, displacement, turn_deg)``.
    db_table : dict of 1-D ndarray
        ``synth_db.table`` (``image, orientation_bin, mode, motion_area``).
    speeds : ndarray of float
        Displacements over ``delta`` frames seen in the video (pixels), e.g. the
        displacement column of ``make_samples``; one is drawn per step.
    turn_limit_deg : float
        Largest turn over ``delta`` frames seen in the video (degrees).
    legal : (x0, y0, x1, y1) or ndarray of shape (row, col), bool
        Legal area: a rectangle (x0 <= x < x1, y0 <= y < y1) or a mask.
    body_length : float
        Fish body length (pixels): the wall look-ahead distance.
    delta : int
        The model's interval in frames; per-frame motion is the control divided by delta.
    rng : numpy.random.Generator

    Notes
    -----
    Steering: candidate turns span ``[-turn_limit_deg, turn_limit_deg]``; the fish takes
    the one closest to the goal direction whose look-ahead point (one body length ahead,
    or the goal if nearer) is legal, and the slowest speed seen while it must turn harder
    than the limit. If no look-ahead point is legal it turns at the limit toward the
    centre of the legal area. A move that would leave the legal area is replaced by
    turning on the spot, so a fish that starts inside never leaves.

    The model predicts the state after ``delta`` frames; each frame moves the motion area
    ``1/delta`` of the way to that prediction and takes the predicted (rounded) mode.
    """

    def __init__(self, weights, db_table, *, speeds, turn_limit_deg, legal, body_length,
                 delta=1, rng, n_candidates=13):
        check_weights(weights)
        self.weights = {k: np.asarray(v, np.float64) for k, v in weights.items()}
        self.speeds = np.asarray(speeds, float)
        self.speeds = self.speeds[np.isfinite(self.speeds) & (self.speeds >= 0)]
        if len(self.speeds) == 0:
            raise ValueError("speeds: need at least one finite, non-negative displacement")
        if not turn_limit_deg > 0:
            raise ValueError(f"turn_limit_deg must be > 0, got {turn_limit_deg}")
        self.turn_limit = float(turn_limit_deg)
        self.body_length = float(body_length)
        self.delta = int(delta)
        self.rng = rng
        self.candidates = np.linspace(-self.turn_limit, self.turn_limit, n_candidates)
        self._set_legal(legal)
        self._index_db(db_table)

    def _set_legal(self, legal):
        legal = np.asarray(legal)
        if legal.ndim == 2:
            self.mask = legal.astype(bool)
            rows, cols = np.nonzero(self.mask)
            if len(rows) == 0:
                raise ValueError("legal: the mask has no legal pixel")
            self.centre = (cols.mean(), rows.mean())
        elif legal.shape == (4,):
            self.mask = None
            self.rect = tuple(float(v) for v in legal)
            x0, y0, x1, y1 = self.rect
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"legal: rectangle (x0, y0, x1, y1) is empty: {self.rect}")
            self.centre = ((x0 + x1) / 2, (y0 + y1) / 2)
        else:
            raise ValueError(f"legal: expected (x0, y0, x1, y1) or a 2-D bool mask, got shape "
                             f"{legal.shape}")

    def _index_db(self, db):
        self.db = {}
        bins = np.asarray(db["orientation_bin"])
        modes = np.asarray(db["mode"])
        for key in set(zip(bins.tolist(), modes.tolist())):
            rows = np.flatnonzero((bins == key[0]) & (modes == key[1]))
            self.db[key] = (np.asarray(db["motion_area"], float)[rows],
                            np.asarray(db["image"])[rows])
        if not self.db:
            raise ValueError("db_table is empty: no image to show")

    def is_legal(self, x, y):
        """Whether the point (x, y) lies in the legal area."""
        if self.mask is None:
            x0, y0, x1, y1 = self.rect
            return x0 <= x < x1 and y0 <= y < y1
        r, c = int(round(y)), int(round(x))
        return 0 <= r < self.mask.shape[0] and 0 <= c < self.mask.shape[1] and bool(self.mask[r, c])

    def pick_image(self, heading_deg, mode, motion_area):
        """Database image of this orientation bin and mode (any mode if none) closest in area."""
        b = int(orientation_bin(heading_deg))
        keys = [(b, mode)] if (b, mode) in self.db else [k for k in self.db if k[0] == b]
        if not keys:
            raise ValueError(f"db_table has no image in orientation bin {b}")
        areas = np.concatenate([self.db[k][0] for k in keys])
        images = np.concatenate([self.db[k][1] for k in keys])
        return int(images[np.argmin(np.abs(areas - motion_area))])

    def control(self, state, goal):
        """Control ``(displacement, turn_deg)`` over delta frames toward ``goal`` (x, y)."""
        x, y, heading = state["x"], state["y"], state["heading_deg"]
        gx, gy = float(goal[0]), float(goal[1])
        dist = math.hypot(gx - x, gy - y)
        desired = float(angle_diff(screen_angle(gx - x, gy - y), heading))
        turns = np.append(self.candidates, np.clip(desired, -self.turn_limit, self.turn_limit))
        probe = min(self.body_length, dist)
        ok = []
        for turn in turns:
            ux, uy = unit_vector(heading + turn / self.delta)
            ok.append(self.is_legal(x + probe * ux, y + probe * uy))
        ok = np.array(ok)
        disp = float(self.rng.choice(self.speeds))
        if ok.any():
            turn = turns[ok][np.argmin(np.abs(turns[ok] - desired))]
            hard = abs(desired) > self.turn_limit
        else:
            cx, cy = self.centre
            to_centre = angle_diff(screen_angle(cx - x, cy - y), heading)
            turn = math.copysign(self.turn_limit, to_centre)
            hard = True
        if hard:
            disp = float(self.speeds.min())
        return min(disp, dist * self.delta), float(turn)

    def step(self, state, goal):
        """Advance one output frame toward ``goal`` (x, y).

        ``state`` is a mapping with ``x, y, heading_deg, motion_area, mode`` (``image``
        optional); returns a new dict with the same keys and ``image``.
        """
        state = _as_state(state)
        disp, turn = self.control(state, goal)
        nxt = predict(self.weights, np.array([state["motion_area"], state["mode"], disp, turn]))
        heading = float(np.mod(state["heading_deg"] + turn / self.delta, 360.0))
        ux, uy = unit_vector(heading)
        x, y = state["x"] + disp / self.delta * ux, state["y"] + disp / self.delta * uy
        if not self.is_legal(x, y):
            x, y = state["x"], state["y"]
        area = state["motion_area"] + (nxt[0] - state["motion_area"]) / self.delta
        mode = int(np.clip(np.round(nxt[1]), -1, 1))
        return {"x": float(x), "y": float(y), "heading_deg": heading, "motion_area": float(area),
                "mode": mode, "image": self.pick_image(heading, mode, area)}


def play(weights, db_table, start, goals, *, speeds, turn_limit_deg, legal, body_length,
         delta=1, seed=0, budget_factor=3.0):
    """Chase ``goals`` in turn in neural-network play mode (the paper's Fig. 11).

    Parameters
    ----------
    weights, db_table, speeds, turn_limit_deg, legal, body_length, delta
        As for ``NNPlayer``.
    start : mapping
        ``x, y, heading_deg, motion_area, mode``.
    goals : ndarray of shape (g, 2)
        Goal points (x, y); a goal is reached within one body length.
    seed : int
        Seed of the speed draws.
    budget_factor : float
        Frames allowed per goal: ``budget_factor * (distance / mean speed + frames to turn
        about)``; when spent the fish moves on to the next goal.

    Returns
    -------
    dict of 1-D ndarray
        One row per output frame: ``frame, image, x, y, heading_deg, mode, motion_area,
        goal`` (index into goals).
    """
    player = NNPlayer(weights, db_table, speeds=speeds, turn_limit_deg=turn_limit_deg,
                      legal=legal, body_length=body_length, delta=delta,
                      rng=np.random.default_rng(seed))
    state = _as_state(start)
    rows = []
    for g, goal in enumerate(np.asarray(goals, float).reshape(-1, 2)):
        dist = math.hypot(goal[0] - state["x"], goal[1] - state["y"])
        for _ in range(_budget(player, dist, budget_factor)):
            if math.hypot(goal[0] - state["x"], goal[1] - state["y"]) <= body_length:
                break
            state = player.step(state, goal)
            rows.append((state["image"], state["x"], state["y"], state["heading_deg"],
                         state["mode"], state["motion_area"], g))
    cols = list(zip(*rows)) if rows else [()] * 7
    return {"frame": np.arange(len(rows), dtype=np.int64),
            "image": np.asarray(cols[0], np.int64),
            "x": np.asarray(cols[1], float), "y": np.asarray(cols[2], float),
            "heading_deg": np.asarray(cols[3], float),
            "mode": np.asarray(cols[4], np.int64),
            "motion_area": np.asarray(cols[5], float),
            "goal": np.asarray(cols[6], np.int64)}


def _budget(player, dist, budget_factor):
    """Frames allowed for a goal ``dist`` px away: distance at the mean speed plus a half turn."""
    speed = max(float(player.speeds.mean()) / player.delta, 1e-6)
    turn_frames = 180.0 / (player.turn_limit / player.delta)
    return math.ceil(budget_factor * (dist / speed + turn_frames))


def random_trials(motion, legal, n, *, seed):
    """``n`` random (start, goal) pairs in a legal rectangle, for ``goal_trials``.

    Parameters
    ----------
    motion : dict of 1-D ndarray
        ``posture.motion`` table; each start takes ``motion_area`` and ``mode`` of a random
        valid frame with a finite motion area.
    legal : (x0, y0, x1, y1)
    n : int
    seed : int

    Returns
    -------
    starts : list of dict
        ``x, y`` uniform in the rectangle, ``heading_deg`` uniform in [0, 360),
        ``motion_area, mode``.
    goals : ndarray of shape (n, 2)
        Uniform in the rectangle.
    """
    x0, y0, x1, y1 = (float(v) for v in legal)
    area = np.asarray(motion["motion_area"], float)
    rows = np.flatnonzero(np.asarray(motion["valid"], bool) & np.isfinite(area))
    if len(rows) == 0:
        raise ValueError("motion: no valid frame with a finite motion area to start from")
    rng = np.random.default_rng(seed)
    pos = rng.uniform((x0, y0), (x1, y1), size=(n, 2))
    goals = rng.uniform((x0, y0), (x1, y1), size=(n, 2))
    heading = rng.uniform(0.0, 360.0, n)
    pick = rng.choice(rows, n)
    starts = [{"x": float(p[0]), "y": float(p[1]), "heading_deg": float(h),
               "motion_area": float(area[r]), "mode": int(motion["mode"][r])}
              for p, h, r in zip(pos, heading, pick)]
    return starts, goals


def goal_trials(weights, db_table, starts, goals, *, speeds, turn_limit_deg, legal, body_length,
                delta=1, seed=0, budget_factor=3.0):
    """Independent chases, start i -> goal i, each from a fresh state, scored.

    Parameters
    ----------
    weights, db_table, speeds, turn_limit_deg, legal, body_length, delta, seed, budget_factor
        As for ``play``; trial i draws its speeds with seed ``seed + i``.
    starts : sequence of mapping
        Start states (``x, y, heading_deg, motion_area, mode``), one per trial.
    goals : ndarray of shape (n, 2)
        Goal (x, y) of each trial.

    Returns
    -------
    dict of 1-D ndarray
        One row per trial: ``trial``, ``distance`` (start to goal, px), ``frames`` played,
        ``budget`` (frames allowed, as in ``play``), ``reached`` (bool: the last position,
        or the start if no frame was played, lies within ``body_length`` of the goal),
        ``final_distance`` (px), ``outside`` (played frames outside the legal area),
        ``frames_per_straight`` (frames over distance / mean speed per frame).
    """
    goals = np.asarray(goals, float).reshape(-1, 2)
    if len(starts) != len(goals):
        raise ValueError(f"{len(starts)} starts but {len(goals)} goals: one goal per start")
    player = NNPlayer(weights, db_table, speeds=speeds, turn_limit_deg=turn_limit_deg,
                      legal=legal, body_length=body_length, delta=delta,
                      rng=np.random.default_rng(seed))
    speed = max(float(player.speeds.mean()) / player.delta, 1e-6)
    cols = {k: [] for k in ("distance", "frames", "budget", "reached", "final_distance",
                            "outside", "frames_per_straight")}
    for i, (start, goal) in enumerate(zip(starts, goals)):
        tab = play(weights, db_table, start, goal[None], speeds=speeds,
                   turn_limit_deg=turn_limit_deg, legal=legal, body_length=body_length,
                   delta=delta, seed=seed + i, budget_factor=budget_factor)
        dist = math.hypot(goal[0] - start["x"], goal[1] - start["y"])
        end = (tab["x"][-1], tab["y"][-1]) if len(tab["x"]) else (start["x"], start["y"])
        final = math.hypot(goal[0] - end[0], goal[1] - end[1])
        outside = sum(not player.is_legal(x, y) for x, y in zip(tab["x"], tab["y"]))
        for k, v in zip(cols, (dist, len(tab["x"]), _budget(player, dist, budget_factor),
                               final <= body_length, final, outside,
                               len(tab["x"]) / max(dist / speed, 1e-9))):
            cols[k].append(v)
    out = {"trial": np.arange(len(goals), dtype=np.int64)}
    for k, v in cols.items():
        dtype = bool if k == "reached" else (np.int64 if k in ("frames", "budget", "outside")
                                             else float)
        out[k] = np.asarray(v, dtype)
    return out


def trajectory_png(play_table, goals, legal):
    """PNG bytes of the played path, the goals (A, B, C, ...) and the legal area."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(6, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    legal = np.asarray(legal)
    if legal.ndim == 2:
        ax.contour(legal.astype(float), levels=[0.5], colors="0.4")
        ax.set_xlim(0, legal.shape[1])
        ax.set_ylim(legal.shape[0], 0)
    else:
        x0, y0, x1, y1 = legal.astype(float)
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.4"))
        pad = 0.05 * max(x1 - x0, y1 - y0)
        ax.set_xlim(x0 - pad, x1 + pad)
        ax.set_ylim(y1 + pad, y0 - pad)  # y down, as on screen
    goals = np.asarray(goals, float).reshape(-1, 2)
    for g in range(len(goals)):
        sel = play_table["goal"] == g
        ax.plot(play_table["x"][sel], play_table["y"][sel], lw=1.2)
        ax.plot(*goals[g], "k*", ms=10)
        ax.annotate(chr(ord("A") + g % 26), goals[g], xytext=(4, 4), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_title("Neural-network play: fish chasing goals")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
