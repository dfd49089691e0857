"""Segmentation stages: hand-made frames with known answers, and accuracy against synthetic ground truth."""
import numpy as np
import pytest
import zarr

from fishflow.core import segment as seg
from fishflow.core import sprites as sp
from fishflow.core import swimming, synthetic


def _tank(h=60, w=80, value=200):
    return np.full((h, w, 3), value, np.uint8)


def test_one_dark_rectangle_gives_its_exact_box_centroid_and_area():
    plate = _tank()
    f = plate.copy()
    f[10:20, 30:50] = 60  # 10 x 20 px fish, centroid (39.5, 14.5)
    labels, b = seg.segment_frames(f[None], plate, min_area=20, edge_fraction=0.5)
    assert list(b["label"]) == [1]
    assert (b["x0"][0], b["y0"][0], b["x1"][0], b["y1"][0]) == (30, 10, 50, 20)
    assert b["area"][0] == 200 and (labels[0] == 1).sum() == 200
    assert b["x"][0] == pytest.approx(39.5) and b["y"][0] == pytest.approx(14.5)
    assert not b["edge"][0]


def test_polarity_roi_wall_margin_and_min_area():
    plate = _tank(value=50)
    f = plate.copy()
    f[30:40, 2:12] = 220  # light blob near the left wall
    f[5:8, 60:63] = 220  # 9 px speck
    f[20:30, 70:80] = 220  # outside the ROI below
    _, b = seg.segment_frames(f[None], plate, polarity="dark", min_area=20)
    assert len(b["frame"]) == 0  # a light fish is invisible to the dark polarity
    _, b = seg.segment_frames(f[None], plate, polarity="light", min_area=20, roi=[0, 0, 65, 60], wall_margin=3)
    assert len(b["frame"]) == 1 and b["area"][0] == 100 and bool(b["edge"][0])


def test_refinement_moves_the_outline_and_makes_no_holes():
    """A pale 12 x 30 px fish (contrast 170, so the outline's cut is 85) with two eyes of contrast 70: one
    inside, which stays, one on the outline, whose outer pixels go; a corner of faint shading (contrast
    30) goes too. The cut used to punch the inner eye out of the mask as well."""
    plate = _tank(value=50)
    f = plate.copy()
    f[20:32, 20:50] = 220
    f[24:26, 24:26] = 120  # the inner eye, 4 px
    f[20:22, 40:42] = 120  # an eye on the top edge, 2 of its 4 px on the outline
    f[31, 49] = 80  # faint shading at a corner
    labels, b = seg.segment_frames(f[None], plate, polarity="light", min_area=20, open_radius=0, close_radius=0)
    m = labels[0] == 1
    assert m[24:26, 24:26].all()
    assert not m[20, 40:42].any() and m[21, 40:42].all()
    assert not m[31, 49]
    assert b["area"][0] == 12 * 30 - 3
    from _segment_reference import reference_segment_frames
    ref, _ = reference_segment_frames(f[None], plate, polarity="light", min_area=20, open_radius=0, close_radius=0)
    assert np.array_equal(ref, labels)


def test_blobs_are_numbered_by_area_and_frames_by_first_frame():
    plate = _tank()
    f = plate.copy()
    f[5:10, 5:10] = 0
    f[30:50, 40:60] = 0
    _, b = seg.segment_frames(np.stack([plate, f]), plate, min_area=10, first_frame=100)
    assert list(b["frame"]) == [101, 101] and list(b["area"]) == [400, 25] and list(b["label"]) == [1, 2]


@pytest.mark.parametrize("size,seed,color", [((640, 480), 0, "dark"), ((640, 480), 1, "koi"),
                                             ((1280, 720), 2, "dark"), ((1280, 720), 3, "koi")])
