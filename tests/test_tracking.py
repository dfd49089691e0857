import numpy as np
import pytest

from fishflow.core.tracking import choose_fish, track_blobs


def table(rows):
    """Blobs table from rows (frame, label, x, y, area[, edge]); box = 10 px around the centre."""
    cols = {k: [] for k in ("frame", "label", "x", "y", "area", "x0", "y0", "x1", "y1", "edge")}
    for r in rows:
        f, lab, x, y, a = r[:5]
        for k, v in zip(cols, (f, lab, x, y, a, int(x) - 5, int(y) - 5, int(x) + 5, int(y) + 5,
                               r[5] if len(r) > 5 else False)):
            cols[k].append(v)
    return {k: np.array(v) for k, v in cols.items()}


def ids_of(tracks, blobs, label):
    return set(tracks["track"][blobs["label"] == label].tolist())


def test_crossing_blobs_keep_identities():
    # A moves right-down, B left-down on the same rows: they pass 5 px apart between frames 9, 10.
    rows = []
    for f in range(20):
        rows.append((f, 1, 5 + 5 * f, 5 + 5 * f, 500))
        rows.append((f, 2, 100 - 5 * f, 5 + 5 * f, 500))
    blobs = table(rows)
    tr = track_blobs(blobs, gate_px=8)
    a, b = ids_of(tr, blobs, 1), ids_of(tr, blobs, 2)
    assert len(a) == 1 and len(b) == 1 and a != b
    assert not tr["merged"].any()
    # At frame 10 B (50, 55) is nearer A's last position (50, 50) than A (55, 55) is: only the
    # constant-velocity prediction keeps the identities.


def test_merge_ends_tracks_and_new_ones_start():
    rows = []
    for f in range(12):
        if 5 <= f < 8:  # touching: one blob of twice the area between the two fish
            rows.append((f, 1, 50, 50, 1000))
            continue
        d = abs(f - 6.5) * 4
        rows.append((f, 1, 50 - d, 50, 500))
        rows.append((f, 2, 50 + d, 50, 500))
    blobs = table(rows)
    tr = track_blobs(blobs, gate_px=10)
    merged = blobs["area"] == 1000
    assert (tr["merged"] == merged).all() and (tr["track"][merged] == -1).all()
    before = set(tr["track"][blobs["frame"] < 5].tolist())
    after = set(tr["track"][blobs["frame"] >= 8].tolist())
    assert len(before) == 2 and len(after) == 2 and not before & after


def test_two_tracks_claiming_one_blob_is_a_merge():
    rows = [(0, 1, 40, 50, 500), (0, 2, 60, 50, 500), (1, 1, 45, 50, 500), (1, 2, 55, 50, 500),
            (2, 1, 50, 50, 600),  # one blob of ordinary size where both fish are
            (3, 1, 45, 50, 500), (3, 2, 55, 50, 500)]
    blobs = table(rows)
    tr = track_blobs(blobs, gate_px=8, merge_area_factor=1.6)
    assert tr["merged"].tolist() == [False, False, False, False, True, False, False]
    assert len(set(tr["track"][:4].tolist()) & set(tr["track"][5:].tolist())) == 0


def test_gate_and_gap():
    rows = [(0, 1, 10, 10, 500), (1, 1, 13, 10, 500), (3, 1, 19, 10, 500), (4, 1, 60, 10, 500)]
    blobs = table(rows)
    no_gap = track_blobs(blobs, gate_px=8)["track"]
    assert no_gap[0] == no_gap[1] != no_gap[2] != no_gap[3]
    gap = track_blobs(blobs, gate_px=8, max_gap=1)["track"]
    assert gap[0] == gap[1] == gap[2] != gap[3]  # continued over the missed frame 2, not the jump


def test_choose_fish_largest_with_reasons():
    rows = [(0, 1, 10, 10, 500), (0, 2, 40, 10, 700),
            (1, 1, 10, 10, 1200),                     # only a merged blob
            (3, 4, 30, 30, 450, True),               # touches the edge
            (4, 2, 20, 20, 300), (4, 3, 70, 20, 1100)]
    blobs = table(rows)
    tr = track_blobs(blobs, gate_px=5, single_area=500)
    fish = choose_fish(tr, blobs, 5, choice="largest")
    assert fish["reason"].tolist() == [0, 3, 1, 2, 0]
    assert fish["valid"].tolist() == [True, False, False, False, True]
    assert fish["label"].tolist() == [2, 0, 0, 4, 2]
    assert fish["x"][0] == 40 and np.isnan(fish["x"][2]) and fish["track"][2] == -1
    assert (fish["x0"][0], fish["y0"][0], fish["x1"][0], fish["y1"][0]) == (35, 5, 45, 15)
    assert set(fish) == {"frame", "valid", "label", "x", "y", "area", "x0", "y0", "x1", "y1",
                         "track", "reason"}


def test_choose_fish_longest_and_by_id():
    rows = [(f, 1, 10 + f, 10, 500) for f in range(6)] + [(f, 2, 80, 80 + f, 500) for f in range(2, 5)]
    blobs = table(rows)
    tr = track_blobs(blobs, gate_px=5)
    longest = choose_fish(tr, blobs, 7, choice="longest")
    assert longest["valid"].tolist() == [True] * 6 + [False] and (longest["label"][:6] == 1).all()
    other = int(tr["track"][blobs["label"] == 2][0])
    picked = choose_fish(tr, blobs, 7, choice=other)
    assert picked["valid"].tolist() == [False, False, True, True, True, False, False]
    assert picked["reason"].tolist() == [1, 1, 0, 0, 0, 1, 1]
    with pytest.raises(ValueError, match="choice must be"):
        choose_fish(tr, blobs, 7, choice="biggest")


def test_empty_blobs():
    blobs = table([])
    tr = track_blobs(blobs, gate_px=5)
    fish = choose_fish(tr, blobs, 3, choice="longest")
    assert fish["reason"].tolist() == [1, 1, 1] and not fish["valid"].any()


@pytest.mark.slow
def test_real_clip_tracks(real_clip):
    from test_posture import crude_blobs
    blobs, _, n = crude_blobs(real_clip)
    tr = track_blobs(blobs, gate_px=20, max_gap=2)
    _, counts = np.unique(tr["track"][tr["track"] >= 0], return_counts=True)
    assert (counts >= 100).sum() >= 6
    # no track takes two blobs in a frame
    key = tr["frame"][tr["track"] >= 0] * 100000 + tr["track"][tr["track"] >= 0]
    assert len(np.unique(key)) == len(key)
    fish = choose_fish(tr, blobs, n, choice="longest")
    assert fish["valid"].mean() >= 0.8
