"""The video reader: a file and a folder of numbered images give the same frames, in any blocks."""
import cv2
import numpy as np
import pytest

from fishflow.core import swimming, synthetic

from fishflow.io import video
from fishflow.errors import FishflowError


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    traj = swimming.simulate(40, width=320, height=240, seed=3, fps=25)
    frames, _ = synthetic.render(traj, 0, 40, color="dark", seed=3)
    folder = d / "images"
    folder.mkdir()
    for i, f in enumerate(frames):  # lossless, so the folder holds exactly these frames
        cv2.imwrite(str(folder / f"frame_{i + 1}.png"), f)
    w = video.VideoWriter(d / "clip.avi", 25, (320, 240))
    for f in frames:
        w.write(f)
    w.close()
    return frames, folder, d / "clip.avi"


@pytest.mark.parametrize("start, stop, block", [(0, 40, 40), (0, 40, 16), (7, 33, 5), (39, 40, 8)])
def test_blocks_concatenate_to_the_range(clip, start, stop, block):
    frames, folder, avi = clip
    img = video.probe(folder)
    got = np.concatenate([b.copy() for b in video.iter_blocks(img, start, stop, block)])
    assert np.array_equal(got, frames[start:stop])  # numbered 1..40, read in numeric order
    vid = video.probe(avi)
    cap, decoded = cv2.VideoCapture(str(avi)), []
    while True:  # a plain sequential decode, no seeking: what frames start:stop really are
        ok, f = cap.read()
        if not ok:
            break
        decoded.append(f)
    cap.release()
    expected = np.stack(decoded)[start:stop]
    assert np.array_equal(video.read_range(vid, start, stop), expected)
    blocks = np.concatenate([b.copy() for b in video.iter_blocks(vid, start, stop, block)])
    assert np.array_equal(blocks, expected)  # the same decoded frames, however they are split


def test_image_folder_too_short_is_an_error(clip):
    _, folder, _ = clip
    info = video.probe(folder)
    with pytest.raises(video.FishflowError, match="has 40 images"):
        list(video.iter_blocks(info, 30, 45, 8))


def test_blocks_reuse_one_buffer(clip):
    _, folder, _ = clip
    blocks = list(video.iter_blocks(video.probe(folder), 0, 20, 8))
    assert [len(b) for b in blocks] == [8, 8, 4]
    assert np.shares_memory(blocks[0], blocks[1])  # documented: use a block before the next one


def test_two_buffers_take_turns(clip):
    _, folder, _ = clip
    blocks = list(video.iter_blocks(video.probe(folder), 0, 24, 8, buffers=2))
    assert not np.shares_memory(blocks[0], blocks[1]) and np.shares_memory(blocks[0], blocks[2])


def test_source_stores_exactly_the_decoded_frames(clip, tmp_path):
    """The source task decodes spans of chunks and writes each chunk on a second thread while the next
    one decodes: every stored frame is the frame a plain sequential decode gives."""
    from conftest import committed, fishflow

    frames, _, avi = clip
    store = tmp_path / "store"
    fishflow("run", "source", "-S", f"source.path={avi}", "-S", "source.chunk=4",
             "--scheduler", "threads", store=store, check=0)
    cap, decoded = cv2.VideoCapture(str(avi)), []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        decoded.append(f)
    stored = committed(store, "source").load("frames")[...]
    assert np.array_equal(stored, np.stack(decoded))


def test_gif_has_one_palette_so_still_pixels_keep_their_colour(tmp_path):
    """write_gif: every frame, its duration and the loop are stored; with one palette and no dithering,
    the still tank decodes to the same colours in every frame and the fish is close to its RGB."""
    from PIL import Image

    from fishflow.io.video import write_gif

    rng = np.random.default_rng(3)
    tank = cv2.GaussianBlur(rng.integers(150, 220, (120, 160, 3), dtype=np.uint8), (0, 0), 3)
    frames = []
    for k in range(12):
        f = tank.copy()
        cv2.ellipse(f, (30 + 8 * k, 60), (14, 5), 10 * k, 0, 360, (60, 70, 80), -1)
        frames.append(f)
    write_gif(tmp_path / "a.gif", frames, 80)
    im = Image.open(tmp_path / "a.gif")
    assert im.n_frames == 12 and im.info["loop"] == 0 and im.info["duration"] == 80
    decoded = []
    for k in range(12):
        im.seek(k)
        decoded.append(np.asarray(im.convert("RGB"), np.int16))
    still = np.all([np.all(f == tank, axis=2) for f in frames], axis=0)  # pixels no frame's fish covers
    assert still.mean() > 0.5
    for d in decoded[1:]:
        assert np.array_equal(d[still], decoded[0][still])
    err = np.mean([np.abs(d - f).mean() for d, f in zip(decoded, frames)])
    assert err < 3, err
    with pytest.raises(FishflowError, match="no frames"):
        write_gif(tmp_path / "b.gif", [], 80)


@pytest.mark.parametrize("frames", [[0, 1, 2], [3, 20, 21, 39], [0, 17, 18, 35, 39], [5], [], [30, 5, 5]])
def test_read_frames_gives_the_sequentially_decoded_frames(clip, tmp_path, frames):
    """Frames near the last one (decoded forward) and far from it (a seek), from an MJPG AVI, an mp4
    whose frames depend on those before them, and a folder: each equal to a plain sequential decode."""
    images, folder, avi = clip
    mp4 = tmp_path / "clip.mp4"
    w = video.VideoWriter(mp4, 25, (320, 240))
    for f in images:
        w.write(f)
    w.close()
    for path in (avi, mp4, folder):
        cap, decoded = cv2.VideoCapture(str(path)), []
        if path == folder:
            decoded = list(images)
        while path != folder:
            ok, f = cap.read()
            if not ok:
                break
            decoded.append(f)
        cap.release()
        got = video.read_frames(video.probe(path), frames)
        assert got.shape == (len(frames), 240, 320, 3)
        assert np.array_equal(got, np.stack(decoded)[frames] if frames else got), path
        if path != folder and frames:  # the MJPG file's frames by stream copy; the mp4's cannot be
            out = np.zeros_like(got)
            assert video._remuxed_frames(video.probe(path), frames, out) == (path == avi), path
            assert path != avi or np.array_equal(out, got)
