"""The run report: one HTML page in the store that shows what a run did, without reading logs.

Layout under the store root::

    reports/<run>/index.html          the DAG with each task's status and time, every figure, the
                                      position table, the animation, metrics, parameters, a link to the
                                      dask performance report; images and videos are copied beside it
    reports/sweep-<sweep>/index.html  a sweep: one plot per metric against each swept parameter

In a store at a URL the page is built in a local scratch folder and uploaded there whole
(``Store.report_dir``); its links stay relative, so the folder works wherever the store is served.
The report reads committed objects through :class:`fishflow.store.Store` only; it never writes
objects. Everything that comes from data (names, values, reasons, paths) is HTML-escaped.
"""
from __future__ import annotations

import html
import json
import math
import os
import time
from pathlib import Path

import networkx as nx
import numpy as np
from matplotlib import rc_context
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..errors import FishflowError
from . import dagdraw
from .report_tank import tank_section

__all__ = ["CAPTIONS", "TABLES", "build_report", "build_sweep_report"]

# Figure captions by ``task.output``; an output not listed is captioned by its name.
CAPTIONS = {
    "posture.plot_area": "Fig. 4a motion area",
    "posture.plot_mode": "Fig. 4b swimming mode",
    "posture.contact": "Backbones of evenly spaced frames: each fish's outline, skeleton, B-spline and control "
                       "points (the key under the sheet), labelled with its library row and motion area a",
    "distance_map.png_full": "Fig. 5a distance map D, Eq. 5 (darker: more alike)",
    "distance_map.png_gated": "Fig. 5b gated map, Eq. 6 (white: pairs the gate skips)",
    "loops.plot_map": "Fig. 5c filtered map with the loops kept (red circles)",
    "loops.plot_arrows": "Fig. 7a loop displacements",
    "position_table.plot": "Fig. 7 position table displacements",
    "train_model.plot_loss": "Fig. 10 training error",
    "nn_play.plot": "Fig. 11 NN play",
    "plan.plot": "Fig. 12 hybrid play",
    "aquarium.plot": "The tank as the aquarium task drew it: each fish's path and the occupancy (the tank section "
                     "below sets them against the sources)",
    "tank_render.mp4": "The tank rendered on the clean plate, every fish in a fixed depth order (H.264)",
    "tank_render.gif": "Its GIF preview",
    "render.mp4": "The hybrid play rendered on the clean tank (H.264)",
    "render.gif": "Its GIF preview",
    "synth_db.sheet": "Synthetic fish database: the median-area image of each swimming mode and heading",
}
# Table outputs shown as a preview of their first rows.
TABLES = {"position_table.table": "Position table (loops by quadrant of displacement)"}
TABLE_HELP = {"position_table.table": "Each transition endpoint and the next one that playing on reaches (every "
                                      "pair up to loops.table_max_frames apart, where set), with the quadrant of "
                                      "the fish's displacement from the earlier to the later (Fig. 7b: 1 right/up, "
                                      "2 left/up, 3 left/down, 4 right/down), and in the fish's own frame "
                                      "(dx_fish, dy_fish: ahead, and to its right)."}
PREVIEW_ROWS = 20
_COLORS = {"ran": "#8fd18f", "cached": "#9cc3e6", "skipped": "#e8e0b0", "failed": "#f08c8c",
           "not run": "#dddddd", None: "#ffffff"}
_CSS = """
body{font-family:sans-serif;margin:1.5em;max-width:1200px;color:#222}
h1{font-size:1.4em} h2{font-size:1.15em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;font-size:.9em;margin:.5em 0}
td,th{border:1px solid #ccc;padding:2px 8px;text-align:left;vertical-align:top}
th{background:#f2f2f2} td.num{text-align:right;font-family:monospace}
figure{display:inline-block;margin:.5em 1em .5em 0;vertical-align:top}
figure img,figure video{max-width:560px;max-height:480px;border:1px solid #ddd}
figure.wide{display:block} figure.wide img{max-width:100%;max-height:none}
figcaption{font-size:.9em;margin-top:.3em} .src{color:#777;font-family:monospace}
.missing{color:#8a5a00;background:#fff6e0;padding:.3em .6em;border-left:3px solid #e0a800}
.dag img{max-width:100%} pre{background:#f7f7f7;padding:.5em;overflow:auto}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(v) -> str:
    """A number as people read it: 4 significant digits, thousands grouped, no exponent between 0.001 and
    10^15, and "none" for a missing value (NaN)."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return f"{int(v):,}"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "none"
        if math.isinf(v):
            return "infinite" if v > 0 else "minus infinite"
        if v == 0 or 1e-3 <= abs(v) < 1e15:
            digits = max(0, 3 - math.floor(math.log10(abs(v)))) if v else 0
            text = f"{round(v, digits):,.{digits}f}"
            return text.rstrip("0").rstrip(".") if "." in text else text
        return format(v, ".3e")
    return str(v)


