"""The motion model, synthetic database and NN play as the flow produces them (short synthetic clip)."""
import numpy as np
import pytest

from conftest import SHORT_FRAMES as FRAMES
from fishflow.core import goals as gl
from fishflow.core import model, nnplay
from fishflow.core.geometry import N_BINS
from fishflow.core.realism import realism
from fishflow.store import Store


@pytest.fixture(scope="module")
def run(short_flow):
    """The flow through nn_play on a 600-frame clip (conftest.short_flow): its run record, tasks by id, and
    the outputs that run committed or reused."""
    store, record = short_flow
    assert record["params"]["synthetic"]["frames"] == FRAMES
    tasks = {t["id"]: t for t in record["tasks"]}
    s = Store(store)
    return record, tasks, {k: s.committed(k, t["key"]) for k, t in tasks.items()}


def test_weights_reload_and_reproduce_the_recorded_metrics(run):
    record, tasks, objs = run
    w = objs["train_model"].arrays("weights")
    model.check_weights(w)
    motion = objs["posture"].table("motion")
    p = record["params"]["model"]
    delta = record["params"]["posture"]["delta"]
    X, Y, t = model.make_samples(motion, delta=delta)
    tr, va = model.split_blocks(t, val_fraction=p["val_fraction"], n_blocks=p["n_blocks"], seed=p["seed"],
                                gap=delta)
    pred = model.predict(w, X)
    assert pred.shape == (len(X), 2) and np.isfinite(pred).all()
    m = tasks["train_model"]["metrics"]
    assert m["samples"] == len(X) and m["n_val"] == len(va) and m["n_train"] == len(tr)
    # The reloaded network gives the recorded validation error (float32 weights round trip exactly).
    rmse = np.sqrt(np.mean((pred[va, 0] - Y[va, 0]) ** 2))
    assert rmse == pytest.approx(m["rmse_area_model"], rel=1e-9)
    assert m["rmse_area_model"] < m["rmse_area_persistence"]
    lt = w["loss_train"]
    assert len(lt) == p["epochs"] and lt[-1] < lt[0]
    assert lt[19] / lt[-1] < 1.5  # flat after about 20 epochs (the paper's Fig. 10)
    assert m["loss_epoch20_over_final"] == pytest.approx(lt[19] / lt[-1])


def test_database_covers_every_orientation_of_every_mode_seen(run):
    _, tasks, objs = run
    motion = objs["posture"].table("motion")
    seen = set(np.unique(motion["mode"][np.asarray(motion["valid"], bool)]).tolist())
    db = objs["synth_db"].table("table")
    assert set(np.unique(db["mode"]).tolist()) == seen
    for m in seen:
        bins = set(np.asarray(db["orientation_bin"])[db["mode"] == m].tolist())
        assert bins == set(range(N_BINS)), (m, sorted(set(range(N_BINS)) - bins))
    assert tasks["synth_db"]["metrics"]["orientation_coverage"] == 1.0
    assert objs["synth_db"].array("rgba").shape[0] == len(db["image"])


def test_nn_play_reaches_random_goals_with_the_pipeline_model(run):
    record, tasks, objs = run
    motion = objs["posture"].table("motion")
    info = objs["source"].load("info")
    pp, delta = record["params"]["plan"], record["params"]["posture"]["delta"]
    factor = record["params"]["nn_play"]["budget_factor"]
    length, _, _ = gl.motion_limits(motion)
    legal = gl.legal_area(info["width"], info["height"], legal=pp["legal"], margin=pp["legal_margin"] * length)
    w, db = objs["train_model"].arrays("weights"), objs["synth_db"].table("table")
    for seed in (0, 1):
        starts, goals = nnplay.random_trials(motion, legal, 20, seed=seed)
        trials = nnplay.goal_trials(w, db, starts, goals, motion=motion, legal=legal,
                                    body_length=length, delta=delta, seed=seed, budget_factor=factor)
        assert trials["reached"].all(), trials["final_distance"][~trials["reached"]]
        assert (trials["final_distance"] <= length).all()
        assert (trials["frames"] <= trials["budget"]).all()
        assert (trials["outside"] == 0).all()
        # Not merely inside the budget: about as many frames as the straight distance takes.
        far = trials["distance"] > 3 * length
        assert far.any() and (trials["frames_per_straight"][far] < 2.0).all()
    m = tasks["nn_play"]["metrics"]
    assert m["trials"] == 20 and m["trials_reached"] == 1.0 and m["trials_frames_outside_legal"] == 0
    play = objs["nn_play"].table("play")
    x0, y0, x1, y1 = legal
    assert ((play["x"] >= x0) & (play["x"] < x1) & (play["y"] >= y0) & (play["y"] < y1)).all()
    assert m["goals_reached"] == 1.0 and m["frames_outside_legal"] == 0
    # the realism metrics are those of the stored play list against the stored source
    r = realism(play, motion)
    for k in ("ks_speed", "ks_turn", "turn_median", "source_turn_median"):
        assert m[k] == pytest.approx(r[k]), k
    assert np.isin(play["image"], db["image"]).all()