def test_accuracy_against_ground_truth(size, seed, color):
    w, h = size
    traj = swimming.simulate(240, width=w, height=h, seed=seed)
    sample, _ = synthetic.render(traj, 0, 240, color=color, seed=seed)
    plate = seg.background_plate(sample[::5])
    frames, truth = sample[::4], _[::4]
    labels, b = seg.segment_frames(frames, plate, polarity="dark" if color == "dark" else "light")
    masks = labels == 1
    iou = (masks & truth).sum((1, 2)) / (masks | truth).sum((1, 2))
    ys, xs = np.mgrid[:h, :w]
    cx = (masks * xs).sum((1, 2)) / masks.sum((1, 2))
    cy = (masks * ys).sum((1, 2)) / masks.sum((1, 2))
    tt = synthetic.truth_table(traj)
    err = np.hypot(cx - tt["x"][::4], cy - tt["y"][::4])
    print(f"{w}x{h} seed {seed} {color}: median IoU {np.median(iou):.3f}, median centroid error "
          f"{np.median(err):.2f} px")
    assert np.median(iou) >= 0.95
    assert np.median(err) <= 1.0


def test_sprites_are_centred_and_alpha_is_the_mask():
    frames = np.zeros((1, 50, 60, 3), np.uint8)
    frames[0, 20:30, 25:35] = 255
    masks = frames[..., 0] > 0
    rgba, x0, y0 = sp.crop_sprites(frames, masks, np.array([29.5]), np.array([24.5]), np.array([True]),
                                    size=16, feather=0)
    assert (x0[0], y0[0]) == (30 - 8, 24 - 8) or (x0[0], y0[0]) == (29 - 8, 24 - 8)
    a = rgba[0, ..., 3] > 0
    assert a.sum() == 100 and (rgba[0, ..., :3][a] == 255).all()


