"""The synthetic fish's motion: a cheap kinematic model of one fish in a tank, seen from above.

:func:`simulate` runs the model (burst-and-coast speed, alternating straight and turning phases,
wall avoidance by turning, a travelling body wave, optional rest bouts) and returns a
:class:`Trajectory`: the fish's midline, outline and fins in every frame, which
``fishflow.core.synthetic`` draws into frames, masks and ground truth.

Conventions are those of :mod:`fishflow.core.geometry`: pixel coordinates x right, y down,
origin top-left; angles in degrees, counter-clockwise as seen on screen, 0 = +x.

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

import numpy as np

from fishflow.core.geometry import angle_diff, unit_vector

__all__ = ["N_MIDLINE", "Trajectory", "half_width", "simulate"]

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