def _page(title: str, body: list[str]) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<link rel=\"icon\" href=\"data:,\">"  # no favicon request, so no console error
            f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def _table(header, rows, numeric=()) -> str:
    head = "<thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in header) + "</tr></thead>" if header else ""
    body = "".join("<tr>" + "".join(f"<td class=\"num\">{_e(_num(v))}</td>" if i in numeric
                                    else f"<td>{_e(_num(v))}</td>" for i, v in enumerate(r)) + "</tr>"
                   for r in rows)
    return f"<table>{head}<tbody>{body}</tbody></table>"


def _missing(text: str) -> str:
    return f"<p class=\"missing\">{_e(text)}</p>"


def _run_name(flow, tid: str) -> str | None:
    t = flow.tasks.get(tid) if flow is not None else None
    return t.run if t is not None else None


def _caption(flow, tid: str, name: str) -> str:
    return (CAPTIONS.get(f"{tid}.{name}") or CAPTIONS.get(f"{_run_name(flow, tid)}.{name}")
            or f"{tid}.{name}")


# ------------------------------------------------------------------ the DAG figure
def _dag_graph(record, flow) -> nx.DiGraph:
    g = flow.graph() if flow is not None else nx.DiGraph()
    for t in record.get("tasks", []):
        g.add_node(t["id"])
    return g


def _task_label(n, t) -> str:
    if t is None:
        return f"{n}\nnot in this run"
    if t["status"] == "not run":
        return f"{n}\nnot run"
    return f"{n}\n{t['status']}  {float(t.get('seconds') or 0):.1f} s"


_LEGEND = ("ran", "cached", "skipped", "failed", "not run")


def _draw_dag(g: nx.DiGraph, tasks: dict, path: Path) -> None:
    """Tasks laid out by Graphviz's ``dot`` (edges routed around the boxes), boxes coloured by status;
    without ``dot``, in layers drawn by matplotlib."""
    src = dagdraw.dot_source(g, {n: _task_label(n, tasks.get(n)) for n in g},
                             {n: _COLORS.get((tasks.get(n) or {}).get("status"), "#ffffff") for n in g},
                             dashed={n for n in g if n not in tasks}, legend=[(s, _COLORS[s]) for s in _LEGEND])
    if not dagdraw.draw(src, path, "svg"):
        _draw_dag_layers(g, tasks, path)


def _draw_dag_layers(g: nx.DiGraph, tasks: dict, path: Path) -> None:
    """Tasks in layers top to bottom (topological generations), boxes coloured by status."""
    layers = list(nx.topological_generations(g)) if nx.is_directed_acyclic_graph(g) else [list(g)]
    order = {n: i for i, n in enumerate(g)}  # flow order
    pos, depth = {}, {}
    for k, layer in enumerate(layers):
        # put each task under the mean position of its inputs, so few edges cross
        layer = sorted(layer, key=lambda n: (np.mean([pos[u][0] for u in g.pred[n]]) if g.pred[n]
                                             else 0.0, order[n]))
        for i, n in enumerate(layer):
            pos[n], depth[n] = ((i - (len(layer) - 1) / 2) * 1.0, -k * 1.0), k
    wide = max((len(layer) for layer in layers), default=1)
    fig = Figure(figsize=(max(5.0, 2.2 * wide), 0.9 * max(len(layers), 1) + 0.8))
    ax = fig.add_axes((0, 0.5 / fig.get_figheight(), 1, 1 - 0.5 / fig.get_figheight()))
    ax.set_axis_off()
    boxes = {}
    for n, (x, y) in pos.items():
        t = tasks.get(n)
        status = t["status"] if t else None
        label = _task_label(n, t)
        boxes[n] = ax.text(x, y, label, ha="center", va="center", fontsize=9, family="DejaVu Sans",
                           bbox=dict(boxstyle="round,pad=0.4", fc=_COLORS.get(status, "#ffffff"),
                                     ec="#333" if t else "#aaa", ls="-" if t else "--"))
    for i, (u, v) in enumerate(g.edges):
        # an edge that skips layers bows about 0.7 in outwards, clear of the boxes it passes
        # (arc3 on a downward edge: rad > 0 bows to the left)
        span = depth[v] - depth[u]
        side = -np.sign(pos[u][0] + pos[v][0]) or (1 if i % 2 else -1)
        bend = side * min(0.8, 1.5 / span) if span > 1 else 0.0
        ax.annotate("", xy=pos[v], xytext=pos[u],
                    arrowprops=dict(arrowstyle="-|>", color="#555", lw=1, shrinkA=2, shrinkB=2,
                                    patchA=boxes[u].get_bbox_patch(), patchB=boxes[v].get_bbox_patch(),
                                    connectionstyle=f"arc3,rad={bend}"))
    ax.set_xlim(-wide / 2 - 0.1, wide / 2 + 0.1)
    ax.set_ylim(-len(layers) + 0.5, 0.5)
    fig.legend(handles=[Patch(fc=_COLORS[s], ec="#333", label=s)
                        for s in _LEGEND],
               loc="lower center", fontsize=8, ncol=4, frameon=False)
    with rc_context({"svg.fonttype": "none"}):  # keep labels as text: searchable, selectable
        fig.savefig(path, format="svg")