@pytest.mark.parametrize("k", [1, 2, 3, 4, 7, 8, 49, 50])
def test_background_plate_is_numpys_median_rounded(k):
    rng = np.random.default_rng(k)
    frames = rng.integers(0, 256, (k, 13, 17, 3), dtype=np.uint8)
    frames[:, :4] = rng.integers(100, 104, (k, 4, 17, 3))  # few values: many middle pairs a half apart
    want = np.median(frames, axis=0).round().astype(np.uint8)
    got = seg.background_plate(frames)
    assert got.dtype == np.uint8 and got.shape == (13, 17, 3)
    assert np.array_equal(got, want)
    if k % 2 == 0:  # the case that can fail: halves, both ways of rounding them
        s = np.sort(frames, axis=0)
        halves = (s[k // 2 - 1].astype(int) + s[k // 2]) % 2 == 1
        assert halves.any()
        assert np.array_equal(seg.background_plate(frames[:, :, ::-1]), want[:, ::-1])  # not contiguous


@pytest.mark.parametrize("k", [2, 5, 50, 255, 256, 301])
def test_background_plate_over_many_pixel_blocks_and_samples(k, monkeypatch):
    """Blocks that end mid-row, and more samples than a uint8 count holds."""
    monkeypatch.setattr(seg, "_PIXEL_BLOCK", 97)
    rng = np.random.default_rng(k)
    frames = rng.integers(0, 256, (k, 21, 19, 3), dtype=np.uint8)
    frames[:, :3] = rng.integers(0, 3, (k, 3, 19, 3))  # the extremes: ties at 0 and at 255
    frames[:, 3:6] = 255 - frames[:, :3]
    frames[:, 6, :, 0] = 7  # one value only
    want = np.median(frames, axis=0).round().astype(np.uint8)
    assert np.array_equal(seg.background_plate(frames), want)


def test_background_plate_of_more_samples_than_a_uint16_count_holds():
    frames = np.random.default_rng(1).integers(0, 256, (70001, 1, 2, 3), dtype=np.uint8)
    frames[:35000, 0, 0] = 9  # one value holds nearly half the samples
    frames[:, 0, 1] = np.random.default_rng(2).integers(0, 4, (70001, 3))  # all 70001 below 128: counts pass 65535
    assert np.array_equal(seg.background_plate(frames), np.median(frames, axis=0).round().astype(np.uint8))


def test_background_plate_from_stored_sample_chunks_by_row_bands_equals_the_whole_median(tmp_path):
    """What ``background`` does: the chunks holding a sample read once each, the bands' medians taken
    from them, joined."""
    import zarr

    from fishflow.store import write_block
    from fishflow.tasks.background import _join_bands, _median_band, _sample_chunk

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (70, 37, 11, 3), dtype=np.uint8)
    loc = str(tmp_path / "frames")
    zarr.create_array(store=loc, shape=frames.shape, chunks=(32, 37, 11, 3), dtype="uint8", compressors=None)
    write_block(loc, 0, frames)
    idx = [0, 5, 31, 32, 33, 69]
    whole = seg.background_plate(frames[idx])
    parts = [_sample_chunk(s, min(70, s + 32), loc, idx) for s in (0, 32, 64)]
    assert [len(p) for p in parts] == [3, 2, 1]
    edges = [0, 5, 20, 37]
    bands = _join_bands([_median_band(parts, a, b) for a, b in zip(edges, edges[1:])])
    assert np.array_equal(bands, whole)


def test_background_median_of_sample_chunks_by_row_bands_equals_the_whole_median():
    """Sample chunks of any sizes, the bands taken from them."""
    from fishflow.tasks.background import _median_band

    rng = np.random.default_rng(0)
    parts = [rng.integers(0, 256, (k, 37, 11, 3), dtype=np.uint8) for k in (3, 1, 4)]
    whole = seg.background_plate(np.concatenate(parts))
    edges = [0, 5, 20, 37]
    bands = np.concatenate([_median_band(parts, a, b) for a, b in zip(edges, edges[1:])])
    assert np.array_equal(bands, whole)


def test_worker_writes_keep_every_chunk(tmp_path):
    # zarr keeps runtime config out of the metadata: a worker's open must re-apply
    # write_empty_chunks, or chunks equal to the fill value are silently not written
    from fishflow.store import open_array, write_block

    z = zarr.create_array(store=str(tmp_path / "a"), shape=(8, 4), chunks=(2, 4), dtype="uint8", fill_value=0)
    assert open_array(str(tmp_path / "a"), "r+").config.write_empty_chunks
    write_block(str(tmp_path / "a"), 0, np.zeros((8, 4), np.uint8))
    assert len(list((tmp_path / "a" / "c").rglob("*"))) >= 4
    assert z.nchunks_initialized == 4


def test_partial_sort_percentile_is_numpys_bit_for_bit():
    # the outline cut is compared exactly with grey levels, so even the last bit must agree
    from fishflow.core.segment import _percentile

    rng = np.random.default_rng(0)
    for n in list(range(1, 60)) + rng.integers(60, 3000, 300).tolist():
        v = rng.integers(0, 256, n).astype(np.uint8)
        assert _percentile(v, 90) == np.percentile(v, 90), n


@pytest.mark.parametrize("polarity", ["dark", "light"])
def test_difference_of_a_block_is_each_frames_own_channel_maximum(polarity):
    """The difference reuses one set of buffers for a whole block: each frame must still get its own."""
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (5, 23, 37, 3), dtype=np.uint8)
    plate = rng.integers(0, 256, (23, 37, 3), dtype=np.uint8)
    a, b = (plate, frames) if polarity == "dark" else (frames, plate)
    want = np.clip(a.astype(int) - b.astype(int), 0, 255).max(axis=-1).astype(np.uint8)
    assert np.array_equal(seg.difference(frames, plate, polarity), want)


