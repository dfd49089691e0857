"""``fishflow export bundle --out DIR``: a finished run as files for game engines and web pages.

The directory holds

- ``manifest.json``: format, versions, the source (fps, size, body length, speed), the legal area, the
  files, and the ONNX check;
- ``atlas.json`` + ``atlas_<k>.png``: every graph node's sprite (:func:`fishflow.core.bundle.atlas_json`);
- ``graph.json``: the play graph, node-link (:func:`fishflow.core.bundle.graph_json`);
- ``policy.json``: cost-to-go and best next edge per (node, relative goal direction);
- ``motion_model.onnx``: the motion model;
- ``plate.png``: the clean tank;
- ``index.html`` + ``player.js``: a static web player (no server, no build step; opens from file://).
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core import bundle as bd
from ..core import graph as gr
from ..errors import FishflowError

__all__ = ["export_bundle", "source_motion_rates", "write_bundle"]

STATIC = Path(__file__).with_name("bundle_static")
NEED = ("background", "source", "sprites", "posture", "train_model", "synth_db", "graph")


def source_motion_rates(graph):
    """The source's median speed (px/frame) and 95th-percentile |turn| per frame (deg, at least 1) over
    the graph's play edges (as :class:`fishflow.core.planner.PlayIndex` measures them)."""
    play = [e for e in graph["links"] if e["kind"] == "play"]
    d = np.hypot([e["dx"] for e in play], [e["dy"] for e in play])
    speed = float(np.median(d)) if len(d) and np.median(d) > 0 else 1.0
    turn = np.abs([e["turn_deg"] for e in play])
    return speed, max(float(np.percentile(turn, 95)) if len(turn) else 0.0, 1.0)


