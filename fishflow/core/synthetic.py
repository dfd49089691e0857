"""A procedurally drawn fish in a tank, seen from above, with exact ground truth.

The synthetic source is what every later stage is tested against. :func:`simulate` runs a
cheap kinematic model of one fish (burst-and-coast speed, alternating straight and turning
phases, wall avoidance by turning, a travelling body wave); :func:`render` draws frames and
masks for any frame range, deterministically per frame index; :func:`truth_table` gives the
per-frame ground truth of ``source.truth`` (see ``docs/design.md``).

Conventions are those of :mod:`fishflow.geometry`: pixel coordinates x right, y down,
origin top-left; angles in degrees, counter-clockwise as seen on screen, 0 = +x. Arrays of
frames are (t, row, col, 3) BGR uint8.

Notes
-----
Body model. The midline is an inextensible curve of length ``fish_length`` sampled at
``N_NODES`` nodes from the snout (arc length s = 0) to the end of the caudal peduncle
(s = L). Its forward tangent angle is

    theta(s) = phi + bend * (s0 - s) / L + A * (e(s) sin(k s - psi) - e(s0) sin(k s0 - psi))

where ``phi`` is the swimming direction, fixed at the pivot ``s0 = 0.3 L`` (about the
centre of mass, which moves along ``phi``), ``bend`` is proportional to the turn rate,
and the last term is a travelling wave (k = 2 pi / wavelength, phase psi advancing at the
tail-beat frequency, which grows with speed) whose envelope e(s) grows toward the tail.
Integrating the tangent gives the midline, so its length is exactly ``fish_length``.

Every silhouette point lies within ``REACH * L`` of the pivot, so keeping the pivot inside
the rectangle inset by ``REACH * L + margin`` keeps the whole fish at least ``margin``
pixels from the border. The fish steers away from that rectangle by turning and braking.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from fishflow.core.geometry import angle_diff, screen_angle, unit_vector

__all__ = ["COLORS", "Trajectory", "simulate", "render", "mosaic", "truth_table", "silhouette", "rasterize",
           "coverage", "tank_texture", "half_width", "N_MIDLINE"]

COLORS = ("dark", "koi")
N_MIDLINE = 16
N_NODES = 61                       # fine midline nodes; every 4th is a truth midline point
PIVOT_U = 0.3                      # pivot (centre of mass) as a fraction of the length
REACH = 0.98                       # silhouette radius around the pivot, in body lengths
REF_FPS = 25.0                     # the per-frame figures below are quoted at this rate

# Behaviour, in per-second units so that the motion does not depend on fps.
TURN_RATE = (2.5 * REF_FPS, 8.0 * REF_FPS)     # deg/s during a turn
TURN_TIME = (10 / REF_FPS, 60 / REF_FPS)       # s
STRAIGHT_TIME = (0.6, 3.0)                     # s
DRIFT_RATE = 0.35 * REF_FPS                    # deg/s, largest heading drift when straight
RATE_ACCEL = 2.0 * REF_FPS ** 2                # deg/s^2, how fast the turn rate can change
AVOID_RATE = 7.0 * REF_FPS                     # deg/s, turning away from a wall
AVOID_MIN_TIME = 10 / REF_FPS                  # s
BEND_TIME = 0.3                                # s: bend (deg) = BEND_TIME * turn rate (deg/s)
BURST_SPEED = (1.0, 2.4)                       # body lengths / s, burst target
COAST_END = (0.3, 0.6)                         # body lengths / s, next burst starts below
BURST_TIME = (0.16, 0.4)                       # s
COAST_TAU = (0.6, 1.4)                         # s, exponential speed decay while coasting
ACCEL_TAU = 0.12                               # s
BRAKE_SPEED = 0.25                             # body lengths / s while avoiding a wall
BRAKE_TAU = 0.25                               # s
STRIDE = 0.7                                   # body lengths per tail beat
MIN_BEAT = 0.8                                 # Hz
WAVELENGTH = 1.0                               # body lengths
WAVE_AMP = (0.5, 0.06)                         # rad, burst / coast amplitude of the wave
WAVE_TAU = 0.12                                # s
FIN_ANGLE = 55.0                               # deg, pectoral fins fully out
FIN_TAU = 0.2                                  # s
REST_TIME = (2.0, 5.0)                         # s, a rest bout (rest_fraction > 0)
ACTIVE_SPREAD = (0.5, 1.5)                     # an active bout, in multiples of its mean length
REST_TAU = 0.15                                # s, exponential speed decay into a rest ...
REST_DECEL = 2.0                               # body lengths / s^2, ... and a braking that stops it
REST_WAVE_AMP = 0.03                           # rad, the tail's slight motion at rest
REST_FIN = 0.3                                 # pectoral fins partly out at rest

# Shape, in body lengths, in the local frame (back, lateral) where it is not a profile.
MAX_HALF_WIDTH = 0.1
MAX_WIDTH_AT = 0.27
PEDUNCLE_AT = 0.88
PEDUNCLE_HALF_WIDTH = 0.035
END_HALF_WIDTH = 0.045
CAUDAL = np.array([[0.05, 0.07], [0.14, 0.115], [0.24, 0.13], [0.17, 0.07], [0.05, 0.0],
                   [0.17, -0.07], [0.24, -0.13], [0.14, -0.115], [0.05, -0.07]])
CAUDAL_FLEX = 1.0                  # the fin continues the curvature of the last body part
PECTORAL = np.array([[-0.025, -0.01], [0.03, 0.022], [0.075, 0.026], [0.11, 0.01],
                     [0.10, -0.008], [0.05, -0.018], [0.0, -0.02]])   # (along, across)
PECTORAL_U = 0.3
SUPERSAMPLE = 4                    # scan lines per pixel row for the anti-aliased coverage


def half_width(u):
    """Half-width of the body (in body lengths) at fractions ``u`` of the length from the snout.

    Widens quickly behind a rounded snout to ``MAX_HALF_WIDTH`` at ``MAX_WIDTH_AT``, tapers to a
    narrow caudal peduncle and flares slightly where the tail fin starts.
    """
    u = np.clip(np.asarray(u, float), 0.0, 1.0)
    head = MAX_HALF_WIDTH * np.sqrt(np.clip(1 - (1 - u / MAX_WIDTH_AT) ** 2, 0, 1)) ** 1.1
    t = np.clip((u - MAX_WIDTH_AT) / (PEDUNCLE_AT - MAX_WIDTH_AT), 0, 1)
    body = PEDUNCLE_HALF_WIDTH + (MAX_HALF_WIDTH - PEDUNCLE_HALF_WIDTH) * (0.5 + 0.5 * np.cos(np.pi * t ** 1.4))
    flare = (END_HALF_WIDTH - PEDUNCLE_HALF_WIDTH) * np.clip((u - PEDUNCLE_AT) / (1 - PEDUNCLE_AT), 0, 1) ** 2
    return np.where(u < MAX_WIDTH_AT, head, body + flare)


@dataclass(frozen=True)
class Trajectory:
    """Whole-clip state of the simulated fish (all per-frame arrays have length ``n_frames``).

    Attributes
    ----------
    width, height : int
        Frame size in pixels.
    fish_length : float
        Midline length (snout to the end of the caudal peduncle) in pixels.
    fps : float
    margin : float
        Smallest distance in pixels kept between the silhouette and the image border.
    seed : int
    pivot : ndarray of shape (t, 2)
        Centre-of-mass point of the midline, ``(x, y)``.
    swim_heading : ndarray of shape (t,)
        Direction of travel of the pivot, degrees, unwrapped (not reduced to [0, 360)).
    turn_rate : ndarray of shape (t,)
        ``swim_heading[t + 1] - swim_heading[t]``, degrees per frame.
    speed : ndarray of shape (t,)
        Pivot displacement from frame t to t + 1, pixels per frame.
    mode : ndarray of shape (t,), int8
        Intended turning state: +1 left (CCW), -1 right, 0 straight.
    resting : ndarray of shape (t,), bool
        The fish is in a rest bout (``simulate``'s ``rest_fraction``): it stops within 0.3 s of the
        bout's start (``speed`` exactly 0 from then on) and keeps its heading to the bout's end.
    fin : ndarray of shape (t,)
        Pectoral fin extension, 0 (folded) to 1 (out at ``FIN_ANGLE``).
    spine : ndarray of shape (t, N_NODES, 2)
        Fine midline, snout to tail.
    normal : ndarray of shape (t, N_NODES, 2)
        Unit normal to the fish's left at each node.
    outline : ndarray of shape (t, P, 2)
        Silhouette polygon of body and caudal fin.
    pectoral : ndarray of shape (t, 2, Q, 2)
        Left and right pectoral fin polygons.
    """

    width: int
    height: int
    fish_length: float
    fps: float
    margin: float
    seed: int
    pivot: np.ndarray
    swim_heading: np.ndarray
    turn_rate: np.ndarray
    speed: np.ndarray
    mode: np.ndarray
    resting: np.ndarray
    fin: np.ndarray
    spine: np.ndarray
    normal: np.ndarray
    outline: np.ndarray
    pectoral: np.ndarray

    def __len__(self):
        return len(self.pivot)

    @property
    def midline(self):
        """Truth midline, float32 (t, 16, 2), snout to tail, equally spaced along the arc."""
        step = (N_NODES - 1) // (N_MIDLINE - 1)
        return self.spine[:, ::step].astype(np.float32)


def _ray_exit(p, direction, lo, hi):
    """Distance from ``p`` (inside the box ``lo..hi``) along unit ``direction`` to the box edge."""
    with np.errstate(divide="ignore"):
        t = np.where(direction > 0, (hi - p) / direction,
                     np.where(direction < 0, (lo - p) / direction, np.inf))
    return max(float(t.min()), 0.0)


def _escape(pos, phi, rate, v, side, length, dt, lo, hi):
    """Closest approach to the safe box edge (px, negative = outside) of a braking turn to ``side``.

    Rolls the avoidance manoeuvre forward until the fish has turned half a circle.
    """
    worst = np.inf
    for _ in range(int(np.ceil(180 / (AVOID_RATE * dt))) + 4):
        rate = float(np.clip(side * AVOID_RATE, rate - RATE_ACCEL * dt, rate + RATE_ACCEL * dt))
        v += (BRAKE_SPEED - v) * (1 - np.exp(-dt / BRAKE_TAU))
        pos = pos + v * length * dt * unit_vector(phi)
        phi += rate * dt
        worst = min(worst, float(np.min(pos - lo)), float(np.min(hi - pos)))
    return worst


def _behaviour(n_frames, length, fps, lo, hi, rng, rest_fraction, rests):
    """Run the swimming state machine.

    With ``rest_fraction`` > 0, rest bouts of ``REST_TIME`` alternate with active ones, their lengths
    drawn from ``rests`` (a generator of their own, so that without rests ``rng`` gives today's clip).

    Returns the pivot (t, 2), the mode (t,), whether the fish rests (t,) and a dict of per-frame
    columns: phi (deg), rate (deg/frame), speed (px/frame), amp and psi (wave amplitude and phase,
    rad), fin (0..1).
    """
    dt = 1.0 / fps
    pos = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
    phi = rng.uniform(0, 360)
    out = {k: np.zeros(n_frames) for k in ("phi", "rate", "speed", "amp", "psi", "fin")}
    pivot = np.zeros((n_frames, 2))
    mode = np.zeros(n_frames, np.int8)
    # Turning: state is the mode; a turn whose time is up keeps its mode while the rate decays.
    state, state_left, target, ending, avoiding = 0, rng.uniform(*STRAIGHT_TIME), 0.0, False, False
    drift, rate = 0.0, 0.0                                   # deg/s
    v = rng.uniform(*COAST_END) * 1.5                        # body lengths / s
    bursting, burst_left = False, 0.0
    burst_v, coast_tau, coast_end = BURST_SPEED[0], COAST_TAU[0], COAST_END[0]
    amp, psi, fin, fin_target = WAVE_AMP[1], rng.uniform(0, 2 * np.pi), 0.0, 0.0
    resting, still = False, np.zeros(n_frames, bool)
    rests = rests if rest_fraction > 0 else None
    if rests is not None:  # the mean active bout that makes the rests rest_fraction of the time
        active_time = float(np.mean(REST_TIME)) * (1 - rest_fraction) / rest_fraction
        bout_left = rests.uniform(*ACTIVE_SPREAD) * active_time
    for t in range(n_frames):
        if rests is not None:  # the fish rests in bouts, about rest_fraction of the time
            bout_left -= dt
            if resting and bout_left <= 0:
                resting, bout_left = False, rests.uniform(*ACTIVE_SPREAD) * active_time
                state, ending, state_left = 0, False, rng.uniform(*STRAIGHT_TIME)
            elif not resting and bout_left <= 0 and not avoiding:
                resting, bout_left = True, rests.uniform(*REST_TIME)
                state, ending, bursting, fin_target = 0, False, False, REST_FIN
        if resting:  # it stops, and keeps its heading; the tail and the fins barely move
            rate = float(np.clip(0.0, rate - RATE_ACCEL * dt, rate + RATE_ACCEL * dt))
            v = max(0.0, v * np.exp(-dt / REST_TAU) - REST_DECEL * dt)
            amp += (REST_WAVE_AMP - amp) * (1 - np.exp(-dt / WAVE_TAU))
            fin += (fin_target - fin) * (1 - np.exp(-dt / FIN_TAU))
        else:
            # Burst-and-coast speed.
            if bursting:
                burst_left -= dt
                if burst_left <= 0:
                    bursting = False
                    coast_tau, coast_end = rng.uniform(*COAST_TAU), rng.uniform(*COAST_END)
            elif v < coast_end and not avoiding:
                bursting, burst_left, burst_v = True, rng.uniform(*BURST_TIME), rng.uniform(*BURST_SPEED)

            # Wall avoidance: can the pivot, at the speed it is about to swim, still turn away
            # before it reaches the safe box?
            v_plan = max(v, burst_v) if bursting else v
            v_px = v_plan * length * dt
            need = v_px / np.radians(AVOID_RATE * dt) + 0.15 * length + 3 * v_px
            ahead = _ray_exit(pos, unit_vector(phi), lo, hi)
            if ahead < need and not avoiding:
                room = {side: _escape(pos, phi, rate, v, side, length, dt, lo, hi) for side in (1, -1)}
                # Keep turning the way the fish already turns if that gets it clear.
                keep = state != 0 and not ending and room[state] >= 0
                side = state if keep else max(room, key=room.get)
                avoiding, ending, bursting = True, False, False
                state, state_left, target, fin_target = side, AVOID_MIN_TIME, side * AVOID_RATE, 1.0
            elif avoiding and state_left <= 0 and ahead > need + 0.5 * length:
                avoiding, ending = False, True
            elif state != 0 and not avoiding and not ending and state_left <= 0:
                ending = True
            elif state == 0 and state_left <= 0:                 # a turn follows a straight phase
                state = int(rng.choice([-1, 1]))
                if ahead < 2 * need + length:                    # near a wall: turn the open way
                    room = {side: _escape(pos, phi, rate, v, side, length, dt, lo, hi) for side in (1, -1)}
                    state = max(room, key=room.get)
                state_left, target = rng.uniform(*TURN_TIME), state * rng.uniform(*TURN_RATE)
                fin_target = float(rng.random() < 0.6)
            if ending and abs(rate) <= DRIFT_RATE:
                state, ending, state_left = 0, False, rng.uniform(*STRAIGHT_TIME)
                fin_target = float(rng.random() < 0.2)
            state_left -= dt
            if state == 0 or ending:
                drift = np.clip(0.9 * drift + rng.normal(0, 0.3 * DRIFT_RATE), -DRIFT_RATE, DRIFT_RATE)
                target = drift
            rate = float(np.clip(target, rate - RATE_ACCEL * dt, rate + RATE_ACCEL * dt))

            if avoiding:
                v += (BRAKE_SPEED - v) * (1 - np.exp(-dt / BRAKE_TAU))
            elif bursting:
                v += (burst_v - v) * (1 - np.exp(-dt / ACCEL_TAU))
            else:
                v *= np.exp(-dt / coast_tau)
            amp += ((WAVE_AMP[0] if bursting else WAVE_AMP[1]) - amp) * (1 - np.exp(-dt / WAVE_TAU))
            fin += (fin_target - fin) * (1 - np.exp(-dt / FIN_TAU))

        # Safety net, normally idle: never step out of the safe box (slow down, never jump).
        step_px = min(v * length * dt, _ray_exit(pos, unit_vector(phi), lo, hi))
        pivot[t], mode[t], still[t] = pos, state, resting
        out["phi"][t], out["rate"][t], out["speed"][t] = phi, rate * dt, step_px
        out["amp"][t], out["psi"][t], out["fin"][t] = amp, psi, fin
        pos = pos + step_px * unit_vector(phi)
        phi += rate * dt
        psi += 2 * np.pi * max(v / STRIDE, MIN_BEAT) * dt
    return pivot, mode, still, out


def _body(length, phi, bend, amp, psi, fin):
    """Midline nodes, left normals, silhouette and pectoral polygons, relative to the pivot."""
    u = np.linspace(0.0, 1.0, N_NODES)
    k = 2 * np.pi / WAVELENGTH

    def env(x):
        return 0.05 + 0.95 * x ** 2

    wave = amp[:, None] * (env(u) * np.sin(k * u - psi[:, None])
                           - env(PIVOT_U) * np.sin(k * PIVOT_U - psi[:, None]))
    theta = phi[:, None] + bend[:, None] * (PIVOT_U - u) + np.degrees(wave)     # (t, N)
    forward = unit_vector(theta)                                                # (t, N, 2)
    seg = unit_vector(0.5 * (theta[:, 1:] + theta[:, :-1])) * (length / (N_NODES - 1))
    ahead = np.concatenate([np.zeros_like(seg[:, :1]), np.cumsum(seg, axis=1)], axis=1)
    k0 = round(PIVOT_U * (N_NODES - 1))
    spine = ahead[:, k0:k0 + 1] - ahead                      # relative to the pivot
    normal = np.stack([forward[..., 1], -forward[..., 0]], axis=-1)
    hw = half_width(u)[None, :, None] * length
    left, right = spine + hw * normal, spine - hw * normal

    flex = theta[:, -1] + CAUDAL_FLEX * angle_diff(theta[:, -1], theta[:, -4])
    f_tail = unit_vector(flex)
    n_tail = np.stack([f_tail[:, 1], -f_tail[:, 0]], axis=-1)
    caudal = (spine[:, -1:] - CAUDAL[None, :, :1] * length * f_tail[:, None]
              + CAUDAL[None, :, 1:] * length * n_tail[:, None])
    outline = np.concatenate([left, caudal, right[:, :0:-1]], axis=1)

    kf = round(PECTORAL_U * (N_NODES - 1))
    fins = []
    a = np.radians(FIN_ANGLE * fin)[:, None, None]
    f, n = forward[:, kf:kf + 1], normal[:, kf:kf + 1]
    for side in (1.0, -1.0):
        root = spine[:, kf:kf + 1] + side * 0.65 * hw[:, kf:kf + 1] * n
        along = -f * np.cos(a) + side * n * np.sin(a)
        across = side * n * np.cos(a) + f * np.sin(a)
        fins.append(root + length * (PECTORAL[None, :, :1] * along + PECTORAL[None, :, 1:] * across))
    return spine, normal, outline, np.stack(fins, axis=1)


def simulate(n_frames, *, width=640, height=480, fish_length=None, seed=0, fps=25.0, rest_fraction=0.0):
    """Simulate the swimming of one fish in a ``width`` x ``height`` tank.

    Parameters
    ----------
    n_frames : int
    width, height : int
        Frame size in pixels.
    fish_length : float, optional
        Midline length in pixels (snout to the caudal fork); default ``0.18 * min(width, height)``.
        The forked caudal fin adds about a quarter of that behind the fork.
    seed : int
        Seed of the behaviour (start position, phases, speeds).
    fps : float
        Frame rate; behaviour is defined per second, so speeds in px/frame scale with 1/fps.
    rest_fraction : float
        Share of the time, in [0, 1), the fish spends resting, in bouts of 2-5 s between active
        bouts: it stops within 0.3 s (its speed exactly 0 from then on), stops turning, and only its
        tail and fins stir. 0 (the default) is the clip without rests, unchanged.

    Returns
    -------
    Trajectory
        Per-frame state of the fish (see :class:`Trajectory`).

    Raises
    ------
    ValueError
        If the tank is too small for the fish to turn around in.

    Notes
    -----
    Turning alternates straight phases (``|turn_rate|`` below 0.35 deg/frame at 25 fps) with
    left and right turns of 2.5-8 deg/frame lasting 10-60 frames; the body bends by
    ``BEND_TIME`` times the turn rate. Speed follows bursts (accelerating toward 1-2.4 body
    lengths per second) and exponential coasts. When the pivot is about to leave the safe
    box, the fish brakes and turns toward the tank centre until its path is clear. A rest begins
    only once such a turn is over; the fish then bursts away from it in the heading it rested in.
    """
    length = float(0.18 * min(width, height) if fish_length is None else fish_length)
    margin = max(3.0, 0.1 * length)
    inset = REACH * length + margin
    lo, hi = np.array([inset, inset]), np.array([width - 1 - inset, height - 1 - inset])
    if np.any(hi - lo < 1.2 * length):
        raise ValueError(f"a {width}x{height} tank is too small for a fish of length {length:.1f} px; "
                         f"need at least {2 * inset + 1.2 * length:.0f} px in each direction")
    if not 0 <= rest_fraction < 1:
        raise ValueError(f"rest_fraction {rest_fraction}: a share of the time in [0, 1)")
    rng = np.random.default_rng(seed)
    pivot, mode, resting, s = _behaviour(int(n_frames), length, float(fps), lo, hi, rng, float(rest_fraction),
                                         np.random.default_rng([seed, 6151]))
    bend = BEND_TIME * s["rate"] * fps
    spine, normal, outline, fins = _body(length, s["phi"], bend, s["amp"], s["psi"], s["fin"])
    at = pivot[:, None]
    return Trajectory(width=int(width), height=int(height), fish_length=length, fps=float(fps),
                      margin=margin, seed=int(seed), pivot=pivot, swim_heading=s["phi"],
                      turn_rate=s["rate"], speed=s["speed"], mode=mode, resting=resting, fin=s["fin"],
                      spine=spine + at, normal=normal, outline=outline + at,
                      pectoral=fins + pivot[:, None, None])


def silhouette(traj, i):
    """Polygons ``[outline, left pectoral, right pectoral]`` (float (k, 2) arrays) of frame ``i``."""
    return [traj.outline[i], traj.pectoral[i, 0], traj.pectoral[i, 1]]


def _fixed(points, origin, scale=1.0):
    """Points to int32 OpenCV coordinates with 4 fractional bits, relative to ``origin``."""
    return np.round((points - origin) * scale * 16).astype(np.int32)


def _crop(traj, i):
    """Integer crop ``(x0, y0, x1, y1)`` holding frame ``i``'s fish with a 2 px border."""
    pts = np.concatenate(silhouette(traj, i))
    x0, y0 = np.maximum(np.floor(pts.min(0)).astype(int) - 2, 0)
    x1 = min(int(np.ceil(pts[:, 0].max())) + 3, traj.width)
    y1 = min(int(np.ceil(pts[:, 1].max())) + 3, traj.height)
    return x0, y0, x1, y1


def _spans(polygons, r0, dr, n_rows):
    """Inside spans of the union of ``polygons`` on the horizontal lines ``y = r0 + k * dr``.

    Exact scan conversion with the non-zero winding rule (every polygon is oriented the same
    way first, so overlapping polygons merge). An edge crosses the lines ``ymin <= y < ymax``.

    Returns
    -------
    k : ndarray of int
        Line index of each span.
    a, b : ndarray of float
        x where each span enters and leaves the union.
    """
    ps, qs = [], []
    for poly in polygons:
        p = np.asarray(poly, float)
        q = np.roll(p, -1, axis=0)
        if np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]) < 0:
            p, q = q[::-1], p[::-1]
        ps.append(p)
        qs.append(q)
    p, q = np.concatenate(ps), np.concatenate(qs)
    k_lo = np.clip(np.ceil((np.minimum(p[:, 1], q[:, 1]) - r0) / dr), 0, n_rows).astype(int)
    k_hi = np.clip(np.ceil((np.maximum(p[:, 1], q[:, 1]) - r0) / dr), 0, n_rows).astype(int)
    count = k_hi - k_lo
    e = np.repeat(np.arange(len(p)), count)
    k = k_lo[e] + np.arange(len(e)) - np.repeat(np.cumsum(count) - count, count)
    t = (r0 + k * dr - p[e, 1]) / (q[e, 1] - p[e, 1])
    x = p[e, 0] + t * (q[e, 0] - p[e, 0])
    d = np.sign(q[e, 1] - p[e, 1])
    span = max(float(np.ptp(x)), 1.0) + 1.0 if len(x) else 1.0
    order = np.argsort(k * span + (x - x.min() if len(x) else x))      # by line, then by x
    k, x, d = k[order], x[order], d[order]
    winding = np.cumsum(d)                 # every line's crossings sum to zero
    before = winding - d
    enter, leave = (before == 0) & (winding != 0), (winding == 0) & (before != 0)
    return k[enter], x[enter], x[leave]


