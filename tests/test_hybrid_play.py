"""The hybrid play on a real pipeline world: the flow run through the CLI on a short synthetic clip,
checked against goals, legal area and frame budget recomputed here from the stored motion (not from
the planner's own figures)."""
import numpy as np
import pytest
from conftest import SHORT_FRAMES as FRAMES, committed, fishflow, run_record

from fishflow.core import goals as gl

# frames spent on all goals <= K * distance / median speed + C per goal; on any one goal, twice that: the
# fish swims at the source's paces and turns at its rates, so near a wall it may swing round the long way
BUDGET_K, BUDGET_C = 2.0, 25.0


@pytest.fixture(scope="module")
def store(short_flow):
    """Flow up to ``plan`` on a 600-frame synthetic clip, chasing 50 random goals: in the store of
    conftest.short_flow (the same clip through nn_play), whose upstream outputs it reuses."""
    store, _ = short_flow
    fishflow("run", "plan", "--scheduler", "sync", "-S", f"synthetic.frames={FRAMES}",
             "-S", "plan.random_goals=50", store=store, check=0, timeout=300)
    return store


def world(store):
    """Body length, median source speed per frame and legal area, from the stored motion."""
    motion = committed(store, "posture").table("motion")
    length, _, _ = gl.motion_limits(motion)
    v = np.asarray(motion["valid"], bool)
    step = np.hypot(np.diff(motion["x"]), np.diff(motion["y"]))[v[1:] & v[:-1]]
    legal = gl.legal_area(640, 480, margin=0.6 * length)
    return length, float(np.median(step)), legal


def per_goal(play, goals):
    """Per goal: distance from where its chase began, frames spent, closest approach while chasing it."""
    gi, x, y = np.asarray(play["goal"]), np.asarray(play["x"], float), np.asarray(play["y"], float)
    prev, out = np.array([x[0], y[0]]), []
    for g, goal in enumerate(goals):
        sel = np.flatnonzero(gi == g)
        assert len(sel), f"goal {g} never chased"
        out.append((float(np.hypot(*(goal - prev))), len(sel),
                    float(np.min(np.hypot(x[sel] - goal[0], y[sel] - goal[1])))))
        prev = np.array([x[sel[-1]], y[sel[-1]]])
    return np.array(out)


def check_play(play, goals, length, speed, legal):
    x0, y0, x1, y1 = legal
    x, y = np.asarray(play["x"]), np.asarray(play["y"])
    assert np.all((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
    pg = per_goal(play, goals)
    assert np.all(pg[:, 2] <= length * 1.001), f"goals not reached: {np.flatnonzero(pg[:, 2] > length)}"
    budget = BUDGET_K * pg[:, 0] / speed + BUDGET_C
    assert pg[:, 1].sum() <= budget.sum(), f"{pg[:, 1].sum():.0f} frames for a budget of {budget.sum():.0f}"
    assert np.all(pg[:, 1] <= 2 * budget), f"over budget: {np.flatnonzero(pg[:, 1] > 2 * budget)}"
    assert np.all(np.asarray(play["goal"])[-1:] == len(goals) - 1)  # stops at the last goal
    return pg, budget


def test_fifty_random_goals(store):
    m = run_record(store)["by_id"]["plan"]["metrics"]
    play = committed(store, "plan").table("play")
    length, speed, legal = world(store)
    goals = gl.make_goals(legal, random_goals=50, seed=0)
    np.testing.assert_allclose(np.column_stack([play["goal_x"], play["goal_y"]])[np.asarray(play["goal"]) >= 0],
                               goals[np.asarray(play["goal"])[np.asarray(play["goal"]) >= 0]])
    pg, budget = check_play(play, goals, length, speed, legal)
    video = float(np.mean(np.asarray(play["mode"]) == "video"))
    print(f"50 random goals: {len(play['x'])} frames, video {video:.1%}, frames/budget max "
          f"{np.max(pg[:, 1] / budget):.2f}, switches {m['mode_switches']:.0f}")
    assert m["goals"] == 50 and m["goals_reached"] == 1.0 and m["frames_outside_legal"] == 0
    assert m["frames"] == len(play["x"])
    assert video >= 0.5 and m["video_share"] == pytest.approx(video)
    # both modes take part: video loops where they serve, the network where they do not
    assert 0 < m["mode_switches"] and np.any(np.asarray(play["mode"]) == "nn")


def test_scenario_abc_and_seams(store):
    fishflow("run", "render", "--scheduler", "sync", "-S", f"synthetic.frames={FRAMES}", store=store, check=0,
             timeout=300)
    rec = run_record(store)["by_id"]
    m, r = rec["plan"]["metrics"], rec["render"]["metrics"]
    play = committed(store, "plan").table("play")
    length, speed, legal = world(store)
    goals = gl.make_goals(legal)
    pg, budget = check_play(play, goals, length, speed, legal)
    print(f"A-B-C: frames {pg[:, 1].tolist()} (budgets {np.round(budget).tolist()}), video {m['video_share']:.1%}; "
          f"seam worst {r['seam_worst']:.4f} vs consecutive p95 {r['consecutive_p95']:.4f}")
    assert m["goals"] == 3 and m["goals_reached"] == 1.0 and m["frames_outside_legal"] == 0
    assert m["seams"] > 0 and r["seams_within_p95"] == 1.0 and r["seam_worst"] <= r["consecutive_p95"]
