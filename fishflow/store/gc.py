"""Garbage collection: what no recent run refers to goes, never anything outside the store."""
from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

from ..errors import FishflowError
from .layout import _dumps
from .liveness import (
    GC_HEARTBEAT,
    STALE_AFTER,
    _Heartbeat,
    _in_progress,
    _is_dead,
    _owner_record,
    _running_keys,
    process_start,
)


class Collector:
    """Readers' records and the gc protocol of a store, over its file operations."""

    @contextlib.contextmanager
    def _gc_intent(self):
        """While gc deletes, its record ``gc/<id>.json`` (host, pid, heartbeat) says so.

        gc writes it before its last read of the run and reader records; a run or reader writes its
        own record before it looks for gc records (:meth:`wait_for_gc`). So either gc sees the run
        and keeps its keys, or the run sees gc and waits until it has finished, before it looks
        anything up."""
        rel, started, stopped = f"gc/{self.new_run_id()}.json", time.time(), threading.Event()

        def beat():
            if not stopped.is_set():
                self.put_text(rel, _owner_record(started))

        beat()
        heartbeat = _Heartbeat(beat, GC_HEARTBEAT)
        try:
            yield
        finally:
            stopped.set()
            heartbeat.stop()
            self.remove_file(rel)

    def gc_in_progress(self) -> list[dict]:
        """Records of the gc runs deleting from this store now. One of this host is alive while its
        process is and its heartbeat is fresh (a reused pid does not keep a dead gc alive); one of
        another host until its heartbeat is ``STALE_AFTER`` s old (clocks differ)."""
        host, now = socket.gethostname(), time.time()
        return [r for r in self._list_json("gc") if isinstance(r, dict) and "pid" in r and not _is_dead(r, host)
                and not (r.get("host") == host and now - float(r.get("alive", 0)) > 6 * GC_HEARTBEAT)]

    def wait_for_gc(self, log=print, timeout=None, poll=0.2):
        """Return once no gc is deleting from this store; a run or reader calls this after writing its
        record, and before it looks up any cached output. It waits as long as the gc lives (``timeout``
        None), and raises after ``timeout`` seconds otherwise."""
        t0, told = time.monotonic(), False
        while busy := self.gc_in_progress():
            who = f"gc (pid {busy[0].get('pid')} on {busy[0].get('host')})"
            if not told:
                log(f"waiting for {who} to finish deleting old entries from {self.url_root}; a gc of "
                    f"another host that stopped is taken for dead {STALE_AFTER:.0f} s after its last "
                    f"heartbeat (if you know it is gone, remove its record in {self.url_root}/gc/)")
                told = True
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise FishflowError(f"a {who} has been deleting from store {self.url_root} for more than "
                                    f"{timeout:.0f} s: run again when it has finished")
            time.sleep(poll)

    def _readers(self) -> list[dict]:
        return self._list_json("readers")

    def _clean_readers(self) -> list[str]:
        """Remove the records of readers whose process is gone (killed before it could remove its own)."""
        gone = [r["run"] for r in self._readers() if r.get("run") and not _in_progress(r)]
        for rid in gone:
            self.remove_file(f"readers/{rid}.json")
        return [f"readers/{rid}.json" for rid in gone]

    @contextlib.contextmanager
    def reading(self, keys, command="read"):
        """For a command that reads committed outputs without running (export, play, report): while
        it reads, its record ``readers/<id>.json`` (like a running run's) makes gc keep ``keys``
        (``(task_id, key)`` pairs); it waits for a gc already deleting before it yields."""
        rid = self.new_run_id()
        rel = f"readers/{rid}.json"
        try:
            self.put_text(rel, _dumps({"run": rid, "command": command, "status": "running",
                                       "host": socket.gethostname(), "pid": os.getpid(),
                                       "pid_start": process_start(), "started": time.time(),
                                       "tasks": [{"id": t, "key": k} for t, k in keys]}))
        except OSError as e:
            # a store this user may only read (permissions, a read-only mount) is still exported from; its
            # gc is someone else's, whom no record of ours could reach anyway
            if not isinstance(e, PermissionError) and e.errno != errno.EROFS:
                raise
            rel = None
        try:
            self.wait_for_gc()
            yield
        finally:
            if rel is not None:
                with contextlib.suppress(OSError):
                    self.remove_file(rel)

    def _live_keys(self, keep_runs) -> set:
        """What gc keeps: the keys of the last ``keep_runs`` runs, of runs still in progress, and of
        each task's ref (its latest result); ``(task, None)`` keeps every key of a task whose ref
        cannot be read."""
        runs = self.runs()
        recent = runs[-keep_runs:] if keep_runs > 0 else []
        live = {(t["id"], t["key"]) for rec in recent for t in rec.get("tasks", [])}
        live |= _running_keys(runs + self._readers())
        live |= {(tid, ref.get("key") if isinstance(ref, dict) else None) for tid, ref in self._refs()}
        return live

class LocalCollector:
    """gc on a local disk: objects taken out by rename, links never followed."""

    def gc(self, keep_runs: int = 5) -> list[str]:
        """Remove objects that neither the last ``keep_runs`` runs, nor a run still in progress (its
        record is written first with every key it plans), nor the refs refer to (a ref that cannot be
        read keeps every object of its task); and what ``quarantine/`` holds. Links are never
        followed: one in ``objects/`` is removed itself, what it points to is left alone; nothing
        outside the store is deleted."""
        live = self._live_keys(keep_runs)
        doomed = []
        for tdir in self._entries("objects"):
            if tdir.is_symlink() or not tdir.is_dir(follow_symlinks=False):
                continue  # links: clean_staging below removes them, never what they point to
            doomed += [(tdir.name, Path(e.path)) for e in self._entries(f"objects/{tdir.name}")
                       if not e.is_symlink() and not _is_live(live, tdir.name, e.name)]
        removed = []
        with self._gc_intent():
            live |= self._live_keys(keep_runs)  # a run or reader that started (or even finished) meanwhile
            for tid, p in doomed:
                if not _is_live(live, tid, p.name) and self._delete(p):
                    removed.append(f"{tid}/{p.name}")
            for e in self._entries("quarantine"):
                self._remove_tree(Path(e.path))
                removed.append(f"quarantine/{e.name}")
        return removed + self.clean_staging() + self._clean_readers()

    def _refs(self):
        """``(task, ref)`` for every ref; ref None where it cannot be read."""
        for e in self._entries("refs"):
            if e.name.endswith(".json") and not e.name.startswith("."):
                try:
                    ref = json.loads(Path(e.path).read_text())
                except FileNotFoundError:
                    continue  # replaced this instant by a run writing it
                except (OSError, ValueError):
                    ref = None
                yield e.name[:-len(".json")], ref if isinstance(ref, dict) else None

    def _delete(self, p: Path) -> bool:
        """Take an object out of objects/ atomically (its marker goes with it), then delete it; False if
        it was gone already (another gc). A link is removed itself, never what it points to."""
        if os.path.islink(p):
            self._remove_tree(p)
            return True
        gone = self.root / "staging" / f"gc-{uuid.uuid4().hex[:8]}"
        if not (self._inside(p) and self._inside(gone)):
            raise FishflowError(f"refusing to delete {p}: it is not inside the store {self.root}")
        try:
            os.rename(p, gone)
        except FileNotFoundError:
            return False
        self._remove_tree(gone)
        return True


def _is_live(live: set, task_id, key) -> bool:
    """Whether gc keeps ``task_id``'s ``key`` (``live`` from ``_live_keys``)."""
    return (task_id, key) in live or (task_id, None) in live