# What each metric the tasks publish means, and its unit. "fraction" is 0-1; "distance" is the feature
# distance of Eq. 5 (grey levels per pixel of a sprite); a test keeps every metric of a run listed here.
FRACTION, COUNT, DISTANCE = "fraction", "count", "feature distance"
METRICS = {
    "polarity_votes_light": ("sampled frames in which the fish looked lighter than the tank", "frames"),
    "polarity_votes_dark": ("sampled frames in which the fish looked darker than the tank", "frames"),
    "polarity_light": ("segmented as a light fish on a dark tank (1) or dark on light (0)", "yes/no"),
    "frames_with_fish": ("frames with at least one fish blob", FRACTION),
    "blobs_per_frame": ("blobs per frame, on average", "blobs"),
    "valid_fraction": ("library rows measurable (the fish found whole, not merged, off the wall)", FRACTION),
    "mask_iou_median": ("median mask IoU against the synthetic ground truth", FRACTION),
    "centroid_err_median": ("median centroid error against the ground truth", "px"),
    "heading_err_median": ("median heading error against the ground truth", "deg"),
    "heading_err_p95": ("95th percentile of the heading error against the ground truth", "deg"),
    "head_tail_swaps": ("frames whose head and tail are swapped against the ground truth", FRACTION),
    "mode_agreement": ("frames whose swimming mode equals the ground truth's (where it holds 3 frames)", FRACTION),
    "area_bend_spearman": ("rank correlation of the motion area with the true body bend", "Spearman rho"),
    "tracks": ("fish tracks found", COUNT), "sprite_size": ("sprite side", "px"),
    "body_length": ("fish body length", "px"),
    "heading_jump_frames": ("tracked frames that posture found unmeasurable", "frames"),
    "n_rows": ("feature vectors (measurable frames)", COUNT), "feature_size": ("values per feature vector", COUNT),
    "tile": ("tile side of the distance map", "rows"),
    "work_saved": ("pair-distance work the Eq. 6 gate skipped", FRACTION),
    "pairs_passing_gate": ("frame pairs that pass the Eq. 6 gate", FRACTION),
    "typical_consecutive": ("median distance between consecutive frames where the fish moves", DISTANCE),
    "knn": ("transitions found from a table of each row's cheapest candidates, not a dense map", "yes/no"),
    "knn_k": ("candidates kept per row in the kNN table", COUNT),
    "knn_rows_full": ("rows whose kNN candidates all lie under the map's bound", FRACTION),
    "knn_rows_at_k": ("rows with all kNN candidates under the loop threshold (may have more)", COUNT),
    "loops_full": ("loops found on the full (ungated) map", COUNT), "n_loops": ("video loops kept", COUNT),
    "gated_recall_of_full_passing": ("the full map's loops that pass the gate also found on the gated map",
                                     FRACTION),
    "gated_extra": ("loops found on the gated map only", COUNT),
    "loops_full_passing_gate": ("loops of the full map whose filtered cost passes the gate", COUNT),
    "gated_cells_filled": ("gated-out cells around gated candidates read from the full map", "cells"),
    "cost_in_consecutive_range": ("loops whose jump cost lies within the consecutive-frame range", FRACTION),
    "quadrants_covered": ("quadrants (of 4) the position table reaches", COUNT),
    "train_seconds": ("training time", "s"), "samples": ("training samples", COUNT),
    "n_train": ("samples the network was trained on", COUNT),
    "n_val": ("samples held out to validate the network", COUNT),
    "rmse_area_model": ("error of the network's predicted motion area on the held-out samples (RMSE)",
                        "motion area"),
    "rmse_area_persistence": ("the same error when the state is taken not to change (a baseline)", "motion area"),
    "rmse_area_linear": ("the same error of a least-squares linear model (a baseline)", "motion area"),
    "mode_acc_model": ("held-out samples whose rounded predicted mode is right", FRACTION),
    "mode_acc_persistence": ("the same when the mode is taken not to change (a baseline)", FRACTION),
    "mode_acc_linear": ("the same for a least-squares linear model (a baseline)", FRACTION),
    "loss_epoch20_over_final": ("training loss at epoch 20 over the final loss", "ratio"),
    "images": ("images in the database", COUNT), "modes": ("swimming modes present", COUNT),
    "orientation_coverage": ("of the 24 orientation bins x 3 modes, those with an image", FRACTION),
    "goals": ("goals set", COUNT), "goals_reached": ("goals reached (within a body length)", FRACTION),
    "trials": ("random chases run", COUNT), "trials_reached": ("random chases that reached their goal", FRACTION),
    "trials_frames_outside_legal": ("frames outside the legal area, over all chases", "frames"),
    "trials_frames_per_straight_max": (("worst chase: frames played over the frames a straight swim at mean speed "
                                        "would take"), "ratio"),
    "frames": ("frames played", "frames"), "frames_outside_legal": ("frames outside the legal area", "frames"),
    "video_share": ("frames played from video loops (the rest: neural-network mode)", FRACTION),
    "mode_switches": ("switches between video-loop and neural-network mode", COUNT),
    "seams": ("seams (jumps) played", COUNT),
    "gateways": ("gateways found", COUNT), "images_with_gateway": ("synthetic images with a gateway", FRACTION),
    "threshold": ("gateway distance threshold", DISTANCE),
    "video_nodes_kept": ("video frames in the transition graph", "frames"),
    "video_nodes_cut": ("video frames cut off (dead ends)", "frames"),
    "loops_cut": ("loops cut off (dead ends)", COUNT), "edges": ("edges of the transition graph", COUNT),
    "consecutive_p95": (("95th percentile of the change between consecutive source frames (the source video "
                         "playing on)"), "grey levels"),
    "ks_speed": (("two-sample KS statistic of per-frame speed, play list against the source's consecutive "
                  "frames (0 = same distribution)"), "KS statistic"),
    "ks_turn": ("two-sample KS statistic of per-frame |turn rate|, play list against the source's",
                "KS statistic"),
    "speed_median": ("median speed of the play list", "px/frame"),
    "turn_median": ("median |turn rate| of the play list", "deg/frame"),
    "source_speed_median": ("median speed of the source fish", "px/frame"),
    "source_turn_median": ("median |turn rate| of the source fish", "deg/frame"),
    "library_rows": ("fish images in the source library (every valid frame of every track used)", "rows"),
    "runs": ("runs of consecutive frames in the library (one fish each)", COUNT),
    "fish_in_library": ("tracks that contribute frames to the library", COUNT),
    "n_transitions": ("transitions kept: loops and jumps between runs", COUNT),
    "transitions_between_runs": ("transitions from one run (fish) of the library to another", COUNT),
    "rotation_abs_median": ("median turn a transition applies to what follows", "deg"),
    "seam_worst": ("largest change at a seam", "grey levels"),
    "seams_within_p95": ("seams no more visible than consecutive_p95", FRACTION),
    **{f"quadrant_{q}": (f"position-table entries in quadrant {q}", COUNT) for q in range(1, 5)},
}
METRIC_HELP = {k: meaning for k, (meaning, _) in METRICS.items()}


