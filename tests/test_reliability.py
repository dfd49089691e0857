"""Hostile but realistic input and damage: parameters that validate only when sane, a store that heals,
gc that never leaves the store, exports that never leave a partial file, a lost scheduler, workers
started any way, runs that were killed. Each case gives one line and exit status 2, or completes."""
import dataclasses
import json
import math
import os
import subprocess
import sys

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from fishflow.cli import main
from fishflow.params import SECTIONS

from conftest import REAL_CLIP, ROOT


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
            "from fishflow.cli import main\n"
            "codes = [main(['status', '--params', sys.argv[1], '--store', sys.argv[3]]),\n"
            "         main(['status', '-S', sys.argv[2], '--store', sys.argv[3]])]\n"
            "print(codes, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)\n")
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
