"""The one module that owns video I/O (OpenCV capture and writing).

A source is a video file OpenCV can read (avi, mp4, mov, ...) or a folder of numbered images. Frames are
uint8 BGR arrays (row, col, 3).
"""
from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

# FFmpeg's own log lines (e.g. "[mjpeg] overread") would bury the one-line error of a corrupt file.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import FishflowError

__all__ = ["VideoInfo", "probe", "fingerprint", "frame_count", "read_range", "iter_blocks", "VideoWriter", "write_gif",
           "IMAGE_EXTS"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class VideoInfo:
    path: str
    kind: str  # "video" or "images"
    n_frames: int
    width: int
    height: int
    fps: float
    files: tuple = ()
    fourcc: str = ""  # the video stream's codec tag, as OpenCV reports it


def _numbered_images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS]

    def num(p):
        m = re.findall(r"\d+", p.stem)
        return (int(m[-1]) if m else -1, p.name)

    return sorted(files, key=num)


def probe(path, fps_default: float = 25.0) -> VideoInfo:
    """Open a source and check that every frame it claims can be read.

    Raises
    ------
    FishflowError
        Missing path, not a video, zero frames, or a truncated file (fewer readable frames than its
        header says).
    """
    p = Path(path)
    if not p.exists():
        raise FishflowError(f"source video {p} does not exist (give a video file or a folder of numbered "
                            f"images: source.path)")
    if p.is_dir():
        files = _numbered_images(p)
        if not files:
            raise FishflowError(f"source folder {p} has no images ({', '.join(IMAGE_EXTS)})")
        first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise FishflowError(f"source image {files[0]} cannot be read")
        return VideoInfo(str(p), "images", len(files), first.shape[1], first.shape[0], fps_default,
                         tuple(str(f) for f in files))
    cap = cv2.VideoCapture(str(p))
    try:
        if not cap.isOpened():
            raise FishflowError(f"source {p} is not a video OpenCV can read (avi, mp4, mov, ... or a "
                                "folder of numbered images)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or fps_default
        ok, frame = cap.read()
        if n <= 0 or not ok:
            raise FishflowError(f"source {p} has zero readable frames")
        # Verify the header's count: the last frame must be readable (truncated files fail here).
        if n > 1:
            cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
            ok, _ = cap.read()
            if not ok:
                readable = _count_sequential(p)
                raise FishflowError(f"source {p} is truncated or corrupt: its header says {n} frames, "
                                    f"only {readable} can be read")
        return VideoInfo(str(p), "video", n, w or frame.shape[1], h or frame.shape[0], fps, fourcc=_fourcc(cap))
    finally:
        cap.release()


def frame_count(path) -> int:
    """The frames a video file's header says it holds (0 where OpenCV cannot open it): how a writer's
    output is checked, since ``cv2.VideoWriter`` says nothing when a write fails."""
    cap = cv2.VideoCapture(str(path))
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if cap.isOpened() else 0
    finally:
        cap.release()


def _count_sequential(p: Path) -> int:
    cap = cv2.VideoCapture(str(p))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def fingerprint(path) -> dict:
    """Size plus a content hash: whole files up to 4 MiB, 16 sampled 64 KiB blocks of larger ones; for a
    folder, every file's name, size and modification time plus the content of a sample of files.
    Replacing the input changes it; reading it stays cheap. A single file's name is not part of it,
    so a renamed or moved copy of a video keeps its cached results."""
    p = Path(path)
    folder = p.is_dir()
    files = _numbered_images(p) if folder else [p]
    h = hashlib.sha256()
    total = 0
    for f in files:
        st = f.stat()
        total += st.st_size
        h.update(f"{f.name if folder else ''}\0{st.st_size}\0{st.st_mtime_ns if folder else ''}\0".encode())
    for f in files if len(files) <= 64 else files[:: max(1, len(files) // 64)] + [files[-1]]:
        size = f.stat().st_size
        with open(f, "rb") as fh:
            if size <= 4 << 20:
                h.update(fh.read())
                continue
            for off in np.linspace(0, size - 65536, 16).astype(np.int64):
                fh.seek(int(off))
                h.update(fh.read(65536))
    return {"size": total, "n_files": len(files), "sha256_sampled": h.hexdigest()[:32]}


def read_range(info: VideoInfo, start: int, stop: int) -> np.ndarray:
    """Frames ``start:stop`` as uint8 (n, row, col, 3); seeks, and verifies the position it reached."""
    if stop <= start:
        return np.empty((0, info.height, info.width, 3), np.uint8)
    blocks = iter_blocks(info, start, stop, stop - start)
    try:
        return next(blocks)  # the only block: nothing else will overwrite its buffer
    finally:
        blocks.close()


_SEEK_BACK = 16  # OpenCV's FFmpeg seek lands this many frames early and decodes forward to the frame
# codec tags of plain Motion JPEG, whose every frame is coded on its own (no frame depends on another);
# not the Avid and other variants, whose decoding may depend on what the container holds besides the packets
_INTRA_ONLY = frozenset({"MJPG", "mjpg", "jpeg"})


def _fourcc(cap) -> str:
    v = int(cap.get(cv2.CAP_PROP_FOURCC))
    return bytes((v >> s) & 255 for s in (0, 8, 16, 24)).decode("latin-1")


def _remuxed_frames(info: VideoInfo, frames, out) -> bool:
    """Decode the frames numbered ``frames`` of a Motion JPEG video into ``out`` by stream copy; False,
    with ``out`` to be filled another way, for any other codec, when a seek lands elsewhere, or when this
    OpenCV cannot copy a stream (``VIDEOWRITER_PROP_RAW_VIDEO`` came with OpenCV 4.9).

    Reaching a far frame, OpenCV's seek decodes the ``_SEEK_BACK`` frames before it and drops them, so a
    sample of 50 frames decodes about 850. Here a capture in raw mode (``CAP_PROP_FORMAT = -1``) reads each
    asked frame's packet as it is stored, its seeks reading the packets before it without decoding them;
    the packets go unchanged into a temporary AVI (a stream copy), which is decoded in one pass: the same
    decoder on the same packets, so the same pixels as a seek and read (``tests/test_video.py``; the one
    pass also checks every sampled frame against the chunk task that decodes it, ``tasks/source.py``).
    """
    copy = getattr(cv2, "VIDEOWRITER_PROP_RAW_VIDEO", None)
    if info.fourcc not in _INTRA_ONLY or copy is None:
        return False
    try:
        fd, tmp = tempfile.mkstemp(prefix="fishflow-remux-", suffix=".avi")
    except OSError:  # no writable temporary folder: the plain decode
        return False
    os.close(fd)
    try:
        if not _copy_packets(info, frames, tmp, copy):
            return False
        cap = cv2.VideoCapture(tmp, cv2.CAP_FFMPEG)
        # POSIX: the open capture keeps reading it, and a kill from here on leaves no file behind
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        try:
            for k in range(len(frames)):
                ok, frame = cap.read(out[k])
                if not ok or frame is None:
                    return False
                if frame.ndim == 2:
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                if frame.shape != out[k].shape:
                    return False
                if not np.shares_memory(frame, out[k]):
                    out[k] = frame
            return not cap.grab()  # as many frames as packets, no more
        finally:
            cap.release()
    except cv2.error:
        return False
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _copy_packets(info: VideoInfo, frames, dest, copy) -> bool:
    """Write the packets of the frames numbered ``frames``, unchanged, into the AVI ``dest``; False where
    raw mode is refused or a seek lands elsewhere."""
    raw = cv2.VideoCapture(info.path, cv2.CAP_FFMPEG)
    try:
        if not raw.isOpened() or not raw.set(cv2.CAP_PROP_FORMAT, -1):
            return False
        w = cv2.VideoWriter(dest, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"MJPG"), float(info.fps),
                            (info.width, info.height), [copy, 1])
        try:
            if not w.isOpened():
                return False
            pos = 0  # the frame whose packet the next read gives
            for f in frames:
                if f < pos or f - pos > _SEEK_BACK:
                    raw.set(cv2.CAP_PROP_POS_FRAMES, f)
                    if int(raw.get(cv2.CAP_PROP_POS_FRAMES)) != f:
                        return False
                    pos = f
                while pos < f:  # near frames: their packets read, not decoded
                    if not raw.grab():
                        return False
                    pos += 1
                ok, packet = raw.read()
                if not ok or packet is None or not packet.size:
                    return False
                w.write(packet)
                pos = f + 1
            return True
        finally:
            w.release()
    finally:
        raw.release()


def read_frames(info: VideoInfo, frames) -> np.ndarray:
    """The frames numbered ``frames`` (increasing) as uint8 (k, row, col, 3), one capture for all: a
    frame near the last one read is reached by decoding forward (``grab``), a far one by a seek whose
    position is verified, as :func:`iter_blocks` verifies it. Once a seek lands elsewhere, the rest are
    reached by decoding forward from the start, as :func:`iter_blocks` then does. A plain Motion JPEG
    video's frames come by stream copy instead (:func:`_remuxed_frames`), with the same pixels."""
    frames = [int(f) for f in frames]
    out = np.empty((len(frames), info.height, info.width, 3), np.uint8)
    if info.kind == "images" or not frames:
        for k, f in enumerate(frames):
            out[k] = read_range(info, f, f + 1)[0]
        return out
    if _remuxed_frames(info, frames, out):
        return out
    cap = cv2.VideoCapture(info.path)
    pos, seek = 0, True  # the frame the next read gives; whether seeks land where they are asked
    try:
        for k, f in enumerate(frames):
            if f < pos or (seek and f - pos > _SEEK_BACK):  # a seek costs about as many decodes as it lands early
                if seek:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, f)
                    seek = int(cap.get(cv2.CAP_PROP_POS_FRAMES)) == f
                if seek:
                    pos = f
                else:  # inexact seek: from the start, decoding forward from now on
                    cap.release()
                    cap, pos = cv2.VideoCapture(info.path), 0
            ok = True
            while ok and pos < f:
                ok, pos = cap.grab(), pos + 1
            frame = None
            if ok:
                ok, frame = cap.read(out[k])
                pos = f + 1
            if not ok or frame is None:
                raise FishflowError(f"source {info.path}: frame {f} cannot be read (truncated?)")
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            if not np.shares_memory(frame, out[k]):
                out[k] = frame
    finally:
        cap.release()
    return out


def iter_blocks(info: VideoInfo, start: int, stop: int, block: int, *, buffers: int = 1):
    """Frames ``start:stop`` in consecutive blocks of ``block`` frames (the last may be shorter).

    The file is opened and seeked once; blocks are decoded into ``buffers`` buffers in turn, so a
    yielded block stays intact until ``buffers`` more have been asked for (one: a consumer must use
    or copy a block before asking for the next; two: it can write a block out while the next one
    decodes). Seeking is verified; an inexact seek decodes forward instead.
    """
    rows = min(block, max(0, stop - start))
    bufs = [np.empty((rows, info.height, info.width, 3), np.uint8) for _ in range(max(1, buffers))]
    turn = itertools.cycle(bufs)
    if info.kind == "images":
        for b0 in range(start, stop, block):
            out = next(turn)[:min(block, stop - b0)]
            files = info.files[b0:b0 + len(out)]
            if len(files) < len(out):
                raise FishflowError(f"source folder {info.path} has {len(info.files)} images; frame "
                                    f"{b0 + len(files)} was asked for")
            for i, f in enumerate(files):
                img = cv2.imread(f, cv2.IMREAD_COLOR)
                if img is None or img.shape[:2] != (info.height, info.width):
                    raise FishflowError(f"source image {f} cannot be read or has another size")
                out[i] = img
            yield out
        return
    cap = cv2.VideoCapture(info.path)
    try:
        if start:
            cap.set(cv2.CAP_PROP_POS_FRAMES, start)
            if int(cap.get(cv2.CAP_PROP_POS_FRAMES)) != start:  # inexact seek: decode forward instead
                cap.release()
                cap = cv2.VideoCapture(info.path)
                for _ in range(start):
                    cap.grab()
        for b0 in range(start, stop, block):
            out = next(turn)[:min(block, stop - b0)]
            for i in range(len(out)):
                ok, frame = cap.read(out[i])  # decodes in place when the frame is BGR of this size
                if not ok:
                    raise FishflowError(f"source {info.path}: frame {b0 + i} cannot be read (truncated?)")
                if frame.ndim == 2:
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                if not np.shares_memory(frame, out[i]):
                    out[i] = frame
            yield out
    finally:
        cap.release()


class VideoWriter:
    """Write BGR frames to a video file that plays everywhere.

    - ``.mp4`` / ``.mov``: H.264 (libx264 through PyAV), yuv420p, the index at the front (faststart),
      which every browser plays as it downloads;
    - ``.webm``: VP9 (libvpx-vp9 through PyAV);
    - ``.avi``: Motion JPEG (OpenCV), the format the readers here seek fastest in.

    yuv420p needs even sides: an odd-sized frame is padded by one row or column (the edge repeated).
    """

    _CODECS = {".mp4": "libx264", ".mov": "libx264", ".webm": "libvpx-vp9"}

    def __init__(self, path, fps, size):
        path = str(path)
        ext = os.path.splitext(path)[1].lower()
        if ext not in (".avi", *self._CODECS):
            raise FishflowError(f"cannot write video {path}: name it .mp4 or .mov (H.264), .webm (VP9) or .avi "
                                "(Motion JPEG)")
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.size = (int(size[0]), int(size[1]))
        self._cv = self._av = None
        if ext == ".avi":
            self._cv = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), float(fps), self.size)
            if not self._cv.isOpened():
                raise FishflowError(f"cannot write video {path}")
            return
        import av
        from fractions import Fraction

        try:
            options = {"movflags": "+faststart"} if ext != ".webm" else {}
            self._av = av.open(path, "w", options=options)
            stream = self._av.add_stream(self._CODECS[ext], rate=Fraction(float(fps)).limit_denominator(1001))
        except (OSError, ValueError, av.error.FFmpegError) as e:
            raise FishflowError(f"cannot write video {path}: {e}") from None
        stream.width, stream.height = self.size[0] + self.size[0] % 2, self.size[1] + self.size[1] % 2
        stream.pix_fmt = "yuv420p"
        # ultrafast: the tank is still and the fish small, so the faster presets cost little in size, and
        # encoding stays about as fast as compositing the frame
        stream.options = ({"crf": "20", "preset": "ultrafast"} if ext != ".webm"
                          else {"crf": "32", "b": "0", "deadline": "realtime", "cpu-used": "8"})
        self._stream = stream

    def write(self, frame):
        frame = np.ascontiguousarray(frame[..., :3])
        if self._cv is not None:
            self._cv.write(frame)
            return
        import av

        w, h = self._stream.width, self._stream.height
        if frame.shape[1] != w or frame.shape[0] != h:
            frame = cv2.copyMakeBorder(frame, 0, h - frame.shape[0], 0, w - frame.shape[1], cv2.BORDER_REPLICATE)
        # OpenCV's conversion to planar 4:2:0 is several times faster than the encoder's own
        yuv = av.VideoFrame.from_ndarray(cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_I420), format="yuv420p")
        for packet in self._stream.encode(yuv):
            self._av.mux(packet)

    def close(self):
        if self._cv is not None:
            self._cv.release()
        elif self._av is not None:
            for packet in self._stream.encode():
                self._av.mux(packet)
            self._av.close()
            self._av = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_gif(path, frames, duration_ms, *, palette_samples=16):
    """Write RGB frames (each (row, col, 3) uint8) as a looping GIF animation.

    One 256-colour palette serves the whole animation (median cut over a mosaic of up to
    ``palette_samples`` evenly spaced frames), with no dithering: a pixel that does not change
    keeps its index from frame to frame, so the GIF stores only what changes (the fish over a
    still tank). A palette per frame, as Pillow makes by default, changes every index of every
    frame. Measured on the default run's 153-frame 320x240 preview: 0.29 s and 0.23 MB, against
    3.37 s and 10.49 MB with a palette per frame (imageio over Pillow, as ``render`` wrote it
    before), at a mean absolute error of 1.60 against 0.65 grey levels.
    """
    from PIL import Image

    frames = [np.asarray(f, np.uint8) for f in frames]
    if not frames:
        raise FishflowError(f"cannot write GIF {path}: no frames")
    picks = frames[::max(1, len(frames) // max(1, palette_samples))][:max(1, palette_samples)]
    palette = Image.fromarray(np.concatenate(picks, axis=0)).quantize(256, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    images[0].save(str(path), format="GIF", save_all=True, append_images=images[1:], duration=duration_ms,
                   loop=0)
