"""`fishflow run` and `fishflow sweep`: a plan run in the store, its record and its dask report."""
from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import os
import socket
import time

import numpy as np

from ..engine import run as engine
from ..engine.params import load_params, parse_override, split_sweep_values
from ..errors import FishflowError, io_cause
from ..store import process_start
from .setup import _runner_for, _setup, _store


@contextlib.contextmanager
def _dask_report(runner, store, run_id):
    """Record a dask performance report of the run into ``runs/<run>-dask-report.html``; yields a list
    that holds the report's location once it is stored (written locally, then put in the store)."""
    stored: list[str] = []
    if runner.client is None:
        yield stored
        return
    import tempfile

    from distributed import performance_report

    with tempfile.TemporaryDirectory(prefix="fishflow-report-") as tmp:
        local = os.path.join(tmp, "report.html")
        failed = False
        report = performance_report(filename=local)
        report.__enter__()
        try:
            yield stored
        except BaseException as e:
            failed = True
            # the report asks the scheduler for its records: when the run failed because the scheduler went
            # away, that waits for it and then fails too, and the run's own error is the one to report
            if runner.lost() is None:
                with contextlib.suppress(Exception):
                    report.__exit__(type(e), e, e.__traceback__)
            raise
        else:
            try:
                report.__exit__(None, None, None)
            except Exception:
                if runner.lost() is None:
                    raise
                print(f"no dask performance report: the dask scheduler at {runner.lost()} went away at the end "
                      f"of the run", flush=True)
        finally:
            if os.path.exists(local):
                try:
                    stored.append(store.put_file(local, f"runs/{run_id}-dask-report.html"))
                except Exception as e:
                    if not failed or io_cause(e) is None:
                        raise  # a failed run's own error (most likely the same store) is the one to report


def cmd_run(args):
    flow, files, params, _ = _setup(args, store=None)
    instances = engine.plan(flow, params, args.tasks or None)  # a bad video is reported here, store untouched
    store = _store(args)
    run_id = store.new_run_id()
    record = {"run": run_id, "command": "run", "flow": flow.path, "params_files": files,
              "overrides": args.set, "params": params.as_dict(), "started": time.time(),
              "host": socket.gethostname(), "pid": os.getpid(), "pid_start": process_start(), "status": "running",
              "tasks": [{"id": i.id, "key": i.key, "status": "planned"} for i in instances.values()]}
    store.write_run(run_id, record)  # first as "running": gc keeps what a run in progress uses
    t0 = time.perf_counter()
    done: dict = {}
    report: list[str] = []
    try:
        store.wait_for_gc()  # ...or, if a gc was already deleting, it has finished before anything is looked up
        _clean_up_after_the_dead(store, run_id, [(i.id, i.key) for i in instances.values()])
        need = engine.to_run(store, instances, set(args.tasks) if args.tasks else None)
        idle = not need
        with _runner_for(args, idle) as runner:
            print(f"fishflow run {run_id}: {len(instances)} tasks, store {store.url_root}, scheduler "
                  f"{'none needed (nothing to compute)' if idle else args.scheduler}", flush=True)
            if args.dashboard and runner.dashboard_link:
                print(f"dask dashboard: {runner.dashboard_link}", flush=True)
            elif args.dashboard:
                why = ("nothing to compute, so no cluster was started" if idle else
                       f"--scheduler {args.scheduler} runs without a dask cluster; use local or a scheduler address")
                print(f"dask dashboard: none ({why}); no dask performance report either", flush=True)
            with _dask_report(runner, store, run_id) as report:
                engine.execute(store, [instances], runner, log=lambda m: print(m, flush=True), done=done,
                               need=need, fuse=args.one_pass)
        record["status"] = "ok"
    except BaseException as e:
        record["status"] = "failed"
        record["error"] = engine.format_exception(e)
        raise
    finally:
        record["seconds"] = time.perf_counter() - t0
        record["tasks"] = _task_records({i.key: i for i in instances.values()}, done)
        if report:
            record["dask_report"] = report[0]
        try:
            store.write_run(run_id, record)
        except Exception as e:
            if record["status"] == "ok" or io_cause(e) is None:
                raise
            # the run failed, most likely on this same store: its own error is the one to report
    ran = sum(o.status == "ran" for o in done.values())
    skipped = sum(o.status == "skipped" for o in done.values())
    print(f"done: {ran} ran, {len(done) - ran - skipped} cached{f', {skipped} skipped' if skipped else ''} in "
          f"{record['seconds']:.1f}s; record {store.run_path(run_id)}")
    return 0


def _clean_up_after_the_dead(store, run_id, keys):
    """At a run's start: the records of runs that were killed are marked dead, and the debris of dead
    runs (staging of these ``keys``; of every key in a local store) is removed."""
    dead = store.mark_dead_runs(run_id)
    if dead:
        print(f"marked {len(dead)} killed run{'s' if len(dead) > 1 else ''} dead: {', '.join(dead)}", flush=True)
    store.clean_staging(keys)