def _runs(polygons, shape, origin):
    """Row, first column and stop column (exclusive) of the pixel runs inside ``polygons``."""
    h, w = shape
    k, a, b = _spans([np.asarray(p, float) - origin for p in polygons], 0.0, 1.0, h)
    return k, np.clip(np.floor(a).astype(int) + 1, 0, w), np.clip(np.ceil(b).astype(int), 0, w)


def rasterize(polygons, shape, origin=(0.0, 0.0)):
    """Pixels whose centre lies inside the union of ``polygons``.

    Parameters
    ----------
    polygons : list of ndarray of shape (k, 2)
        Vertices ``(x, y)`` in image coordinates; pixel ``(col, row)`` is centred at
        ``(col, row) + origin``.
    shape : (int, int)
        ``(rows, cols)`` of the output.
    origin : (float, float)

    Returns
    -------
    ndarray of shape ``shape``, bool
    """
    h, w = shape
    k, first, stop = _runs(polygons, shape, origin)
    diff = np.bincount(k * (w + 1) + first, minlength=h * (w + 1)) \
        - np.bincount(k * (w + 1) + stop, minlength=h * (w + 1))
    return np.cumsum(diff.reshape(h, w + 1)[:, :w], axis=1) > 0


def coverage(polygons, shape, origin=(0.0, 0.0), rows_per_pixel=SUPERSAMPLE):
    """Fraction of each pixel covered by the union of ``polygons``, float32 in [0, 1].

    Exact along x, sampled on ``rows_per_pixel`` lines per pixel along y. Arguments as for
    :func:`rasterize`; pixel ``(col, row)`` spans ``col - 0.5 .. col + 0.5`` (plus origin).
    """
    h, w = shape
    s = rows_per_pixel
    k, a, b = _spans([np.asarray(p, float) - origin for p in polygons], -0.5 + 0.5 / s, 1.0 / s, h * s)
    row = k // s
    # Shifted so that pixel c covers [c, c + 1): partial first / last pixels, full ones between.
    a, b = np.clip(a + 0.5, 0, w), np.clip(b + 0.5, 0, w)
    ia, ib = np.minimum(a.astype(int), w - 1), np.minimum(b.astype(int), w - 1)
    n = h * (w + 2)
    flat = row * (w + 2)
    part = np.bincount(flat + ia, ia + 1 - a, n) + np.bincount(flat + ib, b - ib - 1, n)
    full = np.bincount(flat + ia + 1, minlength=n) - np.bincount(flat + ib + 1, minlength=n)
    cov = np.cumsum(full.reshape(h, w + 2), axis=1) + part.reshape(h, w + 2)
    return (cov[:, :w] / s).astype(np.float32)


