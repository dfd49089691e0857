import contextlib
import shutil
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
REAL_CLIP = SHARED / "data" / "idtracker_test_A.avi"


def fishflow(*args, store=None, check=None, timeout=600, env=None, process=False, scheduler="threads"):
    """Run the fishflow CLI and return a CompletedProcess (text): in this process (``fishflow.app.cli.main``
    with its output captured, from the project's folder), or, with ``env`` or ``process=True``, in a
    subprocess of its own (a clean interpreter; the exit status of the real command).

    A ``run`` or ``sweep`` in this process that names no scheduler runs on ``scheduler``: dask's threads
    unless a test asks for the CLI's default (``scheduler=None``, a LocalCluster whose workers each
    import fishflow, torch and matplotlib again); the tests of the default and of clusters say so. A
    subprocess runs the command as given."""
    argv = [*map(str, args)]
    if store is not None and args and args[0] in ("run", "status", "sweep", "export", "gc", "dag", "report", "play"):
        argv += ["--store", str(store)]
    in_process = env is None and not process
    if in_process and scheduler and args[:1] in (("run",), ("sweep",)) \
            and not {"--scheduler", "--dashboard", "--help"} & set(argv):
        argv += ["--scheduler", scheduler]
    if not in_process:
        p = subprocess.run([sys.executable, "-m", "fishflow", *argv], cwd=ROOT, capture_output=True, text=True,
                           timeout=timeout, env={**os.environ, **(env or {})})
    else:
        import contextlib
        import io

        from fishflow.app.cli import main

        out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
        try:
            os.chdir(ROOT)
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = main(argv)
                except SystemExit as e:  # argparse's own errors
                    code = e.code if isinstance(e.code, int) else 2
        finally:
            os.chdir(here)
        p = subprocess.CompletedProcess([sys.executable, "-m", "fishflow", *argv], code, out.getvalue(), err.getvalue())
    if check is not None:
        assert p.returncode == check, f"exit {p.returncode}\nSTDOUT:\n{p.stdout}\nSTDERR:\n{p.stderr}"
    return p


@pytest.fixture
def real_clip():
    if not REAL_CLIP.exists():
        pytest.skip(f"real clip {REAL_CLIP} not present")
    return REAL_CLIP


def run_record(store):
    """The newest run record of a store, with tasks keyed by id."""
    import json

    rec = json.loads(sorted((Path(store) / "runs").glob("*.json"))[-1].read_text())
    rec["by_id"] = {t["id"]: t for t in rec["tasks"]}
    return rec


def committed(store, task_id):
    """The committed output of ``task_id`` that the newest run including it used."""
    import json

    from fishflow.store import Store

    for p in sorted((Path(store) / "runs").glob("*.json"), reverse=True):
        for t in json.loads(p.read_text())["tasks"]:
            if t["id"] == task_id:
                return Store(store).committed(task_id, t["key"])
    raise KeyError(f"no run in {store} included {task_id}")


@pytest.fixture(scope="session")
def real_store(tmp_path_factory):
    """The flow up to ``plan`` on the shared real clip (eight zebrafish), run once per session."""
    if not REAL_CLIP.exists():
        pytest.skip(f"real clip {REAL_CLIP} not present")
    store = tmp_path_factory.mktemp("real") / "store"
    fishflow("run", "plan", "--params", "flows/idtracker.params.yaml", "-S", f"source.path={REAL_CLIP}",
             store=store, check=0)
    return store


@pytest.fixture(scope="session")
def synthetic_store(tmp_path_factory):
    """The whole default flow (1200-frame synthetic clip, through ``render``) on the default scheduler."""
    store = tmp_path_factory.mktemp("synthetic") / "store"
    fishflow("run", "render", store=store, check=0, scheduler=None)
    return store


SHORT_FRAMES = 600


@pytest.fixture(scope="session")
def short_flow(tmp_path_factory):
    """The flow through ``nn_play`` on a 600-frame synthetic clip, synchronous scheduler, and its run
    record: test_model_flow checks that run, and test_hybrid_play runs ``plan`` on the same store, so
    what the two share upstream (source to train_model and synth_db) runs once."""
    import json

    store = tmp_path_factory.mktemp("short") / "store"
    fishflow("run", "nn_play", "--scheduler", "sync", "-S", f"synthetic.frames={SHORT_FRAMES}", store=store,
             check=0, timeout=300)
    record, = [json.loads(p.read_text()) for p in (store / "runs").glob("*.json")]
    return store, record


@pytest.fixture(scope="session")
def aquarium_store(tmp_path_factory):
    """flows/aquarium.yaml (the dark fish and the koi) on 400-frame clips, through ``aquarium``."""
    store = tmp_path_factory.mktemp("aquarium") / "store"
    fishflow("run", "aquarium", "--flow", "flows/aquarium.yaml", "-S", "synthetic.frames=400",
             "-S", "aquarium.fish=2", "-S", "aquarium.frames=20", store=store, check=0, timeout=900)
    return store


