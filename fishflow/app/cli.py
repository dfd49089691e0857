"""Command line: ``fishflow run | status | sweep | dag | export | gc | synth``."""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import itertools
import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from ..engine import run as engine
from ..errors import FishflowError, io_cause
from ..engine.flow import load_flow
from ..engine.params import load_params, parse_override, split_sweep_values
from ..store import open_store, process_start

__all__ = ["main"]

DEFAULTS = Path(__file__).resolve().parents[1] / "defaults"  # the flow and params shipped in the package


def _default(rel: str) -> str:
    """The current folder's ``params.yaml`` or ``flows/fish.yaml`` where it has one (a checkout, a project of
    one's own), else the one that comes with fishflow."""
    here = Path.cwd() / rel
    return str(here if here.exists() else DEFAULTS / Path(rel).name)


def _common(p: argparse.ArgumentParser, scheduler=True):
    p.add_argument("-S", dest="set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a parameter, e.g. -S segment.threshold=30 (the value is read as YAML)")
    p.add_argument("--params", action="append", default=None, metavar="FILE",
                   help="parameter file(s); later ones override earlier ones (default: params.yaml)")
    p.add_argument("--flow", default=None, metavar="FILE", help="flow file (default: flows/fish.yaml)")
    p.add_argument("--store", default=None, metavar="PATH|URL",
                   help="store location: a path, or an fsspec URL every worker can reach such as "
                        "s3://bucket/store (default: ./store, or $FISHFLOW_STORE)")
    if scheduler:
        p.add_argument("--scheduler", default="local", metavar="ADDR",
                       help="'local' (a LocalCluster sized to the machine), 'threads', 'sync', or the "
                            "address of a running dask scheduler (tcp://host:port)")
        p.add_argument("--dashboard", action="store_true", help="serve and print the dask dashboard link")


def _setup(args, overrides=None, store="w"):
    """Flow, parameter files, parameters and the store (opened with ``store`` as its mode; None: not
    yet, see :func:`_store`): bad input is reported before the store is touched."""
    import fishflow.tasks  # noqa: F401  (registers the tasks)

    if getattr(args, "scheduler", None) is not None:
        from ..runtime.cluster import check_scheduler

        check_scheduler(args.scheduler)  # a mistyped name is reported before the store is touched

    flow = load_flow(args.flow or _default("flows/fish.yaml"))
    files = args.params or [_default("params.yaml")]
    if args.params and Path(_default("params.yaml")).exists() and _default("params.yaml") not in files:
        files = [_default("params.yaml")] + files
    ov = overrides if overrides is not None else [parse_override(s) for s in args.set]
    params = load_params(files, ov)
    return flow, files, params, None if store is None else _store(args, store)


def _store(args, mode="w"):
    return open_store(args.store or os.environ.get("FISHFLOW_STORE") or "store", mode)


def _connect(args, progress=True):
    from ..runtime.cluster import connect

    return connect(args.scheduler, dashboard=args.dashboard, progress=progress, preload=("fishflow.tasks",))


def _runner_for(args, idle, progress=True):
    """The dask connection, or none when ``idle`` (nothing to compute: a run with nothing stale answers
    from the store without starting or reaching a cluster)."""
    from ..runtime.cluster import Runner

    return contextlib.nullcontext(Runner(None, "sync", progress=False)) if idle else _connect(args, progress=progress)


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


def cmd_status(args):
    flow, files, params, store = _setup(args, store="r")
    instances = engine.plan(flow, params, args.tasks or None)
    for tid, why in engine.status(store, instances):
        print(f"{tid:<16} {'up to date' if why is None else 'stale':<11} {instances[tid].key[:10]}"
              f"{'  (' + why + ')' if why else ''}")
    return 0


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


