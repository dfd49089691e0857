"""Hostile but realistic input and damage: parameters that validate only when sane, a store that heals,
gc that never leaves the store, exports that never leave a partial file, a lost scheduler, workers
started any way, runs that were killed. Each case gives one line and exit status 2, or completes."""
import contextlib
import dataclasses
import errno
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import time

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from fishflow.app.cli import main
from fishflow.engine.params import SECTIONS

from conftest import ROOT, _n_workers, free_port


def _one_line_error(capsys, argv, *needles):
    """``fishflow argv`` in this process exits 2 with one line on stderr holding every needle."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("fishflow: error: "), (code, err)
    for n in needles:
        assert n in err, err
    return err


# ---------------------------------------------------------------- parameters
@pytest.mark.parametrize("override", [
    "render.gif_scale=.nan", "nn_play.budget_factor=.nan", "plan.legal=[0,0,.inf,.inf]", "model.val_fraction=.nan",
    "synthetic.fps=.nan", "synthetic.fish_length=.nan", "segment.edge_fraction=.nan", "track.gate_px=.nan",
    "sprites.feather=.nan", "plan.cost_bound=.inf", "loops.alpha=.nan", "plan.goals=[[100,-.inf]]",
    "segment.roi=[0,0,.nan,10]", "track.merge_area_factor=1.0e+400",
])
def test_nan_and_inf_are_refused(tmp_path, capsys, override):
    _one_line_error(capsys, ["status", "-S", override, "--store", str(tmp_path / "s")], "is not a finite number",
                    f"'{override.split('=')[0]}'")


def test_a_huge_number_is_refused_where_no_range_bounds_it(tmp_path, capsys):
    _one_line_error(capsys, ["status", "-S", f"model.seed={10 ** 30}", "--store", str(tmp_path / "s")],
                    "'model.seed'", "is beyond +-2**53")


@pytest.mark.parametrize("override, says", [
    ("segment.roi=[0,0,100000,100000]", "'segment.roi' = [0, 0, 100000, 100000] is not inside the 640x480 frame"),
    ("plan.legal=[10,10,700,400]", "'plan.legal' = [10, 10, 700, 400] is not inside the 640x480 frame"),
    ("plan.goals=[[100,80],[84963,45005]]", "'plan.goals': the goal [84963, 45005] is not inside the 640x480"),
    ("segment.roi=[-5,0,100,100]", "'segment.roi' = [-5, 0, 100, 100] is not inside"),
])
def test_regions_and_goals_are_checked_against_the_frame(tmp_path, capsys, override, says):
    store = tmp_path / "s"
    _one_line_error(capsys, ["run", "-S", override, "--scheduler", "sync", "--store", str(store)], says,
                    "(x from 0 to 640, y from 0 to 480)")
    assert not store.exists()  # refused before the store is touched
    assert main(["status", "-S", "segment.roi=[0,0,640,480]", "-S", "plan.goals=[[0,0],[640,480]]",
                 "--store", str(store)]) == 0


def test_a_region_past_a_real_clip_frame_is_refused(real_clip, tmp_path, capsys):
    _one_line_error(capsys, ["status", "-S", f"source.path={real_clip}", "-S", "segment.roi=[0,0,100000,100000]",
                             "-S", "plan.goals=[[1161,10]]", "--store", str(tmp_path / "s")],
                    "2 problems in the parameters", f"1160x938 frame of {real_clip}")


def _alias_bomb(tmp_path, where="segment:\n  threshold:"):
    """10 levels of 9 aliases (9**10 values once expanded) in about 400 bytes."""
    names = "abcdefghij"
    lines = [where, f"    - &a [{','.join(['0'] * 9)}]"]
    lines += [f"    - &{n} [{','.join(['*' + p] * 9)}]" for p, n in zip(names, names[1:])]
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("where", ["segment:\n  threshold:", "segment:\n  roi:", "plan:\n  goals:"])
def test_an_alias_bomb_is_refused_with_little_memory(tmp_path, where):
    """A params file of ~400 bytes that stands for 3.5e9 values, and the same through one -S value, are
    refused before anything formats them: in a process held to 1.5 GB of address space (what the
    expansion took before ended in MemoryError there), at a peak of under 200 MB resident (the time it
    takes is in bench/params.py)."""
    bomb = _alias_bomb(tmp_path, where)
    assert len(bomb.read_bytes()) < 500
    value = "[" + ", ".join(line.strip()[2:] for line in bomb.read_text().splitlines()[2:]) + "]"
    key = where.replace(":\n  ", ".").rstrip(":")
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, 1536 << 20))\n"
            "from fishflow.app.cli import main\n"
            "codes = [main(['status', '--params', sys.argv[1], '--store', sys.argv[3]]),\n"
            "         main(['status', '-S', sys.argv[2], '--store', sys.argv[3]])]\n"
            # this process's own peak (ru_maxrss would count the parent's, which exec folds into it)
            "print(codes, int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]) // 1024)\n")
    r = subprocess.run([sys.executable, "-c", code, str(bomb), f"{key}={value}", str(tmp_path / "s")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    codes, rss_mb = r.stdout.rsplit("]", 1)
    assert codes == "[2, 2" and int(rss_mb) < 200, r.stdout
    lines = r.stderr.splitlines()
    assert len(lines) == 2 and all("once its aliases (*name) are expanded" in ln for ln in lines), r.stderr
    assert all(len(ln) < 300 for ln in lines), r.stderr  # the value shown is cut short


@pytest.mark.parametrize("text, says", [
    ("a: &a [*a]", "a recursive value"),
    ("[" * 30 + "]" * 30, "nested more than 20 deep"),
    ("[" * 3000 + "]" * 3000, "nested too deep"),
    ("1" * 5000, "4300 digits"),
    ("[1, " + "9" * 70 + "]", "is beyond +-2**53"),
])
def test_recursive_deep_and_long_yaml_is_refused(tmp_path, capsys, text, says):
    _one_line_error(capsys, ["status", "-S", f"plan.goals={text}", "--store", str(tmp_path / "s")], says)


def test_a_params_file_that_is_not_a_text_file_is_refused(tmp_path, capsys):
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (5 << 20))
    _one_line_error(capsys, ["status", "--params", str(big), "--store", str(tmp_path / "s")], "holds more than 4 MiB")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"segment: \xff\xfe")
    _one_line_error(capsys, ["status", "--params", str(binary), "--store", str(tmp_path / "s")], "is not UTF-8 text")


def test_a_long_value_is_cut_short_in_the_message(tmp_path, capsys):
    err = _one_line_error(capsys, ["status", "-S", f"segment.polarity={'x' * 5000}", "--store", str(tmp_path / "s")],
                          "'segment.polarity' = 'xxxx", "...")
    assert len(err) < 300, err


_FIELDS = sorted(f"{sec}.{f.name}" for sec, cls in SECTIONS.items() for f in dataclasses.fields(cls))
_SCALARS = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-2 ** 80, 2 ** 80)
            | st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2 ** 53 + 1, 2 ** 63, 0, -1, 1])
            | st.booleans() | st.none() | st.text(max_size=20))
_VALUES = st.recursive(_SCALARS, lambda kids: st.lists(kids, max_size=5)
                       | st.dictionaries(st.text(max_size=5), kids, max_size=3), max_leaves=20)


@pytest.mark.slow
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(_FIELDS), value=_VALUES, as_file=st.booleans())
def test_any_parameter_value_is_one_line_or_accepted(tmp_path, capsys, name, value, as_file):
    """Finite, NaN, infinite, huge and nested values, by -S or in a params file: `status` either
    accepts them or refuses them with one line and exit status 2, never a traceback."""
    sec, _, key = name.partition(".")
    if as_file:
        path = tmp_path / "p.yaml"
        path.write_text(yaml.safe_dump({sec: {key: value}}))
        argv = ["status", "--params", str(path)]
    else:
        argv = ["status", "-S", f"{name}={yaml.safe_dump(value, default_flow_style=True).strip()}"]
    code = main(argv + ["--store", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code in (0, 2), err
    assert code == 0 or (err.count("\n") == 1 and err.startswith("fishflow: error: ")), err


# ---------------------------------------------------------------- a store that checks what it reads
SMALL = ["-S", "synthetic.frames=64", "-S", "synthetic.width=320", "-S", "synthetic.height=240", "-S", "source.chunk=16"]


@pytest.fixture
def small_flow(tmp_path):
    """flows/fish.yaml up to `sprites`: a whole-flow run of it (no task named) recomputes every missing output."""
    flow = yaml.safe_load((ROOT / "flows" / "fish.yaml").read_text())
    ids = ["source", "background", "segment", "track", "sprites"]
    flow["tasks"] = [t for t in flow["tasks"] if t["id"] in ids]
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(flow))
    return path


def _run(flow, store, *extra):
    return main(["run", "--flow", str(flow), *SMALL, "--scheduler", "sync", "--store", str(store), *extra])


def _digests(store):
    """sha256 of each committed object's files (its marker and owner record, which hold times, aside),
    by task."""
    out = {}
    for obj in sorted((store / "objects").glob("*/*")):
        h = hashlib.sha256()
        for f in sorted(p for p in obj.rglob("*") if p.is_file() and p.name not in ("_fishflow.json", "_owner.json")):
            h.update(str(f.relative_to(obj)).encode() + b"\0" + f.read_bytes())
        out[obj.parent.name] = (obj.name, h.hexdigest())
    return out


def _truncate(path, keep=40):
    path.write_bytes(path.read_bytes()[:keep])


@pytest.mark.slow
def test_a_damaged_store_heals_in_one_run(tmp_path, small_flow, capsys):
    """A deleted array (a table's column), a deleted output folder, a deleted array of frames, a truncated
    marker and a truncated ref: status names each damage (and changes nothing), gc keeps what the
    unreadable ref may name, and one run sets the damaged objects aside and recomputes them, to outputs
    whose files hash as a clean run's do."""
    clean, store = tmp_path / "clean", tmp_path / "store"
    assert _run(small_flow, clean) == 0 and _run(small_flow, store) == 0
    expected = _digests(clean)
    assert _digests(store) == expected  # the comparison holds between two clean runs
    obj = {tid: key for tid, (key, _) in expected.items()}
    o = lambda tid: store / "objects" / tid / obj[tid]  # noqa: E731
    shutil.rmtree(o("segment") / "blobs" / "area")  # an array
    shutil.rmtree(o("track") / "tracks")  # an output folder
    shutil.rmtree(o("source") / "frames")
    _truncate(o("sprites") / "_fishflow.json")
    _truncate(store / "refs" / "background.json")
    capsys.readouterr()
    assert main(["status", "--flow", str(small_flow), *SMALL, "--store", str(store)]) == 0
    st = capsys.readouterr().out
    for tid, says in [("source", "output 'frames' is missing"), ("segment", "output 'blobs' has lost its column 'area'"),
                      ("track", "output 'tracks' is missing"), ("sprites", "its marker _fishflow.json is unreadable")]:
        line = next(ln for ln in st.splitlines() if ln.startswith(tid + " "))
        assert "stale" in line and says in line, st
    _one_line_error(capsys, ["export", "track.tracks", "--out", str(tmp_path / "tracks.csv"), "--flow", str(small_flow),
                             *SMALL, "--store", str(store)], "the stored output of 'track' is damaged (output 'tracks'")
    assert not any((store / "quarantine").iterdir())  # status and export only read
    assert main(["gc", "--keep", "0", "--flow", str(small_flow), "--store", str(store)]) == 0
    assert (o("background") / "_fishflow.json").exists()  # its ref cannot be read: kept
    assert _run(small_flow, store) == 0
    out = capsys.readouterr().out
    assert "background       cached" in out and "a run sets it aside in quarantine/ and recomputes it" in out, out
    assert _digests(store) == expected
    assert sorted(p.name.split("-")[0] for p in (store / "quarantine").iterdir()) == ["segment", "source", "sprites",
                                                                                       "track"]
    assert json.loads((store / "refs" / "background.json").read_text())["key"] == obj["background"]  # mended
    assert main(["status", "--flow", str(small_flow), *SMALL, "--store", str(store)]) == 0
    assert capsys.readouterr().out.count("up to date") == 5
    assert main(["gc", "--keep", "1", "--flow", str(small_flow), "--store", str(store)]) == 0
    assert not any((store / "quarantine").iterdir()) and _digests(store) == expected


@pytest.mark.slow
def test_a_truncated_ref_does_not_crash_gc_and_keeps_its_task(tmp_path, small_flow, capsys):
    store = tmp_path / "store"
    assert _run(small_flow, store) == 0
    assert _run(small_flow, store, "-S", "segment.threshold=30") == 0  # a second segment, track, sprites
    _truncate(store / "refs" / "segment.json", 10)
    (store / "refs" / "track.json").write_text("[1, 2]")  # JSON, but not a ref
    assert main(["gc", "--keep", "0", "--flow", str(small_flow), "--store", str(store)]) == 0
    out = capsys.readouterr().out
    assert len(list((store / "objects" / "segment").iterdir())) == 2, out  # both kept
    assert len(list((store / "objects" / "track").iterdir())) == 2, out
    assert len(list((store / "objects" / "sprites").iterdir())) == 1, out  # its ref is fine: the old one went


def test_an_input_removed_while_a_task_runs_is_one_line(tmp_path, small_flow, capsys, monkeypatch):
    """`source` is deleted while `track` reads from it: one line naming the task and the path, exit 2,
    nothing of `track` committed or left in staging; the next run recomputes both."""
    from fishflow.engine import run as engine

    store = tmp_path / "store"
    assert main(["run", "segment", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    src = next((store / "objects" / "source").iterdir())
    real = engine.Context.input_location

    def location_then_removed(self, name):
        loc = real(self, name)
        if self.name == "track" and name == "truth_mask":
            shutil.rmtree(src)  # after the task has its location, before it reads there
        return loc

    monkeypatch.setattr(engine.Context, "input_location", location_then_removed)
    capsys.readouterr()
    err = _one_line_error(capsys, ["run", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)],
                          "task 'track' failed: its input 'truth", f"(the output of 'source', {src}) was removed while "
                          "the task ran", "run again")
    assert "Traceback" not in err
    assert not (store / "objects" / "track").exists() and not any((store / "staging").iterdir())
    monkeypatch.undo()
    assert _run(small_flow, store) == 0
    assert "source           ran" in capsys.readouterr().out


# ---------------------------------------------------------------- gc never leaves the store
def _outside(tmp_path, name):
    d = tmp_path / name
    (d / "sub").mkdir(parents=True)
    (d / "a.txt").write_text("keep me")
    (d / "sub" / "b.txt").write_text("keep me too")
    return d


def _intact(d):
    return (d / "a.txt").read_text() == "keep me" and (d / "sub" / "b.txt").read_text() == "keep me too"


def test_gc_never_follows_a_link_out_of_the_store(tmp_path, small_flow, capsys):
    """Links in objects/ (a task folder, a key folder) and in staging/ to folders outside: gc removes the
    links and leaves what they point to intact; nothing is left behind in staging/ and the next gc has
    nothing to say; a run on such a store goes ahead."""
    store = tmp_path / "store"
    assert main(["run", "source", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    task_dir, key_dir, staged = (_outside(tmp_path, n) for n in ("task_dir", "key_dir", "staged"))
    (store / "objects" / "evil_task").symlink_to(task_dir)
    (store / "objects" / "source" / ("ab" * 12)).symlink_to(key_dir)
    (store / "staging" / "source-0123-link").symlink_to(staged)
    capsys.readouterr()
    assert main(["gc", "--keep", "0", "--flow", str(small_flow), "--store", str(store)]) == 0
    out = capsys.readouterr().out
    assert all(_intact(d) for d in (task_dir, key_dir, staged)), out
    assert not any(os.path.islink(p) for p in (store / "objects").rglob("*")), out
    assert not any((store / "staging").iterdir()), out
    assert "what it points to is left alone" in out, out
    assert main(["gc", "--keep", "0", "--flow", str(small_flow), "--store", str(store)]) == 0
    assert capsys.readouterr().out.strip() == "gc: 0 entries removed"
    (store / "objects" / "source").rename(store / "objects" / "source_real")
    (store / "objects" / "source").symlink_to(task_dir)  # a run refuses to read through it, and removes it
    assert main(["run", "source", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    assert _intact(task_dir) and not (store / "objects" / "source").is_symlink()


def test_gc_refuses_a_store_folder_that_leads_out_of_the_store(tmp_path, small_flow, capsys):
    store = tmp_path / "store"
    assert main(["run", "source", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    elsewhere = tmp_path / "elsewhere"
    (store / "objects").rename(elsewhere)
    (store / "objects").symlink_to(elsewhere)
    before = sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*"))
    _one_line_error(capsys, ["gc", "--keep", "0", "--flow", str(small_flow), "--store", str(store)],
                    "leads out of the store", "fishflow deletes only inside the store")
    assert sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*")) == before


# ---------------------------------------------------------------- exports
@pytest.fixture
def export_argv(tmp_path, small_flow):
    """``fishflow export`` arguments for a store with the small flow run."""
    store = tmp_path / "store"
    assert _run(small_flow, store) == 0
    return lambda *args: ["export", *args, "--flow", str(small_flow), *SMALL, "--store", str(store)]


def test_export_takes_the_latest_run_and_names_what_differs(tmp_path, export_argv, small_flow, capsys):
    """Right after ``fishflow run ... -S``, an export without the -S takes that run's output; other values
    are refused with the keys that differ and both values; --run names a run (a wrong id: the closest)."""
    store = tmp_path / "store"
    run_id = json.loads(next((store / "runs").glob("*.json")).read_text())["run"]

    def bare(*args):
        return ["export", *args, "--flow", str(small_flow), "--store", str(store)]

    capsys.readouterr()
    assert main(bare("track.fish", "--out", str(tmp_path / "a.csv"))) == 0
    said = capsys.readouterr().out
    assert f"exporting from run {run_id}" in said and "synthetic.frames=64" in said, said
    assert main(export_argv("track.fish", "--out", str(tmp_path / "b.csv"))) == 0  # the same values given
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    _one_line_error(capsys, export_argv("track.fish", "--out", str(tmp_path / "c.csv"), "-S", "segment.threshold=37"),
                    f"differ from run {run_id}", "segment.threshold (that run: ", "here: 37)",
                    "leave out -S/--params")
    assert main(bare("track.fish", "--out", str(tmp_path / "d.csv"), "--run", run_id)) == 0
    _one_line_error(capsys, bare("track.fish", "--out", str(tmp_path / "e.csv"), "--run", run_id[:-1]),
                    f"did you mean '{run_id}'?")
    _one_line_error(capsys, export_argv("track.fish", "--out", str(tmp_path / "e.csv"), "--run", run_id),
                    "give --run ID or -S/--params, not both")


def _no_partial_files(folder):
    return [p.name for p in folder.iterdir() if ".part" in p.name] == []


def test_export_refuses_to_overwrite_without_force(tmp_path, export_argv, capsys):
    out = tmp_path / "out"
    out.mkdir()
    dest = out / "fish.csv"
    dest.write_text("mine")
    _one_line_error(capsys, export_argv("track.fish", "--out", str(dest)), "already exists: give --force to overwrite it")
    assert dest.read_text() == "mine"
    assert main(export_argv("track.fish", "--out", str(dest), "--force")) == 0
    assert dest.read_text().startswith("frame,") and _no_partial_files(out)
    (out / "a.csv").mkdir()
    _one_line_error(capsys, export_argv("track.fish", "--out", str(out / "a.csv"), "--force"), "is a folder")


def _full_disk_after(n_bytes):
    """A write that writes up to ``n_bytes`` of what it is given and then fails as a full disk does."""
    def write(f, data):
        f.write(bytes(memoryview(data).cast("B")[:n_bytes]))
        raise OSError(errno.ENOSPC, "No space left on device")
    return write


@pytest.mark.parametrize("what, suffix", [("source.frames", ".npy"), ("track.fish", ".csv"),
                                          ("source.frames", ".mp4"), ("distance", None)])
def test_an_export_to_a_full_disk_leaves_no_partial_file(tmp_path, export_argv, capsys, monkeypatch, what, suffix):
    """Each writer fails part way as on a full disk (numpy's array write, the CSV writer, the video
    writer's frames; and OpenCV's silent failure: a video that holds fewer frames than written): one
    line naming the destination, exit 2, and no file at --out (nor a temporary one beside it); an
    existing file given --force stays as it was."""
    import numpy as np

    from fishflow.app import exports

    from fishflow.io import video

    out = tmp_path / "out"
    out.mkdir()
    if suffix == ".npy":
        monkeypatch.setattr(np.lib.format, "write_array", lambda f, a, **kw: _full_disk_after(1000)(f, a.tobytes()))
    elif suffix == ".csv":
        def write_csv(table, path):
            with open(path, "wb") as f:
                _full_disk_after(10)(f, b"frame,x,y\n0,1,2\n")

        monkeypatch.setattr(exports, "write_csv", write_csv)
    elif suffix == ".mp4":
        real_write = video.VideoWriter.write
        count = [0]

        def write(self, frame):
            count[0] += 1
            if count[0] > 5:
                raise OSError(errno.ENOSPC, "No space left on device")
            real_write(self, frame)

        monkeypatch.setattr(video.VideoWriter, "write", write)
    else:  # OpenCV's writer fails without a word
        what, suffix = "source.frames", ".avi"
        monkeypatch.setattr(video, "frame_count", lambda path: 3)
    dest = out / f"x{suffix}"
    err = _one_line_error(capsys, export_argv(what, "--out", str(dest)), f"to {dest} failed", "nothing was written there")
    assert ("No space left on device" in err) != (what == "source.frames" and suffix == ".avi"), err
    assert not dest.exists() and _no_partial_files(out), list(out.iterdir())
    dest.write_bytes(b"before")
    assert main(export_argv(what, "--out", str(dest), "--force")) == 2
    assert dest.read_bytes() == b"before" and _no_partial_files(out)
    monkeypatch.undo()
    assert main(export_argv(what, "--out", str(dest), "--force")) == 0 and dest.read_bytes() != b"before"


# ---------------------------------------------------------------- a lost scheduler
@contextlib.contextmanager
def _cluster(worker_args=(), workers=2):
    """A `dask scheduler` and `workers` one-thread `dask worker` processes on loopback (``worker_args``
    added to theirs): yields (address, scheduler process). Workers are stopped before the scheduler."""
    port = free_port()
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=ROOT)
    sched = subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             **quiet)
    procs = []
    try:
        while not _listening(port):
            time.sleep(0.1)
        procs = [subprocess.Popen(["dask", "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--no-dashboard",
                                   "--host", "127.0.0.1", *worker_args], **quiet) for _ in range(workers)]
        while _n_workers(port) < workers:
            time.sleep(0.1)
        yield f"tcp://127.0.0.1:{port}", sched
    finally:
        for group in (procs, [sched]):
            for p in group:
                # workers whose scheduler is gone would wait for it before they exit
                p.kill() if sched.poll() is not None else p.terminate()
            for p in group:
                p.wait(timeout=60)


def _listening(port):
    import socket

    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
        return True
    except OSError:
        return False


@pytest.mark.slow
def test_a_scheduler_killed_mid_run_is_one_line(tmp_path):
    """The scheduler of a `--scheduler tcp://...` cluster is killed while `source` runs on it: one line
    naming the scheduler and the task, exit 2, no traceback (the performance report's exit among
    them), nothing committed; the run's record says failed, and the next run leaves no debris."""
    store = tmp_path / "store"
    args = [sys.executable, "-m", "fishflow", "run", "source", "-S", "synthetic.frames=2000", "-S", "synthetic.width=320",
            "-S", "synthetic.height=240", "--store", str(store)]
    with _cluster() as (address, sched):
        run = subprocess.Popen(args + ["--scheduler", address], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        while run.poll() is None and not (store.joinpath("staging").is_dir() and any(store.joinpath("staging").iterdir())):
            time.sleep(0.02)
        time.sleep(0.5)
        assert run.poll() is None, "the run ended before the scheduler could be killed"
        sched.kill()
        out, err = run.communicate(timeout=120)
    assert run.returncode == 2 and err.count("\n") == 1, err
    assert f"the dask scheduler at {address} went away during task 'source'" in err and "run again to resume" in err
    assert not (store / "objects" / "source").exists()
    rec, = [json.loads(p.read_text()) for p in (store / "runs").glob("*.json")]
    assert rec["status"] == "failed" and "went away" in rec["error"]
    assert main(["run", "source", "-S", "synthetic.frames=16", "--scheduler", "sync", "--store", str(store)]) == 0
    assert not any((store / "staging").iterdir())  # what a worker still wrote after the failure went at this start


# ---------------------------------------------------------------- workers started any way
@pytest.mark.slow
def test_a_distance_map_does_not_depend_on_how_workers_were_started(tmp_path):
    """The full and gated distance maps of a 128-frame clip in 32-row tiles (10 GEMM tasks), from a
    LocalCluster (its nanny sets one BLAS thread per worker before it starts) and from `dask worker
    --no-nanny` processes (nothing set: the worker plugin sets it), are equal bit for bit (without the
    plugin's limits, 2516 of the 16384 entries differed in their last bits)."""
    import numpy as np

    from fishflow.store import Store

    from conftest import fishflow

    args = ["-S", "synthetic.frames=128", "-S", "synthetic.width=320", "-S", "synthetic.height=240",
            "-S", "distance.tile=32"]
    upstream = tmp_path / "upstream"
    assert main(["run", "features", *args, "--scheduler", "sync", "--store", str(upstream)]) == 0
    stores = {}
    for how in ("local", "no-nanny"):
        store = stores[how] = tmp_path / how
        for tid in ("posture", "features"):  # what distance_map reads; nothing upstream of them is needed
            key_dir = next((upstream / "objects" / tid).iterdir())
            shutil.copytree(key_dir, store / "objects" / tid / key_dir.name)
        if how == "local":
            r = fishflow("run", "distance_map", *args, store=store, check=0, scheduler="local")
        else:
            with _cluster(["--no-nanny"]) as (address, _):
                r = fishflow("run", "distance_map", *args, "--scheduler", address, store=store, check=0)
        assert "distance_map     ran" in r.stdout, r.stdout
    key = next((stores["local"] / "objects" / "distance_map").iterdir()).name
    a, b = (Store(stores[h]).committed("distance_map", key) for h in ("local", "no-nanny"))
    for name in ("full", "gated"):
        np.testing.assert_array_equal(a.load(name), b.load(name), err_msg=name)


# ---------------------------------------------------------------- runs that were killed
def test_killed_runs_are_marked_dead_and_their_staging_removed_at_the_next_run(tmp_path, small_flow, capsys):
    import socket

    from fishflow.store import OWNER, process_start

    store = tmp_path / "store"
    assert main(["run", "source", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    host, now = socket.gethostname(), time.time()
    records = {"killed": dict(host=host, pid=gone.pid, started=now - 60),
               "pid_reused": dict(host=host, pid=os.getpid(), pid_start=1, started=now - 60),  # a later process
               "elsewhere_long_ago": dict(host="another-host", pid=1, started=now - 3 * 86400),
               "alive": dict(host=host, pid=os.getpid(), pid_start=process_start(), started=now - 1),
               "finished": dict(host=host, pid=gone.pid, started=now - 60, status="ok")}
    for name, rec in records.items():
        rec = {"run": name, "status": "running", "tasks": [], **rec}
        (store / "runs" / f"0-{name}.json").write_text(json.dumps(rec))
    staging = store / "staging"
    (staging / "source-abc-dead0001").mkdir()
    (staging / "source-abc-dead0001" / OWNER).write_text(json.dumps({"host": host, "pid": gone.pid, "started": now}))
    (staging / "track-abc-noowner1" / "mask" / "c").mkdir(parents=True)  # a write after its attempt was removed
    (staging / ".segment-abc-born0001.new").mkdir()  # being born this instant: kept
    (staging / "sprites-abc-live0001").mkdir()
    (staging / "sprites-abc-live0001" / OWNER).write_text(json.dumps({"host": host, "pid": os.getpid(), "started": now}))
    capsys.readouterr()
    assert main(["run", "source", "--flow", str(small_flow), *SMALL, "--scheduler", "sync", "--store", str(store)]) == 0
    assert "marked 3 killed runs dead" in capsys.readouterr().out
    status = {n: json.loads((store / "runs" / f"0-{n}.json").read_text()) for n in records}
    assert {n: r["status"] for n, r in status.items()} == {"killed": "dead", "pid_reused": "dead",
                                                           "elsewhere_long_ago": "dead", "alive": "running",
                                                           "finished": "ok"}
    assert f"pid {gone.pid}" in status["killed"]["error"] and "was gone when run" in status["killed"]["error"]
    assert sorted(p.name for p in staging.iterdir()) == [".segment-abc-born0001.new", "sprites-abc-live0001"]


def test_a_full_disk_leaves_no_staging_folder_behind(tmp_path, monkeypatch):
    import pathlib

    from fishflow.store import OWNER, Store

    st = Store(tmp_path / "store")
    real = pathlib.Path.write_text

    def full(self, *a, **kw):
        if self.name == OWNER:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **kw)

    monkeypatch.setattr(pathlib.Path, "write_text", full)
    with pytest.raises(OSError, match="No space left"):
        st.staging("source", "ab" * 12)
    assert not any((tmp_path / "store" / "staging").iterdir())
