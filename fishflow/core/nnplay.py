"""Neural-network play mode: steer the "artificial fish" toward goals (paper sections 3, 5.2).

Each step is one output frame. The fish's per-frame speed and turn are played back from
"motion snippets": runs of the source fish's own consecutive valid frames, so its bouts,
glides and turn rates are the source's. Every few frames the player samples candidate
snippets (mirrored too: a left turn played as a right turn), simulates each a short
horizon ahead, and keeps one that steers toward the goal and stays in the legal area,
preferring to go on with the snippet it is playing. The heading is continuous; the
motion model (``fishflow.model``) still decides the fish's appearance: the snippet's
control over the model's interval ``delta`` gives the next state (motion area, swimming
mode), and the shown image is the synthetic-database image (``fishflow.synthdb``) of that
mode in the nearest orientation bin with the closest motion area, to be drawn rotated
from its own heading to the fish's. Pixel coordinates are x right, y down; angles are
degrees counter-clockwise as seen on screen (``fishflow.geometry``).
"""
from __future__ import annotations

import io
import math

import numpy as np

from fishflow.core.geometry import N_BINS, angle_diff, orientation_bin, screen_angle, unit_vector
from fishflow.core.model import check_weights, predict
from fishflow.core.nnroom import clear_frame, clear_move

GAIN = 0.5
_N_SHARES = 10  # bins of equal source share the player balances its frames over

__all__ = ["motion_snippets", "NNPlayer", "play", "goal_trials", "random_trials", "trajectory_png"]


def motion_snippets(motion, *, delta=1):
    """The source fish's per-frame steps, in runs of consecutive valid frames.

    Parameters
    ----------
    motion : dict of 1-D ndarray
        ``posture.motion`` (``frame, valid, x, y, heading_deg``) in row order. Rows ``r`` and
        ``r + 1`` make a step when both are valid with finite position and heading and their
        ``frame`` values differ by one, the steps ``fishflow.realism.source_steps`` measures
        (rows of different tracks in a library timeline never do); where the table has a
        ``run`` column, both rows must also be of one run.
    delta : int
        The motion model's interval (frames): each step also carries the control over the
        ``delta`` frames it begins.

    Returns
    -------
    dict of 1-D ndarray
        One entry per step; the steps of a run are contiguous and in frame order.
        ``row`` (motion row the step starts from), ``speed`` (px/frame), ``turn_deg``
        (signed heading change, deg/frame), ``left`` (steps from this one to the end of its
        run, >= 1), ``disp_delta`` and ``turn_delta`` (the control of Eq. 3 from the step's
        row over ``delta`` frames: chord length in px and signed heading change in deg;
        where the run ends sooner, its last frames' rate is carried on to ``delta``).

    Examples
    --------
    >>> m = dict(frame=np.array([0, 1, 2, 5, 6]), valid=np.ones(5, bool),
    ...          x=np.array([0., 3., 3., 0., 1.]), y=np.array([0., 4., 4., 0., 0.]),
    ...          heading_deg=np.array([0., 10., 30., 0., 350.]))
    >>> s = motion_snippets(m, delta=2)
    >>> s["row"].tolist(), s["speed"].tolist(), s["turn_deg"].tolist(), s["left"].tolist()
    ([0, 1, 3], [5.0, 0.0, 1.0], [10.0, 20.0, -10.0], [2, 1, 1])
    >>> s["disp_delta"].tolist(), s["turn_delta"].tolist()
    ([5.0, 0.0, 2.0], [30.0, 40.0, -20.0])
    """
    delta = int(delta)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    frame = np.asarray(motion["frame"], np.int64)
    x, y, h = (np.asarray(motion[k], float) for k in ("x", "y", "heading_deg"))
    ok = np.asarray(motion["valid"], bool) & np.isfinite(x) & np.isfinite(y) & np.isfinite(h)
    linked = ok[1:] & ok[:-1] & (np.diff(frame) == 1)
    if "run" in motion:
        linked &= np.diff(np.asarray(motion["run"], np.int64)) == 0
    rows = np.flatnonzero(linked)
    # step k goes on from step k - 1 when it starts on the row that one ended on
    new_run = np.r_[True, np.diff(rows) != 1] if len(rows) else np.zeros(0, bool)
    run = np.cumsum(new_run) - 1
    last = np.flatnonzero(np.r_[new_run[1:], True]) if len(rows) else np.zeros(0, np.int64)
    left = (last[run] - np.arange(len(rows)) + 1).astype(np.int64)
    span = np.minimum(delta, left)
    end, scale = rows + span, delta / np.maximum(span, 1)
    return {"row": rows.astype(np.int64),
            "speed": np.hypot(x[rows + 1] - x[rows], y[rows + 1] - y[rows]),
            "turn_deg": np.asarray(angle_diff(h[rows + 1], h[rows]), float),
            "left": left,
            "disp_delta": np.hypot(x[end] - x[rows], y[end] - y[rows]) * scale,
            "turn_delta": np.asarray(angle_diff(h[end], h[rows]), float) * scale}