# ------------------------------------------------------------------ the run report
def _file_name(tid, name, kind) -> str:
    """``render.mp4``, ``distance_map_full.png``, ``posture_plot_area.png``: the task, then the output's
    name less its kind (the file's suffix says it), joined by underscores."""
    words = [w for w in name.split("_") if w != kind]
    return "_".join([tid, *words]) + f".{kind}"


def _copy_output(committed, tid, name, kind, out: Path) -> str:
    fname = _file_name(tid, name, kind)
    (out / fname).write_bytes(committed.bytes(name))
    return fname


def _header(record) -> list[str]:
    started = record.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started)) if started else "unknown"
    rows = [("run", record.get("run")), ("command", record.get("command", "")),
            ("flow", record.get("flow", "")), ("status", record.get("status", "")),
            ("started", when), ("seconds", _num(float(record.get("seconds") or 0.0)))]
    out = [f"<h1>fishflow run {_e(record['run'])}</h1>", _table(None, rows)]
    if record.get("error"):
        out.append(f"<p>The run failed:</p><pre>{_e(record['error'])}</pre>")
    return out


def _params_section(record) -> list[str]:
    params = record.get("params") or {}
    overrides = [str(o) for o in record.get("overrides") or []]
    changed = {o.partition("=")[0].strip() for o in overrides}
    rows = []
    for sec, values in params.items():
        items = values.items() if isinstance(values, dict) else [("", values)]
        for k, v in items:
            key = f"{sec}.{k}" if k else sec
            rows.append((key, json.dumps(v, default=str), "yes" if key in changed else ""))
    out = ["<h2 id=\"params\">Parameters</h2>"]
    files = record.get("params_files") or []
    if files:
        out.append("<p>from " + ", ".join(f"<code>{_e(f)}</code>" for f in files)
                   + (", overridden by " + ", ".join(f"<code>{_e(o)}</code>" for o in overrides)
                      if overrides else "") + "</p>")
    out.append(_table(("parameter", "value", "overridden"), rows) if rows
               else _missing("The run record holds no parameters."))
    return out


