"""The one-pass ingest (``tasks.one_pass.ingest_one_pass``): where a run computes ``source``, ``background``
and ``segment``, they run as one pass over the frames, and give what the three tasks give run one by one."""
from __future__ import annotations

import numpy as np
import pytest

import fishflow.tasks  # noqa: F401  (registers the tasks and the fusion)
from conftest import ROOT, fishflow
from fishflow.engine import run as engine
from fishflow.runtime.cluster import connect
from fishflow.errors import FishflowError
from fishflow.engine.flow import load_flow
from fishflow.engine.params import load_params
from fishflow.store import Store

SMALL = [("synthetic.frames", 72), ("synthetic.width", 320), ("synthetic.height", 240), ("source.chunk", 16),
         ("background.samples", 20)]
INGEST = ("source", "background", "segment")


def _run(store, overrides, *, fuse, targets=("segment",), scheduler="sync", groups=None):
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    instances = engine.plan(flow, load_params([ROOT / "params.yaml"], overrides), list(targets))
    log = []
    st = Store(store)
    with connect(scheduler, progress=False) as runner:
        done = engine.execute(st, groups or [instances], runner, log=log.append, fuse=fuse)
    return st, instances, {o.id: o for o in done.values()}, "\n".join(log)


def _outputs(st, instances):
    """Every output of source, background and segment, loaded."""
    out = {}
    for tid in INGEST:
        c = st.committed(tid, instances[tid].key)
        assert c is not None, tid
        for name in c.meta["outputs"]:
            value = c.load(name)
            if isinstance(value, dict):
                for col, v in value.items():
                    out[f"{tid}.{name}.{col}"] = np.asarray(v)
            elif isinstance(value, (bytes, str)):
                out[f"{tid}.{name}"] = value
            else:
                out[f"{tid}.{name}"] = np.asarray(value[...])
    return out


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("video, scheduler", [(None, "sync"), ("clip.avi", "sync"), ("clip.mp4", "sync"),
                                              (None, "threads"), ("clip.avi", "threads")])
def test_one_pass_gives_the_outputs_of_the_tasks_run_one_by_one(tmp_path, video, scheduler):
    """Synthetic clip, an MJPG AVI and an mp4 (frames that depend on the frames before them, so a seek
    must land exactly): the same keys, and every output equal, bit for bit. On two threads the samples
    come from two tasks and the plate is the median of two bands of rows, joined."""
    overrides = list(SMALL)
    if video:
        fishflow("synth", "--out", str(tmp_path / video), "--frames", "72", "--width", "320", "--height", "240",
                 check=0)
        overrides.append(("source.path", str(tmp_path / video)))
    st1, inst1, one_pass, log = _run(tmp_path / "one", overrides, fuse=True, scheduler=scheduler)
    st2, inst2, apart, log2 = _run(tmp_path / "apart", overrides, fuse=False)
    assert {t: inst1[t].key for t in INGEST} == {t: inst2[t].key for t in INGEST}
    for tid in INGEST:
        assert one_pass[tid].status == apart[tid].status == "ran"
        assert "one pass: source, background, segment" in one_pass[tid].reason, log
        assert "one pass" not in apart[tid].reason, log2
        assert st1.committed(tid, inst1[tid].key).meta["one_pass"] == list(INGEST)
    _assert_same(_outputs(st1, inst1), _outputs(st2, inst2))
    # nothing left in staging
    assert not any((tmp_path / "one" / "staging").iterdir())


@pytest.mark.parametrize("color, want", [("dark", "dark"), ("koi", "light")])
def test_auto_polarity_is_decided_alike_by_the_one_pass_and_by_segment(tmp_path, color, want):
    """``segment.polarity: auto`` (the default) on a dark fish and on a pale one, on two threads (two sample
    tasks): the one pass and segment run on its own decide the same side, with the same evidence in the
    log and the metrics, and segment the frames as the polarity forced to that side does."""
    overrides = [*SMALL, ("synthetic.color", color)]
    st1, inst1, one_pass, _ = _run(tmp_path / "one", overrides, fuse=True, scheduler="threads")
    st2, inst2, apart, _ = _run(tmp_path / "apart", overrides, fuse=False, scheduler="threads")
    assert "one pass" in one_pass["segment"].reason and "one pass" not in apart["segment"].reason
    notes = [st.committed("segment", inst["segment"].key).meta["notes"] for st, inst in ((st1, inst1), (st2, inst2))]
    assert notes[0] == notes[1] and len(notes[0]) == 1 and notes[0][0].startswith(f"polarity auto -> {want} (")
    assert one_pass["segment"].metrics == apart["segment"].metrics
    assert apart["segment"].metrics["polarity_light"] == (want == "light")
    assert apart["segment"].metrics["polarity_votes_" + want] == 20  # background.samples, all for one side
    _assert_same(_outputs(st1, inst1), _outputs(st2, inst2))
    st3, inst3, forced, _ = _run(tmp_path / "apart", [*overrides, ("segment.polarity", want)], fuse=False)
    assert forced["background"].status == "cached" and forced["segment"].status == "ran"
    a, b = _outputs(st2, inst2), _outputs(st3, inst3)
    assert [k for k in a if k.startswith("segment.")] and all(np.array_equal(a[k], b[k]) for k in a
                                                              if k.startswith("segment."))
    assert forced["segment"].metrics["polarity_light"] == (want == "light")
    assert "polarity_votes_light" not in forced["segment"].metrics


