"""The package as users get it from ``pip install .``: a real (not editable) install in a fresh virtual
environment runs the default flow from a folder that is not the checkout."""
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """A venv that sees this interpreter's packages (torch, dask, ... are not downloaded again) with the
    wheel ``pip wheel`` builds from the checkout installed into it."""
    where = tmp_path_factory.mktemp("venv")
    wheels = tmp_path_factory.mktemp("wheels")
    # built from a copy: setuptools leaves build/ behind, and files deleted from the checkout linger there
    source = tmp_path_factory.mktemp("source") / "fishflow"
    anywhere = shutil.ignore_patterns(".git", "*.egg-info", "__pycache__", ".hypothesis")

    def ignore(folder, names):  # the checkout's own store/, build/ and dist/, not fishflow/store
        top = {"store", "build", "dist"} if os.path.samefile(folder, ROOT) else set()
        return anywhere(folder, names) | (top & set(names))

    shutil.copytree(ROOT, source, symlinks=True, ignore=ignore)
    build = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
             "--disable-pip-version-check", "-w", str(wheels), str(source)]
    r = subprocess.run(build, capture_output=True, text=True, cwd=wheels)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    (wheel,) = wheels.glob("fishflow-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(where)], check=True)
    pip = [str(where / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
           "--disable-pip-version-check", str(wheel)]
    r = subprocess.run(pip, capture_output=True, text=True, cwd=where)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return where


def test_the_installed_package_is_the_wheel_not_the_checkout(venv, tmp_path):
    r = subprocess.run([str(venv / "bin" / "python"), "-c", "import fishflow; print(fishflow.__file__)"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(str(venv)), r.stdout
    listing = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "show", "-f", "fishflow"],
                             capture_output=True, text=True).stdout
    for shipped in ("fishflow/defaults/fish.yaml", "fishflow/defaults/params.yaml"):
        assert shipped in listing, listing


def test_fishflow_run_works_from_any_folder(venv, tmp_path):
    """The default flow with the default params (a shorter, smaller synthetic clip to keep the suite quick),
    from a folder holding nothing of fishflow's: the store is made there."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    # dask's threads: the scheduler is not what this test is about, and a LocalCluster's workers would
    # import everything again
    small = ["-S", "synthetic.frames=240", "-S", "synthetic.width=320", "-S", "synthetic.height=240",
             "--scheduler", "threads"]
    r = subprocess.run([str(venv / "bin" / "fishflow"), "run", *small], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "done:" in r.stdout
    assert (tmp_path / "store").is_dir()
    assert list((tmp_path / "store" / "runs").glob("*.json"))