def build_report(store, record: dict, flow=None) -> Path:
    """Write the HTML report of one run into the store.

    Parameters
    ----------
    store : fishflow.store.Store
    record : dict
        A run record (``store/runs/<run>.json``): run, command, flow, params, overrides, started,
        seconds, status, tasks (each id, key, status, seconds, reason, metrics), optional dask_report.
    flow : fishflow.flow.Flow, optional
        The flow the run executed; it supplies the DAG's edges. Without it tasks are drawn unconnected.

    Returns
    -------
    pathlib.Path
        ``store/reports/<run>/index.html``; the DAG (``dag.svg``) and every image and video are files
        beside it, so the folder can be copied or served on its own.
    """
    with store.report_dir(record["run"]) as out:
        _run_page(store, record, flow, out)
    return store.report_page(record["run"])


def _run_page(store, record, flow, out: Path) -> None:
    tasks = {t["id"]: t for t in record.get("tasks", [])}
    committed = {}
    for t in tasks.values():
        obj = store.committed(t["id"], t["key"]) if t.get("key") else None
        if obj is not None:
            committed[t["id"]] = obj

    body = _header(record)
    _draw_dag(_dag_graph(record, flow), tasks, out / "dag.svg")
    body += ["<h2 id=\"dag\">Tasks</h2>",
             "<div class=\"dag\"><img src=\"dag.svg\" alt=\"the flow's DAG with each task's status\"></div>",
             _table(("task", "status", "seconds", "key", "why it ran"),
                    [(t["id"], t["status"], _num(float(t.get("seconds") or 0.0)), (t.get("key") or "")[:10],
                      t.get("reason") or "") for t in tasks.values()], numeric=(2,))]

    body.append("<h2 id=\"figures\">Figures</h2>")
    figures, media = [], []
    for tid, obj in committed.items():
        for name, kind in obj.meta.get("outputs", {}).items():
            if kind == "png":
                src = _copy_output(obj, tid, name, kind, out)
                figures.append(f"<figure><a href=\"{_e(src)}\" title=\"full size\"><img src=\"{_e(src)}\" "
                               f"alt=\"{_e(tid)}.{_e(name)}\"></a>"
                               f"<figcaption>{_e(_caption(flow, tid, name))} "
                               f"<span class=\"src\">{_e(tid)}.{_e(name)}</span></figcaption></figure>")
            elif kind in ("gif", "mp4"):
                src = _copy_output(obj, tid, name, kind, out)
                if kind == "gif":
                    tag = f"<img src=\"{_e(src)}\" alt=\"{_e(tid)}.{_e(name)}\">"
                else:  # H.264 with its index first: browsers play it as it loads
                    tag = (f"<video controls loop muted preload=\"metadata\" src=\"{_e(src)}\"></video><br>"
                           f"<a href=\"{_e(src)}\">{_e(src)}</a> (H.264)")
                media.append(f"<figure>{tag}<figcaption>{_e(_caption(flow, tid, name))} "
                             f"<span class=\"src\">{_e(tid)}.{_e(name)}</span></figcaption></figure>")
    body += figures or [_missing("No task of this run produced a figure.")]
    body += tank_section(record, flow, committed, out, _e)
    absent = [t for tid, t in tasks.items() if tid not in committed]
    for t in absent:
        expected = [c for k, c in CAPTIONS.items()
                    if k.partition(".")[0] in (t["id"], _run_name(flow, t["id"]))]
        body.append(_missing(f"Task '{t['id']}' has not run (status: {t['status']}); its outputs"
                             + (f", {', '.join(expected)}," if expected else "")
                             + " are missing from this report."))

    body.append("<h2 id=\"tables\">Tables</h2>")
    for ref, title in TABLES.items():
        want, _, name = ref.partition(".")
        tid = next((i for i in tasks if want in (i, _run_name(flow, i))), None)
        if tid is None:
            body.append(_missing(f"{title}: task '{want}' is not part of this run."))
        elif tid not in committed:
            body.append(_missing(f"{title}: task '{tid}' has not run (status: {tasks[tid]['status']})."))
        elif committed[tid].meta.get("outputs", {}).get(name) != "table":
            body.append(_missing(f"{title}: task '{tid}' stored no table '{name}'."))
        else:
            tab = committed[tid].table(name)
            cols = list(tab)
            n = len(tab[cols[0]]) if cols else 0
            shown = min(n, PREVIEW_ROWS)
            body.append(f"<h3>{_e(title)} <span class=\"src\">{_e(tid)}.{_e(name)}</span></h3>"
                        f"<p>{_e(TABLE_HELP.get(ref, ''))} First {shown} of {n} rows.</p>")
            numeric = {i for i, c in enumerate(cols) if np.asarray(tab[c]).dtype.kind in "iuf"}
            body.append(_table(cols, [[tab[c][r] for c in cols] for r in range(shown)], numeric))

    body.append("<h2 id=\"animation\">Animation</h2>")
    body += media or [_missing("No task of this run rendered an animation (gif or mp4 output).")]

    body.append("<h2 id=\"metrics\">Metrics</h2>")
    rows = [(tid, m, v, *METRICS.get(m, ("", ""))) for tid, t in tasks.items()
            for m, v in (t.get("metrics") or {}).items()]
    body.append(_table(("task", "metric", "value", "meaning", "unit"), rows, numeric=(2,)) if rows
                else _missing("No task of this run reported metrics."))

    body += _params_section(record)

    body.append("<h2 id=\"dask\">Dask performance report</h2>")
    dask = record.get("dask_report")
    rel = _stored_file(store, dask, "runs") if dask else None
    if rel:
        # runs/ and reports/<name>/ sit side by side in every store, local or remote
        body.append(f"<p><a href=\"../../{_e(rel)}\">{_e(rel[5:])}</a> (task stream, worker profile "
                    "and bandwidth of this run)</p>")
    elif dask:
        body.append(_missing(f"The run wrote a dask performance report, {str(dask).rsplit('/', 1)[-1]}, but it is "
                             "not in this store's runs/ folder."))
    else:
        body.append(_missing("No dask performance report: it is written only when the run uses a "
                             "dask distributed scheduler."))

    (out / "index.html").write_text(_page(f"fishflow run {record['run']}", body), encoding="utf-8")