def cmd_dag(args):
    flow, _, params, store = _setup(args, store="r")
    instances = engine.plan(flow, params)
    st = dict(engine.status(store, instances))
    if args.png:
        _dag_png(flow, st, args.png)
        print(f"wrote {args.png}")
        return 0
    for tid, ft in flow.tasks.items():
        ins = ", ".join(f"{k}<-{v}" for k, v in ft.inputs.items()) or "-"
        print(f"{tid:<16} [{'up to date' if st[tid] is None else 'stale'}] run={ft.run} inputs: {ins} "
              f"-> {', '.join(ft.outputs)}")
    return 0


def _dag_png(flow, st, path):
    if Path(path).suffix.lower() not in (".png", ".svg", ".pdf"):
        raise FishflowError(f"--png {path}: name the picture .png (or .svg, .pdf)")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = flow.graph()
    order = flow.order()
    layer = {}
    for n in order:
        layer[n] = 1 + max([layer[u] for u in g.predecessors(n)], default=-1)
    # one row per layer (a task sits one below its lowest input), tasks spread along it; boxes, not
    # disks, so names stay readable and rows do not overlap however deep the flow is
    rows: dict[int, list] = {}
    for n in order:
        rows.setdefault(layer[n], []).append(n)
    widest = max(len(r) for r in rows.values())
    pos = {n: ((k + 0.5) / len(r) * widest, -float(lay)) for lay, r in rows.items() for k, n in enumerate(r)}
    fig, ax = plt.subplots(figsize=(max(6.0, 2.6 * widest), 0.75 * len(rows) + 1.0))
    for k, (u, v) in enumerate(g.edges):
        span = layer[v] - layer[u]  # an edge over several rows bows out, so it does not run through the boxes
        rad = 0.08 if span <= 1 else (0.12 + 0.06 * min(span, 6)) * (1 if k % 2 else -1)
        ax.annotate("", xy=pos[v], xytext=pos[u], zorder=1,
                    arrowprops=dict(arrowstyle="-|>", color="#555555", lw=0.8, shrinkA=11, shrinkB=11,
                                    connectionstyle=f"arc3,rad={rad:.2f}"))
    for n, (x, y) in pos.items():
        ax.text(x, y, n, ha="center", va="center", fontsize=9, zorder=2,
                bbox=dict(boxstyle="round,pad=0.35", fc="#9bd29b" if st.get(n) is None else "#f3c77b", ec="#333333"))
    ax.set_xlim(-0.2, widest + 0.2)
    ax.set_ylim(-len(rows) + 0.4, 0.6)
    ax.set_title("fishflow DAG (green: up to date, orange: stale)")
    ax.axis("off")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


# what each output kind exports to (by the file name's suffix); other kinds are files of their own type
_EXPORT_SUFFIXES = {"table": (".csv",), "array": (".npy",), "frames": (".npy", ".mp4", ".avi"),
                    "symmetric": (".npy",), "arrays": (".npz",)}


def cmd_export(args):
    flow, _, params, store = _setup(args, store="e")
    tid, out = flow.find_output(args.name)
    planned = engine.plan(flow, params, [tid])  # tid and everything upstream of it
    inst = planned[tid]
    with store.reading([(tid, inst.key)], "export"):  # gc keeps what is being exported
        return _export(store, tid, inst, out, args, fps=lambda: _clip_fps(planned, store))


def _clip_fps(planned, store):
    """Frame rate of the clip the exported output came from (the upstream ``source`` task's ``info``), or
    None when no such output is committed."""
    src = next((i for i in planned.values() if i.run == "source"), None)
    if src is None:
        return None
    c = store.committed(src.id, src.key)
    try:
        fps = float(c.json("info")["fps"]) if c is not None else None
    except (KeyError, TypeError, ValueError, OSError):
        return None
    return fps if fps and fps > 0 else None