def cmd_sweep(args):
    fixed, axes, given = [], [], {}
    for s in args.set:
        key, _, raw = s.partition("=")
        key = key.strip()
        if key in given:
            raise FishflowError(f"-S {key} is given twice in a sweep (as {given[key]!r} and {raw!r}): give each key "
                                f"once, with all its values, e.g. -S {key}={given[key]},{raw}")
        given[key] = raw
        values = split_sweep_values(raw)
        if len(values) > 1:
            axes.append([parse_override(f"{key}={v}") for v in values])
        else:
            fixed.append(parse_override(s))
    if not axes:
        raise FishflowError("sweep needs at least one -S key=v1,v2,... with several values")
    points = [list(p) for p in itertools.product(*axes)]
    groups = []
    flow, files, _, _ = _setup(args, fixed + points[0], store=None)
    # Flow, files and store are the same for every point: only the parameters differ.
    for pt in points:
        groups.append(engine.plan(flow, load_params(files, fixed + pt), args.tasks or None))
    planned = {i.key: i for g in groups for i in g.values()}
    store = _store(args)
    n_unique = len(planned)
    print(f"fishflow sweep: {len(points)} points, {sum(len(g) for g in groups)} task instances, "
          f"{n_unique} unique", flush=True)
    run_id = store.new_run_id()
    base = {"run": run_id, "command": "sweep", "flow": flow.path, "params_files": files, "overrides": args.set,
            # the parameters without the swept keys, and each point's values of those
            "params": _without(load_params(files, fixed).as_dict(), [k for k, _ in points[0]]),
            "points": [{k: v for k, v in pt} for pt in points],
            "started": time.time(), "host": socket.gethostname(), "pid": os.getpid(), "pid_start": process_start()}
    store.write_run(run_id, dict(base, status="running",  # gc keeps what a run in progress uses
                                 tasks=[{"id": i.id, "key": k, "status": "planned"} for k, i in planned.items()]))
    t0, done = time.perf_counter(), {}
    try:
        store.wait_for_gc()
        _clean_up_after_the_dead(store, run_id, [(i.id, k) for k, i in planned.items()])
        idle = all(store.committed(i.id, k) for k, i in planned.items())
        with _runner_for(args, idle, progress=False) as runner:
            # no need given: a sweep recomputes every missing output, so its table has every task's metrics
            engine.execute(store, groups, runner, log=lambda m: print(m, flush=True), parallel=True, done=done,
                           fuse=args.one_pass)
    except BaseException as e:
        with contextlib.suppress(Exception):  # the sweep's own error is the one to report
            store.write_run(run_id, dict(base, seconds=time.perf_counter() - t0, status="failed",
                                         error=engine.format_exception(e), tasks=_task_records(planned, done)))
        raise
    store.write_run(run_id, dict(base, seconds=time.perf_counter() - t0, status="ok",
                                 tasks=_task_records(planned, done)))
    rows = []
    for pt, g in zip(points, groups):
        row = {k: v for k, v in pt}
        for inst in g.values():
            for m, v in done[inst.key].metrics.items():
                row[f"{inst.id}.{m}"] = v
        rows.append(row)
    cols = list(dict.fromkeys(c for r in rows for c in r))
    sweep_id = store.new_run_id()
    table = io.StringIO(newline="")
    w = csv.writer(table)
    w.writerow(cols)
    for r in rows:
        w.writerow([_fmt(r.get(c, "")) for c in cols])
    path = store.put_text(f"sweeps/{sweep_id}.csv", table.getvalue())
    store.put_text(f"sweeps/{sweep_id}.json", json.dumps(
        {"sweep": sweep_id, "axes": [[k for k, _ in a][0] for a in axes], "rows": rows}, default=str))
    print(_sweep_text(cols, rows))
    print(f"sweep table: {path}")
    return 0


def _without(sections: dict, keys) -> dict:
    """``sections`` (``{section: {key: value}}``) without the dotted ``keys``."""
    out = {sec: dict(vals) for sec, vals in sections.items()}
    for k in keys:
        sec, _, name = k.partition(".")
        out.get(sec, {}).pop(name, None)
    return out


def _sweep_text(cols, rows) -> str:
    """The sweep table for the terminal, aligned: one column per point (one line per parameter and
    metric) when there are few points, else one line per point."""
    cells = [[_fmt(r.get(c, "")) for c in cols] for r in rows]
    if len(rows) <= 10:
        grid = [["", *(f"point {i + 1}" for i in range(len(rows)))]]
        grid += [[c, *(cells[i][j] for i in range(len(rows)))] for j, c in enumerate(cols)]
    else:
        grid = [list(cols), *cells]
    widths = [max(len(row[k]) for row in grid) for k in range(len(grid[0]))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip() for row in grid)


def _task_records(planned, done):
    """A run record's tasks: each planned instance (``{key: instance}``) with its outcome, or "not run"."""
    return [{"id": i.id, "key": k, "status": done[k].status if k in done else "not run",
             "seconds": done[k].seconds if k in done else 0.0, "reason": done[k].reason if k in done else None,
             "metrics": done[k].metrics if k in done else {},
             "started": done[k].started if k in done else None,
             "finished": done[k].finished if k in done else None} for k, i in planned.items()]


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return format(float(v), ".6g")
    return json.dumps(v) if isinstance(v, (list, dict)) else str(v)
