"""Task ``render``: the play list composited on the clean tank, crossfading at seams; mp4 and GIF."""
from __future__ import annotations

import cv2
import numpy as np

from ..core import render as rd
from ..engine.registry import task
from ..errors import FishflowError
from ..io.video import VideoWriter, write_gif
from ..store import local_output, open_array, read_rows
from .world import sprite_lookup


def encode(frames, shape, fps, mp4_path, gif_path, *, stride, scale, max_gif):
    """Write the BGR ``frames`` (of ``shape``) to the mp4 and every ``stride``-th of them, at most
    ``max_gif``, scaled by ``scale``, to the GIF; yields each frame once it is written."""
    h, w = shape[:2]
    gif = []
    with local_output(mp4_path) as mp4_file, VideoWriter(mp4_file, fps, (w, h)) as out:
        for k, frame in enumerate(frames):
            out.write(frame)
            if k % stride == 0 and len(gif) < max_gif:
                small = cv2.resize(frame, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_AREA)
                gif.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
            yield frame
    with local_output(gif_path) as gif_file:
        write_gif(gif_file, gif, 1.0 / fps * stride * 1000)


def video_outputs(ctx, what="play list"):
    """The ``render`` params, the play list, the source info and the locations of the mp4 and the GIF of a
    render task; an empty play list is refused."""
    play = ctx.input("play")
    if not len(play["frame"]):
        raise FishflowError(f"the {what} is empty: nothing to render")
    return ctx.params["render"], play, ctx.input("info"), ctx.out.file("mp4", "mp4"), ctx.out.file("gif", "gif")


def _render(play, plate, rgba_loc, db_loc, fps, mp4_path, gif_path, crossfade, stride, scale, max_gif, source):
    x, y, rows = source
    # only the sprites the play list and the seam scale show: a library's are 0.45 GB at 36,000 rows
    shown = {int(n[2:]) for n in play["node"] if n.startswith("v:")}
    need = np.array(sorted(shown | set(np.asarray(rows).tolist()) | set((np.asarray(rows) + 1).tolist())), np.int64)
    have = {r: k for k, r in enumerate(need.tolist())}
    picked = read_rows(rgba_loc, need)
    rgba = _Rows(picked, have)
    get_sprite = sprite_lookup(rgba, np.asarray(open_array(db_loc, "r")[...]))

    seams = np.asarray(play["seam"], bool)
    diffs, prev = [], None
    for frame in encode(rd.render_play(plate, play, get_sprite, crossfade=crossfade), plate.shape, fps, mp4_path,
                        gif_path, stride=stride, scale=scale, max_gif=max_gif):
        if prev is not None:
            diffs.append(float(cv2.absdiff(frame, prev).mean()))
        prev = frame
    diffs = np.array(diffs)
    base = rd.consecutive_differences(plate, lambda r: rgba[r], x, y, rows)
    return diffs, base, seams[1:]


class _Rows:
    """Rows of an array read by row number: ``rows[r]`` is row ``r`` of the rows ``index`` holds."""

    def __init__(self, data, index):
        self.data, self.index = data, index

    def __getitem__(self, r):
        return self.data[self.index[int(r)]]


def consecutive_rows(motion, most=300):
    """Up to ``most`` rows ``r``, evenly spread, whose next row is the fish's next frame (both valid)."""
    frame, valid = np.asarray(motion["frame"], np.int64), np.asarray(motion["valid"], bool)
    rows = np.flatnonzero(valid[:-1] & valid[1:] & (np.diff(frame) == 1))
    return rows[np.linspace(0, len(rows) - 1, min(most, len(rows))).astype(np.int64)] if len(rows) else rows


@task("render", inputs=("play", "plate", "rgba", "db", "info", "motion"), outputs={"mp4": "mp4", "gif": "gif"},
      sections=("render",))
def render(ctx):
    """Composite every frame's sprite on the clean tank, crossfading at seams; mp4 and a GIF preview."""
    p, play, info, mp4, gif = video_outputs(ctx)
    motion = ctx.input("motion")
    source = (np.asarray(motion["x"], float), np.asarray(motion["y"], float), consecutive_rows(motion))
    (diffs, cons, seams), = ctx.compute([ctx.delayed(
        _render, play, np.asarray(ctx.input("plate")), ctx.input_location("rgba"), ctx.input_location("db"),
        float(info["fps"]), mp4, gif, p.crossfade, p.gif_stride, p.gif_scale, p.gif_max_frames, source,
        part="frames")], progress=False)
    # the scale of a seam: how much the frame changes when the source video simply plays on
    base = float(np.percentile(cons, 95)) if cons.size else float("nan")
    at_seams = diffs[seams]
    ctx.metric("frames", len(play["frame"]))
    ctx.metric("consecutive_p95", base)
    ctx.metric("seam_worst", float(at_seams.max()) if at_seams.size else 0.0)
    ctx.metric("seams_within_p95", float(np.mean(at_seams <= base)) if at_seams.size else 1.0)
