"""`fishflow export` and `fishflow dag`: outputs to files, and the task graph drawn."""
from __future__ import annotations

import contextlib
import csv
import json
import os
import uuid
from pathlib import Path

import numpy as np

from ..engine import run as engine
from ..errors import FishflowError
from . import dagdraw
from .runs import _fmt
from .setup import _setup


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
    g = flow.graph()
    src = dagdraw.dot_source(g, {n: f"{n}\n{'up to date' if st.get(n) is None else 'stale'}" for n in g},
                             {n: "#9bd29b" if st.get(n) is None else "#f3c77b" for n in g},
                             legend=[("up to date", "#9bd29b"), ("stale", "#f3c77b")])
    if dagdraw.draw(src, path):
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    given = bool(args.set or args.params)
    if args.run and given:
        raise FishflowError("export: give --run ID or -S/--params, not both (--run exports what that run made, "
                            "with its parameters)")
    flow, _, params, store = _setup(args, store="e")
    bundle = args.name == "bundle"
    if bundle:
        from .export_bundle import NEED

        tids, shown = list(NEED), "plan"
    else:
        tid, out = flow.find_output(args.name)
        tids, shown = [tid], tid
    # with no -S/--params the latest run's outputs are exported, as they stand in the store: what a user
    # just ran is what they mean, even if params.yaml or the code changed since
    record = _run_record(store, args.run) if args.run else None if given else _latest_run_with(store, tids)
    keys = None
    if record is not None:
        keys = {t["id"]: t["key"] for t in record.get("tasks", []) if t.get("id") and t.get("key")}
        lacking = [t for t in tids if t not in keys]
        if lacking:
            raise FishflowError(f"run {record['run']} did not include task '{lacking[0]}': name a run that did "
                                f"(--run ID), or run 'fishflow run {shown}' first")
        print(f"exporting from run {record['run']}" + (f" (-S {' -S '.join(record['overrides'])})"
                                                       if record.get("overrides") else ""), flush=True)
    if bundle:
        from .export_bundle import export_bundle

        if record is not None:
            params = _params_of(record)
        elif given:
            _explain_missing(store, flow, params, tids, shown)
        return export_bundle(store, flow, params, args.out, force=args.force, keys=keys)
    if keys is None:
        planned = engine.plan(flow, params, [tid])  # tid and everything upstream of it
        if given:
            _explain_missing(store, flow, params, [tid], tid, planned)
        keys = {t: i.key for t, i in planned.items()}
    source = next((t for t in flow.order([tid]) if flow.tasks[t].run == "source" and t in keys), None)
    with store.reading([(tid, keys[tid])], "export"):  # gc keeps what is being exported
        return _export(store, tid, keys[tid], out, args,
                       fps=lambda: _clip_fps(store, source, keys[source]) if source else None)


def _run_record(store, run_id):
    """The record of ``fishflow run`` ``run_id``; a wrong id is one line with the closest ids."""
    runs = {r.get("run"): r for r in store.runs() if r.get("command") == "run"}
    if run_id not in runs:
        from ..errors import did_you_mean

        raise FishflowError(f"--run {run_id}: no such run in {store.url_root}/runs"
                            + (did_you_mean(run_id, runs, list_allowed=False) if runs else " (none recorded)"))
    return runs[run_id]


def _latest_run_with(store, tids):
    """The newest run record whose outputs of every task in ``tids`` are in the store (committed, or
    damaged: the export then says so), or None."""
    for r in reversed([r for r in store.runs() if r.get("command") == "run"]):
        keys = {t.get("id"): t.get("key") for t in r.get("tasks", [])}
        if all(keys.get(t) and (store.committed(t, keys[t]) is not None or store.damage(t, keys[t]))
               for t in tids):
            return r
    return None


def _params_of(record):
    """The run's parameters, as validated values, from its record."""
    from ..engine.params import load_params

    return load_params([], [(f"{sec}.{k}", v) for sec, body in (record.get("params") or {}).items()
                            if isinstance(body, dict) for k, v in body.items()])


def _flat(params: dict) -> dict:
    # JSON-normal values, so a tuple of the parameters equals the list its record holds
    return {f"{sec}.{k}": json.dumps(v, default=str, sort_keys=True) for sec, body in params.items()
            if isinstance(body, dict) for k, v in body.items()}


def _explain_missing(store, flow, params, tids, shown, planned=None):
    """Raise, naming what differs, when the outputs of ``tids`` for ``params`` are not in the store but a
    recorded run's are: the parameter keys whose values differ from the latest such run, or, when none
    does, that the code or an input changed since."""
    planned = planned or engine.plan(flow, params, [shown])
    stale = next((t for t in tids if store.committed(t, planned[t].key) is None), None)
    if stale is None or store.damage(stale, planned[stale].key):
        return  # all there, or damaged: the export says which
    record = _latest_run_with(store, tids)
    if record is None:
        return  # no run made them at all: the export's own message
    here, there = _flat(params.as_dict()), _flat(record.get("params") or {})
    differ = [k for k in here if k in there and here[k] != there[k]]
    run = record["run"]
    if not differ:
        raise FishflowError(f"'{stale}' is not up to date for these parameters, which are those of run {run}: the "
                            f"code of a task or an input changed since; export that run's output with --run {run}, "
                            f"or run 'fishflow run {shown}' first")
    said = "; ".join(f"{k} (that run: {there[k]}, here: {here[k]})" for k in differ[:3])
    more = f"; and {len(differ) - 3} more" if len(differ) > 3 else ""
    raise FishflowError(f"'{stale}' is not up to date for these parameters: they differ from run {run}, the latest "
                        f"that made it, in {said}{more}; leave out -S/--params (or give --run {run}) to export that run's "
                        f"output, or run 'fishflow run {shown}' with these parameters first")


def _clip_fps(store, source, key):
    """Frame rate of the clip (the ``source`` task's ``info``), or None when it is not committed."""
    c = store.committed(source, key)
    try:
        fps = float(c.json("info")["fps"]) if c is not None else None
    except (KeyError, TypeError, ValueError, OSError):
        return None
    return fps if fps and fps > 0 else None


def _export(store, tid, key, out, args, fps=lambda: None):
    c = store.committed(tid, key)
    if c is None:
        damage = store.damage(tid, key)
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
