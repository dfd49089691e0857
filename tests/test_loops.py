import numpy as np
import pytest

from fishflow.core import distance as d
from fishflow.core import dynfilter as dyn
from fishflow.core import tileplan as tp
from fishflow.core.loops import find_loops, future_costs, loop_motion, position_table


def periodic(n, period, f=30, noise=0.05, seed=0):
    """Features of a clip that repeats every ``period`` frames, plus noise."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(period, f))
    return (base[np.arange(n) % period] + noise * rng.normal(size=(n, f))).astype(np.float32)


@pytest.mark.parametrize("period, seed", [(17, 0), (23, 1), (40, 2)])
def test_find_loops_finds_the_period(period, seed):
    n = 6 * period
    Dp = dyn.filter_dynamics(tp.distance_matrix(periodic(n, period, seed=seed)), m=2)
    loops = find_loops(Dp, np.arange(n), min_length=5, threshold_factor=0.3)
    assert len(loops["id"]) > 0
    assert np.all(loops["length"] % period == 0)
    assert loops["length"].min() == period
    assert np.all(loops["end"] - loops["start"] + 1 == loops["length"])
    assert np.all(np.isfinite(loops["future_cost"])) and np.all(loops["future_cost"] >= loops["cost"] ** 2)


def test_threshold_is_relative_so_it_transfers_between_clips():
    n, period = 120, 20
    X = periodic(n, period)
    a = find_loops(dyn.filter_dynamics(tp.distance_matrix(X)), np.arange(n), min_length=5, threshold_factor=0.3)
    b = find_loops(dyn.filter_dynamics(tp.distance_matrix(7.0 * X)), np.arange(n), min_length=5, threshold_factor=0.3)
    assert len(a["id"]) > 0
    assert np.array_equal(a["start"], b["start"]) and np.array_equal(a["end"], b["end"])


def test_min_length_and_frame_numbers():
    n, period = 100, 20
    frames = np.arange(n) + 1000
    frames[50:] += 3  # three missing frames between rows 49 and 50
    contiguous = np.diff(frames) == 1
    Dp = dyn.filter_dynamics(tp.distance_matrix(periodic(n, period)), m=2, contiguous=contiguous)
    loops = find_loops(Dp, frames, min_length=30, threshold_factor=0.3, between_runs=False)
    assert len(loops["id"]) > 0 and np.all(loops["length"] >= 30)
    # no loop plays across the missing frames: start and end (and end + 1) in one run
    assert np.all((loops["end"] < 1049) | (loops["start"] >= 1053))
    assert set(np.unique(loops["length"])) <= {40}
    # with jumps between runs: the same loops, and jumps from one run into the other (length 0)
    every = find_loops(Dp, frames, min_length=30, threshold_factor=0.3)
    inside = every["length"] > 0
    assert np.array_equal(every["start"][inside], loops["start"]) and np.array_equal(every["end"][inside], loops["end"])
    assert (~inside).any()
    assert np.all((every["end"][~inside] < 1049) != (every["start"][~inside] < 1049))


def test_future_cost_hand_worked_and_dead_end():
    # rows 0..9 and 10..19 are two runs; jump 8 -> 2 makes a cycle, jump 5 -> 16 leads into
    # a run that plays into its end with no way out
    contiguous = np.ones(19, bool)
    contiguous[9] = False
    alpha = 0.9
    F = future_costs(np.array([8, 5]), np.array([2, 16]), np.array([1.0, 0.5]), contiguous, alpha=alpha, p=1.0)
    # m_8 = 1 + alpha * m_2 and m_2 = alpha^6 m_8 (play 2..8)  =>  F(8->2) = 1 / (1 - alpha^7)
    np.testing.assert_allclose(F[0], 1.0 / (1.0 - alpha ** 7), rtol=1e-9)
    assert np.isinf(F[1])


def gate_for(n, period, seed):
    """Orientation bins that follow the clip's phase (with some noise) and random-ish modes."""
    rng = np.random.default_rng(seed)
    phase = np.arange(n) % period
    bins = (phase * 24 // period + (rng.random(n) < 0.1)) % 24
    return d.Gate(bins, np.zeros(n, int), rng.uniform(0, 10, n), 6.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("m, size", [(2, 5), (0, 3), (1, 4)])
def test_gated_loops_are_the_full_loops_that_pass_the_gate(seed, m, size):
    n, period = 150, 25
    X = periodic(n, period, seed=seed)
    gate = gate_for(n, period, seed)
    frames = np.arange(n)
    filt = (lambda D: dyn.filter_dynamics(D, m=m)) if m else (lambda D: D)
    full = filt(tp.distance_matrix(X, tile=32))
    gated = filt(tp.distance_matrix(X, tile=32, gate=gate))
    typical = float(np.median(np.diagonal(full, -1)[np.isfinite(np.diagonal(full, -1))]))
    kw = dict(min_length=5, threshold_factor=0.3 if m else 0.6, neighbourhood=size, typical=typical)
    asked = []

    def fill(rows, cols):  # the ungated filtered cost of cells, from the features alone
        asked.extend(zip(rows.tolist(), cols.tolist()))
        return dyn.filtered_cells(X, rows, cols, m=m)

    lf, lg = find_loops(full, frames, **kw), find_loops(gated, frames, fill=fill, **kw)
    cell = lambda t: set(zip(t["end"] + 1, t["start"]))  # (row i + 1, column j) of D'
    window_passes = np.isfinite(gated)
    full_passing = {c for c in cell(lf) if window_passes[c]}
    assert len(full_passing) > 0
    assert cell(lg) == full_passing
    # only gated-out cells were computed, each once, and far fewer than the map's
    assert len(asked) == len(set(asked)) and all(np.isinf(gated[c]) for c in asked)
    assert 0 < len(asked) < 0.2 * n * n
    # the gated map holds the same distances where it is finite
    np.testing.assert_allclose(lg["cost"], full[lg["end"] + 1, lg["start"]], rtol=1e-4)  # float32, as tiles
    # without the fill, the gate's holes leave extra minima, each lost only to a gated-out neighbour
    bare = find_loops(gated, frames, **kw)
    assert full_passing <= cell(bare) and len(cell(bare) - full_passing) > 0
    lo, hi = size // 2, size - size // 2 - 1
    for r, j in cell(bare) - full_passing:
        win = (slice(max(r - lo, 0), r + hi + 1), slice(max(j - lo, 0), j + hi + 1))
        assert np.any((full[win] < full[r, j]) & ~window_passes[win])


def test_filtered_cells_equal_the_filtered_map():
    """Cells of filter_dynamics computed from the features alone: the same +inf cells (window off the
    clip or across missing frames) and the same values to float32 rounding, for m = 0..3."""
    X = periodic(90, 20, seed=3)
    contiguous = np.ones(89, bool)
    contiguous[40] = False
    D = tp.distance_matrix(X, tile=32)
    r, c = (a.ravel() for a in np.mgrid[0:90, 0:90])
    for m in range(4):
        want = dyn.filter_dynamics(D, m=m, contiguous=contiguous)
        if m == 0:
            assert np.array_equal(want, D)
        got = dyn.filtered_cells(X, r, c, m=m, contiguous=contiguous).reshape(90, 90)
        assert np.array_equal(np.isinf(got), np.isinf(want)), m
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5, atol=1e-5 * want[fin].max())


def test_loop_motion_hand_worked():
    x = np.array([0.0, 1, 2, 3, 4, 5])
    y = np.array([0.0, 0, -1, -2, -3, -4])
    heading = np.array([350.0, 0, 10, 20, 30, 40])
    loops = {"start": np.array([0, 2]), "end": np.array([2, 5])}
    dx, dy, turn = loop_motion(loops, x, y, heading)
    assert dx.tolist() == [2, 3] and dy.tolist() == [-1, -3]
    assert np.allclose(turn, [20.0, 30.0])


def test_position_table_hand_worked():
    # fish positions (x right, y down) at the loop endpoints 1, 3, 6, 8
    x = np.zeros(10)
    y = np.zeros(10)
    x[[1, 3, 6, 8]] = [0, 5, 2, 10]
    y[[1, 3, 6, 8]] = [0, -5, 4, 1]
    loops = {"start": np.array([1, 3]), "end": np.array([6, 8])}
    t = position_table(loops, x, y, max_frames=10)
    rows = {(a, b): (q, dx, dy) for a, b, q, dx, dy in zip(t["from"], t["to"], t["quadrant"], t["dx"], t["dy"])}
    assert rows == {(1, 3): (1, 5, -5), (1, 6): (4, 2, 4), (1, 8): (4, 10, 1),
                    (3, 6): (3, -3, 9), (3, 8): (4, 5, 6), (6, 8): (1, 8, -3)}
    valid = np.ones(10, bool)
    valid[7] = False  # frame 7 cannot be played: nothing reaches 8 from before it
    t = position_table(loops, x, y, valid=valid, max_frames=10)
    assert set(zip(t["from"], t["to"])) == {(1, 3), (1, 6), (3, 6)}
    t = position_table(loops, x, y, max_frames=3)
    assert set(zip(t["from"], t["to"])) == {(1, 3), (3, 6), (6, 8)}
    # by default each endpoint and the next one: the table grows with the endpoints, not their square
    t = position_table(loops, x, y, valid=valid)
    assert set(zip(t["from"], t["to"])) == {(1, 3), (3, 6)}


def test_position_table_in_the_fish_frame():
    # the fish faces up (90 deg) at frame 0 and swims 5 px up by frame 4: straight ahead in its own frame
    x, y = np.zeros(5), np.array([0.0, -1, -2, -3, -5])
    heading = np.full(5, 90.0)
    t = position_table({"start": np.array([0]), "end": np.array([4])}, x, y, heading=heading)
    np.testing.assert_allclose([t["dx_fish"][0], t["dy_fish"][0]], [5.0, 0.0], atol=1e-9)
    assert t["quadrant"][0] == 2 and t["quadrant_fish"][0] == 1  # up on screen; ahead of the fish
