"""``segment.polarity: auto``: whether the fish is darker or lighter than the tank, decided from the frames
sampled for the plate (the stage, on synthetic and real footage; the one pass against the segment task is
in test_one_pass.py)."""
import doctest

import numpy as np
import pytest

from conftest import committed
from fishflow.core import segment as seg
from fishflow.core import polarity as pol
from fishflow.core import swimming, synthetic


def test_the_stage_examples_hold():
    """The examples of ``auto_polarity``: noise, a lamp that dims in most frames, a glint, an empty tank."""
    result = doctest.testmod(pol, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 10 and result.failed == 0


def _plain_evidence(frames, plate, threshold, roi):
    """The counts of ``pol.polarity_evidence`` written out in integers, frame by frame."""
    h, w = plate.shape[:2]
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else roi
    base = plate[y0:y1, x0:x1].astype(np.int16)
    out = []
    for f in frames:
        d = f[y0:y1, x0:x1].astype(np.int16) - base
        d -= np.round(np.median(d[::4, ::4].reshape(-1, 3), axis=0)).astype(np.int16)
        out.append((np.count_nonzero(d.min(axis=2) <= -threshold), np.count_nonzero(d.max(axis=2) >= threshold)))
    return np.array(out)


@pytest.mark.parametrize("seed", range(6))
def test_evidence_counts_are_the_plain_integer_counts(seed):
    """Random frames with lighting shifts of up to +-80 grey levels (beyond the threshold too), per channel,
    with and without a region of interest."""
    rng = np.random.default_rng(seed)
    h, w = rng.integers(8, 50, 2)
    plate = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    shift = rng.integers(-80, 81, (4, 1, 1, 3))
    frames = np.clip(plate[None].astype(int) + shift + rng.integers(-50, 50, (4, h, w, 3)), 0, 255).astype(np.uint8)
    threshold = int(rng.integers(1, 60))
    roi = None if seed % 2 else [1, 2, int(w) - 1, int(h) - 3]
    got = pol.polarity_evidence(frames, plate, threshold=threshold, roi=roi)
    assert got.dtype == np.int64 and got.shape == (4, 2)
    assert np.array_equal(got, _plain_evidence(frames, plate, threshold, roi))


@pytest.mark.parametrize("color, size, want", [("dark", (320, 240), "dark"), ("koi", (320, 240), "light"),
                                               ("koi", (640, 480), "light")])
def test_auto_polarity_of_the_synthetic_fish(color, size, want):
    """The frames a plate is made of, with the synthetic clip's flicker and noise: every frame votes for the
    fish's side."""
    traj = swimming.simulate(120, width=size[0], height=size[1], seed=5)
    frames = np.concatenate([synthetic.render(traj, i, i + 1, color=color, seed=5)[0] for i in range(0, 120, 6)])
    choice = pol.auto_polarity(frames, seg.background_plate(frames))
    assert choice.polarity == want
    assert (choice.light_frames if want == "light" else choice.dark_frames) == len(frames)
    other = choice.dark_px if want == "light" else choice.light_px
    assert max(choice.dark_px, choice.light_px) > 20 * max(other, 1)


def test_a_tank_lit_unevenly_from_frame_to_frame_still_gives_the_fish():
    """A dark fish whose frames are lit 40 grey levels brighter than the plate in three of five: the plain
    count would see the whole tank as lighter in those (three votes for ``light``)."""
    traj = swimming.simulate(50, width=320, height=240, seed=2)
    frames = np.concatenate([synthetic.render(traj, i, i + 1, color="dark", seed=2)[0] for i in range(0, 50, 10)])
    plate = seg.background_plate(frames)
    frames[1:4] = np.minimum(frames[1:4].astype(int) + 40, 255).astype(np.uint8)
    assert pol.auto_polarity(frames, plate).polarity == "dark"


def test_choose_polarity_votes_per_frame():
    ev = np.array([[0, 900], [5, 800], [4000, 0], [10, 20], [0, 850]])  # one glint frame, one without a fish
    c = pol.choose_polarity(ev, min_area=60)
    assert (c.polarity, c.light_frames, c.dark_frames, c.frames) == ("light", 3, 1, 5)
    assert (c.dark_px, c.light_px) == (5.0, 800.0)
    assert pol.choose_polarity(np.zeros((0, 2)), min_area=60).polarity == "dark"
    assert pol.choose_polarity([[100, 0], [0, 100]], min_area=60).polarity == "dark"  # a tie: the usual setting


def test_segment_frames_needs_the_polarity_decided():
    plate = np.full((40, 40, 3), 100, np.uint8)
    with pytest.raises(ValueError, match="auto_polarity"):
        seg.segment_frames(plate[None], plate, polarity="auto")


def test_the_real_clip_is_dark_fish_on_a_light_tank(real_store):
    """The shared clip (eight zebrafish on white, a transparent box at the right edge): every sampled frame
    votes dark, and the run log says so."""
    c = committed(real_store, "segment")
    assert c.meta["metrics"]["polarity_light"] == 0
    assert c.meta["metrics"]["polarity_votes_dark"] == 50 and c.meta["metrics"]["polarity_votes_light"] == 0
    assert any(n.startswith("polarity auto -> dark (dark fish on a light tank") for n in c.meta["notes"])
