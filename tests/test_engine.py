"""The engine: flow validation, parameters, cache keys, staleness, atomic commits, sweeps, schedulers."""
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

import fishflow.tasks  # noqa: F401
from fishflow.engine import run as engine
from fishflow.errors import FishflowError, ProblemList
from fishflow.engine.flow import load_flow
from fishflow.engine.params import SECTIONS, load_params, split_sweep_values
from fishflow.store import Store

from conftest import ROOT, assert_reads_back, assert_same_outputs, dask_processes, fishflow

SMALL = ["-S", "synthetic.frames=64", "-S", "synthetic.width=320", "-S", "synthetic.height=240",
         "-S", "source.chunk=16"]


def _write_flow(tmp_path, tasks):
    p = tmp_path / "flow.yaml"
    p.write_text(yaml.safe_dump({"tasks": tasks}))
    return p


BASE = [
    {"id": "source", "run": "source", "params": ["source", "synthetic"]},
    {"id": "background", "run": "background", "inputs": {"frames": "source.frames"}, "params": ["background"]},
]


def test_params_yaml_matches_dataclasses():
    data = yaml.safe_load((ROOT / "params.yaml").read_text())
    for name, cls in SECTIONS.items():
        assert name in data, f"section '{name}' is missing from params.yaml: add it there"
        fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert set(data[name]) == set(fields), (
            f"params.yaml section '{name}' and {cls.__name__} in fishflow/params.py differ: "
            f"{set(data[name]) ^ set(fields)}; edit params.yaml (values) or params.py (schema)")
        for k, v in data[name].items():
            assert v == fields[k], f"params.yaml {name}.{k} = {v!r} but the dataclass default is {fields[k]!r}"
    assert set(data) == set(SECTIONS), f"params.yaml has sections without a dataclass: {set(data) - set(SECTIONS)}"


def test_flow_file_is_valid_and_every_task_declares_its_params():
    from fishflow.engine.registry import TASKS

    flow = load_flow(ROOT / "flows" / "fish.yaml")
    assert flow.order()[0] == "source"
    # the default flow runs every registered task but the tank's, which flows/aquarium.yaml runs
    assert set(TASKS) - {t.run for t in flow.tasks.values()} == {"aquarium", "tank_render"}
    for path in ("fish.yaml", "aquarium.yaml", "aquarium_real.yaml"):
        for tid, t in load_flow(ROOT / "flows" / path).tasks.items():
            declared = {p.partition(".")[0] for p in t.params}
            assert declared == set(TASKS[t.run].sections), (path, tid, sorted(declared), TASKS[t.run].sections)


def test_cycle_is_printed(tmp_path):
    p = _write_flow(tmp_path, BASE + [
        {"id": "a", "run": "background", "inputs": {"frames": "b.plate"}},
        {"id": "b", "run": "background", "inputs": {"frames": "a.plate"}}])
    with pytest.raises(ProblemList, match=r"cycle: (a -> b -> a|b -> a -> b)"):
        load_flow(p)


def test_an_output_the_task_does_not_write_names_the_ones_it_does(tmp_path):
    # e.g. a flow copied before distance_map stopped declaring gate_features (now a file of the attempt,
    # written only for compressed or remote features)
    p = _write_flow(tmp_path, [{**BASE[0], "outputs": ["frames", "sprites"]}, BASE[1]])
    with pytest.raises(ProblemList) as e:
        load_flow(p)
    assert "task 'source': unknown output 'sprites' (allowed: frames, info, truth, truth_mask, truth_midline)" \
        in str(e.value)


def test_all_flow_problems_reported_together(tmp_path):
    p = _write_flow(tmp_path, BASE + [
        {"id": "seg", "run": "segmnt", "inputs": {"frames": "source.frames"}},
        {"id": "bg2", "run": "background", "inputs": {"frames": "sorce.frames"}, "params": ["background"]},
        {"id": "bg3", "run": "background", "inputs": {"frames": "source.frame"}, "params": ["backgrond"]}])
    with pytest.raises(ProblemList) as e:
        load_flow(p)
    msg = str(e.value)
    assert msg.startswith("4 problems in")
    assert "unknown task 'segmnt'; did you mean 'segment'?" in msg
    assert "names unknown task 'sorce'; did you mean 'source'?" in msg
    assert "unknown output 'source.frame'; did you mean 'frames'?" in msg
    assert "unknown params section 'backgrond'" in msg


def test_unknown_and_mistyped_parameters(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("segment:\n  treshold: 30\n  polarity: green\n  min_area: -5\nsegmnt: {}\n")
    with pytest.raises(ProblemList) as e:
        load_params([ROOT / "params.yaml", p])
    msg = str(e.value)
    assert "4 problems" in msg
    assert "unknown parameter 'segment.treshold'; did you mean 'segment.threshold'?" in msg
    assert "'segment.polarity' = 'green' is not one of 'auto', 'dark', 'light'" in msg
    assert "out of range" in msg
    assert "unknown section 'segmnt'; did you mean 'segment'?" in msg


@pytest.mark.parametrize("override, says", [
    ("plan.goals=[[100,80,5]]", "each goal is [x, y] in px"),
    ("plan.goals=[[a,b]]", "each goal is [x, y] in px"),
    ("plan.goals=[]", "give at least one goal"),
    ("plan.legal=[10,10,5,50]", "expected x0 < x1 and y0 < y1"),
    ("segment.roi=[0,0,10]", "expected [x0, y0, x1, y1]"),
    ("track.fish=biggest", "use 'all', 'largest', 'longest' or a track id"),
    ("track.fish=-1", "a track id is an integer >= 0"),
    ("segment.nosuchkey=3", "(allowed: segment.close_radius, segment.edge_fraction,"),
    ("synthetic.color=kio", "is not one of 'dark', 'koi'; did you mean 'koi'?"),
])
def test_parameter_values_are_checked_before_anything_runs(override, says):
    from fishflow.engine.params import parse_override

    with pytest.raises(ProblemList) as e:
        load_params([ROOT / "params.yaml"], [parse_override(override)])
    assert says in str(e.value), str(e.value)
    load_params([ROOT / "params.yaml"], [parse_override("plan.goals=[[100, 80], [500.5, 300]]"),
                                         parse_override("track.fish=3"), parse_override("segment.roi=[0,0,10,10]")])


def test_a_relative_video_path_in_a_params_file_is_relative_to_that_file(tmp_path):
    from fishflow.engine.params import parse_override

    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "p.yaml").write_text("source:\n  path: clips/a.avi\n")
    got = load_params([ROOT / "params.yaml", tmp_path / "sub" / "p.yaml"])
    assert got["source"].path == str(tmp_path / "sub" / "clips" / "a.avi")
    got = load_params([ROOT / "params.yaml", tmp_path / "sub" / "p.yaml"], [parse_override("source.path=b.avi")])
    assert got["source"].path == "b.avi"  # the command line's: relative to where the command runs