def _versions():
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("fishflow", "numpy", "networkx", "onnx", "onnxruntime", "opencv-contrib-python-headless"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _inline(text):
    """JSON text that may stand inside an HTML ``<script>`` element."""
    return text.replace("</", "<\\/")


def write_bundle(out, *, G, motion, sprites, db_sprites, plate, weights, info, legal, body_length, start,
                 max_turn_deg, directions=16, plan_key=None, delta=None, log=print):
    """Write a bundle directory ``out`` (a new or emptied folder) from the pieces of a run.

    Parameters
    ----------
    G : networkx.DiGraph
        The run's play graph (``graph.graph``).
    motion : table
        ``posture.motion``; its rows sample the ONNX check.
    sprites, db_sprites : ndarray of shape (n, S, S, 4), uint8
        ``sprites.rgba`` (by library row) and ``synth_db.rgba`` (by image), BGRA.
    plate : ndarray of shape (H, W, 3), uint8
    weights : dict of ndarray
        ``train_model.weights``.
    info : dict
        ``source.info`` (fps, width, height, ...).
    legal : (x0, y0, x1, y1)
    body_length : float
    start : (str, float, float)
        Start node and position.
    max_turn_deg : float
        ``plan.max_turn_deg``: jumps turning the fish more are left out.
    directions : int
        Relative goal directions of the policy tables.
    delta : int, optional
        The motion model's interval, frames (``posture.delta``).
    plan_key : str, optional
        Cache key of the run's ``plan`` task, kept in the manifest.

    Returns
    -------
    dict
        The manifest.
    """
    from ..core.model import make_samples

    out = Path(out)
    graph = bd.graph_json(G, max_turn_deg=max_turn_deg, start=start)
    speed, turn_rate = source_motion_rates(graph)
    t0 = time.perf_counter()
    tables = bd.policy_tables(graph, speed=speed, turn_rate=turn_rate, directions=directions)
    log(f"policy tables: {len(graph['nodes'])} nodes x {directions} directions, {tables['iterations']} "
        f"iterations (residual {tables['residual']:.1e}) in {time.perf_counter() - t0:.1f} s")
    policy = bd.policy_json(graph, tables)

    names = [n["id"] for n in graph["nodes"]]
    imgs = [sprites[n["index"]] if n["kind"] == "video" else db_sprites[n["index"]] for n in graph["nodes"]]
    pages, places = bd.pack_atlas(imgs)
    page_files = [f"atlas_{k}.png" for k in range(len(pages))]
    extra = [{"kind": n["kind"], "heading_deg": n["heading_deg"], "mode": n["mode"], "dx": n["dx"], "dy": n["dy"]}
             for n in graph["nodes"]]
    atlas = bd.atlas_json(names, places, pages, page_files, extra, version=_versions()["fishflow"] or "0")

    model = bd.onnx_model(weights)
    X = make_samples(motion, delta=delta or 1)[0] if delta else np.zeros((0, 4), np.float32)
    rng = np.random.default_rng(0)
    lo, hi = (X.min(0), X.max(0)) if len(X) else (np.zeros(4), np.ones(4))
    X = np.concatenate([X, rng.uniform(lo, hi, (1000, X.shape[1] if len(X) else 4))]).astype(np.float32)
    diff = bd.onnx_check(model, weights, X)
    log(f"motion model as ONNX: max |onnxruntime - numpy| = {diff:.2e} over {len(X)} inputs")
    if not diff <= 1e-5:
        raise FishflowError(f"the ONNX motion model differs from the numpy one by {diff:.3g} (> 1e-5)")

    files = {"atlas": "atlas.json", "atlas_pages": page_files, "graph": "graph.json", "policy": "policy.json",
             "motion_model": "motion_model.onnx", "plate": "plate.png", "player": ["index.html", "player.js"]}
    x0, y0, x1, y1 = legal
    manifest = {
        "format": bd.FORMAT, "format_version": bd.FORMAT_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "plan_key": plan_key, "versions": _versions(),
        "source": {"name": str(info.get("source", "")), "fps": float(info["fps"]), "width": int(info["width"]),
                   "height": int(info["height"]), "body_length_px": round(float(body_length), 4),
                   "speed_px_per_frame": round(speed, 4), "turn_rate_deg_per_frame": round(turn_rate, 4),
                   "model_delta_frames": delta},
        "legal": [round(float(v), 4) for v in (x0, y0, x1, y1)],
        "start": graph["graph"]["start"],
        "conventions": "pixels: x right, y down, the centre of pixel (i, j) at (i, j); angles: degrees "
                       "counter-clockwise on screen, 0 = +x (atan2(-dy, dx)); a goal is reached within one "
                       "body length; the sprite of a node is drawn at the fish position turned "
                       "counter-clockwise by the fish's rotation (world heading minus the node's heading_deg)",
        "files": files,
        "counts": {"video_nodes": graph["graph"]["video_nodes"], "db_nodes": graph["graph"]["db_nodes"],
                   "links": len(graph["links"]), "refused_jumps": graph["graph"]["refused_jumps"],
                   "atlas_pages": len(pages)},
        "onnx": {"input": "x (n, 4) float32: motion_area, mode, displacement_px, turn_deg",
                 "output": "y (n, 2) float32: motion_area, mode after model_delta_frames",
                 "max_abs_diff_vs_numpy": diff, "checked_inputs": len(X)},
    }
    out.mkdir(parents=True, exist_ok=True)
    texts = {"manifest.json": json.dumps(manifest, indent=1), "atlas.json": bd.dumps(atlas),
             "graph.json": bd.dumps(graph), "policy.json": bd.dumps(policy)}
    for name, text in texts.items():
        (out / name).write_text(text)
    for f, page in zip(page_files, pages):
        (out / f).write_bytes(bd.png_bytes(page))
    (out / "plate.png").write_bytes(bd.png_bytes(plate))
    (out / "motion_model.onnx").write_bytes(model)
    shutil.copyfile(STATIC / "player.js", out / "player.js")
    # the data stand in the page too: a page opened from file:// may not fetch() files beside it
    html = (STATIC / "index.html").read_text()
    for tag, name in (("MANIFEST", "manifest.json"), ("ATLAS", "atlas.json"), ("GRAPH", "graph.json"),
                      ("POLICY", "policy.json")):
        html = html.replace(f"/*{tag}*/{{}}", _inline(texts[name] if name != "manifest.json"
                                                       else bd.dumps(manifest)), 1)
    (out / "index.html").write_text(html)
    return manifest


def export_bundle(store, flow, params, out, *, force=False, directions=16, keys=None):
    """Write the bundle of the run ``params`` describes (``fishflow export bundle --out DIR``); ``keys``
    (task id -> cache key, from a run record) names the stored outputs to read instead of planning them.

    The files are written to a new folder beside ``out`` and moved into place at the end, so ``out``
    never holds half a bundle. A folder ``out`` that holds anything is replaced whole with ``force``,
    and refused without.
    """
    from ..engine.run import plan as engine_plan
    from ..tasks.world import world_of
    from ..tasks.world import start_of
    from .world import committed_outputs

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FishflowError(f"--out {out}: is a file; a bundle is a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise FishflowError(f"--out {out} already exists: give --force to replace the folder, or a new name")
    if keys is None:
        keys = {t: i.key for t, i in engine_plan(flow, params, ["plan"]).items()}
    with store.reading([(t, keys[t]) for t in NEED], "export"):
        got = committed_outputs(store, keys, NEED)
        pp = params["plan"]
        motion, info = got["posture"].table("motion"), got["source"].json("info")
        length, _, _, legal, _ = world_of(pp, motion, info, params["segment"].roi)
        G = gr.from_arrays(got["graph"].arrays("graph"))
        db_table = got["synth_db"].table("table")
        node, xy = start_of(G, motion, legal, db_table)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
        try:
            manifest = write_bundle(
                tmp, G=G, motion=motion, sprites=np.asarray(got["sprites"].array("rgba")[...]),
                db_sprites=np.asarray(got["synth_db"].array("rgba")[...]),
                plate=np.asarray(got["background"].array("plate")[...]), weights=got["train_model"].arrays("weights"),
                info=info, legal=legal, body_length=length, start=(node, *xy), max_turn_deg=pp.max_turn_deg,
                directions=directions, delta=params["posture"].delta, plan_key=keys.get("plan"))
            os.chmod(tmp, 0o755)
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
                os.replace(out, old / out.name)
                os.replace(tmp, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, out)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            why = e.strerror or str(e) or type(e).__name__
            raise FishflowError(f"export of the bundle to {out} failed: {why}; nothing was written there") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"wrote {out}/ (bundle: {manifest['counts']['video_nodes']} video nodes, {manifest['counts']['db_nodes']} "
          f"database images, {manifest['counts']['links']} links, {manifest['counts']['atlas_pages']} atlas "
          f"page(s), {size / 1e6:.1f} MB); open {out / 'index.html'} in a browser")
    return 0
