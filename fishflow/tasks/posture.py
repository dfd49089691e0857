"""Task ``posture``: backbone, motion area, head orientation, swimming mode and controls (section 2)."""
from __future__ import annotations

import cv2
import numpy as np

from ..core import backbone, plots, posture
from ..core.geometry import angle_diff
from ..engine.registry import task
from ..store import read_block
from .chunks import row_columns, source_chunks


_BOX_COLUMNS = ("source_frame", "label", "x0", "y0", "x1", "y1")


def _backbone_chunk(start, stop, labels_loc, frames_loc, rows, cols, method):
    """Backbones of the library rows in video frames ``start:stop`` (each fish's box turned grey, not the
    whole frame)."""
    res = backbone.crop_backbones(read_block(labels_loc, start, stop), cols["x0"], cols["y0"], cols["x1"],
                                 cols["y1"], np.ones(len(rows), bool), bgr=read_block(frames_loc, start, stop),
                                 method=method, label=cols["label"], index=cols["source_frame"] - start)
    return rows, res


def _library_backbones(parts, n, n_points=16):
    """The chunk tasks' backbones as arrays over all ``n`` library rows (rows not measured: "empty")."""
    out = dict(points=np.full((n, n_points, 2), np.nan), thickness=np.full((n, 2), np.nan),
               darkness=np.full((n, 2), np.nan), length=np.full(n, np.nan), ok=np.zeros(n, bool),
               reason=np.full(n, backbone.REASONS.index("empty"), np.int64))
    for rows, res in parts:
        for k, v in out.items():
            v[rows] = res[k]
    return out