def _export(store, tid, inst, out, args, fps=lambda: None):
    c = store.committed(tid, inst.key)
    if c is None:
        damage = store.damage(tid, inst.key)
        if damage:
            raise FishflowError(f"the stored output of '{tid}' is damaged ({damage}): run 'fishflow run {tid}' to "
                                f"recompute it")
        raise FishflowError(f"'{tid}' is not up to date for these parameters: run 'fishflow run {tid}' first")
    kind = c.kind(out)
    dest = Path(args.out)
    allowed = _EXPORT_SUFFIXES.get(kind, (f".{kind}",))
    arr = c.array(out) if kind in ("array", "frames") else None
    if kind == "frames" and not (arr.ndim == 4 and arr.dtype == np.uint8 and arr.shape[3] in (3, 4)):
        allowed = (".npy",)  # masks and labels: (t, row, col) arrays, not pictures
    if dest.suffix.lower() not in allowed:
        what = f"{'an' if kind[0] in 'aeiou' else 'a'} {kind} output"
        if allowed == (".npy",) and kind == "frames":
            what = f"a {arr.dtype} array of shape {arr.shape}, not colour frames"
        raise FishflowError(f"--out {args.out}: {tid}.{out} is {what}; name the file with {' or '.join(allowed)}")
    if dest.is_dir():
        raise FishflowError(f"--out {args.out} is a folder: name the file to write, e.g. {dest / (tid + allowed[0])}")
    if os.path.lexists(dest) and not args.force:
        raise FishflowError(f"--out {args.out} already exists: give --force to overwrite it, or another name")
    # written beside the destination under a hidden name and renamed over it at the end: a failed
    # export (a full disk) leaves no partial file, and an existing file stays as it was
    tmp = dest.with_name(f".{dest.stem}.{uuid.uuid4().hex[:8]}.part{dest.suffix}")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        note = _write_export(c, out, kind, arr, tmp, fps)
        os.replace(tmp, dest)
    except OSError as e:
        why = e.strerror or str(e) or type(e).__name__
        raise FishflowError(f"export of {tid}.{out} to {dest} failed: {why}; nothing was written there") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    print(f"wrote {dest} ({tid}.{out}, {kind}{note})")
    return 0


def _write_export(c, out, kind, arr, path, fps) -> str:
    """Write output ``out`` of the committed ``c`` to the file ``path`` (its suffix says how); returns a
    note for the message. An OSError (a full disk) is the caller's to report."""
    note = ""
    if kind == "table":
        write_csv(c.table(out), path)
    elif kind in ("array", "frames"):
        if path.suffix.lower() in (".mp4", ".avi"):
            from ..io.video import VideoWriter, frame_count

            rate = fps()
            if rate is None:
                rate, note = 25.0, "; the clip's frame rate is not in the store, so 25 fps"
            else:
                note = f"; {rate:g} fps"
            h, w_ = arr.shape[1], arr.shape[2]
            pad = ((0, h % 2), (0, w_ % 2), (0, 0))  # the codecs take even sizes: pad, never crop
            if h % 2 or w_ % 2:
                note += f"; {w_}x{h} padded to {w_ + w_ % 2}x{h + h % 2} (the codec needs even sizes)"
            with VideoWriter(path, rate, (w_ + w_ % 2, h + h % 2)) as w:
                for s in range(0, arr.shape[0], arr.chunks[0]):
                    for f in arr[s:s + arr.chunks[0]]:
                        w.write(np.pad(f[..., :3], pad, mode="edge") if h % 2 or w_ % 2 else f[..., :3])
            # OpenCV's writer says nothing when a write fails (a full disk): the file is read back
            if frame_count(path) != arr.shape[0]:
                raise OSError(f"the video written holds {frame_count(path)} of {arr.shape[0]} frames (is the disk "
                              f"full?)")
        else:
            np.save(path, arr[...], allow_pickle=False)
    elif kind == "symmetric":
        np.save(path, c.load(out), allow_pickle=False)
    elif kind == "arrays":
        np.savez(path, **c.arrays(out))
    else:
        path.write_bytes(c.bytes(out))
    return note