def _mask_crop(traj, i, box):
    """Binary silhouette of frame ``i`` inside ``box``: pixels whose centre is inside."""
    x0, y0, x1, y1 = box
    return rasterize(silhouette(traj, i), (y1 - y0, x1 - x0), (x0, y0))


def _coverage_crop(traj, i, box):
    """Fraction of each pixel of ``box`` covered by frame ``i``'s fish."""
    x0, y0, x1, y1 = box
    return coverage(silhouette(traj, i), (y1 - y0, x1 - x0), (x0, y0))


# BGR colours: body edge, body back, dorsal stripe, fins, eyes, koi patches.
_PALETTE = {
    "dark": dict(edge=(70, 78, 86), back=(58, 64, 70), stripe=(46, 52, 58), fin=(76, 84, 92),
                 eye=(18, 20, 24), patch=None, tank=(176, 188, 198), tank_var=12.0, grain=20.0),
    "koi": dict(edge=(214, 222, 232), back=(228, 234, 242), stripe=(212, 220, 230), fin=(196, 204, 212),
                eye=(135, 128, 140), patch=(62, 142, 240), tank=(72, 64, 42), tank_var=8.0, grain=14.0),
}


@lru_cache(maxsize=8)
def tank_texture(width, height, seed, color):
    """The static tank floor, uint8 (height, width, 3) BGR: a function of its arguments only.

    Smooth low-frequency shading, a light vignette, gravel grains and fine static grain.
    """
    pal = _PALETTE[color]
    rng = np.random.default_rng([seed, 7919, COLORS.index(color)])
    coarse = rng.normal(0, 1, (max(2, height // 48), max(2, width // 48), 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC),
                              (0, 0), 6)
    smooth = smooth / (smooth.std() + 1e-6) * pal["tank_var"]
    smooth = smooth * 0.15 + smooth.mean(axis=2, keepdims=True) * 0.85     # mostly brightness
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - width / 2) / width) ** 2 + ((yy - height / 2) / height) ** 2
    vignette = (1 - 0.4 * r2)[..., None]
    grains = np.zeros((height, width), np.float32)
    n = width * height // 40
    gx, gy = rng.integers(0, width, n), rng.integers(0, height, n)
    grains[gy, gx] = rng.normal(0, 1, n)
    grains = cv2.GaussianBlur(grains, (0, 0), 0.8) * pal["grain"] * 3
    fine = rng.normal(0, 2.0, (height, width)).astype(np.float32)
    img = (np.array(pal["tank"], np.float32) + smooth + (grains + fine)[..., None]) * vignette
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    img.setflags(write=False)
    return img


