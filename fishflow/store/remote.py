"""Stores at fsspec URLs (S3 and the like): no rename, so each attempt commits by its marker."""
from __future__ import annotations

import contextlib
import json
import os
import socket
import tempfile
import time
import uuid
from pathlib import Path

import zarr

from ..errors import FishflowError
from .arrays import is_url
from .gc import _is_live
from .layout import (
    _ATTEMPT,
    _KEY,
    _NAME,
    FIRST,
    MARKER,
    OWNER,
    _check_key,
    _check_rel,
    _check_report,
    _dumps,
    _safe,
    _valid_rel,
)
from .liveness import _Heartbeat, _is_dead, _owner_record, _removed_while_written
from .base import BaseStore
from .local import Store
from .objects import Committed, Staging


# ------------------------------------------------------------------ stores at fsspec URLs
def open_store(root, mode="w") -> BaseStore:
    """The store at ``root``: a local path or ``file://`` URL (:class:`Store`), or an fsspec URL such as
    ``s3://bucket/store`` that every worker can reach (:class:`RemoteStore`). ``mode`` as for
    :class:`Store` (a URL store has no folders to create)."""
    return RemoteStore(root) if is_url(str(root)) else Store(root, mode)


def _attempt_name() -> str:
    return f"{time.time_ns():016x}-{uuid.uuid4().hex[:8]}"


class _RemoteStaging(Staging):
    """An attempt written in place under ``objects/<task>/<key>/``; the marker written last commits it."""

    def __init__(self, store: "RemoteStore", task_id: str, key: str):
        self.store, self.task_id, self.key = store, task_id, key
        attempt = _attempt_name()
        self.token = attempt.rsplit("-", 1)[1]
        self.path = f"{store.key_dir(task_id, key)}/{attempt}"
        # the owner first: an attempt that has any object has an owner, so one without is debris
        self._started = time.time()
        self._beat()
        # mode "a": "w" would delete the owner again
        self.group = zarr.open_group(store.url(self.path), mode="a", zarr_format=3)
        self.kinds = {}
        self._committed = False
        self._heartbeat = _Heartbeat(self._beat)

    def _beat(self):
        self.store.fs.pipe_file(f"{self.path}/{OWNER}", _owner_record(self._started).encode())

    def _check_owned(self):
        if self.store._read_json(f"{self.path}/{OWNER}") is None:
            raise _removed_while_written(self.task_id)

    def location(self, name: str) -> str:
        return self.store.url(f"{self.path}/{_safe(name, 'output name')}")

    def file(self, name, kind) -> str:
        """URL of a file output; a writer fills it through :func:`local_output`."""
        self.kinds[_safe(name, "output name")] = kind
        return self.store.url(f"{self.path}/{name}.{kind}")

    def write_bytes(self, name, data: bytes, kind="png"):
        self.store.fs.pipe_file(f"{self.path}/{_safe(name, 'output name')}.{kind}", data)
        self.kinds[name] = kind

    def commit(self, meta: dict) -> "Committed":
        self._heartbeat.stop()
        self._check_owned()
        meta = dict(meta, task=self.task_id, key=self.key, outputs=self.kinds, committed=time.time())
        self.store.fs.pipe_file(f"{self.path}/{MARKER}", _dumps(meta).encode())
        self._committed = True
        if self.store._first(self.task_id, self.key) is None:  # never overwrite a claim (where create is
            self.store._claim_first(self.task_id, self.key, self.path)  # not atomic, that would)
        return self.store.committed(self.task_id, self.key)

    def abort(self):
        self._heartbeat.stop()
        if not self._committed:  # once the marker is stored, others may be reading it
            self.store._rm(self.path)


class _RemoteCommitted(Committed):
    def __init__(self, store: "RemoteStore", path: str, meta: dict):
        self.store, self.path, self.meta = store, path, meta

    def location(self, name) -> str:
        return self.store.url(f"{self.path}/{_safe(name, 'output name')}")

    def bytes(self, name) -> bytes:
        return self.store.fs.cat_file(f"{self.path}/{_safe(name, 'output name')}.{self.kind(name)}")


