"""Behaviour on real footage: ../shared/data/idtracker_test_A.avi (eight zebrafish that touch and cross)."""
import numpy as np

from fishflow.core.geometry import angle_diff, screen_angle

from conftest import committed, run_record


def test_flow_runs_end_to_end(real_store):
    rec = run_record(real_store)
    assert rec["status"] == "ok"
    assert {t["id"] for t in rec["tasks"] if t["status"] == "ran"} >= {"source", "segment", "posture", "loops",
                                                                       "train_model", "plan"}


def test_merged_and_wall_frames_are_flagged_invalid(real_store):
    fish = committed(real_store, "track").table("fish")
    blobs = committed(real_store, "segment").table("blobs")
    area = np.median(blobs["area"])
    valid, reason = np.asarray(fish["valid"], bool), np.asarray(fish["reason"])
    assert (reason[~valid] != 0).all() and (reason[valid] == 0).all()
    # Every chosen blob much larger than one fish is a merge, and is invalid.
    big = np.asarray(fish["area"]) > 1.6 * area
    assert not (big & valid).any()
    # Blobs touching the wall are never used.
    edge = {(f, l) for f, l, e in zip(blobs["frame"], blobs["label"], blobs["edge"]) if e}
    assert not any((f, l) in edge for f, l, v in zip(fish["frame"], fish["label"], valid) if v)
    # The clip has merges (README: ~14% of frames hold a merged pair): the tracker saw them.
    tracks = committed(real_store, "track").table("tracks")
    assert np.asarray(tracks["merged"], bool).any()


def test_tracks_and_the_chosen_fish(real_store):
    tracks = committed(real_store, "track").table("tracks")
    t = np.asarray(tracks["track"])
    lengths = np.bincount(t[t >= 0])
    print(f"tracks >= 100 frames: {(lengths >= 100).sum()}; longest {sorted(lengths)[-6:]}")
    assert (lengths >= 100).sum() >= 6
    m = committed(real_store, "posture").table("motion")
    v = np.asarray(m["valid"], bool)
    centre = np.stack([m["x"], m["y"]], 1)
    vel = np.full_like(centre, np.nan)
    vel[1:-1] = (centre[2:] - centre[:-2]) / 2
    moving = v & (np.hypot(*vel.T) > 1.5)
    err = np.abs(angle_diff(m["heading_deg"], screen_angle(vel[:, 0], vel[:, 1])))[moving]
    both = v[1:] & v[:-1]
    jump = np.abs(angle_diff(m["heading_deg"][1:], m["heading_deg"][:-1]))[both]
    print(f"chosen fish: {v.mean():.1%} valid; heading within 30 deg of motion on {(err <= 30).mean():.1%} of "
          f"{moving.sum()} moving frames; largest heading jump {jump.max():.1f} deg")
    assert v.mean() >= 0.8
    assert (err <= 30).mean() >= 0.95
    assert jump.max() <= 90


def test_loops_model_and_plan_on_real_footage(real_store):
    rec = run_record(real_store)["by_id"]
    loops = rec["loops"]["metrics"]
    print(f"real clip loops: {loops['n_loops']:.0f} from the gated map, {loops['loops_full']:.0f} on the full map, "
          f"{loops['loops_full_passing_gate']:.0f} of them passing the gate")
    assert loops["n_loops"] > 0 and loops["cost_in_consecutive_range"] == 1.0
    assert loops["gated_recall_of_full_passing"] == 1.0 and loops["gated_extra"] == 0
    m = rec["train_model"]["metrics"]
    print(f"real clip model: val RMSE area {m['rmse_area_model']:.4f} vs persistence "
          f"{m['rmse_area_persistence']:.4f}, linear {m['rmse_area_linear']:.4f}")
    plan = rec["plan"]["metrics"]
    print(f"real clip plan A-B-C: {plan['goals_reached']:.0%} reached in {plan['frames']:.0f} frames, video "
          f"share {plan['video_share']:.0%}")
    assert plan["goals_reached"] == 1.0 and plan["frames_outside_legal"] == 0