@lru_cache(maxsize=8)
def _koi_patches(seed):
    """Orange patch ellipses of the koi in body coordinates: rows (u, d, su, sd)."""
    rng = np.random.default_rng([seed, 4231])
    n = rng.integers(2, 5)
    return np.column_stack([rng.uniform(0.08, 0.8, n), rng.uniform(-0.6, 0.6, n),
                            rng.uniform(0.06, 0.16, n), rng.uniform(0.5, 1.0, n)])


@lru_cache(maxsize=4)
def _noise_pool(size, seed, sigma=3.0):
    """Positive and negative parts (uint8) of ``2 * size`` draws of N(0, sigma) sensor noise.

    Each frame takes a window of ``size`` values at an offset drawn from its own generator:
    per-pixel noise that is independent from frame to frame at a fraction of the cost of
    drawing it afresh (the renderer's bottleneck otherwise).
    """
    q = np.random.default_rng([seed, 104729]).normal(0, sigma, 2 * size).astype(np.float32)
    return (np.round(np.maximum(q, 0)).astype(np.uint8), np.round(np.maximum(-q, 0)).astype(np.uint8))


@lru_cache(maxsize=64)
def _body_coords(u, d):
    """Interpolation of body coordinates: node index, weight and lateral offset (body lengths).

    ``u`` (fractions of the length from the snout) and ``d`` (half-widths to the fish's left)
    are tuples, so the result can be cached for the fixed details of the drawing.
    """
    u = np.clip(np.asarray(u, float), 0, 1)
    k = u * (N_NODES - 1)
    j = np.minimum(k.astype(int), N_NODES - 2)
    return j, (k - j)[:, None], (np.asarray(d, float) * half_width(u))[:, None]


