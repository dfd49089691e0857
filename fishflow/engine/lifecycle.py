"""A run's record in the store, from "running" to "ok" or "failed", shared by `run` and `sweep`.

The record is written first as running, so gc keeps what a run in progress uses; then a gc that is
deleting is waited for and what killed runs left is cleaned up, before anything is looked up; at the end
the record says how it ended, with each planned task's outcome.
"""
from __future__ import annotations

import contextlib
import os
import socket
import time

from ..errors import io_cause
from ..store import process_start
from .run import format_exception


def task_records(planned: dict, done: dict) -> list[dict]:
    """A run record's tasks: each planned instance (``{key: instance}``) with its outcome, or "not run"."""
    out = []
    for k, i in planned.items():
        o = done.get(k)
        out.append({"id": i.id, "key": k, "status": o.status if o else "not run",
                    "seconds": o.seconds if o else 0.0, "reason": o.reason if o else None,
                    "metrics": o.metrics if o else {}, "started": o.started if o else None,
                    "finished": o.finished if o else None, "cpu_seconds": o.cpu if o else None})
    return out


def clean_up_after_the_dead(store, run_id, keys, log=print):
    """The records of runs that were killed are marked dead, and the debris of dead runs (staging of
    these ``keys``; of every key in a local store) is removed."""
    dead = store.mark_dead_runs(run_id)
    if dead:
        log(f"marked {len(dead)} killed run{'s' if len(dead) > 1 else ''} dead: {', '.join(dead)}")
    store.clean_staging(keys)


@contextlib.contextmanager
def recorded_run(store, record: dict, planned: dict, done: dict, log=print):
    """Keep ``record`` (the run's own fields: command, flow, params, ...) in ``runs/<id>.json`` while the
    block runs; yields the record (with its ``run`` id), which the block may add to. ``planned``:
    ``{key: instance}``; ``done``: the outcomes by key, filled by the block as tasks finish."""
    run_id = store.new_run_id()
    record.update(run=run_id, started=time.time(), host=socket.gethostname(), pid=os.getpid(),
                  pid_start=process_start(), status="running",
                  tasks=[{"id": i.id, "key": k, "status": "planned"} for k, i in planned.items()])
    store.write_run(run_id, record)
    t0 = time.perf_counter()
    try:
        store.wait_for_gc()
        clean_up_after_the_dead(store, run_id, [(i.id, k) for k, i in planned.items()], log)
        yield record
        record["status"] = "ok"
    except BaseException as e:
        record.update(status="failed", error=format_exception(e))
        raise
    finally:
        record.update(seconds=time.perf_counter() - t0, tasks=task_records(planned, done))
        try:
            store.write_run(run_id, record)
        except Exception as e:
            if record["status"] == "ok" or io_cause(e) is None:
                raise
            # the run failed, most likely on this same store: its own error is the one to report
