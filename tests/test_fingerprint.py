"""Code versions per function: comments and docstrings change no key; an edit re-runs what reaches it."""
import json
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

from fishflow.engine.keys import changed_functions, code_fingerprint, code_versions

SCRIPT = """
import json
import fishflow.tasks
from fishflow.engine.registry import TASKS, code_versions_of
print(json.dumps({name: code_versions_of(spec) for name, spec in TASKS.items()}))
"""


def versions_of(package_root):
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=package_root, capture_output=True, text=True,
                         env={"PYTHONPATH": str(package_root), "PATH": "/usr/bin:/bin"}, check=True)
    return json.loads(out.stdout)


def copy_package(dest):
    shutil.copytree(ROOT / "fishflow", dest / "fishflow", ignore=shutil.ignore_patterns("__pycache__"))
    return dest / "fishflow"


@pytest.mark.slow
def test_comments_and_docstrings_change_no_task_and_an_edit_changes_only_what_reaches_it(tmp_path):
    before = versions_of(ROOT)
    assert len({code_fingerprint(v) for v in before.values()}) == len(before)  # every task its own version
    pkg = copy_package(tmp_path)
    for py in pkg.rglob("*.py"):  # a comment at the end of every module, and a docstring reworded
        text = py.read_text()
        py.write_text(text.replace('"""', '"""Reworded. ', 1) + "\n# a comment that changes nothing\n")
    assert versions_of(tmp_path) == before
    # one stage edited: only the tasks whose code reaches it change, and the change names it
    loops = pkg / "core" / "loops.py"
    text = loops.read_text()
    loops.write_text(text.replace("    x, y = np.asarray(x, float), np.asarray(y, float)\n    nodes =",
                                  "    x, y = np.asarray(x, float) + 0.0, np.asarray(y, float)\n    nodes =", 1))
    after = versions_of(tmp_path)
    changed = {t for t in before if before[t] != after[t]}
    assert changed == {"position_table"}
    assert changed_functions(before["position_table"], after["position_table"]) == ["fishflow.core.loops.position_table"]


def test_module_constants_are_part_of_the_functions_reading_them():
    import fishflow.core.planner.search as search

    v = code_versions(search.Search.video_plan.__wrapped__ if hasattr(search.Search.video_plan, "__wrapped__")
                      else search.Search)
    old = search.PACE_BAND
    try:
        search.PACE_BAND = old * 2
        assert code_versions(search.Search) != v
    finally:
        search.PACE_BAND = old
    assert code_versions(search.Search) == v


@pytest.mark.slow
def test_status_names_the_function_that_changed_and_ignores_comments(tmp_path):
    """Through the CLI, on a copy of the package: a comment re-runs nothing; an edit to one stage function
    makes the tasks reaching it stale, and status names the function."""
    pkg = copy_package(tmp_path)
    store = tmp_path / "store"
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    small = ["-S", "synthetic.frames=16", "-S", "synthetic.width=96", "-S", "synthetic.height=64",
             "-S", "source.chunk=8", "--store", str(store)]

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "fishflow", *args, *small], cwd=tmp_path, env=env,
                              capture_output=True, text=True, check=True).stdout

    cli("run", "background", "--scheduler", "sync")
    synthetic = pkg / "core" / "synthetic.py"
    synthetic.write_text(synthetic.read_text() + "\n# a comment\n")
    assert "stale" not in cli("status", "background")
    text = synthetic.read_text()
    synthetic.write_text(text.replace("    pal = _PALETTE[color]\n", "    pal = dict(_PALETTE[color])\n", 1))
    lines = {ln.split()[0]: ln for ln in cli("status", "background").splitlines() if ln.strip()}
    assert "stale" in lines["source"] and "code changed: fishflow.core.synthetic.tank_texture" in lines["source"]
    assert "stale" in lines["background"] and "input frames (source) changed" in lines["background"]