def test_blobs_in_the_last_partial_cell_of_a_frame_that_is_not_whole_cells():
    """Frames whose sides are not multiples of the 8-px coarse cell (the real clip is 1160 x 938): fish in
    the partial cells at the right and bottom are found, frame after frame, with their exact boxes."""
    plate = _tank(h=61, w=83)
    frames = np.repeat(plate[None], 3, axis=0)
    frames[0, 50:61, 70:83] = 40  # the bottom-right corner, into the partial cells
    frames[1, 5:15, 10:25] = 40  # elsewhere: the buffers of frame 0 must not leak into frame 1
    frames[2, 52:60, 76:82] = 40
    labels, b = seg.segment_frames(frames, plate, min_area=20, edge_fraction=0.5)
    boxes = {int(f): (x0, y0, x1, y1) for f, x0, y0, x1, y1 in zip(b["frame"], b["x0"], b["y0"], b["x1"], b["y1"])}
    assert len(b["frame"]) == 3
    assert boxes == {0: (70, 50, 83, 61), 1: (10, 5, 25, 15), 2: (76, 52, 82, 60)}
    assert [(labels[i] > 0).sum() for i in range(3)] == [11 * 13, 10 * 15, 8 * 6]


def _hard_scene(rng, h, w, t):
    """Frames of blobs of every size, some cut by the frame border, on a noisy tank; in about half the
    frames two squares 1 px apart, so that one background column lies in both outlines' rings."""
    import cv2

    plate = cv2.GaussianBlur(rng.integers(150, 220, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    frames = np.repeat(plate[None], t, axis=0)
    for i in range(t):
        for _ in range(rng.integers(0, 12)):
            centre = (int(rng.integers(-10, w + 10)), int(rng.integers(-10, h + 10)))
            axes = (int(rng.integers(1, 25)), int(rng.integers(1, 12)))
            v = int(rng.integers(0, 170))
            cv2.ellipse(frames[i], centre, axes, float(rng.uniform(0, 180)), 0, 360, (v, v + int(rng.integers(0, 40)), v), -1)
        if rng.random() < 0.5:
            x, y = int(rng.integers(5, w - 30)), int(rng.integers(5, h - 20))
            frames[i, y:y + 10, x:x + 10] = 20
            frames[i, y:y + 10, x + 11:x + 21] = 30
        frames[i] = np.clip(frames[i] + rng.normal(0, 6, frames[i].shape), 0, 255).astype(np.uint8)
    return frames, plate


def _same_segmentation(frames, plate, **kw):
    from _segment_reference import reference_segment_frames

    want_labels, want = reference_segment_frames(frames, plate, **kw)
    labels, got = seg.segment_frames(frames, plate, **kw)
    assert list(got) == list(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), k
    assert labels.dtype == want_labels.dtype and np.array_equal(labels, want_labels)
    return len(want["frame"])


@pytest.mark.parametrize("seed", range(24))
def test_batched_segmentation_is_the_per_crop_reference_bit_for_bit(seed):
    """Crops of a whole block on one canvas give each crop's own result: frame borders (morphology's
    border), ROI, clean-up radii 0-3, refinement on and off, pixels in two blobs' rings."""
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(30, 130)), int(rng.integers(40, 170))
    frames, plate = _hard_scene(rng, h, w, 6)
    roi = None if seed % 2 else [int(rng.integers(0, 10)), int(rng.integers(0, 10)), w - int(rng.integers(0, 10)),
                                 h - int(rng.integers(0, 10))]
    kw = dict(threshold=int(rng.integers(5, 60)), edge_fraction=[0, 0.3, 0.5, 0.8][seed % 4],
              open_radius=int(rng.integers(0, 4)), close_radius=int(rng.integers(0, 4)),
              min_area=int(rng.integers(1, 80)), polarity=["dark", "light"][seed % 3 == 0], roi=roi,
              wall_margin=int(rng.integers(0, 4)), first_frame=int(rng.integers(0, 100)))
    _same_segmentation(frames, plate, **kw)
    _same_segmentation(frames, plate, threshold=20, min_area=5, open_radius=0, close_radius=0)  # shared rings


@pytest.mark.parametrize("size,color", [((640, 480), "dark"), ((643, 477), "koi")])
def test_batched_segmentation_of_synthetic_frames_is_the_reference(size, color):
    w, h = size
    traj = swimming.simulate(60, width=w, height=h, seed=4)
    frames, _ = synthetic.render(traj, 0, 60, color=color, seed=4)
    plate = seg.background_plate(frames[::3])
    polarity = "dark" if color == "dark" else "light"
    assert _same_segmentation(frames[::4], plate, polarity=polarity) == 15
    _same_segmentation(frames[::4], plate, polarity=polarity, roi=[50, 40, w - 70, h - 33], open_radius=2)


def test_batched_segmentation_of_real_frames_is_the_reference(real_clip):
    import cv2

    cap = cv2.VideoCapture(str(real_clip))
    frames = np.stack([cap.read()[1] for _ in range(24)])
    cap.release()
    plate = seg.background_plate(frames)
    assert _same_segmentation(frames, plate, roi=[0, 0, 955, 938], min_area=100) > 24
    _same_segmentation(frames, plate, threshold=12, min_area=10)


@pytest.mark.parametrize("n_blobs", [1, 50, 5000])
def test_percentiles_of_many_blobs_at_once_are_each_blobs_own(n_blobs):
    """From histograms (few blobs) or by one sort (many, 5000 > 4096): numpy's value, bit for bit."""
    from fishflow.core.segment import _blob_percentiles_90, _percentile

    rng = np.random.default_rng(n_blobs)
    blob = np.concatenate([np.full(int(rng.integers(1, 120)), j) for j in range(1, n_blobs + 1)])
    rng.shuffle(blob)
    values = rng.integers(0, 256, len(blob)).astype(np.uint8)
    want = [_percentile(values[blob == j], 90) for j in range(1, n_blobs + 1)]
    assert np.array_equal(_blob_percentiles_90(blob, values, n_blobs), want)


@pytest.mark.parametrize("seed", range(4))
def test_segment_span_reusing_its_label_buffers_gives_each_blocks_fresh_labels(tmp_path, seed):
    """segment's chunk task writes chunk after chunk from two reused buffers, each zeroed again only in
    its last blobs' boxes (seg.clear_labels): what it stores must be each block's own segmentation."""
    import zarr

    from fishflow.store import read_block, write_block
    from fishflow.tasks.segment import _segment_span

    rng = np.random.default_rng(seed)
    h, w, chunk, n = 70, 90, 4, 19  # the last chunk is short
    frames, plate = _hard_scene(rng, h, w, n)
    floc, lloc = str(tmp_path / "frames"), str(tmp_path / "labels")
    zarr.create_array(store=floc, shape=frames.shape, chunks=(chunk, h, w, 3), dtype="uint8", compressors=None)
    zarr.create_array(store=lloc, shape=(n, h, w), chunks=(chunk, h, w), dtype="uint16")
    write_block(floc, 0, frames)
    kw = dict(polarity="dark", threshold=20, edge_fraction=0.5, open_radius=1, close_radius=1, min_area=5,
              roi=None, wall_margin=2)
    blobs = _segment_span(0, n, floc, plate, lloc, kw, chunk)
    want_labels, want = seg.segment_frames(frames, plate, **kw)
    assert np.array_equal(read_block(lloc, 0, n), want_labels)
    for k in want:
        assert np.array_equal(blobs[k], want[k]), k
    assert len(want["frame"]) > 2 * n  # blobs in most frames: stale labels would show


def test_bbdt_labels_are_opencvs_default_labels():
    """segment_frames labels the coarse cells with BBDT, for its faster statistics; the crops, and so the
    blobs' order, follow the label order of OpenCV's default algorithm (the per-crop code's): they must
    agree, label for label (neither numbers components in pixel raster order)."""
    import cv2

    rng = np.random.default_rng(0)
    for _ in range(400):
        h, w = (int(v) for v in rng.integers(1, 60, 2))
        img = (rng.random((h, w)) < rng.uniform(0.02, 0.7)).astype(np.uint8) * 255
        n, want = cv2.connectedComponents(img, connectivity=8)
        m, got, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(img, 8, cv2.CV_32S, cv2.CCL_BBDT)
        assert m == n and np.array_equal(got, want)
        assert np.array_equal(stats[:, cv2.CC_STAT_AREA], np.bincount(want.ravel(), minlength=n))
