"""The synthetic clip: frames, masks and exact ground truth of a simulated fish in a tank.

The synthetic source is what every later stage is tested against. ``fishflow.core.swimming``
simulates the fish; here :func:`render` draws frames and anti-aliased masks of its silhouette for any
frame range, deterministically per frame index, on a textured tank (:func:`tank_texture`);
:func:`mosaic` puts several fish side by side, each in its own tank; :func:`truth_table` gives the
per-frame ground truth of ``source.truth`` (see ``docs/design.md``).

Conventions are those of :mod:`fishflow.core.geometry`: pixel coordinates x right, y down,
origin top-left. Arrays of frames are (t, row, col, 3) BGR uint8.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from fishflow.core.geometry import angle_diff, screen_angle
from fishflow.core.swimming import N_NODES, half_width

__all__ = ["COLORS", "coverage", "mosaic", "rasterize", "render", "silhouette", "tank_texture", "truth_table"]

COLORS = ("dark", "koi")
SUPERSAMPLE = 4                    # scan lines per pixel row for the anti-aliased coverage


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