class _RemoteFiles:
    """The files of a URL store beside its objects (texts, run files, reports), put whole: object puts are
    atomic (mixed into :class:`RemoteStore`)."""

    def put_text(self, rel: str, text: str) -> str:
        p = self._remote_rel(rel)
        self.fs.pipe_file(p, text.encode())
        return self.url(p)

    def put_file(self, local: str, rel: str) -> str:
        p = self._remote_rel(rel)
        self.fs.put_file(local, p)
        return self.url(p)

    def _remote_rel(self, rel: str) -> str:
        return f"{self.root}/{_check_rel(rel)}"

    def file_location(self, rel: str) -> str:
        return self.url(self._remote_rel(rel))

    def has_file(self, rel: str) -> bool:
        return _valid_rel(rel) and self.fs.isfile(self._remote_rel(rel))

    def read_text(self, rel: str) -> str:
        return self.fs.cat_file(self._remote_rel(rel)).decode()

    @contextlib.contextmanager
    def report_dir(self, name: str):
        """A local scratch folder for the report; uploaded to ``reports/<name>/`` (replacing an older
        one) when it is built without error."""
        dest = f"{self.root}/reports/{_check_report(name)}"
        with tempfile.TemporaryDirectory(prefix="fishflow-report-") as tmp:
            yield Path(tmp)
            self._rm(dest)
            for f in sorted(Path(tmp).iterdir()):
                self.fs.put_file(str(f), f"{dest}/{f.name}")

    def report_page(self, name: str) -> str:
        return self.url(f"{self.root}/reports/{_check_report(name)}/index.html")