def _at(traj, i, coords):
    """Image points of frame ``i`` at body coordinates from :func:`_body_coords`."""
    j, w, off = coords
    p = traj.spine[i, j] * (1 - w) + traj.spine[i, j + 1] * w
    n = traj.normal[i, j] * (1 - w) + traj.normal[i, j + 1] * w
    return p + off * traj.fish_length * n


@lru_cache(maxsize=16)
def _band(u0, u1, d):
    """Body coordinates of the strip ``u0 <= u <= u1``, ``|lateral| <= d`` half-widths."""
    u = np.linspace(u0, u1, 24)
    return _body_coords(tuple(np.r_[u, u[::-1]]), tuple(np.r_[np.full(24, d), np.full(24, -d)]))


@lru_cache(maxsize=8)
def _patch_coords(seed):
    """Body coordinates of the koi's orange patch outlines."""
    t = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    return [_body_coords(tuple(u + su * np.cos(t)), tuple(d + sd * np.sin(t)))
            for u, d, su, sd in _koi_patches(seed)]


_EYES = _body_coords((0.085, 0.085), (0.62, -0.62))


def _fish_colour(traj, i, box, color, seed):
    """The fish's colour layer over ``box``, float32 (h, w, 3): fins, body shading, patches, eyes."""
    pal = _PALETTE[color]
    x0, y0, x1, y1 = box
    layer = np.empty((y1 - y0, x1 - x0, 3), np.uint8)
    layer[:] = pal["fin"]
    org = (x0, y0)

    def fill(poly, col):
        cv2.fillPoly(layer, [_fixed(poly, org)], col, cv2.LINE_AA, shift=4)

    fill(_at(traj, i, _band(0.0, 1.0, 1.0)), pal["edge"])
    fill(_at(traj, i, _band(0.04, 0.97, 0.6)), pal["back"])
    fill(_at(traj, i, _band(0.2, 0.85, 0.18)), pal["stripe"])
    if pal["patch"] is not None:
        for coords in _patch_coords(seed):
            fill(_at(traj, i, coords), pal["patch"])
    radius = max(0.022 * traj.fish_length, 0.8)
    for c in _at(traj, i, _EYES):
        cv2.circle(layer, tuple(_fixed(c, org)), int(round(radius * 16)), pal["eye"], -1, cv2.LINE_AA, 4)
    return layer.astype(np.float32)