def test_synthetic_colours_are_the_ones_the_parameters_allow():
    import typing

    from fishflow.core import synthetic
    from fishflow.engine.params import SyntheticParams

    assert typing.get_args(typing.get_type_hints(SyntheticParams)["color"]) == synthetic.COLORS


def test_a_sweep_key_given_twice_is_refused(tmp_path):
    r = fishflow("sweep", "segment", "-S", "segment.threshold=20,30", "-S", "segment.threshold=40,50",
                 store=tmp_path / "store", check=2)
    assert r.stderr.count("\n") == 1 and "-S segment.threshold is given twice" in r.stderr, r.stderr
    assert "segment.threshold=20,30,40,50" in r.stderr
    assert not (tmp_path / "store" / "runs").exists() or not any((tmp_path / "store" / "runs").iterdir())


def test_sweep_value_split_respects_brackets():
    assert split_sweep_values("1,2,[3,4]") == ["1", "2", "[3,4]"]


def _keys(overrides, targets=None):
    flow = load_flow(ROOT / "flows" / "fish.yaml")
    params = load_params([ROOT / "params.yaml"], overrides)
    return {k: v.key for k, v in engine.plan(flow, params, targets).items()}


def test_cache_key_depends_only_on_declared_params_and_inputs():
    a = _keys([])
    b = _keys([("segment.threshold", 30)])
    assert a["source"] == b["source"] and a["background"] == b["background"]
    assert a["segment"] != b["segment"] and a["track"] != b["track"] and a["sprites"] != b["sprites"]
    c = _keys([("track.gate_px", 10.0)])
    assert c["segment"] == a["segment"] and c["track"] != a["track"]


def _task_lines(out):
    return {line.split()[0]: line.split()[1] for line in out.splitlines()
            if line.split() and line.split()[0] in ("source", "background", "segment", "track", "sprites")
            and len(line.split()) > 1 and line.split()[1] in ("ran", "cached", "skipped")}


def test_rerun_is_cached_and_param_change_reruns_only_downstream(tmp_path):
    store = tmp_path / "store"
    r1 = fishflow("run", "sprites", *SMALL, "--scheduler", "sync", store=store, check=0)
    assert set(_task_lines(r1.stdout).values()) == {"ran"}
    r2 = fishflow("run", "sprites", *SMALL, "--scheduler", "sync", store=store, check=0)
    assert set(_task_lines(r2.stdout).values()) == {"cached"}, r2.stdout
    st = fishflow("status", "sprites", *SMALL, "-S", "segment.threshold=31", store=store, check=0)
    assert "parameter segment.threshold changed: 25 -> 31" in st.stdout, st.stdout
    assert [l.split()[1] for l in st.stdout.splitlines() if l.startswith(("source", "background"))] == \
        ["up", "up"]
    r3 = fishflow("run", "sprites", *SMALL, "-S", "segment.threshold=31", "--scheduler", "sync", store=store, check=0)
    lines = _task_lines(r3.stdout)
    assert lines == {"source": "cached", "background": "cached", "segment": "ran", "track": "ran",
                     "sprites": "ran"}, r3.stdout
    rec = json.loads(sorted((store / "runs").glob("*.json"))[-1].read_text())
    assert rec["status"] == "ok" and {t["id"] for t in rec["tasks"]} >= {"source", "sprites"}
    # each task that ran says when it began and when it was committed, in run order; cached ones do not
    ran = [t for t in rec["tasks"] if t["status"] == "ran"]
    assert [t["id"] for t in ran] == ["segment", "track", "sprites"]
    assert all(t["started"] <= t["finished"] and t["finished"] - t["started"] >= t["seconds"] - 0.01 for t in ran)
    assert all(a["finished"] <= b["started"] for a, b in zip(ran, ran[1:]))
    assert all(t["started"] is None for t in rec["tasks"] if t["status"] == "cached")
    # and the CPU seconds of this process and its children while it ran (also in the log line)
    assert all(t["cpu_seconds"] > 0 for t in ran) and all(t["cpu_seconds"] is None for t in rec["tasks"]
                                                          if t["status"] == "cached")
    assert all(" cpu " in line for line in r3.stdout.splitlines() if line.split()[1:2] == ["ran"])