def _contact_sheet(frames_loc, labels_loc, motion, fish, backbone, ctrl, picks, cell=160):
    tiles = []
    for f in picks:
        sf = int(fish["source_frame"][f])
        img = read_block(frames_loc, sf, sf + 1)[0].copy()
        m = read_block(labels_loc, sf, sf + 1)[0] == fish["label"][f]
        cx, cy = motion["x"][f], motion["y"][f]
        L = max(20.0, float(np.nan_to_num(motion["length"][f], nan=40.0)))
        half = int(0.75 * L) + 4
        x0, y0 = int(cx) - half, int(cy) - half
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 200, 255), 1)
        bb = backbone[f]
        if np.isfinite(bb).all():
            cv2.polylines(img, [np.round(bb * 8).astype(np.int32)], False, (255, 80, 0), 1, cv2.LINE_AA, 3)
            spline = posture.bspline(ctrl[f].astype(float), n=64)
            cv2.polylines(img, [np.round(spline * 8).astype(np.int32)], False, (0, 0, 230), 1, cv2.LINE_AA, 3)
            for k, (px, py) in enumerate(ctrl[f]):
                cv2.circle(img, (int(round(px * 8)), int(round(py * 8))), 2 * 8, (0, 160, 0) if k else (0, 0, 255),
                           -1, cv2.LINE_AA, 3)
        pad = cv2.copyMakeBorder(img, half, half, half, half, cv2.BORDER_CONSTANT, value=(40, 40, 40))
        crop = pad[y0 + half:y0 + 3 * half, x0 + half:x0 + 3 * half]
        crop = cv2.resize(crop, (cell, cell), interpolation=cv2.INTER_NEAREST)
        label = f"{f} a={motion['motion_area'][f]:+.3f}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(crop, (0, 0), (tw + 6, th + 8), (40, 40, 40), -1)  # legible on a light tank
        cv2.putText(crop, label, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(crop)
    while len(tiles) % 4:
        tiles.append(np.full_like(tiles[0], 40))
    rows = [np.hstack(tiles[i:i + 4]) for i in range(0, len(tiles), 4)]
    return cv2.imencode(".png", np.vstack([*rows, _contact_key(rows[0].shape[1])]))[1].tobytes()


def _contact_key(width):
    """The strip under the contact sheet that says what its colours and labels are."""
    key = np.full((58, width, 3), 255, np.uint8)
    x = 6
    for colour, name in (((0, 200, 255), "blob outline"), ((255, 80, 0), "skeleton"), ((0, 0, 230), "B-spline"),
                         ((0, 160, 0), "control points"), ((0, 0, 255), "head")):
        cv2.circle(key, (x + 6, 14), 5, colour, -1, cv2.LINE_AA)
        cv2.putText(key, name, (x + 15, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
        x += 22 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
    cv2.putText(key, "label: library row, a = its signed motion area (Fig. 4a)", (6, 45), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (30, 30, 30), 1, cv2.LINE_AA)
    return key


def truth_metrics(motion, truth, *, stable=3) -> dict:
    """Accuracy of the motion table against the synthetic source's ground truth."""
    v = np.asarray(motion["valid"], bool)
    if not v.any():
        return {}
    err = np.abs(angle_diff(motion["heading_deg"][v], truth["heading_deg"][v]))
    hx, hy, tx, ty = (np.asarray(motion[k])[v] for k in ("head_x", "head_y", "tail_x", "tail_y"))
    d_head = np.hypot(hx - truth["head_x"][v], hy - truth["head_y"][v])
    d_swap = np.hypot(hx - truth["tail_x"][v], hy - truth["tail_y"][v])
    tm = np.asarray(truth["mode"])
    ok = np.ones(len(tm), bool)
    for k in range(1, stable + 1):
        ok[k:] &= tm[k:] == tm[:-k]
        ok[:-k] &= tm[:-k] == tm[k:]
    ok[:stable] = ok[-stable:] = False
    sel = ok & v
    from scipy.stats import spearmanr  # here, not at import: workers need not load scipy.stats

    rho = spearmanr(motion["motion_area"][v], truth["bend"][v]).statistic
    cerr = np.hypot(motion["x"][v] - truth["x"][v], motion["y"][v] - truth["y"][v])
    return {"heading_err_median": float(np.median(err)), "heading_err_p95": float(np.percentile(err, 95)),
            "head_tail_swaps": float(np.mean(d_swap < d_head)),
            "mode_agreement": float(np.mean(motion["mode"][sel] == tm[sel])) if sel.any() else float("nan"),
            "area_bend_spearman": float(rho), "centroid_err_median": float(np.median(cerr))}


@task("posture", inputs=("labels", "fish", "frames", "truth"),
      outputs={"motion": "table", "backbone": "array", "ctrl": "array", "plot_area": "png",
               "plot_mode": "png", "contact": "png"},
      sections=("posture",))
def posture_task(ctx):
    """Per-row backbone (two-pass pruning), motion area, heading, orientation bin, mode and controls."""
    p = ctx.params["posture"]
    fish = ctx.input("fish")
    n = len(fish["frame"])
    frames = ctx.input("frames")
    labels_loc, frames_loc = ctx.input_location("labels"), ctx.input_location("frames")
    parts = ctx.compute([ctx.delayed(_backbone_chunk, s, e, labels_loc, frames_loc, rows,
                                     row_columns(fish, rows, _BOX_COLUMNS),
                                     p.method)
                         for s, e, rows in source_chunks(fish, frames.shape[0], frames.chunks[0])])
    bb = _library_backbones(parts, n)
    valid = np.asarray(fish["valid"], bool) & bb["ok"]
    centroid, run, frame = np.stack([fish["x"], fish["y"]], 1), np.asarray(fish["run"]), np.asarray(fish["frame"])
    kw = dict(delta=p.delta, threshold_deg=p.threshold_deg, centred=p.centred, fps_motion_px=p.fps_motion_px,
              max_jump_deg=p.max_jump_deg)
    # blocks of whole runs measured side by side (a run's measures never reach into another run)
    res = posture.join_library(ctx.compute([
        ctx.delayed(posture.measure_library, bb["points"][a:b], bb["thickness"][a:b], centroid[a:b], valid[a:b],
                    run[a:b], darkness=bb["darkness"][a:b], frame=frame[a:b], part="measure", **kw)
        for a, b in posture.run_blocks(run, 2 * ctx.runner.parallelism) or [(0, n)]], progress=False))
    motion = res["motion"]
    for k in ("track", "source_frame", "run"):
        motion[k] = np.asarray(fish[k])
    ctx.out.write_table("motion", motion)
    ctx.out.write_array("backbone", res["backbone"])
    ctx.out.write_array("ctrl", res["ctrl"])
    frames = np.asarray(motion["frame"])
    ctx.out.write_bytes("plot_area", plots.series_png(frames, motion["motion_area"], title="Motion area (Fig. 4a)",
                                                      ylabel="motion area / length²"))
    ctx.out.write_bytes("plot_mode", plots.series_png(frames, motion["mode"], title="Swimming mode (Fig. 4b)",
                                                      ylabel="swimming mode", step=True, yticks=[-1, 0, 1],
                                                      yticklabels=["turning right", "straight", "turning left"]))
    good = np.flatnonzero(motion["valid"])
    picks = good[np.linspace(0, len(good) - 1, min(p.contact_frames, len(good))).astype(int)] if len(good) else []
    sheet = cv2.imencode(".png", np.full((16, 16, 3), 40, np.uint8))[1].tobytes()
    if len(picks):
        sheet, = ctx.compute([ctx.delayed(_contact_sheet, ctx.input_location("frames"), ctx.input_location("labels"),
                                          motion, row_columns(fish, slice(None), ("source_frame", "label")),
                                          res["backbone"], res["ctrl"], list(picks), part="contact")],
                             progress=False)
    ctx.out.write_bytes("contact", sheet)
    ctx.metric("valid_fraction", float(np.mean(motion["valid"])))
    ctx.metric("heading_jump_frames", int(np.sum(valid & ~np.asarray(motion["valid"], bool))))
    reasons = np.bincount(bb["reason"], minlength=len(backbone.REASONS))
    unmeasured = ", ".join(f"{backbone.REASONS[i]} {c}" for i, c in enumerate(reasons) if c and i)
    ctx.note(f"unmeasured frames: {unmeasured or 'none'}")
    truth = ctx.input("truth")
    if len(truth.get("heading_deg", ())) == frames.shape[0] and len(np.unique(fish["track"][valid])) >= 1:
        sf = np.clip(np.asarray(fish["source_frame"]), 0, None)
        for k, v in truth_metrics(motion, {k: np.asarray(v)[sf] for k, v in truth.items()}).items():
            ctx.metric(k, v)