class RemoteStore(_RemoteFiles, BaseStore):
    """A fishflow store at an fsspec URL (``s3://bucket/store``, ``gs://...``) that every worker reaches.

    Credentials and endpoints come from the filesystem's own configuration (for S3: the AWS
    environment variables or config files, ``AWS_ENDPOINT_URL`` for a non-AWS server), so that
    a location is a plain URL any worker can open.
    """

    def __init__(self, url):
        import fsspec

        super().__init__(str(url).rstrip("/"))
        try:
            self.fs, self.root = fsspec.core.url_to_fs(self.url_root)
        except (ImportError, ValueError) as e:
            raise FishflowError(f"store {url!r}: {e}") from None
        self.root = self.root.rstrip("/")
        self._seen: dict = {}
        probe = f"{self.root}/staging/.probe-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        try:
            self.fs.pipe_file(probe, b"ok")
            self.fs.rm_file(probe)
        except Exception as e:  # the filesystem's own error types: no bucket, no credentials, refused
            raise FishflowError(f"store {url!r} is not writable: {type(e).__name__}: {e}") from None

    def url(self, path: str) -> str:
        return self.fs.unstrip_protocol(path)

    def key_dir(self, task_id, key) -> str:
        return f"{self.root}/objects/{_safe(task_id, 'task id')}/{_check_key(key)}"

    def where(self, task_id, key) -> str:
        return self.url(self.key_dir(task_id, key))

    def _ls(self, path) -> list[str]:
        try:
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False, refresh=True))
        except FileNotFoundError:
            return []

    def _read_json(self, path):
        try:
            return json.loads(self.fs.cat_file(path))
        except (FileNotFoundError, ValueError):  # absent, or a torn write: never read as data
            return None

    def _rm(self, path):
        try:
            self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass

    def _attempts(self, task_id, key):
        """``[(attempt path, marker or None)]`` of a key, in name (start) order."""
        d = self.key_dir(task_id, key)
        return [(f"{d}/{a}", self._read_json(f"{d}/{a}/{MARKER}")) for a in self._ls(d) if _ATTEMPT.fullmatch(a)]

    # The first attempt of a key to commit is its output for every reader. Where the filesystem can
    # create a file only if it is absent (S3's If-None-Match: fsspec mode="create"), the key's FIRST
    # file records which attempt that is: its committer (or, if it died first, the first reader that
    # finds the attempt) creates it, and whoever loses that race reads the winner's. Elsewhere the
    # order comes from the commit times (the server's, then the hosts' clocks).
    def _first(self, task_id, key):
        rec = self._read_json(f"{self.key_dir(task_id, key)}/{FIRST}")
        return rec.get("attempt") if isinstance(rec, dict) else None

    def _claim_first(self, task_id, key, path) -> str | None:
        """Record ``path`` as the key's first committed attempt (callers have found none recorded);
        returns the attempt name recorded (None where the filesystem cannot create exclusively)."""
        name = path.rsplit("/", 1)[1]
        try:
            self.fs.pipe_file(f"{self.key_dir(task_id, key)}/{FIRST}", _dumps({"attempt": name}).encode(),
                              mode="create")
        except FileExistsError:
            pass
        except Exception:  # noqa: BLE001 - no exclusive create here, or a conflict or throttling
            pass           # answer: whatever claim there is now (None: the times decide)
        return self._first(task_id, key)

    def _commit_time(self, path, meta) -> float:
        """When the marker was stored, by the storage server's clock where it tells (S3 LastModified),
        so that hosts with skewed clocks agree; else the committing host's time."""
        try:
            info = self.fs.info(f"{path}/{MARKER}")
        except FileNotFoundError:
            return float("inf")
        for k in ("LastModified", "mtime", "updated", "created"):
            v = info.get(k)
            try:
                if hasattr(v, "timestamp"):
                    return float(int(v.timestamp()))  # whole seconds whatever the backend reports
                if v is not None:
                    return float(v)
            except (TypeError, ValueError):
                continue
        return float(meta.get("committed", 0.0))

    def _committed_attempts(self, task_id, key, attempts=None):
        """``[(path, marker)]`` of the committed attempts of a key (of ``attempts``, its listing, if
        given), the first to commit first."""
        done = [(p, m) for p, m in (self._attempts(task_id, key) if attempts is None else attempts)
                if m is not None]
        if not done:
            return done
        if len(done) > 1:
            # the server's clock may count whole seconds (S3): the committing hosts' clocks break ties
            done.sort(key=lambda pm: (self._commit_time(*pm), float(pm[1].get("committed", 0.0)), pm[0]))
        names = [p.rsplit("/", 1)[1] for p, _ in done]
        first = self._first(task_id, key)
        if first is None:  # none recorded (its committer died first, or an older store): claim it
            first = self._claim_first(task_id, key, done[0][0])
        if first in names:
            done.insert(0, done.pop(names.index(first)))
        elif first is not None:  # claimed after this listing read its marker: read the claimed one
            path = f"{self.key_dir(task_id, key)}/{first}"
            meta = self._read_json(f"{path}/{MARKER}")
            if meta is not None:
                done.insert(0, (path, meta))
            # else: the claimed attempt is gone (a gc that died before removing the claim): times decide
        return done

    def committed(self, task_id, key) -> Committed | None:
        # A committed attempt never changes, so one lookup serves every later call in this process;
        # gc clears it. The first attempt to commit stays the output: a later one never displaces it.
        if (task_id, key) in self._seen:
            return self._seen[task_id, key]
        done = self._committed_attempts(task_id, key)
        if not done:
            return None
        self._seen[task_id, key] = c = _RemoteCommitted(self, *done[0])
        return c

    def staging(self, task_id, key) -> Staging:
        return _RemoteStaging(self, _safe(task_id, "task id"), _check_key(key))

    def _each_key(self):
        for tid in self._ls(f"{self.root}/objects"):
            if _NAME.fullmatch(tid):
                for key in self._ls(f"{self.root}/objects/{tid}"):
                    if _KEY.fullmatch(key):
                        yield tid, key

    def clean_staging(self, keys=None) -> list[str]:
        """Remove attempts without a marker whose run is no longer alive (or that have no owner): a dead
        process on this host, or another host's run whose heartbeat is older than ``STALE_AFTER`` s.

        ``keys`` (``(task_id, key)`` pairs, the ones a run is about to compute) limits the check to
        those keys: one listing each, instead of listing the whole store at every run start (debris
        of other keys is never read, and ``gc`` checks every key). The same listing answers the run's
        cache lookups of those keys: a run calls this after its record is written and any gc has
        finished (:meth:`wait_for_gc`), so what it finds committed stays.
        """
        removed, host = [], socket.gethostname()
        for tid, key in (self._each_key() if keys is None else sorted(set(keys))):
            attempts = self._attempts(tid, key)
            if keys is not None and (done := self._committed_attempts(tid, key, attempts)):
                self._seen.setdefault((tid, key), _RemoteCommitted(self, *done[0]))
            for path, meta in attempts:
                if meta is not None:
                    continue
                owner = self._read_json(f"{path}/{OWNER}")
                if _is_dead(owner, host):
                    self._rm(path)
                    removed.append(f"{tid}/{key}/{path.rsplit('/', 1)[1]}")
        return removed

    def write_ref(self, task_id, info: dict):
        self.fs.pipe_file(f"{self.root}/refs/{_safe(task_id, 'task id')}.json",
                          _dumps(info).encode())

    def read_ref(self, task_id) -> dict | None:
        return self._read_json(f"{self.root}/refs/{_safe(task_id, 'task id')}.json")

    def _refs(self):
        """``(task, ref)`` for every ref; ref None where it cannot be read (gc keeps all of that task)."""
        for name in self._ls(f"{self.root}/refs"):
            if name.endswith(".json"):
                ref = self._read_json(f"{self.root}/refs/{name}")
                yield name[:-len(".json")], ref if isinstance(ref, dict) else None

    def run_path(self, run_id, suffix=".json") -> str:
        return self.url(f"{self.root}/runs/{run_id}{suffix}")

    def _named_json(self, sub) -> list[tuple[str, object]]:
        recs = ((name, self._read_json(f"{self.root}/{sub}/{name}")) for name in self._ls(f"{self.root}/{sub}")
                if name.endswith(".json"))
        return [(name, r) for name, r in recs if r is not None]

    def remove_file(self, rel: str):
        try:
            self.fs.rm_file(self._remote_rel(rel))
        except FileNotFoundError:
            pass

    def gc(self, keep_runs: int = 5) -> list[str]:
        """Remove objects that neither the last ``keep_runs`` runs, nor a run still in progress (its
        record is written first with every key it plans), nor the refs refer to; and the later copies
        of a key that two racing runs both committed (readers use the first)."""
        live = self._live_keys(keep_runs)
        self._seen.clear()
        doomed = []
        for tid, key in self._each_key():
            committed = [p for p, _ in self._committed_attempts(tid, key)]
            doomed += [(tid, key, path, _is_live(live, tid, key), path == committed[0]) for path in
                       (committed if not _is_live(live, tid, key) else committed[1:])]
        removed = []
        with self._gc_intent():
            live |= self._live_keys(keep_runs)  # a run or reader that started (or even finished) meanwhile
            for tid, key, path, extra_copy, first in doomed:
                if extra_copy or not _is_live(live, tid, key):
                    try:
                        self.fs.rm_file(f"{path}/{MARKER}")  # no longer committed before any data goes
                    except FileNotFoundError:
                        continue  # another gc took it
                    self._rm(path)
                    if first:  # the key's output is gone: the next commit is its first again
                        self._rm(f"{self.key_dir(tid, key)}/{FIRST}")
                    removed.append(f"{tid}/{key}/{path.rsplit('/', 1)[1]}")
        return removed + self.clean_staging() + self._clean_readers()
