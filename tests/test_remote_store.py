"""A store at an fsspec URL (S3, served by a local moto server on loopback): commits without a rename,
workers that reach the store by URL, and the same outputs as a local store."""
import contextlib
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import assert_reads_back, assert_same_outputs, dask_processes, fishflow, free_port
from test_engine import SMALL, _keys

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")


@contextlib.contextmanager
def moto_server(bucket):
    """A moto S3 server on 127.0.0.1 holding an empty ``bucket``; yields (environment for boto, server)."""
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "fishflow",
           "AWS_SECRET_ACCESS_KEY": "fishflow", "AWS_DEFAULT_REGION": "us-east-1"}
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()
        s3fs.S3FileSystem(endpoint_url=env["AWS_ENDPOINT_URL"], key="fishflow", secret="fishflow").mkdir(bucket)
        s3fs.S3FileSystem.clear_instance_cache()
        yield env, server
    finally:
        if server.poll() is None:
            server.terminate()
        server.wait(timeout=30)


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1 with a bucket ``fish``, and the environment pointing boto at it."""
    with moto_server("fish") as (env, _):
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            yield env
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


@pytest.mark.slow
def test_flow_on_s3_store_with_separate_workers(s3, tmp_path):
    from fishflow.store import RemoteStore, Store

    url = "s3://fish/run1"
    # the workers run in a scratch folder: they reach the store by its URL only
    with dask_processes(env=s3, cwd=tmp_path) as address:
        r = fishflow("run", "sprites", *SMALL, "--scheduler", address, store=url, env=s3, check=0)
    assert f"store {url}" in r.stdout, r.stdout
    fishflow("run", "sprites", *SMALL, "--scheduler", "sync", store=tmp_path / "local", check=0)
    remote, local = RemoteStore(url), Store(tmp_path / "local")
    keys = _keys([("synthetic.frames", 64), ("synthetic.width", 320), ("synthetic.height", 240),
                  ("source.chunk", 16)], ["sprites"])
    for tid, key in keys.items():
        ca = remote.committed(tid, key)
        assert ca is not None and ca.location("x").startswith("s3://fish/run1/objects/"), tid
        assert_same_outputs(ca, local.committed(tid, key))
    # the run record and the dask performance report are in the bucket
    rec = remote.runs()[-1]
    assert rec["status"] == "ok" and rec["dask_report"] == f"runs/{rec['run']}-dask-report.html"  # in the store
    assert remote.has_file(rec["dask_report"]) and remote.fs.exists(remote.file_location(rec["dask_report"]))
    # nothing changed: every task cached, no cluster needed; status reads the refs from the bucket (these
    # commands run in this process: the s3 fixture points boto at the server here too)
    again = fishflow("run", "sprites", *SMALL, "--scheduler", "tcp://127.0.0.1:9", store=url, check=0)
    assert "none needed" in again.stdout and " ran" not in again.stdout.replace("0 ran", ""), again.stdout
    st = fishflow("status", "sprites", *SMALL, "-S", "segment.threshold=31", store=url, check=0)
    assert "parameter segment.threshold changed: 25 -> 31" in st.stdout, st.stdout
    out = tmp_path / "track.csv"
    fishflow("export", "track.fish", *SMALL, "--out", str(out), store=url, check=0)
    fish = remote.committed("track", keys["track"]).table("fish")
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(fish) and len(lines) == 1 + len(fish[lines[0].split(",")[0]])
    # the HTML report is built locally and uploaded beside the run records; its links stay in the bucket
    rep = fishflow("report", "--run", rec["run"], store=url, check=0)
    page_url = rep.stdout.split("report: ", 1)[1].strip()
    assert page_url == f"{url}/reports/{rec['run']}/index.html", rep.stdout
    page = remote.fs.cat_file(page_url).decode()
    assert f'href="../../runs/{rec["run"]}-dask-report.html"' in page
    assert remote.fs.exists(f"{url}/reports/{rec['run']}/dag.svg")


@pytest.mark.slow
def test_remote_commit_is_the_marker(s3):
    """An attempt without its marker is never read; a dead run's attempt is cleaned; two committed
    attempts of one key read as the earlier one and gc drops the later; names cannot leave the store."""
    from fishflow.errors import FishflowError
    from fishflow.store import RemoteStore

    st = RemoteStore("s3://fish/unit")
    key = "ab" * 16
    a = st.staging("demo", key)
    a.write_array("x", np.arange(10))
    assert st.committed("demo", key) is None  # written but not committed
    # a run that died mid-write (same host, a pid that is gone)
    dead = st.staging("demo", key)
    dead.write_array("x", np.zeros(3))
    st.fs.pipe_file(f"{dead.path}/_owner.json", json.dumps({"host": socket.gethostname(), "pid": 2**22 + 7}).encode())
    c = a.commit({"material": {}})
    assert np.array_equal(c.array("x")[...], np.arange(10))
    b = st.staging("demo", key)  # a second run racing on the same key commits too
    b.write_array("x", np.arange(10))
    b.commit({"material": {}})
    assert RemoteStore("s3://fish/unit").committed("demo", key).path == a.path  # fresh: no memo of a
    live = st.staging("demo", "cd" * 16)  # an attempt of this live process stays
    assert st.clean_staging([("demo", "cd" * 16)]) == []  # a run start checks only the keys it plans
    removed = st.clean_staging([("demo", key), ("demo", "cd" * 16)])
    assert [r.rsplit("/", 1)[1] for r in removed] == [dead.path.rsplit("/", 1)[1]]
    fresh, listed = RemoteStore("s3://fish/unit"), []
    fresh._ls = lambda path, ls=fresh._ls: listed.append(path) or ls(path)
    fresh.clean_staging([("demo", key)])  # a run start: one listing of the key serves the lookup too
    assert fresh.committed("demo", key).path == a.path and listed == [st.key_dir("demo", key)]
    st.write_ref("demo", {"key": key, "material": {}})
    assert st.read_ref("demo")["key"] == key
    assert [r.rsplit("/", 1)[1] for r in st.gc()] == [b.path.rsplit("/", 1)[1]]
    assert st.committed("demo", key).path == a.path and st.fs.exists(live.path)
    assert st.gc_in_progress() == [] and st._ls(f"{st.root}/gc") == []  # gc's own record went with it
    busy = f"gc/{st.new_run_id()}.json"  # a gc deleting right now (this live process)
    st.put_text(busy, json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(),
                                  "alive": time.time()}))
    with pytest.raises(FishflowError, match="has been deleting from store s3://fish/unit"):
        st.wait_for_gc(log=lambda m: None, timeout=0.3)
    st.remove_file(busy)
    st.wait_for_gc(log=lambda m: None, timeout=0.3)
    # an attempt that started earlier but commits later never displaces the output others already use
    first, second = st.staging("demo", "12" * 16), st.staging("demo", "12" * 16)
    second.write_array("x", np.arange(3))
    second.commit({"material": {}})
    time.sleep(1.1)  # S3 dates commits in whole seconds
    first.write_array("x", np.arange(3))
    first.commit({"material": {}})
    assert first.path < second.path and RemoteStore("s3://fish/unit").committed("demo", "12" * 16).path == second.path
    first.abort()  # after its marker is stored, an attempt is never deleted by abort
    assert st.fs.exists(f"{first.path}/_fishflow.json")
    with pytest.raises(FishflowError):
        st.put_text("../escape.txt", "x")
    with pytest.raises(FishflowError):
        st.staging("../demo", key)
    with pytest.raises(FishflowError):
        st.committed("demo", "../" + key)


def test_the_first_commit_wins_whatever_the_clocks_say(s3, monkeypatch):
    """Two attempts of a key commit within the same server second, the later one on a host whose clock
    is behind: the first to commit stays the output (the key's _first.json, created exclusively),
    not the one the clocks would pick. A committer that died before claiming is claimed by the first
    reader, and a later commit never displaces it; gc takes the claim with the key's output."""
    from fishflow.store import RemoteStore

    st = RemoteStore("s3://fish/first")
    key = "ef" * 16
    a, b = st.staging("demo", key), st.staging("demo", key)
    for s in (a, b):
        s.write_array("x", np.arange(4))
    a.commit({"material": {}})
    now = time.time()
    monkeypatch.setattr(time, "time", lambda: now - 100.0)  # b's host clock is 100 s behind
    b.commit({"material": {}})
    monkeypatch.undo()
    fresh = RemoteStore("s3://fish/first")
    assert fresh.committed("demo", key).path == a.path
    assert fresh._first("demo", key) == a.path.rsplit("/", 1)[1]

    # a committer that died between its marker and its claim
    k2 = "ab" * 16
    c = st.staging("demo", k2)
    c.write_array("x", np.arange(2))
    monkeypatch.setattr(RemoteStore, "_claim_first", lambda self, *a: None)
    c.commit({"material": {}})
    monkeypatch.undo()
    assert not st.fs.exists(f"{st.key_dir('demo', k2)}/_first.json")
    assert RemoteStore("s3://fish/first").committed("demo", k2).path == c.path  # claimed by this reader
    d = st.staging("demo", k2)
    d.write_array("x", np.arange(2))
    d.commit({"material": {}})
    assert RemoteStore("s3://fish/first").committed("demo", k2).path == c.path
    st.gc(keep_runs=0)  # no run refers to either key: both go, with their claims
    assert not st.fs.exists(f"{st.key_dir('demo', k2)}/_first.json") and st.committed("demo", k2) is None
    e = st.staging("demo", k2)
    e.write_array("x", np.arange(2))
    e.commit({"material": {}})
    assert RemoteStore("s3://fish/first")._first("demo", k2) == e.path.rsplit("/", 1)[1]


def test_readers_agree_when_the_claim_lands_during_their_listing(s3, monkeypatch):
    """A reader reads A's marker before A commits; A commits and claims, B commits: the reader, whose
    listing holds only B, still uses A, as every other reader does. A claim answered by an error other
    than 'exists' (a conflict, throttling) is read back, not ignored."""
    import errno

    from fishflow.store import FIRST, MARKER, RemoteStore

    st = RemoteStore("s3://fish/agree")
    key = "cd" * 16
    a, b = st.staging("demo", key), st.staging("demo", key)
    for s in (a, b):
        s.write_array("x", np.arange(4))
    r, fired = RemoteStore("s3://fish/agree"), []
    read = r._read_json

    def late(path):
        out = read(path)
        if path == f"{a.path}/{MARKER}" and not fired:
            fired.append(1)
            a.commit({"material": {}})
            b.commit({"material": {}})
        return out

    monkeypatch.setattr(r, "_read_json", late)
    assert r.committed("demo", key).path == a.path == RemoteStore("s3://fish/agree").committed("demo", key).path

    k2 = "ce" * 16
    c, d = st.staging("demo", k2), st.staging("demo", k2)
    for s in (c, d):
        s.write_array("x", np.arange(4))
    with monkeypatch.context() as m:
        m.setattr(RemoteStore, "_claim_first", lambda self, *x: None)  # both committers slow to claim
        c.commit({"material": {}})
        d.commit({"material": {}})
    r2 = RemoteStore("s3://fish/agree")
    put = r2.fs.pipe_file

    def conflict(path, value, mode="overwrite", **kw):
        if path.endswith(FIRST):  # d's claim lands first; ours is answered with a conflict
            put(path, ('{"attempt": "%s"}' % d.path.rsplit("/", 1)[1]).encode(), mode="create")
            raise OSError(errno.EBUSY, "ConditionalRequestConflict")
        return put(path, value, mode=mode, **kw)

    monkeypatch.setattr(r2.fs, "pipe_file", conflict)
    assert r2.committed("demo", k2).path == d.path
    monkeypatch.undo()
    assert RemoteStore("s3://fish/agree").committed("demo", k2).path == d.path


@pytest.mark.parametrize("user, want", [(None, 1), ('{"max_concurrency": 4}', 4)])
def test_s3_reads_are_one_get_unless_the_user_configured_otherwise(user, want):
    """fishflow sets s3fs's max_concurrency to 1 (no HEAD before each GET) in every process that imports
    the store, unless the user's fsspec config sets it."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("FSSPEC_")}
    if user:
        env["FSSPEC_S3"] = user
    code = ("import fishflow.store, s3fs; "
            "print(s3fs.S3FileSystem(anon=True, skip_instance_cache=True).max_concurrency)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split() == [str(want)], out.stdout + out.stderr


@pytest.mark.slow
def test_unreachable_bucket_is_one_clear_error(s3, tmp_path):
    r = fishflow("run", "source", *SMALL, "--scheduler", "sync", store="s3://no-such-bucket/store", env=s3)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "store 's3://no-such-bucket/store' is not writable" in r.stderr, r.stderr


def test_file_outputs_reach_the_bucket_only_when_whole(s3):
    """A writer that needs a real file (the mp4 encoder) writes locally; the upload follows a clean
    finish, so a failed writer leaves nothing behind."""
    from fishflow.store import RemoteStore, local_output

    st = RemoteStore("s3://fish/files")
    stg = st.staging("demo", "ef" * 16)
    url = stg.file("clip", "mp4")
    with local_output(url) as path:
        assert not path.startswith("s3://")
        with open(path, "wb") as fh:
            fh.write(b"\x00video")
    bad = stg.file("broken", "mp4")
    with pytest.raises(RuntimeError):
        with local_output(bad) as path:
            open(path, "wb").write(b"half")
            raise RuntimeError("encoder failed")
    assert not st.fs.exists(bad)
    stg.kinds.pop("broken")
    assert stg.commit({"material": {}}).bytes("clip") == b"\x00video"


def _committed_attempts(st):
    return {(tid, key): [p for p, _ in st._committed_attempts(tid, key)] for tid, key in st._each_key()}


@pytest.mark.slow
def test_sigkill_then_resume_on_s3(s3):
    """A run killed mid-flow on an S3 store: the next run reuses what was committed, removes the dead
    run's attempts, and every committed output reads back whole."""
    import signal

    from conftest import ROOT
    from fishflow.store import RemoteStore

    url = "s3://fish/killed"
    # each chunk task makes a few dozen requests (about 10 ms each on moto), so the frames' size hardly
    # matters: 12 chunks leave track and sprites a few seconds to be killed in (source, background and
    # segment commit together, as one pass)
    args = ["run", "sprites", "-S", "synthetic.frames=192", "-S", "synthetic.width=320", "-S", "synthetic.height=240",
            "-S", "source.chunk=16", "--scheduler", "sync", "--store", url]
    p = subprocess.Popen([sys.executable, "-m", "fishflow", *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env={**os.environ, **s3})
    st = RemoteStore(url)
    deadline = time.time() + 240
    while time.time() < deadline and not any(tid == "background" and done
                                             for (tid, _), done in _committed_attempts(st).items()):
        time.sleep(0.1)
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = {k for k, v in _committed_attempts(st).items() if v}
    assert ("source" in {t for t, _ in before}) and len(before) < 5, before
    debris = [(k, path) for k in _committed_attempts(st) for path, meta in st._attempts(*k) if meta is None]
    r = fishflow(*args, env=s3, check=0)
    for tid, _ in before:
        assert any(ln.split()[:2] == [tid, "cached"] for ln in r.stdout.splitlines()), r.stdout
    for k, path in debris:
        assert not st.fs.exists(f"{path}/_owner.json"), f"attempt {path} of the killed run was not cleaned"
    st = RemoteStore(url)
    for (tid, key), attempts in _committed_attempts(st).items():
        assert len(attempts) == 1
        assert_reads_back(st.committed(tid, key))


@pytest.mark.slow
def test_two_concurrent_runs_on_s3_agree(s3):
    from conftest import ROOT
    from fishflow.store import RemoteStore

    url = "s3://fish/race"
    # up to sprites: frames, tables, label chunks, RGBA crops, each committed by both runs at about
    # the same time
    cmd = [sys.executable, "-m", "fishflow", "run", "sprites", *SMALL, "--scheduler", "sync", "--store", url]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, **s3}) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    st = RemoteStore(url)
    keys = _keys([("synthetic.frames", 64), ("synthetic.width", 320), ("synthetic.height", 240),
                  ("source.chunk", 16)], ["sprites"])
    attempts = _committed_attempts(st)
    for tid, key in keys.items():
        copies = attempts[tid, key]
        assert copies, tid
        for extra in copies[1:]:  # both runs committed this key: the copies hold the same data
            from fishflow.store import _RemoteCommitted

            assert_same_outputs(_RemoteCommitted(st, copies[0], st._read_json(f"{copies[0]}/_fishflow.json")),
                                _RemoteCommitted(st, extra, st._read_json(f"{extra}/_fishflow.json")))
    st.gc()
    assert all(len(v) == 1 for v in _committed_attempts(RemoteStore(url)).values())
    st = RemoteStore(url)
    assert st.committed("segment", keys["segment"]).array("labels").shape[0] == 64
    assert len(st.committed("track", keys["track"]).table("fish")["frame"]) == 64
    assert st.committed("sprites", keys["sprites"]).array("rgba").shape[0] == 64