def _stored_file(store, location, sub: str) -> str | None:
    """``<sub>/<name>`` when ``location`` is that file of ``store`` and it exists; else None."""
    # by name only: a record holds the file's name under <sub>/ (older ones its full path), so a store that
    # was copied or moved still finds it; the name holds the run id, so it is this run's
    rel = f"{sub}/{str(location).replace(os.sep, '/').rsplit('/', 1)[-1]}"
    return rel if store.has_file(rel) else None


# ------------------------------------------------------------------ the sweep report
def _as_float(v) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return math.nan
    return float(v)


def _plot_metric(rows, axes, metric, path: Path) -> None:
    """One panel per swept parameter; with several axes, one line per setting of the others."""
    fig = Figure(figsize=(4.2 * len(axes), 3.2), layout="constrained")
    for k, axis in enumerate(axes):
        ax = fig.add_subplot(1, len(axes), k + 1)
        values = [r.get(axis) for r in rows]
        numeric = all(not math.isnan(_as_float(v)) for v in values)
        cats = list(dict.fromkeys(json.dumps(v, default=str) for v in values))
        xs = [_as_float(v) if numeric else cats.index(json.dumps(v, default=str)) for v in values]
        others = [a for a in axes if a != axis]
        groups: dict[str, list[int]] = {}
        for i, r in enumerate(rows):
            label = ", ".join(f"{a}={json.dumps(r.get(a), default=str)}" for a in others)
            groups.setdefault(label, []).append(i)
        for label, idx in groups.items():
            idx = sorted(idx, key=lambda i: xs[i])
            ax.plot([xs[i] for i in idx], [_as_float(rows[i].get(metric)) for i in idx], "o-",
                    label=label or None)
        if not numeric:
            ax.set_xticks(range(len(cats)), cats)
        ax.set_xlabel(axis)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        if others:
            ax.legend(fontsize=7)
    fig.savefig(path, format="png", dpi=100)