def _as_state(s):
    """A state dict: position (pixels), heading (deg), model state, database image, and the
    snippet cursor (next step to play or -1, its mirror sign, frames since it was chosen)."""
    return {"x": float(s["x"]), "y": float(s["y"]), "heading_deg": float(s["heading_deg"]),
            "motion_area": float(s["motion_area"]), "mode": int(s["mode"]),
            "image": int(s.get("image", -1)), "snippet": int(s.get("snippet", -1)),
            "mirror": 1 if s.get("mirror", 1) >= 0 else -1, "age": int(s.get("age", 0)),
            "spin": int(np.sign(s.get("spin", 0)))}


class NNPlayer:
    """Step the fish toward a goal on the source's own motion, one output frame per step.

    Parameters
    ----------
    weights : mapping of ndarray
        Trained model (``fishflow.model.train``), inputs ``(motion_area, mode, displacement, turn_deg)``.
    db_table : dict of 1-D ndarray
        ``synth_db.table`` (``image, orientation_bin, mode, motion_area``).
    motion : dict of 1-D ndarray
        ``posture.motion`` of the source: the snippets (``motion_snippets``) are taken from
        its consecutive valid frames.
    legal : (x0, y0, x1, y1) or ndarray of shape (row, col), bool
        Legal area: a rectangle (x0 <= x < x1, y0 <= y < y1) or a mask.
    body_length : float
        Fish body length (pixels): the goal is reached within it, and the wall look-ahead
        reaches that far.
    delta : int
        The model's interval in frames.
    rng : numpy.random.Generator
        Draws the candidate snippets; the same seed plays the same frames.
    n_candidates : int
        Snippet starts drawn at each choice; each is tried as recorded and mirrored.
    horizon : int, optional
        Frames a candidate is simulated ahead (default ``2 * delta``).
    replan : int, optional
        Frames played before the snippet is weighed against new candidates (default
        ``delta``).
    tolerance_deg : float
        A candidate whose heading error at the horizon is within this steers well enough
        (see Notes).
    slack : float
        Fraction of the best candidate's gain on the heading error that one further off
        the goal may forgo and still steer well enough (see Notes).

    Notes
    -----
    Each frame plays the next step of the current snippet: the heading turns by the step's
    turn (times the mirror sign, -1 for a mirrored snippet) and the fish moves the step's
    speed along its new heading. So per-frame speed and turn are the source's own, in the
    order the source had them (a glide stays a glide, a bout a bout), and the heading takes
    any value, never a database bin. The snippet is chosen again when it ends, after
    ``replan`` frames, or when its move would leave the legal area: ``n_candidates`` random
    starts, each recorded and mirrored, plus the playing snippet, are simulated ``horizon``
    frames ahead. Candidates whose path stays legal longest win, then those whose end point
    has a legal look-ahead (``body_length`` ahead, or up to the goal if nearer). Of these,
    those steer well enough whose heading error at the horizon (against the direction of
    the goal now, as pure pursuit steers; none for a candidate passing within
    ``body_length``, or half the goal's distance if less, of it) is at most
    ``tolerance_deg``, or at most the smallest error plus ``slack`` times the gain of that
    best candidate on the present error: while the goal lies ahead the fish wanders as the
    source did, and while it lies aside the fish turns about as hard as the candidates
    can. The playing snippet goes on if it steers well enough, so snippets last. Otherwise
    the one taken is the one whose next ``replan`` steps the play has so far shown least:
    the player counts its frames in ten speed bins and ten |turn| bins, each holding a
    tenth of the source's steps, and takes the candidate whose steps fall in the most
    under-shown bins. Steering alone favours the steps that suit it (in the shared clip the
    straighter snippets are the slower ones, so a fish chasing goals would glide more than
    the source did); this keeps the played distributions on the source's. A move that would still leave the
    legal area is replaced by turning on the spot (with ``clear``: ``nnroom.clear_frame``), so a fish never leaves.

    Appearance: the model gets the state and the snippet's control over the next ``delta``
    frames (``disp_delta``, ``turn_delta``, turned by the mirror sign) and predicts the
    state after ``delta`` frames; each frame moves the motion area ``1/delta`` of the way
    there and takes the predicted (rounded) mode. The image is the database image of that
    mode (any mode if none) in the orientation bin nearest the heading with the closest
    motion area; the state's ``heading_deg`` stays exact, so the image is drawn rotated by
    the heading minus its own.
    """

    def __init__(self, weights, db_table, motion, *, legal, body_length, delta=1, rng,
                 n_candidates=8, horizon=None, replan=None, tolerance_deg=20.0, slack=0.25):
        check_weights(weights)
        self.weights = {k: np.asarray(v, np.float64) for k, v in weights.items()}
        self.delta = int(delta)
        self.steps = motion_snippets(motion, delta=self.delta)
        if len(self.steps["speed"]) == 0:
            raise ValueError("motion: no two consecutive valid frames to take the fish's motion from")
        if not body_length > 0:
            raise ValueError(f"body_length must be > 0, got {body_length}")
        self.body_length = float(body_length)
        self.rng = rng
        self.n_candidates = int(n_candidates)
        self.horizon = int(horizon) if horizon else 2 * self.delta
        self.replan = int(replan) if replan else self.delta
        self.tolerance = float(tolerance_deg)
        self.slack = float(slack)
        if self.n_candidates < 1 or self.horizon < 1 or self.replan < 1:
            raise ValueError(f"n_candidates, horizon and replan must be >= 1, got {self.n_candidates}, "
                             f"{self.horizon}, {self.replan}")
        left = self.steps["left"]
        self.starts = np.flatnonzero(left >= min(self.horizon, int(left.max())))
        self.mean_speed = float(self.steps["speed"].mean())
        # a sustained turn: how fast the source turned over the model's interval
        self.turn_rate = float(np.percentile(np.abs(self.steps["turn_delta"]), 95)) / self.delta
        q = np.linspace(0.0, 1.0, _N_SHARES + 1)[1:-1]
        self._edges = (np.quantile(self.steps["speed"], q),
                       np.quantile(np.abs(self.steps["turn_deg"]), q))
        self._speed_bin = np.searchsorted(self._edges[0], self.steps["speed"], side="right")
        self._turn_bin = np.searchsorted(self._edges[1], np.abs(self.steps["turn_deg"]), side="right")
        self._shown = np.zeros((2, _N_SHARES))  # frames played per speed bin and per |turn| bin
        self._set_legal(legal)
        self._index_db(db_table)

    def _set_legal(self, legal):
        legal = np.asarray(legal)
        if legal.ndim == 2:
            self.mask = legal.astype(bool)
            if not self.mask.any():
                raise ValueError("legal: the mask has no legal pixel")
        elif legal.shape == (4,):
            self.mask = None
            self.rect = tuple(float(v) for v in legal)
            x0, y0, x1, y1 = self.rect
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"legal: rectangle (x0, y0, x1, y1) is empty: {self.rect}")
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
        self._cells = {}

    def legal_points(self, x, y):
        """Whether each point (x, y) lies in the legal area (arrays of one shape)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        if self.mask is None:
            x0, y0, x1, y1 = self.rect
            return (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        r, c = np.round(y), np.round(x)
        inside = (r >= 0) & (r < self.mask.shape[0]) & (c >= 0) & (c < self.mask.shape[1])
        out = np.zeros(np.shape(x), bool)
        out[inside] = self.mask[r[inside].astype(np.int64), c[inside].astype(np.int64)]
        return out

    def is_legal(self, x, y):
        """Whether the point (x, y) lies in the legal area."""
        return bool(self.legal_points(x, y))

    def _cell(self, b, mode):
        """Areas and images of the nearest orientation bin to ``b`` holding images of ``mode``
        (of any mode if the database has none of it)."""
        if (b, mode) not in self._cells:
            keys = [k for k in self.db if k[1] == mode] or list(self.db)
            gap = lambda k: abs((k[0] - b + N_BINS // 2) % N_BINS - N_BINS // 2)  # noqa: E731
            near = min(gap(k) for k in keys)
            keys = sorted(k for k in keys if gap(k) == near)
            self._cells[(b, mode)] = (np.concatenate([self.db[k][0] for k in keys]),
                                      np.concatenate([self.db[k][1] for k in keys]))
        return self._cells[(b, mode)]

    def pick_image(self, heading_deg, mode, motion_area):
        """Database image of ``mode`` in the orientation bin nearest ``heading_deg`` closest in area."""
        areas, images = self._cell(int(orientation_bin(heading_deg)), int(mode))
        return int(images[np.argmin(np.abs(areas - motion_area))])

    def _choose(self, state, goal, going=None, clear=None):
        """``(step, mirror)`` of the snippet to play from ``state`` toward ``goal``; ``going`` is
        the playing snippet's, if it may go on (see the class notes); ``clear`` as for :meth:`step`."""
        st, H = self.steps, self.horizon
        ks = self.rng.choice(self.starts, size=self.n_candidates)
        k = np.concatenate([ks, ks])
        sign = np.repeat([1.0, -1.0], self.n_candidates)
        if going is not None:
            k, sign = np.r_[going[0], k], np.r_[float(going[1]), sign]
        j = np.arange(H)
        live = j < st["left"][k][:, None]
        idx = np.minimum(k[:, None] + j, len(st["speed"]) - 1)
        speed = np.where(live, st["speed"][idx], 0.0)
        heading = state["heading_deg"] + np.cumsum(np.where(live, st["turn_deg"][idx], 0.0)
                                                   * sign[:, None], axis=1)
        u = unit_vector(heading)
        px = state["x"] + np.cumsum(speed * u[..., 0], axis=1)
        py = state["y"] + np.cumsum(speed * u[..., 1], axis=1)
        inside = self.legal_points(px, py)
        if clear is not None:
            inside &= clear(px, py, heading, j + 1, keep=1.0)
        inside |= ~live
        legal_for = np.where(inside.all(axis=1), H, np.argmin(inside, axis=1))
        gx, gy = float(goal[0]), float(goal[1])
        aim = float(screen_angle(gx - state["x"], gy - state["y"]))
        # a pursuit point may lie nearer than a body length: reaching it means heading at it
        reach = min(self.body_length, 0.5 * math.hypot(gx - state["x"], gy - state["y"]))
        to_goal = np.hypot(gx - px, gy - py)
        reaches = ((to_goal <= reach) & live & (j < legal_for[:, None])).any(axis=1)
        c = np.arange(len(k))
        end = live.sum(axis=1) - 1
        ex, ey, eh = px[c, end], py[c, end], heading[c, end]
        error = np.where(reaches, 0.0, np.abs(angle_diff(aim, eh)))
        probe = np.minimum(self.body_length, to_goal[c, end])
        ahead = self.legal_points(ex + probe * u[c, end, 0], ey + probe * u[c, end, 1])
        rank = 2 * legal_for + ahead
        best = rank == rank.max()
        now = abs(float(angle_diff(aim, state["heading_deg"])))
        least = error[best].min()
        good = best & (error <= max(self.tolerance, least + self.slack * max(now - least, 0.0)))
        if going is not None and good[0]:
            return going
        cand = self.rng.permutation(np.flatnonzero(good))  # ties go to a random one
        shown = self._shown.sum(axis=1, keepdims=True)
        excess = self._shown / np.maximum(shown, 1) - np.where(shown > 0, 1.0 / _N_SHARES, 0.0)
        near = live[cand, :self.replan]
        steps = idx[cand, :self.replan]
        cost = ((excess[0][self._speed_bin[steps]] + excess[1][self._turn_bin[steps]]) * near).sum(axis=1)
        pick = cand[np.argmin(cost / np.maximum(near.sum(axis=1), 1))]
        return int(k[pick]), int(sign[pick])

    def step(self, state, goal, clear=None):
        """Advance one output frame toward ``goal`` (x, y).

        ``state`` is a mapping with ``x, y, heading_deg, motion_area, mode`` (``image`` and the snippet cursor
        ``snippet, mirror, age`` optional: without them a new snippet is chosen); returns a new dict with all these
        keys. ``clear(x, y, heading, frames, image=None, keep=0.0)`` (arrays that broadcast; ``frames`` from now;
        ``image``: database images shown, default the one shown now; ``keep``: the share of the tank's margin
        kept, 1 choosing a snippet, 0 only not touching) says where the fish keeps clear of a tank's other fish:
        snippets are chosen as for the legal area, a next frame not clear is replaced (``nnroom.clear_frame``)."""
        s = _as_state(state)
        st = self.steps
        k, sign, age = s["snippet"], s["mirror"], s["age"]
        if not 0 <= k < len(st["speed"]):
            (k, sign), age = self._choose(s, goal, clear=clear), 0
        elif age >= self.replan or (clear is not None and not clear_move(st, s, k, sign, clear)):
            (k, sign), age = self._choose(s, goal, going=(k, sign), clear=clear), 0
        heading = float(np.mod(s["heading_deg"] + sign * st["turn_deg"][k], 360.0))
        ux, uy = unit_vector(heading)
        x, y, nxt = s["x"] + st["speed"][k] * ux, s["y"] + st["speed"][k] * uy, k + 1 if st["left"][k] > 1 else -1
        legal, spin = self.is_legal(x, y), 0
        pred = predict(self.weights, np.array([s["motion_area"], s["mode"], st["disp_delta"][k],
                                               sign * st["turn_delta"][k]]))
        area = s["motion_area"] + (pred[0] - s["motion_area"]) / self.delta
        mode = int(np.clip(np.round(pred[1]), -1, 1))
        image = self.pick_image(heading, mode, area)
        if clear is not None and s["image"] >= 0 and not (legal and bool(clear(x, y, heading, 1, image=image, keep=1.0))):
            (x, y, heading, area, mode, image), spin = clear_frame(self, s, (x, y, heading, area, mode, image), legal, clear, goal)
            nxt = -1 if (x, y) == (s["x"], s["y"]) else nxt
        elif not legal:  # it turns on the spot as the snippet turns
            x, y, nxt = s["x"], s["y"], -1
        self._shown[0, np.searchsorted(self._edges[0], math.hypot(x - s["x"], y - s["y"]), side="right")] += 1
        self._shown[1, np.searchsorted(self._edges[1], abs(angle_diff(heading, s["heading_deg"])), side="right")] += 1
        return {"x": float(x), "y": float(y), "heading_deg": heading, "motion_area": float(area),
                "mode": mode, "image": image, "snippet": int(nxt), "mirror": int(sign), "age": age + 1, "spin": spin}


