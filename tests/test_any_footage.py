"""Footage that used to break the video half: a fish at rest, a clip with no loops."""
import numpy as np
import pytest

from conftest import fishflow, run_record
from fishflow.core.loops import threshold_scale


def test_the_threshold_scale_is_taken_where_the_fish_moves():
    # half the steps at rest (near-identical frames), half swimming
    cons = np.concatenate([np.full(60, 0.001), np.linspace(0.8, 1.2, 40)])
    moving = np.arange(100) >= 60
    scale, how = threshold_scale(cons, moving, spread=10.0)
    assert scale == pytest.approx(1.0) and "where the fish moves" in how
    assert np.median(cons) < 0.01  # the median over every step would have made every threshold ~0
    # too few moving steps: the median over all, but never under the floor
    scale, how = threshold_scale(cons[:70], moving[:70], spread=10.0)
    assert scale == pytest.approx(0.5) and how.startswith("the floor")
    scale, how = threshold_scale(np.full(30, 2.0), np.zeros(30, bool), spread=10.0)
    assert scale == 2.0 and how.startswith("median over all")


@pytest.mark.slow
def test_a_fish_that_rests_half_the_time_plays(tmp_path):
    store = tmp_path / "store"
    r = fishflow("run", "plan", "-S", "synthetic.frames=500", "-S", "synthetic.rest_fraction=0.5", "-S",
                 "plan.random_goals=10", "--scheduler", "sync", store=store, check=0)
    assert "loop threshold scale" in r.stdout and "where the fish moves" in r.stdout
    m = {k: v["metrics"] for k, v in run_record(store)["by_id"].items()}
    assert m["loops"]["n_transitions"] > 0 and m["gateways"]["gateways"] > 0
    assert m["plan"]["goals_reached"] == 1.0 and m["plan"]["frames_outside_legal"] == 0
    assert m["plan"]["video_share"] > 0.5


@pytest.mark.slow
def test_a_clip_without_loops_plays_in_the_network_mode(tmp_path):
    store = tmp_path / "store"
    r = fishflow("run", "plan", "-S", "synthetic.frames=300", "-S", "loops.threshold_factor=0", "--scheduler",
                 "sync", store=store, check=0)
    assert "neural-network mode only" in r.stdout and "Traceback" not in r.stderr
    m = {k: v["metrics"] for k, v in run_record(store)["by_id"].items()}
    assert m["loops"]["n_transitions"] == 0 and m["graph"]["video_nodes_kept"] == 0
    assert m["plan"]["video_share"] == 0.0 and m["plan"]["goals_reached"] == 1.0