def _flicker(traj, i, rng):
    """Global lighting gain of frame ``i``: slow swell, faster ripple, per-frame jitter."""
    t = i / traj.fps
    return 1.0 + 0.025 * np.sin(2 * np.pi * t / 3.1 + 1.0) + 0.012 * np.sin(2 * np.pi * t / 0.73) \
        + 0.006 * rng.standard_normal()


def render(traj, start, stop, *, color="dark", seed=0):
    """Draw frames ``start .. stop - 1`` of a trajectory.

    Parameters
    ----------
    traj : Trajectory
    start, stop : int
        Frame range, ``0 <= start <= stop <= len(traj)``.
    color : {'dark', 'koi'}
        'dark': dark fish on a light tank. 'koi': pale orange and white fish on a dark tank.
    seed : int
        Seed of the tank texture, the koi pattern, flicker and sensor noise.

    Returns
    -------
    frames : ndarray of shape (n, row, col, 3), uint8
        BGR frames.
    masks : ndarray of shape (n, row, col), bool
        Pixels whose centre lies inside the fish's silhouette.

    Notes
    -----
    Frame ``i`` depends only on ``(traj, i, color, seed)``: its random numbers come from
    ``np.random.default_rng([seed, i])``, so any split of a range renders the same pixels.
    The fish is composited over the tank with its pixel coverage (exact along x, four scan
    lines per pixel along y); the mask holds the pixels whose centre the same polygons cover.
    Then the global lighting gain and per-pixel Gaussian sensor noise (sigma 3) are applied;
    the noise of a frame is a window, at an offset drawn from its generator, of a cached pool.
    """
    if color not in COLORS:
        raise ValueError(f"unknown color {color!r}; allowed: {', '.join(COLORS)}")
    if not 0 <= start <= stop <= len(traj):
        raise ValueError(f"frame range {start}..{stop} outside 0..{len(traj)}")
    h, w = traj.height, traj.width
    tank = tank_texture(w, h, seed, color)
    pos, neg = _noise_pool(tank.size, seed)
    n = stop - start
    frames = np.empty((n, h, w, 3), np.uint8)
    masks = np.zeros((n, h, w), bool)
    for k, i in enumerate(range(start, stop)):
        rng = np.random.default_rng([seed, i])
        box = _crop(traj, i)
        x0, y0, x1, y1 = box
        a = _coverage_crop(traj, i, box)[..., None]
        frame = frames[k]
        frame[:] = tank
        under = tank[y0:y1, x0:x1].astype(np.float32)
        frame[y0:y1, x0:x1] = np.round(under + (_fish_colour(traj, i, box, color, seed) - under) * a)
        masks[k, y0:y1, x0:x1] = _mask_crop(traj, i, box)
        cv2.convertScaleAbs(frame, dst=frame, alpha=_flicker(traj, i, rng))
        o = int(rng.integers(0, tank.size))
        cv2.add(frame, pos[o:o + tank.size].reshape(frame.shape), dst=frame)
        cv2.subtract(frame, neg[o:o + tank.size].reshape(frame.shape), dst=frame)
    return frames, masks


