"""What keeps big libraries fast and small keeps the results: posture's helpers against scipy's, the library
measured in blocks of whole runs against measured whole, gateways without full copies against the brute force."""
import numpy as np
from hypothesis import given, settings, strategies as st
from scipy import ndimage as ndi

from fishflow.core import gateways as gw
from fishflow.core import backbone as B
from fishflow.core import posture as P


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), fill=st.floats(0.2, 0.95), seed=st.integers(0, 2**16))
def test_fill_holes_and_distance_transform_are_scipys(h, w, fill, seed):
    mask = np.random.default_rng(seed).random((h, w)) < fill
    assert np.array_equal(B._fill_holes(mask), ndi.binary_fill_holes(mask))
    padded = np.pad(mask, 1)  # the backbone's mask: background all round
    assert np.array_equal(B._edt(padded), ndi.distance_transform_edt(padded))


@settings(max_examples=60, deadline=None)
@given(runs=st.lists(st.integers(1, 30), min_size=0, max_size=12), blocks=st.integers(1, 9))
def test_run_blocks_cut_between_runs_only(runs, blocks):
    run = np.repeat(np.arange(len(runs)), runs)
    spans = P.run_blocks(run, blocks)
    assert [r for a, b in spans for r in range(a, b)] == list(range(len(run)))
    assert all(a == 0 or run[a] != run[a - 1] for a, _ in spans)


def fish_backbones(t, seed, n=16, length=40.0):
    """Backbones of a fish swimming and turning: (t, n, 2) points, thickness, centroids."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.08, t))
    bend = 0.4 * np.sin(np.arange(t) / 7.0)
    centre = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * 1.5, axis=0) + 200
    s = np.linspace(-0.5, 0.5, n) * length
    ang = heading[:, None] + bend[:, None] * s[None, :] / length
    pts = centre[:, None, :] + np.stack([np.cos(ang), np.sin(ang)], -1) * s[None, :, None]
    flip = rng.random(t) < 0.5  # ends A and B as thinning leaves them: in either order
    pts[flip] = pts[flip, ::-1]
    thick = np.where(flip[:, None], [[1.0, 2.0]], [[2.0, 1.0]]) + rng.normal(0, 0.1, (t, 2))
    return pts, thick, pts.mean(axis=1)


def test_measure_library_in_blocks_of_runs_is_measure_library():
    pts, thick, cen = fish_backbones(400, 0)
    valid = np.ones(400, bool)
    valid[[50, 51, 300]] = False
    run = np.repeat(np.arange(5), [90, 130, 1, 99, 80])  # a one-row run, as a separator
    kw = dict(delta=5, threshold_deg=10.0, centred=True, fps_motion_px=1.5, max_jump_deg=90.0)
    whole = P.measure_library(pts, thick, cen, valid, run, **kw)
    parts = [P.measure_library(pts[a:b], thick[a:b], cen[a:b], valid[a:b], run[a:b], frame=np.arange(a, b), **kw)
             for a, b in P.run_blocks(run, 3)]
    joined = P.join_library(parts)
    assert len(P.run_blocks(run, 3)) > 1
    for k, v in whole["motion"].items():
        assert np.array_equal(v, joined["motion"][k], equal_nan=True), k
    assert np.array_equal(whole["backbone"], joined["backbone"], equal_nan=True)
    assert np.array_equal(whole["ctrl"], joined["ctrl"], equal_nan=True)
    assert np.isfinite(whole["motion"]["motion_area"][valid]).mean() > 0.9


def test_gateways_are_the_brute_force_closest_frames():
    rng = np.random.default_rng(3)
    fx = rng.normal(size=(300, 12)).astype(np.float32) + 5
    db = fx[rng.choice(300, 20, replace=False)] + rng.normal(0, 0.3, (20, 12)).astype(np.float32)
    tab = {"image": np.arange(20) + 100, "orientation_bin": rng.integers(0, 2, 20), "mode": rng.integers(-1, 2, 20)}
    mot = {"orientation_bin": rng.integers(-1, 2, 300), "mode": rng.integers(-1, 2, 300)}
    frames = np.arange(300) * 2
    got = gw.find_gateways(db, tab, fx, mot, frames, threshold=2.5, max_per_image=3)
    want = []
    for k in range(20):
        ok = (mot["orientation_bin"] == tab["orientation_bin"][k]) & (mot["mode"] == tab["mode"][k])
        d = np.linalg.norm(fx.astype(float) - db[k], axis=1)
        d[~ok] = np.inf
        near = np.argsort(d, kind="stable")[:3]
        want += [(tab["image"][k], frames[i]) for i in near if d[i] <= 2.5]
    assert sorted(zip(got["image"].tolist(), got["frame"].tolist())) == sorted(want)