@pytest.mark.slow
def test_cached_run_needs_no_cluster(tmp_path):
    store = tmp_path / "store"
    fishflow("run", "background", *SMALL, "--scheduler", "sync", store=store, check=0)
    # every task cached: the answer comes from the store, so even an unreachable scheduler is fine
    r = fishflow("run", "background", *SMALL, "--scheduler", "tcp://127.0.0.1:9", store=store, check=0)
    assert "none needed" in r.stdout and set(_task_lines(r.stdout).values()) == {"cached"}, r.stdout
    r = fishflow("run", "segment", *SMALL, "--scheduler", "tcp://127.0.0.1:9", store=store,
                 env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"})
    assert r.returncode == 2 and "cannot reach dask scheduler" in r.stderr and "waits up to 2s" in r.stderr, r.stderr


def test_synthetic_settings_do_not_key_a_real_video(tmp_path):
    from fishflow.core import swimming, synthetic
    from fishflow.io import video

    traj = swimming.simulate(20, width=320, height=240, seed=1, fps=25)
    frames, _ = synthetic.render(traj, 0, 20, color="dark", seed=1)
    clip = tmp_path / "clip.avi"
    with video.VideoWriter(clip, 25, (320, 240)) as w:
        for f in frames:
            w.write(f)
    store, src = tmp_path / "store", ["-S", f"source.path={clip}"]
    fishflow("run", "source", *src, "--scheduler", "sync", store=store, check=0)
    st = fishflow("status", "source", *src, "-S", "synthetic.seed=7", "-S", "synthetic.frames=99", store=store,
                  check=0)
    line = next(ln for ln in st.stdout.splitlines() if ln.startswith("source "))
    assert "up to date" in line and "synthetic" not in line, st.stdout
    # the same bytes under another name and folder are the same video; other bytes are not
    moved = tmp_path / "elsewhere" / "renamed.avi"
    moved.parent.mkdir()
    moved.write_bytes(clip.read_bytes())
    st = fishflow("status", "source", "-S", f"source.path={moved}", store=store, check=0)
    assert "up to date" in next(ln for ln in st.stdout.splitlines() if ln.startswith("source ")), st.stdout
    data = bytearray(clip.read_bytes())
    data[-1000] ^= 0xFF
    moved.write_bytes(bytes(data))
    st = fishflow("status", "source", "-S", f"source.path={moved}", store=store, check=0)
    line = next(ln for ln in st.stdout.splitlines() if ln.startswith("source "))
    assert "stale" in line and "input file changed" in line, st.stdout
    assert f"parameter source.path changed: '{clip}' -> '{moved}' (not part of the key)" in line, st.stdout
    # without a video the synthetic settings are the source: changing one re-runs it
    fishflow("run", "source", *SMALL, "--scheduler", "sync", store=store, check=0)
    st = fishflow("status", "source", *SMALL, "-S", "synthetic.seed=7", store=store, check=0)
    assert "parameter synthetic.seed changed: 0 -> 7" in st.stdout, st.stdout


def _committed_objects(store):
    return sorted(str(p.relative_to(store)) for p in (Path(store) / "objects").glob("*/*")
                  if (p / "_fishflow.json").exists())


@pytest.mark.slow
def test_sigkill_midrun_then_resume(tmp_path):
    store = tmp_path / "store"
    args = ["run", "sprites", "-S", "synthetic.frames=400", "-S", "source.chunk=16", "--scheduler", "sync",
            "--store", str(store)]
    p = subprocess.Popen([sys.executable, "-m", "fishflow", *args], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    # Kill once 'source' has committed, while later tasks are at work.
    deadline = time.time() + 240
    while time.time() < deadline:
        if list((store / "objects" / "background").glob("*/_fishflow.json")) if (store / "objects").exists() \
                else False:
            break
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = _committed_objects(store)
    assert any(o.startswith("objects/source/") for o in before)
    assert len(before) < 5, "the kill came too late to test anything"
    r = fishflow(*args, check=0)
    lines = _task_lines(r.stdout)
    for o in before:
        assert lines[o.split("/")[1]] == "cached", r.stdout
    assert not any((store / "staging").iterdir()), "staging debris of the killed run was not cleaned"
    # Every committed output reads back whole.
    s = Store(store)
    for o in _committed_objects(store):
        _, tid, key = o.split("/")
        assert_reads_back(s.committed(tid, key))


@pytest.mark.slow
def test_two_concurrent_runs_agree(tmp_path):
    store = tmp_path / "store"
    args = [sys.executable, "-m", "fishflow", "run", "sprites", *SMALL, "--scheduler", "sync", "--store", str(store)]
    procs = [subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    s = Store(store)
    keys = _keys([("synthetic.frames", 64), ("synthetic.width", 320), ("synthetic.height", 240),
                  ("source.chunk", 16)], ["sprites"])
    for tid, key in keys.items():
        assert s.committed(tid, key) is not None
    assert len(_committed_objects(store)) == len(keys)
    m = s.committed("sprites", keys["sprites"]).array("rgba")
    assert m.shape[0] == 64


def test_sweep_shares_upstream(tmp_path):
    store = tmp_path / "store"
    r = fishflow("sweep", "track", *SMALL, "-S", "segment.threshold=20,25,30,35", "--scheduler", "sync",
                 store=store, check=0)
    lines = [l for l in r.stdout.splitlines() if l.split() and l.split()[0] in ("source", "background")]
    assert len(lines) == 2, r.stdout  # each ran exactly once for the four points
    assert all(l.endswith("[all points]") for l in lines), r.stdout
    seg = sorted(l.rsplit("[", 1)[1] for l in r.stdout.splitlines() if l.startswith("segment "))
    assert seg == ["point 1]", "point 2]", "point 3]", "point 4]"], r.stdout
    assert len(list((store / "objects" / "segment").iterdir())) == 4
    assert "track.mask_iou_median" in r.stdout
    assert len(list((store / "sweeps").glob("*.csv"))) == 1
    import json

    rec = json.loads(next(p for p in (store / "runs").glob("*.json")).read_text())
    assert rec["command"] == "sweep" and [pt["segment.threshold"] for pt in rec["points"]] == [20, 25, 30, 35]
    assert rec["params"]["synthetic"]["frames"] == 64 and "threshold" not in rec["params"]["segment"]
    assert rec["params"]["segment"]["min_area"] == 60  # the rest of the section, as set
    # the same sweep again is all cached: its table comes from the store, no cluster needed
    again = fishflow("sweep", "track", *SMALL, "-S", "segment.threshold=20,25,30,35", "--scheduler",
                     "tcp://127.0.0.1:9", store=store, check=0)
    def table(out):  # one column per point, one line per parameter and metric
        lines = out.splitlines()
        start = next(i for i, l in enumerate(lines) if l.split()[:2] == ["point", "1"])
        return lines[start:next(i for i, l in enumerate(lines) if l.startswith("sweep table:"))]

    assert table(r.stdout)[0].split() == ["point", "1", "point", "2", "point", "3", "point", "4"], r.stdout
    assert [l.split() for l in table(r.stdout) if l.startswith("segment.threshold ")] == [
        ["segment.threshold", "20", "25", "30", "35"]], r.stdout
    assert table(again.stdout) == table(r.stdout), again.stdout


@pytest.mark.slow
def test_external_scheduler_gives_same_outputs(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    with dask_processes() as address:
        fishflow("run", "sprites", *SMALL, "--scheduler", address, store=a, check=0)
    fishflow("run", "sprites", *SMALL, "--scheduler", "sync", store=b, check=0)
    sa, sb = Store(a), Store(b)
    for tid, key in _keys([("synthetic.frames", 64), ("synthetic.width", 320),
                           ("synthetic.height", 240), ("source.chunk", 16)], ["sprites"]).items():
        assert_same_outputs(sa.committed(tid, key), sb.committed(tid, key))


@pytest.mark.slow
@pytest.mark.parametrize("cluster", ["no fishflow", "other source"])
def test_scheduler_without_this_fishflow_is_one_clear_error(tmp_path, cluster):
    """A cluster whose processes cannot import fishflow cannot read its task graphs, and one that runs
    other fishflow code (same version number) would store its results under this code's keys: one line
    naming the scheduler and what to install, exit status 2, nothing committed (not a hang)."""
    import shutil

    shadow = tmp_path / "shadow" / "fishflow"
    if cluster == "no fishflow":
        shadow.mkdir(parents=True)
        (shadow / "__init__.py").write_text("raise ImportError('fishflow is not installed here')\n")
    else:
        shutil.copytree(ROOT / "fishflow", shadow, ignore=shutil.ignore_patterns("__pycache__"))
        with open(shadow / "core" / "segment.py", "a") as f:
            f.write("\n# an older checkout\n")
    with dask_processes(env={"PYTHONPATH": str(shadow.parent)}) as address:
        r = fishflow("run", "source", *SMALL, "--scheduler", address, store=tmp_path / "s", check=None)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"dask scheduler '{address}'" in lines[0], r.stderr
    assert "install the same fishflow" in lines[0], r.stderr
    if cluster == "no fishflow":
        assert "the scheduler (and 2 more) cannot import fishflow" in lines[0], r.stderr
        assert "fishflow is not installed here" in lines[0], r.stderr
    else:
        assert "the scheduler (and 2 more) runs fishflow 0.1.0 source " in lines[0], r.stderr
    assert not any((tmp_path / "s").rglob("_fishflow.json"))


@pytest.mark.slow
def test_workers_that_join_later_are_checked_before_they_get_work(tmp_path):
    """A worker that joins an external cluster later gets the run's tasks only once a plugin has found
    this fishflow there (so even one that joins in the middle of a computation never computes with
    other code); the next computation also probes it, and one with other fishflow code stops the run
    with one clear error naming it. A good worker that joins gets work."""
    import shutil

    import dask

    from fishflow.runtime.cluster import connect, source_resource
    from fishflow.errors import FishflowError

    shadow = tmp_path / "shadow" / "fishflow"
    shutil.copytree(ROOT / "fishflow", shadow, ignore=shutil.ignore_patterns("__pycache__"))
    with open(shadow / "core" / "segment.py", "a") as f:
        f.write("\n# an older checkout\n")
    late = []

    def where(i):  # defined here, so it is sent by value (the workers cannot import this test module)
        import time

        from distributed import get_worker

        time.sleep(0.05)
        return get_worker().address

    def join(n, env=None):
        late.append(subprocess.Popen(["dask", "worker", address, "--nthreads", "1", "--no-dashboard", "--host",
                                      "127.0.0.1"], env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        for _ in range(300):
            if len(runner.client.nthreads()) == n:
                return (set(runner.client.nthreads()) - known).pop()
            time.sleep(0.1)
        raise AssertionError(f"{n} workers never joined")

    with dask_processes(workers=1) as address, connect(address, progress=False) as runner:
        try:
            known = set(runner.client.nthreads())
            bad = join(2, {"PYTHONPATH": str(shadow.parent)})
            # what a computation under way sees of a worker that just joined: the tasks need the
            # resource that only the plugin's own check gives
            time.sleep(1.0)  # time for the plugin to have run there
            futures = runner.client.compute([dask.delayed(where)(i) for i in range(30)],
                                            resources={source_resource(): 1})
            assert bad not in set(runner.client.gather(futures))
            with pytest.raises(FishflowError, match=r"worker tcp://127\.0\.0\.1:\d+ runs fishflow 0\.1\.0 source"):
                runner.compute([dask.delayed(sum)([1, 2])])
            late.pop().terminate()
            for _ in range(300):
                if len(runner.client.nthreads()) == 1:
                    break
                time.sleep(0.1)
            good = join(2)
            time.sleep(1.0)
            assert good in set(runner.compute([dask.delayed(where)(i) for i in range(30)]))
        finally:
            for p in late:
                p.terminate()
                p.wait(timeout=30)


@pytest.mark.slow
def test_progress_bar_ends_at_the_first_failed_task():
    """A failed (or rejected) future ends the bar at once, so gather raises without waiting for the
    rest of the work."""
    import io

    from distributed import Client

    from fishflow.runtime.cluster import text_progress

    def boom(x):
        raise ValueError(x)

    def slow():
        time.sleep(5)
        return 2

    with Client(processes=False, n_workers=2, threads_per_worker=1, dashboard_address=None) as c:
        futures = [c.submit(slow), c.submit(boom, 1)]
        buf = io.StringIO()
        text_progress(futures, out=buf, interval=0.02)  # back at the error, not after the slow task
        assert futures[1].status == "error" and not futures[0].done()
        assert buf.getvalue().endswith("\n") and "Completed" in buf.getvalue()
        ok = [c.submit(lambda: 1), c.submit(lambda: 2)]
        buf = io.StringIO()
        text_progress(ok, out=buf, interval=0.02)
        assert "100% Completed" in buf.getvalue() and c.gather(ok) == [1, 2]
        # the bar waits on the futures, not a polling interval: with a 60 s interval it still ends when
        # the work does (every flow task's computation would otherwise end up to one interval late)
        quick = [c.submit(time.sleep, 0.05, pure=False)]
        t0 = time.perf_counter()
        text_progress(quick, out=io.StringIO(), interval=60.0)
        assert time.perf_counter() - t0 < 30 and quick[0].done()


def test_io_cause_tells_io_failures_from_bugs():
    import errno

    from fishflow.errors import FishflowError, io_cause

    assert io_cause(OSError(errno.ENOSPC, "No space left on device")) is not None
    assert io_cause(FileNotFoundError(errno.ENOENT, "No such file", "/store/x")) is not None
    assert io_cause(FileNotFoundError("No array found at 'x'")) is None  # a library's report, no errno
    assert io_cause(ValueError("bad")) is None and io_cause(FishflowError("bad input")) is None
    try:
        try:
            raise OSError(errno.EIO, "I/O error")
        except OSError:
            raise ValueError("a bug while handling it, cause suppressed") from None
    except ValueError as e:
        assert io_cause(e) is None
    try:
        try:
            raise OSError(errno.EIO, "I/O error")
        except OSError as inner:
            raise RuntimeError("task failed") from inner
    except RuntimeError as e:
        assert io_cause(e).errno == errno.EIO
    from distributed.comm.core import CommClosedError

    assert io_cause(CommClosedError("scheduler went away")) is None


def test_gc_keeps_what_recent_runs_use(tmp_path):
    store = tmp_path / "store"
    fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    fishflow("run", "segment", *SMALL, "-S", "segment.threshold=40", "--scheduler", "sync", store=store, check=0)
    assert len(list((store / "objects" / "segment").iterdir())) == 2
    r = fishflow("gc", "--keep", "1", store=store, check=0)
    assert "gc: 1 entries removed" in r.stdout, r.stdout
    left = list((store / "objects" / "segment").iterdir())
    assert len(left) == 1 and (store / "objects" / "source").exists()
    st = fishflow("status", "sprites", *SMALL, "-S", "segment.threshold=40", store=store, check=0)
    assert all(" up to date" in l for l in st.stdout.splitlines() if l.split()[0] in ("source", "segment"))


def test_gc_keeps_what_a_run_in_progress_uses(tmp_path):
    """A run's record is written first, as running, with every key it plans: gc keeps those while its
    process lives, however many runs came after it; once the process is gone, they go."""
    store = tmp_path / "store"
    fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    st = Store(store)
    first = {t["id"]: t["key"] for t in st.runs()[-1]["tasks"]}
    running = st.new_run_id()  # a run in progress (this test's own process) that uses the first keys
    st.write_run(running, {"run": running, "status": "running", "host": socket.gethostname(),
                           "pid": os.getpid(), "started": time.time(),
                           "tasks": [{"id": "segment", "key": first["segment"], "status": "planned"}]})
    fishflow("run", "segment", *SMALL, "-S", "segment.threshold=40", "--scheduler", "sync", store=store, check=0)
    rec = st.runs()[-1]
    assert rec["status"] == "ok" and rec["tasks"][0]["status"] in ("ran", "cached")
    r = fishflow("gc", "--keep", "1", store=store, check=0)
    assert "gc: 0 entries removed" in r.stdout, r.stdout
    assert st.committed("segment", first["segment"]) is not None
    rec = json.loads(st.run_path(running).read_text())
    st.write_run(running, dict(rec, pid=2**22 + 7))  # its process died without finishing the record
    r = fishflow("gc", "--keep", "1", store=store, check=0)
    assert "gc: 1 entries removed" in r.stdout, r.stdout
    assert st.committed("segment", first["segment"]) is None
    bad = fishflow("gc", "--keep", "-1", store=store, check=2)
    assert "--keep -1" in bad.stderr


def _gc_record(st, pid, age=0.0):
    rel = f"gc/{st.new_run_id()}.json"
    st.put_text(rel, json.dumps({"host": socket.gethostname(), "pid": pid, "started": time.time() - age,
                                 "alive": time.time() - age}))
    return rel


@pytest.mark.slow
def test_a_run_waits_for_a_gc_that_is_deleting(tmp_path):
    """A gc that is deleting has a record in gc/: a run that starts meanwhile writes its own record,
    then waits, and looks nothing up until gc has finished; a dead gc's record holds nobody."""
    store = tmp_path / "store"
    fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    st = Store(store)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = [_gc_record(st, int(dead)), _gc_record(st, os.getpid(), age=3600)]  # dead; pid reused, no beat
    r = fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    assert "waiting for gc" not in r.stdout and "ran" not in " ".join(_task_lines(r.stdout).values())
    for rel in stale:
        st.remove_file(rel)
    busy = _gc_record(st, os.getpid())  # a gc in progress: this test's own (live) process
    proc = subprocess.Popen([sys.executable, "-m", "fishflow", "run", "segment", *SMALL, "--scheduler", "sync",
                             "--store", str(store)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("waiting for gc (pid %d" % os.getpid()), first
        time.sleep(1.0)
        assert proc.poll() is None  # still waiting
        assert st.runs()[-1]["status"] == "running"  # its record came first
    finally:
        st.remove_file(busy)  # gc finished
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    assert set(_task_lines(out).values()) == {"cached"}, out


def test_gc_keeps_the_keys_of_a_run_that_starts_while_it_plans(tmp_path, monkeypatch):
    """gc writes its own record, then reads the run records again before it deletes: a run whose
    record appeared after gc's first look keeps its keys; gc's record is gone when it finishes."""
    store = tmp_path / "store"
    fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    fishflow("run", "segment", *SMALL, "-S", "segment.threshold=40", "--scheduler", "sync", store=store, check=0)
    st = Store(store)
    old = {t["id"]: t["key"] for t in st.runs()[0]["tasks"]}["segment"]
    first_look = Store._live_keys
    seen = []

    def live_keys_then_a_run_starts(self, keep):
        live = first_look(self, keep)
        rid = self.new_run_id()
        self.write_run(rid, {"run": rid, "status": "running", "host": socket.gethostname(), "pid": os.getpid(),
                             "started": time.time(), "tasks": [{"id": "segment", "key": old}]})
        return live

    real_delete = Store._delete

    def delete(self, p):
        seen.append(len(self.gc_in_progress()))
        return real_delete(self, p)

    monkeypatch.setattr(Store, "_live_keys", live_keys_then_a_run_starts)
    monkeypatch.setattr(Store, "_delete", delete)
    assert st.gc(keep_runs=1) == []
    assert st.committed("segment", old) is not None
    monkeypatch.setattr(Store, "_live_keys", first_look)
    for rid in [r["run"] for r in st.runs() if r.get("status") == "running"]:
        st.remove_file(f"runs/{rid}.json")
    assert [x.split("/")[0] for x in st.gc(keep_runs=1)] == ["segment"]
    assert seen == [1] and st.gc_in_progress() == [] and not list((store / "gc").iterdir())


def test_gc_keeps_what_a_reader_reads_and_a_run_that_finished_meanwhile(tmp_path, monkeypatch):
    """export, play and report read without running: their record in readers/ makes gc keep what they
    read while they read. And a run that started and finished between gc's two looks is the newest
    run: gc keeps its keys too."""
    store = tmp_path / "store"
    fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    fishflow("run", "segment", *SMALL, "-S", "segment.threshold=40", "--scheduler", "sync", store=store, check=0)
    st = Store(store)
    old = {t["id"]: t["key"] for t in st.runs()[0]["tasks"]}["segment"]
    with st.reading([("segment", old)], "export"):
        assert st.gc(keep_runs=0) == [] and st.committed("segment", old) is not None
    assert not list((store / "readers").iterdir())
    st.put_text("readers/killed.json", json.dumps({"run": "killed", "status": "running", "pid": 2**22 + 7,
                                                   "host": socket.gethostname(), "tasks": []}))
    assert fishflow("gc", "--keep", "5", store=store, check=0).stdout.count("removed readers/killed.json") == 1
    first_look, calls = Store._live_keys, []

    def a_run_comes_and_goes(self, keep):
        live = first_look(self, keep)
        calls.append(1)
        if len(calls) == 1:  # between gc's two looks, a run uses the old key and finishes
            rid = self.new_run_id()  # dated to the nanosecond: this one sorts last
            self.write_run(rid, {"run": rid, "status": "ok", "tasks": [{"id": "segment", "key": old}]})
        return live

    monkeypatch.setattr(Store, "_live_keys", a_run_comes_and_goes)
    assert st.gc(keep_runs=1) == [] and st.committed("segment", old) is not None


def test_commands_do_not_import_the_heavy_libraries_of_the_stages():
    """Every command imports every registered task and its stages; scipy's and scikit-image's
    submodules, torch and distributed are imported only by the code that uses them (together they
    took most of a second of each command's start)."""
    heavy = ["scipy.interpolate", "scipy.ndimage", "scipy.optimize", "scipy.sparse", "skimage", "torch",
             "distributed"]
    code = ("import sys, fishflow.app.cli, fishflow.tasks; "
            f"print(' '.join(m for m in {heavy!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [], out.stdout


def test_dag_text_and_png(tmp_path):
    r = fishflow("dag", store=tmp_path / "s", check=0)
    assert "segment" in r.stdout and "inputs: frames<-source.frames" in r.stdout
    png = tmp_path / "dag.png"
    fishflow("dag", "--png", str(png), store=tmp_path / "s", check=0)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_dashboard_link_and_dask_keys_named_after_tasks(tmp_path):
    store = tmp_path / "store"
    r = fishflow("run", "background", *SMALL, "--dashboard", store=store, check=0)
    assert "dask dashboard: http://127.0.0.1:" in r.stdout, r.stdout
    rec = json.loads(sorted((store / "runs").glob("*.json"))[-1].read_text())
    assert rec["dask_report"] == f"runs/{rec['run']}-dask-report.html"  # relative to the store
    report = (store / rec["dask_report"]).read_text()
    assert "source" in report and "background" in report
    # a copy of the store (the original gone) links its own copy of the report
    import re
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    shutil.rmtree(store)
    page = Path(fishflow("report", store=copy, check=0).stdout.strip().rpartition("report: ")[2])
    href = re.search(r'href="([^"]*-dask-report\.html)"', page.read_text()).group(1)
    assert not Path(href).is_absolute() and (page.parent / href).resolve() == (copy / rec["dask_report"]).resolve()


def test_flow_params_keys_are_checked(tmp_path):
    p = _write_flow(tmp_path, BASE + [
        {"id": "seg", "run": "segment", "inputs": {"frames": "source.frames", "plate": "background.plate"},
         "params": ["segment.threshhold"]},
        {"id": "seg2", "run": "segment", "inputs": {"frames": "source.frames", "plate": "background.plate"},
         "params": 5}])
    with pytest.raises(ProblemList) as e:
        load_flow(p)
    assert "unknown parameter 'segment.threshhold'; did you mean 'segment.threshold'?" in str(e.value)
    assert "params must be a list" in str(e.value)


def test_a_section_the_task_reads_must_be_declared(tmp_path):
    p = _write_flow(tmp_path, [{"id": "source", "run": "source", "params": ["source"]}])
    with pytest.raises(ProblemList) as e:
        load_flow(p)
    assert ("task 'source': task 'source' reads params section 'synthetic', which its params do not list"
            in str(e.value)), str(e.value)
    r = fishflow("dag", "--flow", str(p), check=2)
    assert r.stderr.count("\n") == 1 and "reads params section 'synthetic'" in r.stderr, r.stderr


def test_code_fingerprint_follows_shared_helpers():
    from fishflow.engine.registry import TASKS, code_versions_of

    for name in ("posture", "loops", "train_model", "plan"):
        fns = code_versions_of(TASKS[name])
        assert any(f.startswith("fishflow.core.geometry.") for f in fns), (name, fns)
    fns = code_versions_of(TASKS["plan"])
    assert {"fishflow.core.graph.from_arrays", "fishflow.core.model.predict", "fishflow.tasks.world.world_of",
            "fishflow.core.planner.state.HybridPlanner"} <= set(fns)


def test_thinning_choice_is_validated():
    assert load_params([ROOT / "params.yaml"], [("posture.method", "opencv")])["posture"].method == "opencv"
    with pytest.raises(ProblemList, match="'posture.method' = 'cv2' is not one of 'skimage', 'opencv'"):
        load_params([ROOT / "params.yaml"], [("posture.method", "cv2")])


def test_video_export_keeps_the_clip_rate_and_size(tmp_path):
    """mp4/avi export plays at the clip's own frame rate, pads odd sizes (never crops), and a mask is
    offered only the format it can take."""
    import cv2

    odd = ["-S", "synthetic.frames=20", "-S", "synthetic.width=321", "-S", "synthetic.height=241",
           "-S", "synthetic.fps=10", "-S", "source.chunk=16"]
    store = tmp_path / "store"
    fishflow("run", "track", *odd, "--scheduler", "sync", store=store, check=0)
    for suffix in (".mp4", ".avi"):
        out = tmp_path / f"clip{suffix}"
        r = fishflow("export", "source.frames", "--out", str(out), *odd, store=store, check=0)
        assert "10 fps" in r.stdout and "padded to 322x242" in r.stdout, r.stdout
        cap = cv2.VideoCapture(str(out))
        assert cap.get(cv2.CAP_PROP_FPS) == 10.0
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (322, 242)
        assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 20
    r = fishflow("export", "source.truth_mask", "--out", str(tmp_path / "m.mp4"), *odd, store=store, check=2)
    assert r.stderr.count("\n") == 1 and "name the file with .npy" in r.stderr and ".mp4" not in r.stderr.split(";")[1]
    fishflow("export", "source.truth_mask", "--out", str(tmp_path / "m.npy"), *odd, store=store, check=0)
    import numpy as np

    assert np.load(tmp_path / "m.npy").shape == (20, 241, 321)


def test_dashboard_without_a_cluster_says_so(tmp_path):
    store = tmp_path / "store"
    r = fishflow("run", "source", *SMALL, "--scheduler", "sync", "--dashboard", store=store, check=0)
    assert "dask dashboard: none (--scheduler sync runs without a dask cluster" in r.stdout, r.stdout
    r = fishflow("run", "source", *SMALL, "--dashboard", store=store, check=0)
    assert "dask dashboard: none (nothing to compute, so no cluster was started)" in r.stdout, r.stdout


@pytest.mark.parametrize("name, says", [("lcoal", "did you mean 'local'?"), ("foo", "(tcp://host:port)")])
def test_a_mistyped_scheduler_is_refused_before_the_store_is_touched(tmp_path, name, says):
    r = fishflow("run", "source", *SMALL, "--scheduler", name, store=tmp_path / "store", check=2)
    assert r.stderr.count("\n") == 1 and f"--scheduler '{name}' is not 'local', 'threads', 'sync'" in r.stderr
    assert says in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "store").exists()


def test_a_removed_output_is_recomputed_only_where_a_target_needs_it(tmp_path):
    """After source's and segment's outputs are removed (gc, or by hand), `run sprites`, which is up to
    date, recomputes nothing and starts no cluster; status says why they are stale; a whole-flow run
    (or one that names them) recomputes them, with the same keys."""
    import shutil

    store = tmp_path / "store"
    first = _task_lines(fishflow("run", "sprites", *SMALL, "--scheduler", "sync", store=store, check=0).stdout)
    assert set(first.values()) == {"ran"}
    for tid in ("source", "segment"):
        shutil.rmtree(store / "objects" / tid)
    st = fishflow("status", "sprites", *SMALL, store=store, check=0).stdout
    assert st.count("(output removed after it was committed (by gc, or by hand))") == 2, st
    r = fishflow("run", "sprites", *SMALL, "--scheduler", "tcp://127.0.0.1:9", store=store, check=0)
    assert _task_lines(r.stdout) == {"source": "skipped", "background": "cached", "segment": "skipped",
                                     "track": "cached", "sprites": "cached"}, r.stdout
    assert "none needed" in r.stdout and "0 ran, 3 cached, 2 skipped" in r.stdout, r.stdout
    r = fishflow("run", "segment", *SMALL, "--scheduler", "sync", store=store, check=0)
    assert _task_lines(r.stdout) == {"source": "ran", "background": "cached", "segment": "ran"}, r.stdout
    st = fishflow("status", "sprites", *SMALL, store=store, check=0).stdout
    assert st.count("up to date") == 5, st


def test_small_mistakes_get_one_line_that_points_the_right_way(tmp_path):
    r = fishflow("dag", "segment", check=2)  # dag takes no task names
    assert r.stderr.strip().endswith("(see fishflow dag --help)") and r.stderr.count("\n") == 1, r.stderr
    afile = tmp_path / "afile"
    afile.write_text("not a store")
    r = fishflow("status", store=afile, check=2)
    assert "is a file, not a store folder" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    empty = _write_flow(tmp_path, [])
    r = fishflow("dag", "--flow", str(empty), check=2)
    assert "the 'tasks' list is empty" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_a_store_this_user_may_only_read_is_still_read_from(tmp_path, monkeypatch):
    """export/play/report leave a readers/ record for gc; where the store refuses it (permissions, a
    read-only mount) they read anyway, and any other failure to write it is still an error."""
    import errno

    import pathlib

    from fishflow.store import Store

    root = tmp_path / "s"
    Store(root)  # a store, made while it could be written
    real_write = pathlib.Path.write_text
    for exc in (PermissionError(errno.EACCES, "Permission denied"), OSError(errno.EROFS, "Read-only file system")):
        def refuse(self, *a, exc=exc, **kw):  # every file write under the store fails, as on a read-only mount
            if str(self).startswith(str(root)):
                raise exc
            return real_write(self, *a, **kw)

        monkeypatch.setattr(pathlib.Path, "write_text", refuse)
        with pytest.raises(FishflowError, match="is not writable"):
            Store(root, "a")  # what gc and runs open: they need to write
        st = Store(root, "e")  # what export and play open
        with st.reading([("source", "0" * 24)], "export"):
            pass
    assert not any((root / "readers").iterdir())

    def broken(self, *a, **kw):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(pathlib.Path, "write_text", broken)
    with pytest.raises(OSError):
        with Store(root, "e").reading([("source", "0" * 24)], "export"):
            pass


@pytest.mark.parametrize("scheduler", ["sync", "threads"])
def test_in_process_schedulers_show_progress_too(tmp_path, scheduler):
    r = fishflow("run", "background", *SMALL, "--scheduler", scheduler, store=tmp_path / "store", check=0)
    bars = [ln for ln in r.stdout.splitlines() if ln.endswith("s") and "| 100% Completed |" in ln]
    assert len(bars) >= 2 and "\r" not in r.stdout, r.stdout  # a pipe gets each bar's final line only


@pytest.mark.parametrize("seed", range(6))
def test_flow_order_and_cycles_without_networkx(seed):
    """Flow.order (topological, ties in file order, a target's ancestors only) and Flow.find_cycle are
    plain Python, so commands do not import networkx to start: they agree with networkx on random DAGs
    and on the real flow, and a cycle they find is a real cycle."""
    import random

    import networkx as nx

    from fishflow.engine.flow import Flow, FlowTask

    rng = random.Random(seed)
    ids = [f"t{k}" for k in range(12)]
    rng.shuffle(ids)  # file order is not the order of the edges
    rank = {t: k for k, t in enumerate(sorted(ids))}
    tasks = {t: FlowTask(t, "x", {f"i{u}": f"{u}.out" for u in ids if rank[u] < rank[t] and rng.random() < 0.3},
                         (), ("out",)) for t in ids}
    flows = [Flow("random", tasks), load_flow(ROOT / "flows" / "fish.yaml")]
    for flow in flows:
        g = flow.graph()
        key = list(flow.tasks).index
        assert flow.order() == list(nx.lexicographical_topological_sort(g, key=key))
        for target in list(flow.tasks)[::3]:
            keep = {target} | nx.ancestors(g, target)
            assert flow.order([target]) == [t for t in nx.lexicographical_topological_sort(g, key=key) if t in keep]
        assert flow.find_cycle() is None
    a, b = ids[0], ids[1]
    cyclic = dict(tasks)
    cyclic[a] = dataclasses.replace(tasks[a], inputs={**tasks[a].inputs, "back": f"{b}.out"})
    cyclic[b] = dataclasses.replace(tasks[b], inputs={**tasks[b].inputs, "fwd": f"{a}.out"})
    cycle = Flow("cyclic", cyclic).find_cycle()
    assert cycle[0] == cycle[-1] and len(set(cycle)) == len(cycle) - 1
    for u, t in zip(cycle, cycle[1:]):  # each step goes downstream: t reads u
        assert u in cyclic[t].upstream()
    with pytest.raises(ValueError, match="cycle"):
        Flow("cyclic", cyclic).order()