def play(weights, db_table, start, goals, *, motion, legal, body_length, delta=1, seed=0,
         budget_factor=3.0):
    """Chase ``goals`` in turn in neural-network play mode (the paper's Fig. 11).

    Parameters
    ----------
    weights, db_table, motion, legal, body_length, delta
        As for ``NNPlayer``.
    start : mapping
        ``x, y, heading_deg, motion_area, mode``.
    goals : ndarray of shape (g, 2)
        Goal points (x, y); a goal is reached within one body length.
    seed : int
        Seed of the snippet draws.
    budget_factor : float
        Frames allowed per goal: ``budget_factor * (distance / mean speed + frames to turn
        about)`` (the source's mean speed per frame, and its 95th-percentile turn over delta
        frames); when spent the fish moves on to the next goal.

    Returns
    -------
    dict of 1-D ndarray
        One row per output frame: ``frame, image, x, y, heading_deg, mode, motion_area,
        goal`` (index into goals).
    """
    player = NNPlayer(weights, db_table, motion, legal=legal, body_length=body_length,
                      delta=delta, rng=np.random.default_rng(seed))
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
    speed = max(player.mean_speed, 1e-6)
    turn_frames = 180.0 / max(player.turn_rate, 1e-6)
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


def goal_trials(weights, db_table, starts, goals, *, motion, legal, body_length, delta=1, seed=0,
                budget_factor=3.0):
    """Independent chases, start i -> goal i, each from a fresh state, scored.

    Parameters
    ----------
    weights, db_table, motion, legal, body_length, delta, seed, budget_factor
        As for ``play``; trial i draws its snippets with seed ``seed + i``.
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
    player = NNPlayer(weights, db_table, motion, legal=legal, body_length=body_length,
                      delta=delta, rng=np.random.default_rng(seed))
    speed = max(player.mean_speed, 1e-6)
    cols = {k: [] for k in ("distance", "frames", "budget", "reached", "final_distance",
                            "outside", "frames_per_straight")}
    for i, (start, goal) in enumerate(zip(starts, goals)):
        tab = play(weights, db_table, start, goal[None], motion=motion, legal=legal,
                   body_length=body_length, delta=delta, seed=seed + i,
                   budget_factor=budget_factor)
        dist = math.hypot(goal[0] - start["x"], goal[1] - start["y"])
        end = (tab["x"][-1], tab["y"][-1]) if len(tab["x"]) else (start["x"], start["y"])
        final = math.hypot(goal[0] - end[0], goal[1] - end[1])
        outside = int((~player.legal_points(tab["x"], tab["y"])).sum())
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