def assert_same_outputs(ca, cb):
    """Two committed outputs of one task hold equal tables, arrays and JSON (run times aside)."""
    import numpy as np

    assert ca.meta["outputs"] == cb.meta["outputs"]
    for name, kind in ca.meta["outputs"].items():
        va, vb = ca.load(name), cb.load(name)
        if kind == "table":
            assert list(va) == list(vb), name
            for col in va:
                np.testing.assert_array_equal(va[col], vb[col])
        elif kind in ("array", "frames", "symmetric"):
            np.testing.assert_array_equal(va[...], vb[...])
        elif kind == "json":
            drop = lambda d: {k: v for k, v in d.items() if k != "seconds"} if isinstance(d, dict) else d
            assert drop(va) == drop(vb), name


def assert_reads_back(c):
    """Every output of a committed task loads, and every array reads whole."""
    import numpy as np

    for name in c.meta["outputs"]:
        v = c.load(name)
        if hasattr(v, "shape"):
            np.asarray(v[...])


def free_port():
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _n_workers(port) -> int:
    """Workers the scheduler on ``port`` knows, asked without a client (its HTTP-free comm API)."""
    import asyncio

    from distributed.core import rpc

    async def ask():
        async with rpc(f"tcp://127.0.0.1:{port}") as r:
            return len((await r.identity())["workers"])

    try:
        return asyncio.run(ask())
    except Exception:  # noqa: BLE001 - not up yet
        return 0


@contextlib.contextmanager
def dask_processes(env=None, cwd=None, workers=2):
    """A ``dask scheduler`` and ``workers`` single-threaded ``dask worker`` processes on loopback,
    started as separate processes; yields the scheduler address."""
    import time

    port = free_port()
    # this checkout's fishflow, whichever one is installed (unless a test names another)
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {}), "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              **quiet)]
    try:
        for _ in range(300):  # the scheduler listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        procs += [subprocess.Popen(["dask", "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--no-dashboard",
                                    "--host", "127.0.0.1"], cwd=cwd, **quiet) for _ in range(workers)]
        for _ in range(600):  # every worker has registered
            if _n_workers(port) >= workers:
                break
            time.sleep(0.1)
        yield f"tcp://127.0.0.1:{port}"
    finally:
        # the workers first, the scheduler once they are gone: a worker whose scheduler went away
        # while it closed waits for it for about 8 s before it exits
        for group in (procs[1:], procs[:1]):
            for p in group:
                p.terminate()
            for p in group:
                p.wait(timeout=30)


def _shared_fixtures(item):
    """The module- and session-scoped fixtures of this suite that ``item`` uses (module ones named
    with their module)."""
    info = getattr(item, "_fixtureinfo", None)
    out = set()
    for name, defs in (info.name2fixturedefs.items() if info is not None else ()):
        fd = defs[-1]
        ours = getattr(fd.func, "__module__", "").rsplit(".", 1)[-1].startswith(("conftest", "test_"))
        if ours and fd.scope in ("module", "session"):
            out.add(name if fd.scope == "session" else f"{item.module.__name__}.{name}")
    return out


# session fixtures that run a whole flow: the tests that use them are slow (``pytest -m "not slow"``)
WHOLE_FLOWS = {"real_store", "synthetic_store", "short_flow", "aquarium_store"}


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one process more than the cores (``--maxprocesses`` still caps it). Many tests wait
    on something (a browser drawing, a subprocess starting, a server), so a core would stand idle."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores + 1


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (README's test command runs the suite on two processes), tests that share a
    module- or session-scoped fixture of this suite (a flow run, a server, a browser), directly or
    through other tests, run on one process, so each such fixture is built once; every other test
    goes to whichever process is free."""
    parent = {}

    def root(k):
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    uses = [(item, sorted(_shared_fixtures(item))) for item in items]
    for item, keys in uses:
        if WHOLE_FLOWS.intersection(keys):
            item.add_marker(pytest.mark.slow)
    for _, keys in uses:
        for k in keys[1:]:
            parent[root(k)] = root(keys[0])
    for item, keys in uses:
        if keys:
            item.add_marker(pytest.mark.xdist_group(root(keys[0])))


CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or "/usr/bin/chromium", "/usr/bin/chromedriver"


@contextlib.contextmanager
def headless_chromium(profile, size, logs=False):
    """Headless Chromium driven by chromedriver (the flags the project's browser tests run with), its
    profile in the folder ``profile``, the window ``size`` = (w, h); skips the test where either is absent."""
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip("chromium / chromedriver not installed")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
              f"--window-size={size[0]},{size[1]}"):
        opts.add_argument(a)
    if logs:
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()

