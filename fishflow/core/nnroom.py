"""The network mode's moves in a tank: what a fish shows when its next move would come too near another.

:class:`fishflow.core.nnplay.NNPlayer` steps a fish on the source's own motion; in a tank a ``clear`` callable
(:meth:`fishflow.core.crowd.Crowd.nn_clearer`) says where it keeps clear of the others, and these choose the
move that does when the snippet's does not. Coordinates follow :mod:`fishflow.core.geometry`: x right, y down,
px; headings in degrees counter-clockwise on screen.
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import angle_diff, orientation_bin, screen_angle, unit_vector

__all__ = ["clear_frame", "clear_move"]

PIVOT = 1 / 3  # a turn that keeps one end in place pivots this share of a body length from the centroid


def _bin_images(player, b):
    """The database images of the cells nearest bin ``b`` of every mode (what a fish turned to that bin may show)."""
    key = ("any", b)
    if key not in player._cells:
        player._cells[key] = np.unique(np.concatenate([player._cell(b, m)[1] for m in (-1, 0, 1)])).astype(np.int64)
    return player._cells[key]


_NONE = (np.zeros(0),) * 4


def _join(*parts):
    """Tries (x, y, heading, way: arrays) one after another."""
    return tuple(np.concatenate([p[c] for p in parts]) for c in range(4))


def _slow(player):
    """The source's slow swimming (px/frame): its tenth percentile of speed while it swims."""
    if "slow" not in player._cells:
        v = np.asarray(player.steps["speed"], float)
        player._cells["slow"] = float(np.percentile(v[v > 0], 10)) if (v > 0).any() else 1.0
    return player._cells["slow"]


def clear_move(steps, s, k, sign, clear):
    """Whether the next move of snippet ``k`` of ``steps`` (mirrored by ``sign``) from state ``s`` keeps clear."""
    heading = float(np.mod(s["heading_deg"] + sign * steps["turn_deg"][k], 360.0))
    ux, uy = unit_vector(heading)
    v = steps["speed"][k]
    return bool(clear(s["x"] + v * ux, s["y"] + v * uy, heading, 1))