@pytest.mark.slow
def test_store_lost_mid_run_is_one_clear_error(tmp_path):
    """The S3 server dies after the first task committed: one line naming the task and the I/O error,
    exit status 2, no traceback; the store's own clean-up failing too does not bury that line."""
    with moto_server("lost") as (env, server):
        cmd = [sys.executable, "-m", "fishflow", "run", "sprites", *SMALL, "--scheduler", "sync",
               "--store", "s3://lost/run"]
        # a lost server is retried by botocore and s3fs with growing pauses: fewer tries keep the test short
        quick = {"AWS_MAX_ATTEMPTS": "1"}
        proc = subprocess.Popen(cmd, env={**os.environ, **env, **quick}, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        seen = []
        for line in proc.stdout:
            seen.append(line)
            if " ran " in line:  # a task committed: now the store goes away
                server.kill()
                server.wait(timeout=30)
                break
        out, err = proc.communicate(timeout=300)
    assert any(" ran " in ln for ln in seen), "".join(seen) + out + err
    assert proc.returncode == 2, "".join(seen) + out + err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fishflow: error: task '"), err
    assert "I/O error" in lines[0] and "s3://lost/run" in lines[0] and "run again to resume" in lines[0], err


def _other_host_owner(alive):
    return json.dumps({"host": "some-other-host", "pid": 1, "started": alive - 5, "alive": alive})


@pytest.mark.parametrize("where", ["local", "s3"])
def test_attempts_of_dead_runs_on_other_hosts_are_cleaned_by_heartbeat(where, tmp_path, request, monkeypatch):
    """A run on another host sharing the store cannot be checked by pid: its attempt is dead once its
    heartbeat is older than STALE_AFTER; a beating one (or one written before heartbeats) is kept, and
    an attempt that was cleaned as dead refuses to commit."""
    from fishflow import store as sm
    from fishflow.errors import FishflowError

    from fishflow.store import liveness

    monkeypatch.setattr(liveness, "HEARTBEAT", 0.2)
    if where == "s3":
        request.getfixturevalue("s3")
        st = sm.RemoteStore(f"s3://fish/beat-{tmp_path.name}")
        put = lambda a, text: st.fs.pipe_file(f"{a.path}/_owner.json", text.encode())
        get = lambda a: st._read_json(f"{a.path}/_owner.json")
        exists = lambda a: st.fs.exists(f"{a.path}/_owner.json")
    else:
        st = sm.Store(tmp_path / "store")
        put = lambda a, text: (a.path / "_owner.json").write_text(text)
        get = lambda a: json.loads((a.path / "_owner.json").read_text())
        exists = lambda a: a.path.exists()
    ours = st.staging("demo", "ab" * 16)
    first = get(ours)["alive"]
    time.sleep(1.0)
    assert get(ours)["alive"] > first  # the heartbeat rewrites the owner while the attempt runs
    attempts = {name: st.staging("demo", "cd" * 16) for name in ("stale", "beating", "old_format")}
    for a in attempts.values():
        a._heartbeat.stop()  # they stand for other hosts' runs: their owners are written by hand below
    now = time.time()
    put(attempts["stale"], _other_host_owner(now - sm.STALE_AFTER - 60))
    put(attempts["beating"], _other_host_owner(now - 30))
    put(attempts["old_format"], json.dumps({"host": "some-other-host", "pid": 1}))
    removed = st.clean_staging()
    assert len(removed) == 1 and not exists(attempts["stale"])
    assert exists(attempts["beating"]) and exists(attempts["old_format"]) and exists(ours)
    with pytest.raises(FishflowError, match="removed while it was being written"):  # its run comes back
        attempts["stale"].commit({"material": {}})
    ours.write_array("x", np.arange(4))
    c = ours.commit({"material": {}})
    assert np.array_equal(c.array("x")[...], np.arange(4))
    assert not ours._heartbeat._thread.is_alive()  # stopped at commit
