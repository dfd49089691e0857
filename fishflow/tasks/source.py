"""Task ``source``: a video (or the synthetic clip) into the store; and what its chunk tasks do in the one pass."""
from __future__ import annotations

import contextlib
import hashlib

import numpy as np

from ..core import swimming, synthetic
from ..engine.registry import task
from ..errors import FishflowError
from ..io import video
from ..store import write_behind
from .background import _join_bands


def _source_fingerprint(p):
    src = p["source"]
    if not src.path:
        return None
    info = video.probe(src.path)  # bad input is reported before anything runs
    return {**video.fingerprint(src.path), "n_frames": info.n_frames}


def _source_key_params(values):
    """A real video's frames depend on its content, which the key holds (its fingerprint), not on where
    it lies nor on the synthetic clip's settings: drop those from the key, so a moved or renamed
    video (a params file's path resolved from another checkout) keeps its cached results."""
    if values.get("source.path"):
        return {k: v for k, v in values.items() if not k.startswith("synthetic.") and k != "source.path"}
    return values


def _digest(frame) -> bytes:
    return hashlib.sha1(np.ascontiguousarray(frame)).digest()


def _digests(frames):
    """One digest per frame: what a chunk task checks its own decode of a sampled frame against."""
    return [_digest(f) for f in frames]


class _OnePass:
    """What a chunk task of the one pass (:func:`ingest_one_pass`) does with each block of frames it
    stores: segments it (``tasks.segment.BlockSegmenter``) against the plate (its bands of rows, joined),
    and compares the frames sampled for the plate that lie in it with those samples as decoded before
    (by digest: the samples themselves never travel to the chunk tasks)."""

    def __init__(self, pass_args, chunk, write):
        make, plate_bands, labels_loc, kw, choice, self.idx, digests, own = pass_args
        if choice is not None:  # segment.polarity auto, decided from the samples
            kw = {**kw, "polarity": choice.polarity}
        self.segmenter = make(_join_bands(plate_bands), labels_loc, kw, chunk, write)
        flat = [d for part in digests for d in part]
        self.digests = [flat[k] for k in own]
        self.same = True

    def __call__(self, start, block):
        for f, d in zip(self.idx, self.digests):
            if start <= f < start + len(block):
                self.same = self.same and _digest(block[f - start]) == d
        self.segmenter(start, block)

    def result(self):
        return self.segmenter.table(), self.same


def _render_chunk(start, stop, traj, color, seed, frames_loc, mask_loc, offset, pass_args=None):
    frames, masks = synthetic.render(traj, start + offset, stop + offset, color=color, seed=seed)
    with write_behind() as write:
        write(frames_loc, start, frames)
        one_pass = None if pass_args is None else _OnePass(pass_args, stop - start, write)
        if one_pass is not None:  # the chunk segmented as it is stored
            one_pass(start, frames)
        write(mask_loc, start, masks)
    return None if one_pass is None else one_pass.result()


def _decode_span(start, stop, info, frames_loc, offset, chunk, pass_args=None):
    """Decode frames ``start:stop`` (several zarr chunks): one open and seek, two chunk buffers, each
    chunk written (:func:`store.write_behind`) while the next one decodes into the other buffer. With
    ``pass_args`` (:func:`ingest_one_pass`), each chunk is also segmented as it is written, its labels
    written by a second writer thread: returns the blobs, and whether the sampled frames matched."""
    with write_behind() as write, write_behind() as write_labels, \
            contextlib.closing(video.iter_blocks(info, start + offset, stop + offset, chunk, buffers=2)) as blocks:
        one_pass = None if pass_args is None else _OnePass(pass_args, chunk, write_labels)
        for i, block in enumerate(blocks):  # closing: a failed write releases the capture at once
            write(frames_loc, start + i * chunk, block)
            if one_pass is not None:  # reads the block while it is written: neither changes it
                one_pass(start + i * chunk, block)
    return None if one_pass is None else one_pass.result()


def _sample_synthetic(traj, color, seed, frames):
    return np.concatenate([synthetic.render(traj, f, f + 1, color=color, seed=seed)[0] for f in frames])