def clear_frame(player, s, frame, legal, clear, goal):
    """The frame to show instead of ``frame`` (x, y, heading, area, mode, image), whose move leaves the legal
    area (``legal`` False) or does not keep the margin a snippet is chosen with (``clear`` with ``keep=1``),
    and the way it turns (+1 counter-clockwise, -1, 0 not). The first of these that fits, showing any image
    of its heading's bin:

    1. the move as the snippet has it, keeping the margin;
    2. the same stride on a heading turned a third of, then as hard as, the source's sustained turn rate, the
       way the fish turned last (at first toward ``goal``), then the other way, keeping the margin;
    3. the move, then those strides, keeping half the margin;
    4. a turn that way as hard as the source turns, then a third of it, then the same the other way, each
       about a point a third of a body ahead of the centroid (the head stays, the tail swings), then about
       one as far behind it, keeping half the margin;
    5. a drift at the source's slow speed (its tenth percentile), toward ``goal`` first and then the other
       ways round, turning a third of the rate that way or not, keeping half the margin;
    6. the turns of 4, then the drifts of 5, only not touching;
    7. a turn on the spot that way, only not touching; the move that only does not touch; a turn on the spot
       the other way;
    8. else the frame ``s`` as it was (nothing it shows comes nearer).

    ("Keeping" a room: that much, or from a fish already nearer, no less than now. "The source's turn rate": its
    sustained rate; the shares under all of it are scaled by a draw from 0.5 to 1.5 each frame, with the player's
    generator.) The source fish never
    stood still, and a frame on the spot is what the KS of speed counts against a tank: a fish that meets
    another swims round it, into half the margin if it must, and where it cannot, turns about one end, as a
    fish turns, or drifts off slowly. Turns on the spot alone lock fish in: two side by side facing a wall
    sweep head or tail into each other whichever way they turn, and two nose to nose at the least distance
    have no turn that does not meet; a turn about the far end, or a slow drift back or aside, frees them
    (``docs/benchmarks.md``, the aquarium). Against a wall of a rectangle the move slides along it."""
    x, y, heading, area, mode, image = frame
    stride = math.hypot(x - s["x"], y - s["y"])
    if player.mask is None:
        x0, y0, x1, y1 = player.rect
        x, y = float(np.clip(x, x0, np.nextafter(x1, x0))), float(np.clip(y, y0, np.nextafter(y1, y0)))
        legal = legal or (x, y) != (s["x"], s["y"])
    sx, sy, h0 = s["x"], s["y"], s["heading_deg"]
    aim = float(screen_angle(goal[0] - sx, goal[1] - sy))
    way = s["spin"] or (1 if angle_diff(aim, h0) >= 0 else -1)

    # the gentle turns tried (shares under the whole rate) are scaled by one draw from 0.5 to 1.5 a frame: turns
    # of one fixed size pile up at it, where the source's spread; the full turns stay full, as those are what
    # free a fish hemmed in (scaled too, fish stayed hemmed in longer and swam slower)
    gentle = float(player.rng.uniform(0.5, 1.5))

    def turned(w, a):  # headings turned by a share ``a`` of the turn rate, the way ``w`` (arrays)
        a = np.asarray(a, float)
        return np.mod(h0 + np.asarray(w, float) * np.where(a < 1, a * gentle, a) * player.turn_rate, 360.0)

    def legal_only(tx, ty, th, w):
        ok = player.legal_points(tx, ty)
        return tx[ok], ty[ok], th[ok], w[ok]

    def moves():  # the move (if legal), then the strides turned that way (a third, all), then the other way
        w, a = np.array([way, way, -way, -way], float), np.array([1 / 3, 1.0, 1 / 3, 1.0])
        th = turned(w, a)
        r = np.radians(th)
        strides = legal_only(sx + stride * np.cos(r), sy - stride * np.sin(r), th, w) if stride > 0 else _NONE
        return _join([np.array([x]), np.array([y]), np.array([heading]), np.zeros(1)] if legal else _NONE, strides)

    def pivots():
        # a turn about a point a third of a body ahead of the centroid (the head stays where it is, the tail
        # swings), then behind it: a fish beside another turns away from it without its tail (or head)
        # sweeping into it, as a turn on the spot would; the centroid moves by p * (u(h) - u(h'))
        w = np.repeat([way, -way], 4).astype(float)
        th = turned(w, np.tile(np.repeat([1.0, 1 / 3], 2), 2))
        p = np.tile([PIVOT, -PIVOT], 4) * player.body_length
        r0, r = math.radians(h0), np.radians(th)
        return legal_only(sx + p * (math.cos(r0) - np.cos(r)), sy - p * (math.sin(r0) - np.sin(r)), th, w)

    def slips():
        # a slow drift (the source's slow swimming) toward the steer point first, then the other ways round,
        # as the fish turns a little or not: what frees a fish hemmed in beside a wall or another fish
        d = np.arange(0.0, 360.0, 45.0)
        d = d[np.argsort(np.abs(angle_diff(d, aim)), kind="stable")]
        r = np.radians(np.repeat(d, 2))
        w = np.tile([float(way), 0.0], len(d))
        th = np.where(w != 0, turned(way, 1 / 3), h0)
        return legal_only(sx + slow * np.cos(r), sy - slow * np.sin(r), th, w)

    def spins(w):
        th = turned([w, w], [1.0, 1 / 3])
        return np.full(2, sx), np.full(2, sy), th, np.full(2, float(w))

    slow = _slow(player)
    touching = [np.array([x]), np.array([y]), np.array([heading]), np.zeros(1)] if legal else _NONE
    # each room's tries are built when the rooms before it had none that fits, each kind once
    once = {}

    def cached(f):
        if f not in once:
            once[f] = f()
        return once[f]

    rooms = ((1.0, lambda: [cached(moves)]), (0.5, lambda: [cached(moves), cached(pivots), cached(slips)]),
             (0.0, lambda: [cached(pivots), cached(slips), spins(way), touching, spins(-way)]))
    shows = {}  # bin -> the images a fish turned to it may show, found once (the rooms try the same headings)

    def shown_in(heading):
        b = int(orientation_bin(heading))
        if b not in shows:
            shows[b] = np.unique(np.r_[image, s["image"], _bin_images(player, b)])
        return shows[b]

    # the tries of one room at once (one look at the others), the rooms in turn: the first try that fits wins
    for room, build in rooms:
        gx, gy, gh, gw = _join(*build())
        if not len(gx):
            continue
        images = [shown_in(t) for t in gh]
        of = np.repeat(np.arange(len(gx)), [len(m) for m in images])
        tx, ty, th = gx[of], gy[of], gh[of]
        shown = np.concatenate(images)
        fits = np.asarray(clear(tx, ty, th, 1, image=shown, keep=room), bool)
        if fits.any():
            k = int(np.argmax(fits))
            return (float(tx[k]), float(ty[k]), float(th[k]), area, mode, int(shown[k])), int(gw[of[k]])
    return (s["x"], s["y"], s["heading_deg"], s["motion_area"], s["mode"], s["image"]), way