def test_frames_sampled_otherwise_than_decoded_fall_back_to_the_tasks(tmp_path, monkeypatch):
    """Sampled frames that differ from those the chunk tasks decode: the plate and the labels are not
    kept; background and segment run on the stored frames, and give what they give on their own."""
    from fishflow.tasks import source

    real = source._sample_synthetic

    def off_by_one(*args):
        frames = real(*args).copy()
        frames[0, 0, 0, 0] ^= 1
        return frames

    monkeypatch.setattr(source, "_sample_synthetic", off_by_one)
    st1, inst1, out, log = _run(tmp_path / "one", SMALL, fuse=True)
    assert "differ from those the chunk tasks decoded" in log
    assert "one pass: source" in out["source"].reason
    assert "one pass" not in out["background"].reason and "one pass" not in out["segment"].reason
    monkeypatch.setattr(source, "_sample_synthetic", real)
    st2, inst2, _, _ = _run(tmp_path / "apart", SMALL, fuse=False)
    _assert_same(_outputs(st1, inst1), _outputs(st2, inst2))


@pytest.mark.parametrize("bad, message", [(("segment.threshold", 255), "no fish found in any of the 72 frames")])
def test_what_segment_refuses_it_refuses_after_source_and_background_are_kept(tmp_path, bad, message):
    """A clip in which segment finds no fish: the error segment gives on its own, with source and
    background committed, as when the tasks run one by one. (A region of interest outside the frame is
    refused when the run is planned, before anything is stored: tests/test_reliability.py.)"""
    store = tmp_path / "store"
    with pytest.raises(FishflowError, match=message.replace("[", r"\[").replace("]", r"\]")):
        _run(store, [*SMALL, bad], fuse=True)
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    instances = engine.plan(flow, load_params([ROOT / "params.yaml"], [*SMALL, bad]), ["segment"])
    st = Store(store)
    assert st.committed("source", instances["source"].key) is not None
    assert st.committed("background", instances["background"].key) is not None
    assert st.committed("segment", instances["segment"].key) is None
    assert not any((store / "staging").iterdir())


def test_one_pass_only_where_the_run_computes_all_three_once(tmp_path):
    """A sweep over a segment parameter (two segments read one plate), a source already committed, and a
    run that stops at background: no one pass."""
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    plans = [engine.plan(flow, load_params([ROOT / "params.yaml"], [*SMALL, ("segment.threshold", t)]),
                         ["segment"]) for t in (20, 30)]
    st = Store(tmp_path / "store")
    every = [i for p in plans for i in p.values()]
    assert engine.fusable(st, plans[0]["source"], every) is None
    assert engine.fusable(st, plans[0]["source"], list(plans[0].values()))[1] == [plans[0][t] for t in INGEST]
    assert engine.fusable(st, plans[0]["source"], list(plans[0].values()),
                          need={plans[0]["source"].key, plans[0]["background"].key}) is None
    _run(tmp_path / "store", SMALL, fuse=True, targets=("background",))
    st = Store(tmp_path / "store")
    assert st.committed("segment", plans[0]["segment"].key) is None
    # source committed: segment (and nothing before it) runs on its own
    _, _, out, _ = _run(tmp_path / "store", [*SMALL, ("segment.threshold", 20)], fuse=True)
    assert out["source"].status == out["background"].status == "cached"
    assert out["segment"].status == "ran" and "one pass" not in out["segment"].reason


def test_an_io_error_in_the_pass_names_the_pass_and_commits_nothing(tmp_path, monkeypatch):
    import errno

    from fishflow.tasks import source

    def lost(self):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(source._Source, "finish", lost)
    store = tmp_path / "store"
    with pytest.raises(FishflowError, match=r"^task 'source' \(one pass with background, segment\) stopped on an "
                                            r"I/O error \(OSError: \[Errno 5\] Input/output error\)"):
        _run(store, SMALL, fuse=True)
    assert not list((store / "objects").glob("*/*")) if (store / "objects").exists() else True
    assert not any((store / "staging").iterdir())