class _Source:
    """``source``'s work, set up in its staging (the checks made, the arrays created): the chunk tasks
    (:meth:`tasks`), the frames of a few frame numbers (:meth:`samples`) and what is written once the
    frames are in (:meth:`finish`)."""

    def __init__(self, ctx):
        p, s = ctx.params["source"], ctx.params["synthetic"]
        self.ctx, chunk = ctx, p.chunk
        self.chunk = chunk
        if p.path:
            info = video.probe(p.path)
            start, stop = p.start, min(info.n_frames, p.stop if p.stop is not None else info.n_frames)
            n = stop - start
            if n <= 0:
                raise FishflowError(f"source.start={p.start} / source.stop={p.stop} select no frames of "
                                    f"{p.path} ({info.n_frames} frames)")
            self.info, self.traj = info, None
            self.loc = ctx.out.create_array("frames", (n, info.height, info.width, 3), "uint8",
                                            (chunk, info.height, info.width, 3), kind="frames",
                                            compress=p.compress)
            self.fps, self.size, self.name = info.fps, (info.width, info.height), p.path
        else:
            if s.color not in synthetic.COLORS:
                raise FishflowError(f"synthetic.color = {s.color!r} is not one of {', '.join(synthetic.COLORS)}")
            total = s.frames
            start, stop = p.start, min(total, p.stop if p.stop is not None else total)
            n = stop - start
            if n <= 0:
                raise FishflowError(f"source.start/stop select no frames of the {total}-frame synthetic clip")
            self.info = None
            self.traj = swimming.simulate(total, width=s.width, height=s.height, fish_length=s.fish_length,
                                           seed=s.seed, fps=s.fps, rest_fraction=s.rest_fraction)
            self.loc = ctx.out.create_array("frames", (n, s.height, s.width, 3), "uint8",
                                            (chunk, s.height, s.width, 3), kind="frames", compress=p.compress)
            self.mloc = ctx.out.create_array("truth_mask", (n, s.height, s.width), "bool", (chunk, s.height, s.width),
                                             kind="frames")
            self.color, self.seed = s.color, s.seed
            self.fps, self.size, self.name = s.fps, (s.width, s.height), f"synthetic(seed={s.seed}, color={s.color})"
        self.n, self.start, self.stop = n, start, stop
        self._shared = None

    @property
    def shape(self):
        return (self.n, self.size[1], self.size[0])

    def _share(self):
        if self._shared is None:
            self._shared = self.ctx.share(self.info if self.traj is None else self.traj,
                                          "info" if self.traj is None else "traj")
        return self._shared

    def tasks(self, one_pass=None):
        """The chunk tasks (delayed) that store the frames. With ``one_pass`` (``BlockSegmenter``, the
        plate's bands, the labels' location, ``segment_frames``' options, the ``auto`` polarity's
        decision or None, the sampled frame numbers and the sample tasks' digests), each also segments
        its frames and returns their blobs (:class:`_OnePass`); it checks only the samples that lie in
        its frames."""
        ctx, n, chunk = self.ctx, self.n, self.chunk
        # a decoding task seeks once, which costs about 16 decodes (OpenCV lands early and decodes forward):
        # up to 8 chunks a task halve those against 4 (4480 frames: 18 tasks; 0.5-1.8 s less in 3 of 3 rounds)
        span = ctx.span(n, chunk, most=8) if self.traj is None else chunk
        tasks = []
        for s in range(0, n, span):
            e = min(n, s + span)
            pass_args = None
            if one_pass is not None:
                *head, idx, digests = one_pass
                own = [k for k, f in enumerate(idx) if s <= f < e]
                pass_args = (*head, [idx[k] for k in own], digests, own)
            if self.traj is None:
                tasks.append(ctx.delayed(_decode_span, s, e, self._share(), self.loc, self.start, chunk, pass_args))
            else:
                tasks.append(ctx.delayed(_render_chunk, s, e, self._share(), self.color, self.seed, self.loc,
                                         self.mloc, self.start, pass_args))
        return tasks

    def samples(self, idx):
        """Delayed tasks, one per worker, that give the frames ``idx`` (sorted) as decoding them gives them."""
        parts = np.array_split(np.asarray(idx, int) + self.start, min(len(idx), max(1, self.ctx.runner.parallelism)))
        if self.traj is None:
            return [self.ctx.delayed(video.read_frames, self._share(), part.tolist(), part="sample") for part in parts]
        return [self.ctx.delayed(_sample_synthetic, self._share(), self.color, self.seed, part.tolist(),
                                 part="sample") for part in parts]

    def finish(self):
        ctx, n, start, stop = self.ctx, self.n, self.start, self.stop
        if self.traj is None:
            ctx.out.write_table("truth", {"frame": np.zeros(0, np.int64)})
            ctx.out.write_array("truth_midline", np.zeros((0, 16, 2), np.float32))
            ctx.out.create_array("truth_mask", (0, self.size[1], self.size[0]), "bool", (self.chunk, 1, 1),
                                 kind="frames")
        else:
            truth = synthetic.truth_table(self.traj)
            truth = {k: np.asarray(v)[start:stop] for k, v in truth.items()}
            truth["frame"] = np.arange(n)
            ctx.out.write_table("truth", truth)
            ctx.out.write_array("truth_midline", np.asarray(self.traj.midline, np.float32)[start:stop])
        ctx.out.write_json("info", {"fps": self.fps, "width": self.size[0], "height": self.size[1], "n_frames": n,
                                    "source": self.name, "first_frame": start})
        ctx.note(f"{n} frames {self.size[0]}x{self.size[1]} at {self.fps:g} fps from {self.name}")


@task("source", outputs={"frames": "frames", "truth": "table", "truth_midline": "array",
                         "truth_mask": "frames", "info": "json"},
      sections=("source", "synthetic"),
      fingerprint=_source_fingerprint, key_params=_source_key_params)
def source(ctx):
    """Read a video, an image folder or the built-in synthetic clip into the store (streaming)."""
    src = _Source(ctx)
    ctx.compute(src.tasks())
    src.finish()