def build_sweep_report(store, sweep, flow=None) -> Path:
    """Write one HTML page comparing the points of a sweep.

    Parameters
    ----------
    store : fishflow.store.Store
    sweep : dict or str
        The sweep record ``{sweep, axes: [param keys], rows: [{param: value, ..., "task.metric": value}]}``
        or its id (read from ``store/sweeps/<id>.json``).
    flow : fishflow.flow.Flow, optional
        Orders the metrics by task order in the flow.

    Returns
    -------
    pathlib.Path
        ``store/reports/sweep-<id>/index.html`` with one PNG per metric (``metric-<i>.png``): the metric
        against each swept parameter; then the table of every point.
    """
    if isinstance(sweep, str):
        if not store.has_file(f"sweeps/{sweep}.json"):
            raise FishflowError(f"no sweep {sweep!r} in {store.url_root}/sweeps")
        sweep = json.loads(store.read_text(f"sweeps/{sweep}.json"))
    name = f"sweep-{sweep['sweep']}"
    with store.report_dir(name) as out:
        _sweep_page(store, sweep, flow, out)
    return store.report_page(name)


def _sweep_page(store, sweep, flow, out: Path) -> None:
    axes, rows = list(sweep["axes"]), list(sweep["rows"])
    metrics = list(dict.fromkeys(c for r in rows for c in r if c not in axes))
    if flow is not None:
        order = list(flow.tasks)
        metrics.sort(key=lambda m: order.index(m.partition(".")[0]) if m.partition(".")[0] in order
                     else len(order))
    body = [f"<h1>fishflow sweep {_e(sweep['sweep'])}</h1>",
            f"<p>{len(rows)} points over " + ", ".join(f"<code>{_e(a)}</code>" for a in axes) + "</p>"]
    csv = f"sweeps/{sweep['sweep']}.csv"
    if store.has_file(csv):
        body.append(f"<p>table as CSV: <a href=\"../../{_e(csv)}\">{_e(csv[7:])}</a></p>")
    body.append("<h2 id=\"plots\">Metrics against the swept parameters</h2>")
    for i, m in enumerate(metrics):
        if all(math.isnan(_as_float(r.get(m))) for r in rows):
            body.append(_missing(f"{m}: no numeric values to plot."))
            continue
        _plot_metric(rows, axes, m, out / f"metric-{i}.png")
        body.append(f"<figure><img src=\"metric-{i}.png\" alt=\"{_e(m)}\">"
                    f"<figcaption>{_e(m)}</figcaption></figure>")
    if not metrics:
        body.append(_missing("The sweep's tasks reported no metrics."))
    body.append("<h2 id=\"table\">Points</h2>")
    cols = axes + metrics
    body.append(_table(cols, [[json.dumps(r[c], default=str) if isinstance(r.get(c), (list, dict))
                               else r.get(c, "") for c in cols] for r in rows],
                       numeric=set(range(len(axes), len(cols)))))
    (out / "index.html").write_text(_page(f"fishflow sweep {sweep['sweep']}", body), encoding="utf-8")
