"""Bad input gets one clear line naming the problem and what is allowed, exit status 2, no traceback,
and nothing committed in the store."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import fishflow


def _committed(store):
    return [p for p in Path(store, "objects").glob("*/*") if (p / "_fishflow.json").exists()]


def _check_bad(r, *needles, store=None, allow_committed=()):
    assert r.returncode == 2, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    assert len(err.splitlines()) == 1, err
    assert err.startswith("fishflow: error: ")
    for n in needles:
        assert n in err, err
    if store is not None and Path(store).exists():
        assert {p.parent.name for p in _committed(store)} <= set(allow_committed), _committed(store)


def _avi(path, frames):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 120))
    for f in frames:
        w.write(f)
    w.release()
    return path


@pytest.fixture
def store(tmp_path):
    return tmp_path / "store"


def test_missing_file(tmp_path, store):
    r = fishflow("run", "-S", f"source.path={tmp_path / 'nope.avi'}", store=store)
    _check_bad(r, "nope.avi does not exist", "source.path", store=store)


def test_not_a_video(tmp_path, store):
    p = tmp_path / "notes.avi"
    p.write_text("this is not a video\n" * 100)
    r = fishflow("run", "-S", f"source.path={p}", store=store)
    _check_bad(r, "is not a video OpenCV can read", store=store)


def test_truncated_video(tmp_path, store):
    rng = np.random.default_rng(0)
    full = _avi(tmp_path / "full.avi", [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(40)])
    data = full.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    r = fishflow("run", "-S", f"source.path={cut}", store=store)
    _check_bad(r, "cut.avi", store=store)
    assert "truncated" in r.stderr or "zero readable frames" in r.stderr or "not a video" in r.stderr


def test_zero_frames(tmp_path, store):
    p = _avi(tmp_path / "empty.avi", [])
    r = fishflow("run", "-S", f"source.path={p}", store=store)
    _check_bad(r, "empty.avi", store=store)


@pytest.mark.slow
def test_clip_without_fish(tmp_path, store):
    tank = np.full((120, 160, 3), 200, np.uint8)
    p = _avi(tmp_path / "tank.avi", [tank] * 20)
    r = fishflow("run", "-S", f"source.path={p}", store=store)
    _check_bad(r, "no fish found in any of the 20 frames", "segment.polarity=auto -> dark", store=store,
               allow_committed=("source", "background"))


@pytest.mark.parametrize("tasks,needle", [
    ([{"id": "source"}, {"id": "a", "run": "background", "inputs": {"frames": "b.plate"}},
      {"id": "b", "run": "background", "inputs": {"frames": "a.plate"}}], "cycle: "),
    ([{"id": "source"}, {"id": "bg", "run": "backgroud", "inputs": {"frames": "source.frames"}}],
     "unknown task 'backgroud'; did you mean 'background'?"),
    ([{"id": "source"}, {"id": "bg", "run": "background", "inputs": {"frames": "src.frames"}}],
     "names unknown task 'src'"),
])
def test_broken_flow(tmp_path, store, tasks, needle):
    f = tmp_path / "flow.yaml"
    f.write_text(yaml.safe_dump({"tasks": tasks}))
    r = fishflow("run", "--flow", str(f), store=store)
    _check_bad(r, needle, store=store)


def test_flow_file_is_not_yaml(tmp_path, store):
    f = tmp_path / "flow.yaml"
    f.write_text("tasks: [unclosed\n")
    _check_bad(fishflow("run", "--flow", str(f), store=store), "not valid YAML", store=store)


def test_mistyped_parameter_in_file(tmp_path, store):
    f = tmp_path / "p.yaml"
    f.write_text("segment:\n  treshold: 30\n")
    r = fishflow("run", "--params", str(f), store=store)
    _check_bad(r, "unknown parameter 'segment.treshold'; did you mean 'segment.threshold'?", store=store)


def test_unknown_override_key(store):
    r = fishflow("run", "-S", "segment.thresold=3", store=store)
    _check_bad(r, "did you mean 'segment.threshold'?", store=store)
    r = fishflow("run", "-S", "segmnt.threshold=3", store=store)
    _check_bad(r, "unknown section 'segmnt'; did you mean 'segment'?", store=store)


def test_wrong_parameter_value(store):
    _check_bad(fishflow("run", "-S", "segment.threshold=abc", store=store), "is not an integer", store=store)
    _check_bad(fishflow("run", "-S", "synthetic.color=purple", "--scheduler", "sync", store=store),
               "synthetic.color", "koi", store=store)


def test_unwritable_store(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = fishflow("run", "--store", str(blocker / "store"))
    _check_bad(r, "is not writable")


def test_a_bad_video_leaves_no_store_behind(tmp_path, store):
    """Bad input is reported before the store is touched; read-only commands never create one."""
    _check_bad(fishflow("run", "-S", f"source.path={tmp_path / 'nope.avi'}", store=store), "does not exist")
    assert fishflow("status", store=store, check=0).stdout.count("(never run)") > 5
    fishflow("dag", store=store, check=0)
    assert not store.exists()
    _check_bad(fishflow("export", "motion", "--out", str(tmp_path / "m.csv"), store=store),
               f"no fishflow store at {store}")
    _check_bad(fishflow("gc", store=store), "no fishflow store")
    assert not store.exists()


@pytest.mark.parametrize("args, says", [
    (["synth", "--out", "c.avi", "--color", "purple"], "argument --color: invalid choice: 'purple'"),
    (["synth", "--out", "c.avi", "--frames", "0"], "argument --frames: 0 is less than 1"),
    (["synth", "--out", "c.txt", "--frames", "3"], "name it .mp4 or .mov (H.264), .webm (VP9) or .avi"),
    (["synth", "--out", "c.avi", "--frames", "3", "--width", "40", "--height", "40", "--fish-length", "60"],
     "tank is too small"),
    (["gc", "--keep", "abc"], "argument --keep: invalid int value: 'abc'"),
    (["play", "--port", "99999"], "99999 is not a port (0-65535"),
    (["dag", "--png", "dag.txt"], "name the picture .png"),
])
def test_bad_command_arguments_are_one_line(tmp_path, args, says):
    r = fishflow(*[str(tmp_path / a) if a.startswith(("c.", "dag.")) else a for a in args],
                 store=tmp_path / "s")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and says in r.stderr, r.stderr
    assert not list(tmp_path.glob("c.*"))


@pytest.mark.slow
def test_a_closed_pipe_is_the_usual_exit_status_and_no_message(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    p = subprocess.Popen([sys.executable, "-m", "fishflow", "dag", "--store", str(tmp_path / "s")], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # like `fishflow dag | head -0`
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and err == "", err
