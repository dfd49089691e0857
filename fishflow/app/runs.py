"""`fishflow run` and `fishflow sweep`: a plan run in the store, its record and its dask report."""
from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import os

import numpy as np

from ..engine import run as engine
from ..engine.lifecycle import recorded_run
from ..engine.params import load_params, parse_override, split_sweep_values
from ..errors import FishflowError, io_cause
from .setup import _runner_for, _setup, _store


@contextlib.contextmanager
def _dask_report(runner, store, run_id):
    """Record a dask performance report of the run into ``runs/<run>-dask-report.html``; yields a list
    that holds the report's path in the store (relative to it, so a copied or moved store still finds it)
    once it is stored (written locally, then put in the store)."""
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
                    rel = f"runs/{run_id}-dask-report.html"
                    store.put_file(local, rel)
                    stored.append(rel)
                except Exception as e:
                    if not failed or io_cause(e) is None:
                        raise  # a failed run's own error (most likely the same store) is the one to report


def cmd_run(args):
    flow, files, params, _ = _setup(args, store=None)
    instances = engine.plan(flow, params, args.tasks or None)  # a bad video is reported here, store untouched
    store = _store(args)
    planned = {i.key: i for i in instances.values()}
    done: dict = {}
    record = {"command": "run", "flow": flow.path, "params_files": files, "overrides": args.set,
              "params": params.as_dict()}
    with recorded_run(store, record, planned, done, log=_say):
        need = engine.to_run(store, instances, set(args.tasks) if args.tasks else None)
        idle = not need
        with _runner_for(args, idle) as runner:
            _say(f"fishflow run {record['run']}: {len(instances)} tasks, store {store.url_root}, scheduler "
                 f"{'none needed (nothing to compute)' if idle else args.scheduler}")
            if args.dashboard and runner.dashboard_link:
                _say(f"dask dashboard: {runner.dashboard_link}")
            elif args.dashboard:
                why = ("nothing to compute, so no cluster was started" if idle else
                       f"--scheduler {args.scheduler} runs without a dask cluster; use local or a scheduler address")
                _say(f"dask dashboard: none ({why}); no dask performance report either")
            report: list[str] = []
            try:
                with _dask_report(runner, store, record["run"]) as report:
                    # side by side: a task off the longest chain (train_model, synth_db ...) runs while the
                    # tasks on it leave a core idle (loops, graph, plan run mostly in this process)
                    engine.execute(store, [instances], runner, log=_say, done=done, need=need,
                                   fuse=args.one_pass, parallel=args.side_by_side)
            finally:
                if report:
                    record["dask_report"] = report[0]
    ran = sum(o.status == "ran" for o in done.values())
    skipped = sum(o.status == "skipped" for o in done.values())
    print(f"done: {ran} ran, {len(done) - ran - skipped} cached{f', {skipped} skipped' if skipped else ''} in "
          f"{record['seconds']:.1f}s; record {store.run_path(record['run'])}")
    return 0


def _say(msg):
    print(msg, flush=True)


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
    done: dict = {}
    record = {"command": "sweep", "flow": flow.path, "params_files": files, "overrides": args.set,
              # the parameters without the swept keys, and each point's values of those
              "params": _without(load_params(files, fixed).as_dict(), [k for k, _ in points[0]]),
              "points": [{k: v for k, v in pt} for pt in points]}
    with recorded_run(store, record, planned, done, log=_say):
        idle = all(store.committed(i.id, k) for k, i in planned.items())
        with _runner_for(args, idle, progress=False) as runner:
            # no need given: a sweep recomputes every missing output, so its table has every task's metrics
            engine.execute(store, groups, runner, log=_say, parallel=True, done=done, fuse=args.one_pass)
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
        {"sweep": sweep_id, "axes": [a[0][0] for a in axes], "rows": rows}, default=str))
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


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return format(float(v), ".6g")
    return json.dumps(v) if isinstance(v, (list, dict)) else str(v)
