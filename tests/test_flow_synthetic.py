"""The whole default flow on the built-in synthetic clip: what a user gets from README's first command."""
import csv

import cv2
import numpy as np

from conftest import committed, fishflow, run_record


def test_default_flow_accuracy_and_outputs(synthetic_store, tmp_path):
    rec = run_record(synthetic_store)
    assert rec["status"] == "ok" and rec.get("dask_report")
    m = rec["by_id"]
    tr, po = m["track"]["metrics"], m["posture"]["metrics"]
    assert tr["mask_iou_median"] >= 0.95 and tr["centroid_err_median"] <= 1.0
    assert po["heading_err_median"] <= 5 and po["heading_err_p95"] <= 15
    assert po["head_tail_swaps"] <= 0.01 and po["mode_agreement"] >= 0.9 and po["area_bend_spearman"] >= 0.8
    lo = m["loops"]["metrics"]
    print(f"loops on the 1200-frame default: {lo['n_loops']:.0f}; gated map saved "
          f"{m['distance_map']['metrics']['work_saved']:.0%} of the pair work")
    assert lo["n_loops"] >= 20 and lo["cost_in_consecutive_range"] == 1.0
    # the gated map's loops are exactly the full map's loops that pass the gate
    assert lo["gated_recall_of_full_passing"] == 1.0 and lo["gated_extra"] == 0
    assert lo["n_loops"] == lo["loops_full_passing_gate"]
    assert m["position_table"]["metrics"]["quadrants_covered"] == 4
    assert m["synth_db"]["metrics"]["orientation_coverage"] == 1.0
    assert m["plan"]["metrics"]["goals_reached"] == 1.0
    assert m["plan"]["metrics"]["frames_outside_legal"] == 0
    assert m["render"]["metrics"]["seams_within_p95"] == 1.0


def test_exports_have_the_documented_columns(synthetic_store, tmp_path):
    want = {
        "motion": ["frame", "valid", "x", "y", "head_x", "head_y", "tail_x", "tail_y", "heading_deg",
                   "orientation_bin", "motion_area", "mode", "displacement", "turn_deg"],
        "tracks": ["frame", "track", "x", "y"],
        "loops": ["start", "end", "cost", "dx", "dy", "turn_deg"],
        "position_table": ["from", "to", "quadrant", "dx", "dy"],
        "nn_play": ["frame", "image", "x", "y", "heading_deg", "mode", "motion_area"],
        "plan": ["frame", "node", "mode", "x", "y", "heading_deg", "goal"],
    }
    fishflow("run", "nn_play", store=synthetic_store, check=0)

    def export(name, out):  # in this process: a command's start (about 1.3 s) would be most of each export
        from fishflow.app import cli
        assert cli.main(["export", name, "--out", str(out), "--store", str(synthetic_store)]) == 0, name

    for name, cols in want.items():
        out = tmp_path / f"{name}.csv"
        export(name, out)
        with open(out) as fh:
            rows = list(csv.reader(fh))
        assert set(cols) <= set(rows[0]), (name, rows[0])
        assert len(rows) > 1
    video = tmp_path / "render.mp4"
    export("render.mp4", video)
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    assert n == len(committed(synthetic_store, "plan").table("play")["frame"])
    ok, frame = cap.read()
    assert ok and frame.shape == (480, 640, 3)
    w = tmp_path / "weights.npz"
    export("train_model.weights", w)
    with np.load(w, allow_pickle=False) as z:
        assert z["W1"].shape == (20, 4)
    arr = tmp_path / "plate.npy"
    export("background", arr)
    assert np.load(arr).shape == (480, 640, 3)
    # the distance map is stored as its tiles on or above the diagonal; export gives the whole map
    dm = tmp_path / "full.npy"
    export("distance_map.full", dm)
    D = np.load(dm)
    n = len(committed(synthetic_store, "features").load("frames")[...])
    assert D.shape == (n, n) and np.array_equal(D, D.T) and np.all(np.diag(D) == 0) and np.isfinite(D).all()
    for name, wrong, says in (("distance_map.full", "d.csv", "is a symmetric output; name the file with .npy"),
                              ("train_model.weights", "w.npy", "is an arrays output; name the file with .npz"),
                              ("motion", "m.mp4", "is a table output; name the file with .csv")):
        bad = fishflow("export", name, "--out", str(tmp_path / "bad" / wrong), store=synthetic_store, check=2)
        assert says in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert not (tmp_path / "bad").exists()


def test_second_run_is_all_cached(synthetic_store):
    r = fishflow("run", "render", store=synthetic_store, check=0)
    lines = [l.split() for l in r.stdout.splitlines() if len(l.split()) > 2 and l.split()[1] in ("ran", "cached")]
    assert lines and all(l[1] == "cached" for l in lines), r.stdout
    r = fishflow("report", store=synthetic_store, check=0)
    assert "report:" in r.stdout


def test_background_plate_is_the_median_of_the_samples_whether_frames_are_plain_or_compressed(tmp_path):
    """`background` reads its bands straight from plain chunk files, and compressed frames a chunk at a time:
    both give the median of the evenly sampled frames."""
    plates = []
    for compress in ("false", "true"):
        store = tmp_path / f"store_{compress}"
        fishflow("run", "background", "--scheduler", "threads", "-S", "synthetic.frames=90", "-S",
                 f"source.compress={compress}", "-S", "background.samples=12", store=store, check=0)
        frames = committed(store, "source").load("frames")
        idx = np.unique(np.linspace(0, frames.shape[0] - 1, 12).round().astype(int))
        want = np.median(frames[...][idx], axis=0).round().astype(np.uint8)
        plate = np.asarray(committed(store, "background").load("plate"))
        assert np.array_equal(plate, want), compress
        plates.append(plate)
    assert np.array_equal(*plates)
