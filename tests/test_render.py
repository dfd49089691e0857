import numpy as np
import pytest

from fishflow.core.render import composite, render_play, seam_differences


def slow_composite(plate, sprite, x, y):
    """Per-pixel reference: sprite pixel (r, c) lands on frame pixel (cy - S//2 + r, cx - S//2 + c)."""
    out = plate.copy()
    H, W = plate.shape[:2]
    cx, cy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
    for r in range(sprite.shape[0]):
        for c in range(sprite.shape[1]):
            fr, fc = cy - sprite.shape[0] // 2 + r, cx - sprite.shape[1] // 2 + c
            if 0 <= fr < H and 0 <= fc < W:
                a = int(sprite[r, c, 3])
                for ch in range(3):
                    out[fr, fc, ch] = (int(sprite[r, c, ch]) * a + int(plate[fr, fc, ch]) * (255 - a) + 127) // 255
    return out


@pytest.mark.parametrize("seed, S, x, y", [
    (0, 9, 20.0, 15.0),      # inside
    (1, 9, 20.4, 15.6),      # sub-pixel: rounds to (20, 16)
    (2, 8, 0.0, 0.0),        # even size, top-left corner clipped
    (3, 9, 39.5, 29.5),      # bottom-right corner clipped (rounds half up to 40, 30)
    (4, 11, -4.0, 12.0),     # mostly off the left edge
    (5, 9, -30.0, 10.0),     # fully outside
    (6, 9, 20.0, 45.0),      # fully below
])
def test_composite_matches_per_pixel_reference(seed, S, x, y):
    rng = np.random.default_rng(seed)
    plate = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    sprite = rng.integers(0, 256, (S, S, 4), dtype=np.uint8)
    sprite[0, :, 3] = 0
    sprite[1, :, 3] = 255
    before = plate.copy()
    got = composite(plate, sprite, x, y)
    np.testing.assert_array_equal(got, slow_composite(plate, sprite, x, y))
    np.testing.assert_array_equal(plate, before)


def _constant_sprite(value, S=7):
    s = np.zeros((S, S, 4), np.uint8)
    s[..., :3] = value
    s[1:-1, 1:-1, 3] = 255
    s[0, :, 3] = 128
    return s


def test_crossfade_frames_lie_between_outgoing_and_incoming():
    plate = np.full((24, 32, 3), 40, np.uint8)
    sprites = {"v:1": _constant_sprite(200), "v:2": _constant_sprite(200), "v:3": _constant_sprite(200),
               "v:9": _constant_sprite(0), "v:10": _constant_sprite(0), "v:11": _constant_sprite(0),
               "v:12": _constant_sprite(0)}
    nodes = ["v:1", "v:2", "v:3", "v:9", "v:10", "v:11", "v:12"]
    xs = [10.0, 11.0, 12.0, 12.0, 13.0, 14.0, 15.0]
    play = {"node": np.array(nodes), "x": np.array(xs), "y": np.full(7, 12.0),
            "seam": np.array([False, False, False, True, False, False, False])}
    frames = list(render_play(plate, play, sprites.__getitem__, crossfade=3))
    assert len(frames) == 7
    for k in (0, 1, 2, 6):
        np.testing.assert_array_equal(frames[k], composite(plate, sprites[nodes[k]], xs[k], 12.0))
    centre = []
    for k, t in zip((3, 4, 5), range(3)):
        out = composite(plate, sprites["v:3"], xs[k], 12.0).astype(int)
        inc = composite(plate, sprites[nodes[k]], xs[k], 12.0).astype(int)
        f = frames[k].astype(int)
        assert np.all(f >= np.minimum(out, inc)) and np.all(f <= np.maximum(out, inc))
        w = (t + 1) / 4
        np.testing.assert_allclose(f, (1 - w) * out + w * inc, atol=0.5 + 1e-9)
        centre.append(f[12, int(xs[k])].mean())
    # the fade moves monotonically from the outgoing (200) toward the incoming (0) sprite
    assert 200 > centre[0] > centre[1] > centre[2] > 0


def test_no_crossfade_when_disabled_or_at_first_frame():
    plate = np.zeros((16, 16, 3), np.uint8)
    sprites = {"v:0": _constant_sprite(100), "v:5": _constant_sprite(250)}
    play = {"node": np.array(["v:0", "v:5"]), "x": np.array([8.0, 8.0]), "y": np.array([8.0, 8.0]),
            "seam": np.array([True, True])}
    frames = list(render_play(plate, play, sprites.__getitem__, crossfade=0))
    np.testing.assert_array_equal(frames[1], composite(plate, sprites["v:5"], 8.0, 8.0))
    frames = list(render_play(plate, play, sprites.__getitem__, crossfade=2))
    np.testing.assert_array_equal(frames[0], composite(plate, sprites["v:0"], 8.0, 8.0))
    assert not np.array_equal(frames[1], composite(plate, sprites["v:5"], 8.0, 8.0))


def test_seam_differences_hand_worked():
    frames = np.zeros((4, 2, 2, 3), np.uint8)
    frames[1] = 10
    frames[2] = 4
    frames[3, 0] = 250
    diffs = seam_differences(frames, np.array([True, False, True, True]))
    # the seam at frame 0 has no predecessor; |4 - 10| = 6; half the pixels 250 - 4, half 4 - 0
    np.testing.assert_allclose(diffs, [6.0, (246 + 4) / 2])