def test_a_failed_commit_in_the_pass_keeps_what_committed_before_it(tmp_path, monkeypatch):
    """segment's commit fails after source's and background's: those two are committed, logged and in
    ``done`` (the run record's outcomes), as when the tasks run one by one; the pass's time is source's."""
    import errno

    from fishflow import store as store_mod

    real = store_mod.Staging.commit

    def commit(self, meta):
        if self.task_id == "segment":
            raise OSError(errno.EIO, "Input/output error")
        return real(self, meta)

    monkeypatch.setattr(store_mod.Staging, "commit", commit)
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    instances = engine.plan(flow, load_params([ROOT / "params.yaml"], SMALL), ["segment"])
    st, done, log = Store(tmp_path / "store"), {}, []
    with connect("sync", progress=False) as runner, pytest.raises(FishflowError, match="one pass with"):
        engine.execute(st, [instances], runner, log=log.append, done=done)
    by_id = {o.id: o for o in done.values()}
    assert set(by_id) == {"source", "background"} and all(o.status == "ran" for o in by_id.values())
    assert any(line.startswith("background       ran") for line in log), log
    assert st.committed("source", instances["source"].key) is not None
    assert st.committed("segment", instances["segment"].key) is None
    assert not any((tmp_path / "store" / "staging").iterdir())
    assert by_id["background"].seconds < by_id["source"].seconds


def test_read_frames_after_an_inexact_seek_decodes_forward(tmp_path, monkeypatch):
    """A capture whose seeks land elsewhere: read_frames gives the same frames, decoding forward (the
    stream copy of an MJPG file's packets gives up on such a seek, and the plain decode takes over)."""
    import cv2

    from fishflow.core import swimming, synthetic

    from fishflow.io import video

    traj = swimming.simulate(40, width=160, height=120, seed=1, fps=25)
    frames, _ = synthetic.render(traj, 0, 40, color="dark", seed=1)
    w = video.VideoWriter(tmp_path / "c.avi", 25, (160, 120))
    for f in frames:
        w.write(f)
    w.close()
    info = video.probe(tmp_path / "c.avi")
    want = video.read_frames(info, [2, 30, 31, 39])
    real = cv2.VideoCapture

    class Inexact:
        def __init__(self, *args):
            self.cap = real(*args)

        def set(self, prop, value):  # a seek lands 3 frames early
            return self.cap.set(prop, max(0, value - 3) if prop == cv2.CAP_PROP_POS_FRAMES else value)

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(video.cv2, "VideoCapture", Inexact)
    assert not video._remuxed_frames(info, [2, 30, 31, 39], np.empty_like(want))
    assert np.array_equal(video.read_frames(info, [2, 30, 31, 39]), want)


@pytest.mark.slow
def test_the_sampled_frames_are_decoded_on_every_worker(tmp_path):
    """On a cluster of two workers the two tasks that decode the plate's samples run on both, side by side:
    tasks that depend on one shared graph node all went to the worker holding it, one after the other.
    The plate's median runs there too, as two band tasks."""
    from distributed import get_task_stream

    fishflow("synth", "--out", str(tmp_path / "clip.avi"), "--frames", "72", "--width", "320", "--height", "240",
             check=0)
    overrides = [*SMALL, ("source.path", str(tmp_path / "clip.avi"))]
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    instances = engine.plan(flow, load_params([ROOT / "params.yaml"], overrides), ["segment"])
    with connect("local", n_workers=2, progress=False) as runner:
        with get_task_stream(runner.client) as ts:
            done = engine.execute(Store(tmp_path / "store"), [instances], runner, log=lambda _: None, fuse=True)
    assert all("one pass" in o.reason for o in done.values() if o.id in INGEST)
    samples = [t for t in ts.data if t["key"].startswith("source_sample-")]
    assert len(samples) == 2
    workers = {t["worker"] for t in samples}
    if len(workers) == 1:
        # dask hands a task that needs nothing to an idle worker: both may go to one only while the
        # other was busy (a loaded machine), never because one worker holds what both need
        lo = min(t["startstops"][0]["start"] for t in samples)
        hi = max(t["startstops"][-1]["stop"] for t in samples)
        busy = [t["key"] for t in ts.data if t["worker"] not in workers
                and any(ss["start"] < hi and ss["stop"] > lo for ss in t["startstops"])]
        assert busy, samples
    # the plate's median is taken on the workers, a band of rows each, not on the driver
    assert len([t for t in ts.data if t["key"].startswith("source_median-")]) == 2
    # the polarity's evidence is counted where each sample task's frames lie
    evidence = [t for t in ts.data if t["key"].startswith("segment_polarity-")]
    assert sorted(t["worker"] for t in evidence) == sorted(t["worker"] for t in samples)
