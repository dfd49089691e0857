"""The source library: every fish of every track as source material, in runs."""
import cv2
import numpy as np
import pytest

from conftest import committed, fishflow, run_record
from fishflow.core import backbone
from fishflow.core.sprites import crop_sprites
from fishflow.tasks.chunks import source_chunks
from fishflow.core.tracking import REASON_EDGE, REASON_NO_FISH, library, track_blobs


def blob_table(rows):
    """Blobs from (frame, label, x, y, area, edge) rows, with a 10 x 10 box around each centroid."""
    f, lab, x, y, area, edge = (np.array(c) for c in zip(*rows))
    return {"frame": f.astype(np.int64), "label": lab.astype(np.int64), "x": x.astype(float), "y": y.astype(float),
            "area": area.astype(float), "x0": (x - 5).astype(np.int64), "y0": (y - 5).astype(np.int64),
            "x1": (x + 5).astype(np.int64), "y1": (y + 5).astype(np.int64), "edge": edge.astype(bool)}


def two_fish():
    """Fish A swims right over frames 0-5, touching the wall in frame 2; fish B appears in frame 1, is
    missed in frame 3 and swims left; a short fragment (frames 4-5) far away."""
    rows = []
    for f in range(6):
        rows.append((f, 1, 20 + 2 * f, 20, 100, f == 2))
        if f != 3 and f >= 1:
            rows.append((f, 2, 80 - 2 * f, 60, 100, False))
        if f >= 4:
            rows.append((f, 3, 150, 150, 100, False))
    return blob_table(rows)


def test_every_track_is_a_run_after_a_separator_row():
    blobs = two_fish()
    tracks = track_blobs(blobs, gate_px=6, max_gap=2)
    lib = library(tracks, blobs, 6, choice="all", min_frames=3)
    # run 0: fish A, frames 0-5; separator; run 1: fish B, frames 1-5 (the fragment is too short)
    assert lib["run"].tolist() == [0] * 6 + [-1] + [1] * 5
    assert lib["source_frame"].tolist() == [0, 1, 2, 3, 4, 5, -1, 1, 2, 3, 4, 5]
    assert lib["frame"].tolist() == list(range(12))
    assert lib["reason"][2] == REASON_EDGE and lib["reason"][9] == REASON_NO_FISH
    assert lib["valid"].tolist() == [True, True, False, True, True, True, False, True, True, False, True, True]
    assert set(lib["track"][lib["valid"]].tolist()) == {tracks["track"][0], tracks["track"][2]}
    # each valid row holds its own blob
    for r in np.flatnonzero(lib["valid"]):
        b = np.flatnonzero((blobs["frame"] == lib["source_frame"][r]) & (blobs["label"] == lib["label"][r]))
        assert len(b) == 1 and lib["x"][r] == blobs["x"][b[0]]
    # with min_frames 2 the fragment is a run too; 'longest' is the paper's one fish, row = video frame
    assert library(tracks, blobs, 6, choice="all", min_frames=2)["run"].max() == 2
    one = library(tracks, blobs, 6, choice="longest")
    assert one["source_frame"].tolist() == list(range(6)) and set(one["run"].tolist()) == {0}


def test_the_chunks_of_the_video_hold_each_valid_row_once():
    lib = library(track_blobs(two_fish(), gate_px=6, max_gap=2), two_fish(), 6, choice="all", min_frames=3)
    chunks = source_chunks(lib, 6, 4)
    assert [(s, e) for s, e, _ in chunks] == [(0, 4), (4, 6)]
    rows = np.concatenate([r for _, _, r in chunks])
    assert sorted(rows.tolist()) == np.flatnonzero(lib["valid"]).tolist()
    for s, e, r in chunks:
        assert np.all((lib["source_frame"][r] >= s) & (lib["source_frame"][r] < e))