def write_csv(table: dict, dest):
    cols = list(table)
    with open(dest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(len(table[cols[0]]) if cols else 0):
            w.writerow([_fmt(table[c][i]) if not isinstance(table[c][i], (np.bool_, bool))
                        else int(table[c][i]) for c in cols])


def cmd_gc(args):
    if args.keep < 0:
        raise FishflowError(f"--keep {args.keep}: give the number of recent runs to keep, 0 or more")
    _, _, _, store = _setup(args, store="a")
    removed = store.gc(keep_runs=args.keep)
    for r in removed:
        print(f"removed {r}")
    print(f"gc: {len(removed)} entries removed")
    return 0


def cmd_play(args):
    from .player import serve
    from .world import load_world

    flow, _, params, store = _setup(args, store="e")
    serve(load_world(store, flow, params), host=args.host, port=args.port)  # it keeps gc off what it loads
    return 0


def cmd_report(args):
    from .report import build_report, build_sweep_report

    flow, _, _, store = _setup(args, store="a")
    if args.sweep:
        path = build_sweep_report(store, args.sweep, flow)
    else:
        runs = store.runs()
        if args.run:
            runs = [r for r in runs if r.get("run") == args.run]
            if not runs:
                raise FishflowError(f"no run '{args.run}' in {store.url_root}/runs")
        runs = [r for r in runs if r.get("command") == "run"]
        if not runs:
            raise FishflowError(f"no run recorded in {store.url_root}/runs: run 'fishflow run' first")
        with store.reading([(t["id"], t["key"]) for t in runs[-1].get("tasks", []) if t.get("key")], "report"):
            path = build_report(store, runs[-1], flow)
    print(f"report: {path}")
    return 0


def cmd_synth(args):
    from ..core import synthetic
    from ..io.video import VideoWriter

    try:
        traj = synthetic.simulate(args.frames, width=args.width, height=args.height, seed=args.seed,
                                  fish_length=args.fish_length, rest_fraction=args.rest_fraction)
    except ValueError as e:  # a tank too small for the fish, a rest fraction out of [0, 1)
        raise FishflowError(f"synth: {e}") from None
    with VideoWriter(args.out, 25.0, (args.width, args.height)) as w:
        for s in range(0, args.frames, 64):
            frames, _ = synthetic.render(traj, s, min(args.frames, s + 64), color=args.color, seed=args.seed)
            for f in frames:
                w.write(f)
    truth = Path(args.out).with_suffix(".truth.csv")
    write_csv(synthetic.truth_table(traj), truth)
    print(f"wrote {args.out} and {truth}")
    return 0


def _bounded(kind, lo, *, above=False):
    """An argparse type: a ``kind`` (int or float) of at least ``lo`` (more than ``lo``, with ``above``)."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") \
                from None
        if v < lo or (above and v == lo):
            raise argparse.ArgumentTypeError(f"{v} is {'not above' if above else 'less than'} {lo}")
        return v
    return parse


def _port(text):
    v = _bounded(int, 0)(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port (0-65535; 0 = any free port)")
    return v


def _synthetic_colors():
    from ..core.synthetic import COLORS

    return list(COLORS)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``fishflow gc: error: argument --keep: ... (see fishflow gc --help)``."""

    def error(self, message):
        prog = self.prog
        # arguments a command does not take are reported by the top parser: point at that command's help
        argv = self.argv if getattr(self, "argv", None) is not None else sys.argv[1:]
        cmd = argv[0] if argv else ""
        if prog == "fishflow" and message.startswith("unrecognized arguments") and cmd in getattr(self, "commands", ()):
            prog = f"fishflow {cmd}"
        self.exit(2, f"{prog}: error: {message} (see {prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="fishflow", description="Video-based fish animation (Lee & Chen 2003) "
                                 "as a YAML DAG of tasks on dask over a zarr store.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="run the flow (or up to the named tasks)")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p)
    p.add_argument("--no-one-pass", dest="one_pass", action="store_false",
                   help="run every task on its own: by default, where a run computes source, background and "
                        "segment, they take one pass over the frames (segmented as they are decoded; the same "
                        "outputs)")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("status", help="each task up to date or stale, and why")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_status)
    p = sub.add_parser("sweep", help="run the cartesian product of -S key=v1,v2,... as one plan")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p)
    p.add_argument("--no-one-pass", dest="one_pass", action="store_false",
                   help="run every task on its own (see fishflow run --help)")
    p.set_defaults(fn=cmd_sweep)
    p = sub.add_parser("dag", help="the task graph as text, or a PNG with --png")
    p.add_argument("--png", metavar="FILE")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_dag)
    p = sub.add_parser("export", help="a task output to a file: tables to CSV, arrays to .npy, "
                                         "colour frames to .mp4 or .avi")
    p.add_argument("name", metavar="TASK[.OUTPUT]")
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_export)
    p = sub.add_parser("gc", help="remove store entries that no recent run refers to")
    p.add_argument("--keep", type=int, default=5, help="recent runs whose entries are kept (default 5)")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_gc)
    p = sub.add_parser("play", help="serve the interactive player for a finished run (127.0.0.1)")
    p.add_argument("--port", type=_port, default=8765, help="port (default 8765; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, this machine only)")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_play)
    p = sub.add_parser("report", help="write the HTML report of the last run (or --run ID, --sweep ID)")
    p.add_argument("--run", metavar="ID")
    p.add_argument("--sweep", metavar="ID")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_report)
    p = sub.add_parser("synth", help="write the built-in synthetic clip to a video file (+ truth CSV)")
    p.add_argument("--out", required=True, metavar="FILE", help="the clip: .avi (MJPG) or .mp4 (mp4v); the "
                   "ground truth goes beside it as FILE.truth.csv")
    p.add_argument("--frames", type=_bounded(int, 1), default=600, help="frames (default 600, at 25 fps)")
    p.add_argument("--width", type=_bounded(int, 16), default=640, help="tank width, px (default 640)")
    p.add_argument("--height", type=_bounded(int, 16), default=480, help="tank height, px (default 480)")
    p.add_argument("--seed", type=_bounded(int, 0), default=0, help="random seed of the swim and the tank")
    p.add_argument("--color", default="dark", choices=_synthetic_colors(), help="the fish (default dark)")
    p.add_argument("--fish-length", type=_bounded(float, 0, above=True), default=None,
                   help="body length, px (default: in proportion to the tank)")
    p.add_argument("--rest-fraction", type=_bounded(float, 0), default=0.0,
                   help="share of the time the fish rests, in bouts of 2-5 s, below 1 (default 0: never)")
    p.set_defaults(fn=cmd_synth)
    ap.commands = tuple(sub.choices)  # for _Parser.error: a command's own --help
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    ap.argv = list(argv) if argv is not None else None  # what _Parser.error names the command from
    args = ap.parse_args(argv)
    from ..runtime.cluster import keep_big_arrays_on_the_heap

    keep_big_arrays_on_the_heap()  # the sync and threads schedulers run tasks in this process
    try:
        return args.fn(args)
    except FishflowError as e:
        print(f"fishflow: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of our output went away (``fishflow status | head``): the usual
        with contextlib.suppress(OSError):  # exit status of a command whose pipe closed, and no message
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as e:
        cause = io_cause(e)
        if cause is None:
            raise  # a bug: the traceback is for us
        print(f"fishflow: error: I/O error: {engine.format_exception(cause)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fishflow: interrupted", file=sys.stderr, flush=True)
        return 130


def console():
    """The ``fishflow`` command (and ``python -m fishflow``)."""
    code = main()
    if code == 130:
        # what finished is committed and the rest is cleaned up; a cluster interrupted while it started
        # would still complain from distributed's exit hooks: that noise is not for the user
        sys.stderr = open(os.devnull, "w")
    sys.exit(code)


if __name__ == "__main__":
    console()
