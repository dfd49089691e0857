"""Run and sweep records, and the removal of what killed runs left."""
from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

from .layout import _dumps
from .liveness import _in_progress


class RunRecords:
    """Run records of a store, over its ``put_text`` and ``_named_json``."""

    def new_run_id(self) -> str:
        """``<date>-<time>-<nanoseconds>-<pid>-<random>``: ids sort in the order runs started, to the
        nanosecond, and never collide."""
        ns = time.time_ns()
        return (time.strftime("%Y%m%d-%H%M%S", time.gmtime(ns // 10**9))
                + f"-{ns % 10**9:09d}-{os.getpid()}-{uuid.uuid4().hex[:4]}")

    def write_run(self, run_id, record: dict):
        self.put_text(f"runs/{run_id}.json", _dumps(record))

    def runs(self) -> list[dict]:
        return self._list_json("runs")

    def mark_dead_runs(self, by: str) -> list[str]:
        """Mark the records of runs that were killed (status ``running``, and no longer in progress: their
        process gone from this host, or another host's run older than ``RUN_MAX_AGE``) as ``dead``;
        ``by`` is the run that found them. Returns their ids."""
        found = []
        for name, rec in self._named_json("runs"):
            if not isinstance(rec, dict) or rec.get("status") != "running" or "pid" not in rec or _in_progress(rec):
                continue
            rec["status"] = "dead"
            rec["error"] = (f"the run's process (pid {rec.get('pid')} on {rec.get('host')}) was gone when run {by} "
                            f"started: it was killed, or its machine stopped")
            self.put_text(f"runs/{name}", _dumps(rec))
            found.append(str(rec.get("run", name[:-len(".json")])))
        return found

    def _list_json(self, sub) -> list[dict]:
        """The JSON records in ``<root>/<sub>/``, in name order; a torn or vanished one is skipped."""
        return [rec for _, rec in self._named_json(sub)]


class LocalRecords:
    """The file operations :class:`RunRecords` needs, on a local disk."""

    def run_path(self, run_id, suffix=".json") -> Path:
        return self.root / "runs" / f"{run_id}{suffix}"

    def _named_json(self, sub) -> list[tuple[str, object]]:
        """``(file name, record)`` of the JSON records in ``<root>/<sub>/``, in name order; a torn or
        vanished one is skipped."""
        out = []
        for p in sorted((self.root / sub).glob("*.json")):
            try:
                out.append((p.name, json.loads(p.read_text())))
            except (OSError, ValueError):
                continue
        return out

    def remove_file(self, rel: str):
        self._rel(rel).unlink(missing_ok=True)
