"""Who is alive: processes by pid and start, owner records, heartbeats of runs and gc."""
from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from pathlib import Path

from ..errors import FishflowError


def _pid_alive(pid: int, start=None) -> bool:
    """Whether process ``pid`` of this host is alive; with ``start`` (its start time as
    :func:`process_start` gave it), a process under that pid that started at another time is another
    one, given the pid after the one asked about was gone."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if start is not None:
        now = _start_ticks(pid)
        if now is not None and now != start:
            return False
    return True


def _start_ticks(pid: int) -> int | None:
    """When process ``pid`` started, in clock ticks since boot (/proc's field 22, which no clock change
    moves); None where there is no /proc."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def process_start() -> int | None:
    """This process's start (see :func:`_start_ticks`), for records that say which process they are
    of: with the pid, it tells a dead process from a later one given its pid."""
    return _start_ticks(os.getpid())


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its live children (a LocalCluster's workers) so far:
    on a shared machine a task's wall time says little on its own (tasks run side by side share it)."""
    import psutil

    total, me = 0.0, psutil.Process()
    for p in [me, *me.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):  # a child that ended while it was read
            total += sum(p.cpu_times()[:2])
    return total


# A running attempt rewrites its owner file every HEARTBEAT seconds. An uncommitted attempt whose owner
# ran on another host (so its pid cannot be checked) and has not beaten for STALE_AFTER seconds belongs
# to a run that died: clean_staging removes it. STALE_AFTER allows for clocks a few minutes apart.
HEARTBEAT = 60.0
STALE_AFTER = 900.0


def _owner_record(started):
    return json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "pid_start": process_start(),
                       "started": started, "alive": time.time()})


def _is_dead(owner, host) -> bool:
    """Whether the run that owns an uncommitted attempt is gone (``owner`` None: debris)."""
    if not isinstance(owner, dict):
        return True
    try:
        if owner.get("host") == host:
            return not _pid_alive(int(owner["pid"]), owner.get("pid_start"))
        alive = owner.get("alive")  # owners written before heartbeats existed have none: kept
        return alive is not None and time.time() - float(alive) > STALE_AFTER
    except (KeyError, TypeError, ValueError):
        return True  # not an owner record fishflow wrote: debris


GC_HEARTBEAT = 10.0  # a gc rewrites its record this often while it deletes
RUN_MAX_AGE = 86400.0  # a "running" record of another host older than this is a run that died


def _in_progress(rec) -> bool:
    """A run (or reader) record with status ``running`` whose process is alive (this host: the same
    process, not a later one with its pid) or that started less than ``RUN_MAX_AGE`` s ago (another
    host)."""
    if not isinstance(rec, dict) or rec.get("status") != "running" or "pid" not in rec:
        return False
    try:
        if rec.get("host") == socket.gethostname():
            return _pid_alive(int(rec["pid"]), rec.get("pid_start"))
        return time.time() - float(rec.get("started", 0)) < RUN_MAX_AGE
    except (TypeError, ValueError):
        return False  # a record that is not one of ours


def _running_keys(records):
    """``(task, key)`` pairs planned by runs still in progress (:func:`_in_progress`)."""
    return {(t["id"], t["key"]) for rec in records if _in_progress(rec) for t in rec.get("tasks", [])}


def _removed_while_written(task_id):
    return FishflowError(f"the output of task '{task_id}' was removed while it was being written (another run "
                         f"took this attempt for dead: no heartbeat for {STALE_AFTER:.0f} s); run again")


class _Heartbeat:
    """Calls ``beat`` every ``every`` seconds (``HEARTBEAT``) in a daemon thread until stopped."""

    def __init__(self, beat, every=None):
        self._stop = threading.Event()
        self._every = HEARTBEAT if every is None else every
        self._thread = threading.Thread(target=self._run, args=(beat,), daemon=True, name="fishflow-heartbeat")
        self._thread.start()

    def _run(self, beat):
        while not self._stop.wait(self._every):
            try:
                beat()
            except Exception:  # noqa: BLE001 - a store that failed: the run itself reports it
                pass

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=30)