def test_two_fish_in_one_frame_get_their_own_sprite_and_backbone():
    frames = np.full((1, 60, 100, 3), 220, np.uint8)
    labels = np.zeros((1, 60, 100), np.uint16)
    cv2.ellipse(labels[0], (30, 30), (14, 4), 0, 0, 360, 1, -1)   # fish 1 lies along x
    cv2.ellipse(labels[0], (70, 30), (14, 4), 90, 0, 360, 2, -1)  # fish 2 along y, next to it
    frames[0][labels[0] > 0] = 40
    x, y = np.array([30.0, 70.0]), np.array([30.0, 30.0])
    rgba, _, _ = crop_sprites(frames, labels, x, y, np.ones(2, bool), size=48, feather=0, label=np.array([1, 2]),
                              index=np.array([0, 0]))
    for k, lab in enumerate((1, 2)):
        # the alpha is this fish's blob only, though the other one lies inside the crop
        np.testing.assert_array_equal(rgba[k, ..., 3] > 0, labels[0, int(y[k]) - 24:int(y[k]) + 24,
                                                                      int(x[k]) - 24:int(x[k]) + 24] == lab)
    bb = backbone.crop_backbones(labels, np.array([14, 64]), np.array([24, 14]), np.array([46, 76]),
                                np.array([36, 46]), np.ones(2, bool), label=np.array([1, 2]), index=np.array([0, 0]))
    assert bb["ok"].all()
    along = np.abs(bb["points"][:, -1] - bb["points"][:, 0])  # end-to-end extent of each backbone
    assert along[0, 0] > 20 > along[0, 1] and along[1, 1] > 20 > along[1, 0]


def draw_two_fish_clip(folder, n=80, w=200, h=150):
    """Numbered PNGs of two dark fish (ellipses with a darker head) circling counter-clockwise on a light
    tank, at two headings apart: their frames match up to a rotation."""
    folder.mkdir()
    t = np.arange(n)
    for f in t:
        img = np.full((h, w, 3), 210, np.uint8)
        for cx, cy, r, speed, phase in ((60, 70, 35, 0.08, 0.0), (140, 80, 30, 0.1, 1.0)):
            a = phase + speed * f
            px, py = cx + r * np.cos(a), cy - r * np.sin(a)
            heading = np.degrees(a) + (90 if speed > 0 else -90)
            cv2.ellipse(img, (int(px), int(py)), (13, 4), -heading, 0, 360, (50, 50, 50), -1)
            hx, hy = px + 8 * np.cos(np.radians(heading)), py - 8 * np.sin(np.radians(heading))
            cv2.circle(img, (int(hx), int(hy)), 5, (30, 30, 30), -1)
        cv2.imwrite(str(folder / f"{f:04d}.png"), img)


@pytest.mark.slow
def test_a_clip_of_two_fish_pools_both_into_one_library(tmp_path):
    draw_two_fish_clip(tmp_path / "clip")
    store = tmp_path / "store"
    fishflow("run", "loops", "-S", f"source.path={tmp_path / 'clip'}", "-S", "segment.min_area=20",
             "--scheduler", "sync", store=store, check=0)
    rec = run_record(store)["by_id"]
    assert rec["track"]["metrics"]["fish_in_library"] == 2
    fish = committed(store, "track").table("fish")
    motion = committed(store, "posture").table("motion")
    rgba = np.asarray(committed(store, "sprites").array("rgba")[...])
    # both fish give valid library rows, each row a sprite of one fish
    v = np.asarray(motion["valid"], bool)
    assert len(np.unique(np.asarray(fish["track"])[v])) == 2 and v.sum() > 120
    assert np.all(rgba[v, ..., 3].max(axis=(1, 2)) == 255) and np.all(rgba[~v, ..., 3] == 0)
    # every run is one fish; each valid row shows its own video frame
    for r in np.unique(fish["run"][fish["run"] >= 0]):
        assert len(np.unique(fish["track"][(fish["run"] == r) & v])) == 1
    loops = committed(store, "loops").table("loops")
    assert rec["loops"]["metrics"]["transitions_between_runs"] > 0  # the two fish's frames link up
    assert np.all(np.abs(loops["rotation_deg"]) <= 180.0)
