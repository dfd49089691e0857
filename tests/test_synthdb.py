import cv2
import numpy as np
import pytest

from fishflow.core import synthdb
from fishflow.core.geometry import N_BINS, angle_diff, orientation_bin, screen_angle, unit_vector

cv2.setNumThreads(1)


@pytest.mark.parametrize("S", [31, 32])
@pytest.mark.parametrize("angle,expected", [(90, (-6, 0)), (-90, (6, 0)), (180, (0, -6)),
                                            (0, (0, 6))])
def test_rotate_marked_pixel(S, angle, expected):
    c = S // 2
    spr = np.zeros((S, S, 4), np.uint8)
    spr[c, c + 6] = (10, 200, 30, 255)  # 6 px right of the centre
    out = synthdb.rotate_sprite(spr, angle)
    r, col = np.unravel_index(np.argmax(out[..., 3]), out.shape[:2])
    # +90 (counter-clockwise on screen): right of centre -> above the centre (row - 6).
    assert (r - c, col - c) == expected
    assert out[r, col, 3] == 255 and tuple(out[r, col, :3]) == (10, 200, 30)
    assert np.count_nonzero(out[..., 3]) == 1


def test_rotate_keeps_colour_at_soft_edges():
    S = 41
    spr = np.zeros((S, S, 4), np.uint8)
    cv2.ellipse(spr, (20, 20), (15, 5), 0, 0, 360, (60, 120, 240, 255), -1)
    out = synthdb.rotate_sprite(spr, 33.0)
    seen = out[..., 3] > 0
    # premultiplied rotation: partially covered pixels keep the fish colour, not darker
    assert np.abs(out[seen][:, :3].astype(int) - [60, 120, 240]).max() <= 2
    assert abs(int(out[..., 3].sum()) - int(spr[..., 3].sum())) < 0.02 * spr[..., 3].sum()


def _fish_sprite(S, heading):
    """An ellipse body pointing at ``heading`` with a dark head spot."""
    spr = np.zeros((S, S, 4), np.uint8)
    c = S // 2
    cv2.ellipse(spr, (c, c), (14, 5), -heading, 0, 360, (50, 150, 200, 255), -1)
    hx, hy = np.array([c, c]) + 10 * unit_vector(heading)
    cv2.circle(spr, (int(round(hx)), int(round(hy))), 2, (0, 0, 0, 255), -1)
    return spr


def _measured_heading(spr):
    c = spr.shape[0] // 2
    dark = (spr[..., 3] > 200) & (spr[..., :3].max(axis=2) < 40)
    r, col = np.nonzero(dark)
    return float(screen_angle(col.mean() - c, r.mean() - c))


def _motion(modes, headings, areas, valid=None):
    n = len(modes)
    return dict(frame=np.arange(n), valid=np.ones(n, bool) if valid is None else np.asarray(valid),
                heading_deg=np.asarray(headings, float), motion_area=np.asarray(areas, float),
                mode=np.asarray(modes))


def test_select_sources_quantiles_per_mode():
    modes = [0] * 10 + [1] * 3 + [-1] * 2
    areas = list(range(10)) + [50, 40, 60] + [7, 8]
    valid = np.ones(15, bool)
    valid[2] = False
    m = _motion(modes, np.zeros(15), areas, valid)
    got = synthdb.select_sources(m, per_cell=2)
    # position of quantile q among k sorted frames: round(q * k - 0.5), q = 0.25, 0.75.
    # mode 0: 9 valid frames (areas 0, 1, 3..9): positions 2, 6 -> areas 3, 7 -> frames 3, 7;
    # mode 1: areas 40 (frame 11), 50 (10), 60 (12): positions 0, 2 -> frames 11, 12;
    # mode -1: only 2 frames -> both.
    assert list(got) == [3, 7, 11, 12, 13, 14]


def test_select_sources_skips_invalid_and_missing_modes():
    m = _motion([0, 0, 0, 1], [0, 0, 0, 0], [1, np.nan, 3, 4], valid=[True, True, True, False])
    assert list(synthdb.select_sources(m, per_cell=5)) == [0, 2]


@pytest.mark.parametrize("heading", [0.0, 37.0, 200.0])
def test_build_db_covers_every_orientation_with_true_heading(heading):
    S, n = 41, 9
    rgba = np.stack([_fish_sprite(S, heading)] * n)
    m = _motion([0, 0, 0, 1, 1, 1, -1, -1, -1], [heading] * n, np.arange(n) * 10.0)
    frames = synthdb.select_sources(m, per_cell=2)
    db, table = synthdb.build_db(rgba, m, frames, min_per_cell=2)
    assert db.shape == (len(table["image"]), S, S, 4) and db.dtype == np.uint8
    for mode in (-1, 0, 1):
        for b in range(N_BINS):
            cell = (table["mode"] == mode) & (table["orientation_bin"] == b)
            assert np.count_nonzero(cell) >= 2
    np.testing.assert_array_equal(orientation_bin(table["heading_deg"]), table["orientation_bin"])
    np.testing.assert_allclose(angle_diff(heading + table["rotation_deg"], table["heading_deg"]),
                               0, atol=1e-9)
    for i in range(0, len(db), 7):  # the rotated picture really points at heading_deg
        assert abs(angle_diff(_measured_heading(db[i]), table["heading_deg"][i])) < 4


def test_build_db_tops_up_rare_mode():
    S = 21
    rgba = np.stack([_fish_sprite(S, 0.0)] * 6)
    m = _motion([0, 0, 0, 0, 1, 1], np.zeros(6), [1, 2, 3, 4, 5, 6])
    # only one straight frame and no left frame selected; 3 per cell wanted
    db, table = synthdb.build_db(rgba, m, frames=[0], min_per_cell=3)
    assert set(table["mode"].tolist()) == {0, 1}  # no right turns in the video: none made up
    for mode, sources in ((0, 3), (1, 2)):
        for b in range(N_BINS):
            cell = (table["mode"] == mode) & (table["orientation_bin"] == b)
            assert np.count_nonzero(cell) == 3
            assert len(np.unique(table["source_frame"][cell])) == sources
            # a reused source comes back at another heading inside the bin: no duplicates
            pairs = set(zip(table["source_frame"][cell], np.round(table["heading_deg"][cell], 6)))
            assert len(pairs) == 3


def test_contact_sheet_png_decodes():
    rgba = np.stack([_fish_sprite(21, 0.0)] * 2)
    m = _motion([0, -1], [0, 0], [1, 2])
    db, table = synthdb.build_db(rgba, m, [0, 1])
    img = cv2.imdecode(np.frombuffer(synthdb.contact_sheet_png(db, table), np.uint8),
                       cv2.IMREAD_COLOR)
    # two bands of 12 headings: at most 720 px wide, shown near full size on a report page (one row of
    # 24 was 1440 px, shrunk to unreadable)
    assert img is not None and 500 <= img.shape[1] <= 720 and img.shape[0] < img.shape[1] and img.std() > 5