def mosaic(trajs, start, stop, *, cols, color="dark", seed=0):
    """Frames of several fish, each in its own tank: the tanks of ``trajs`` side by side, ``cols`` to a
    row of the mosaic (a long clip with several fish for libraries of many rows).

    Parameters
    ----------
    trajs : list of Trajectory
        One per tank, all of the same frame size and length.
    start, stop : int
        Frame range.
    cols : int
        Tanks per row of the mosaic; the last row is filled with empty tanks.
    color : {'dark', 'koi'}
    seed : int
        Tank ``k`` is rendered with seed ``seed + k`` (its own texture, flicker and noise).

    Returns
    -------
    frames : ndarray of shape (n, rows * height, cols * width, 3), uint8
        BGR frames; tank ``k`` at row ``k // cols``, column ``k % cols``. A mosaic of one tank is
        :func:`render`'s frames.
    masks : ndarray of shape (n, rows * height, cols * width), bool
    """
    h, w = trajs[0].height, trajs[0].width
    if any((t.height, t.width, len(t)) != (h, w, len(trajs[0])) for t in trajs):
        raise ValueError("mosaic: every trajectory must have the same frame size and length")
    rows = -(-len(trajs) // cols)
    n = stop - start
    frames = np.empty((n, rows * h, cols * w, 3), np.uint8)
    masks = np.zeros((n, rows * h, cols * w), bool)
    for k in range(rows * cols):
        y, x = (k // cols) * h, (k % cols) * w
        if k < len(trajs):
            f, m = render(trajs[k], start, stop, color=color, seed=seed + k)
            frames[:, y:y + h, x:x + w], masks[:, y:y + h, x:x + w] = f, m
        else:
            frames[:, y:y + h, x:x + w] = tank_texture(w, h, seed + k, color)
    return frames, masks


def truth_table(traj, masks=None):
    """Per-frame ground truth (``source.truth``) of a trajectory.

    Parameters
    ----------
    traj : Trajectory
    masks : ndarray of shape (t, row, col), bool, optional
        Rendered masks of all frames; when omitted the silhouette is rasterised again, frame by
        frame, inside its bounding box (the same pixels :func:`render` produces).

    Returns
    -------
    dict of ndarray
        frame, x, y (centroid of the rendered mask), head_x, head_y (snout tip), tail_x, tail_y
        (end of the peduncle, the fork centre), heading_deg (direction of the front midline
        segment), mode, bend (front segment angle minus rear segment angle, wrapped; positive
        when the head is rotated counter-clockwise relative to the tail), speed (px/frame of the
        pivot from this frame to the next).
    """
    n = len(traj)
    centroid = np.zeros((n, 2))
    for i in range(n):
        if masks is None:                  # centroid of the runs _mask_crop would fill
            x0, y0, x1, y1 = _crop(traj, i)
            row, first, stop = _runs(silhouette(traj, i), (y1 - y0, x1 - x0), (x0, y0))
            count = stop - first
            area = count.sum()
            centroid[i] = (x0 + np.sum((first + stop - 1) * count) / (2 * area),
                           y0 + np.sum(row * count) / area)
        else:
            m = cv2.moments(masks[i].view(np.uint8), binaryImage=True)
            centroid[i] = m["m10"] / m["m00"], m["m01"] / m["m00"]
    mid = traj.midline.astype(float)
    front = screen_angle(*(mid[:, 0] - mid[:, 1]).T)
    rear = screen_angle(*(mid[:, -2] - mid[:, -1]).T)
    return {
        "frame": np.arange(n), "x": centroid[:, 0], "y": centroid[:, 1],
        "head_x": mid[:, 0, 0], "head_y": mid[:, 0, 1], "tail_x": mid[:, -1, 0], "tail_y": mid[:, -1, 1],
        "heading_deg": front, "mode": traj.mode.astype(np.int64), "bend": angle_diff(front, rear),
        "speed": traj.speed.copy(),
    }
