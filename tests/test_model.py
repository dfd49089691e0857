import io

import cv2
import numpy as np
import pytest
import torch

from fishflow.core import model


def _table(**cols):
    n = len(next(iter(cols.values())))
    base = dict(frame=np.arange(n), valid=np.ones(n, bool), x=np.zeros(n), y=np.zeros(n),
                heading_deg=np.zeros(n), motion_area=np.zeros(n), mode=np.zeros(n, int))
    base.update({k: np.asarray(v) for k, v in cols.items()})
    return base


def test_make_samples_hand_worked():
    m = _table(x=[0, 1, 3, 4, 9, 9], y=[0, 0, 4, 0, 12, 0],
               heading_deg=[350, 0, 10, 20, 40, 40],
               motion_area=[1, 2, 3, np.nan, 5, 6], mode=[0, 1, 1, -1, 0, 0],
               valid=[True, True, True, True, True, False])
    X, Y, t = model.make_samples(m, delta=2)
    # t=0 -> 2: d = |(3, 4)| = 5, turn 350 -> 10 = +20; t=1 -> 3 has NaN area at 3;
    # t=2 -> 4: d = |(6, 8)| = 10, turn +30; t=3 has NaN area.
    np.testing.assert_array_equal(t, [0, 2])
    np.testing.assert_allclose(X, [[1, 0, 5, 20], [3, 1, 10, 30]])
    np.testing.assert_allclose(Y, [[3, 1], [5, 0]])
    assert X.dtype == np.float32 and Y.dtype == np.float32


def test_make_samples_skips_invalid_target_and_frame_gaps():
    m = _table(frame=[0, 1, 2, 4], motion_area=[1, 2, 3, 4], valid=[True, True, False, True])
    X, Y, t = model.make_samples(m, delta=1)
    np.testing.assert_array_equal(t, [0])  # 1 -> 2 invalid target, 2 -> 4 not one frame apart


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("n,n_blocks", [(1000, 5), (237, 3)])
def test_split_blocks_contiguous(seed, n, n_blocks):
    t = np.random.default_rng(seed).permutation(n) + 100  # any order in, time blocks out
    tr, va = model.split_blocks(t, val_fraction=0.2, n_blocks=n_blocks, seed=seed)
    assert len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == n
    assert abs(len(va) / n - 0.2) < 0.02
    times = np.sort(t[va])
    runs = 1 + np.count_nonzero(np.diff(times) > 1)
    assert runs <= n_blocks  # adjacent blocks may merge
    assert np.diff(times).max() > 1 or runs == 1
    again = model.split_blocks(t, val_fraction=0.2, n_blocks=n_blocks, seed=seed)
    np.testing.assert_array_equal(va, again[1])


def test_split_blocks_gap_drops_neighbours():
    t = np.arange(500)
    tr, va = model.split_blocks(t, n_blocks=2, seed=3, gap=4)
    dist = np.abs(t[tr][:, None] - t[va][None, :]).min(axis=1)
    assert dist.min() == 5
    tr0, va0 = model.split_blocks(t, n_blocks=2, seed=3)
    np.testing.assert_array_equal(va, va0)
    dropped = np.setdiff1d(tr0, tr)
    assert np.isin(tr, tr0).all() and len(dropped) > 0
    assert (np.abs(t[dropped][:, None] - t[va][None, :]).min(axis=1) <= 4).all()


def _linear_data(n=600, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 4)) * [30, 1, 5, 20] + [100, 0, 10, 0]
    A = np.array([[0.8, 3.0, 1.5, 0.4], [0.0, 0.5, 0.0, 0.02]])
    return X.astype(np.float32), (X @ A.T + [10, 0]).astype(np.float32)


def test_learns_linear_relation():
    X, Y = _linear_data()
    tr, va = model.split_blocks(np.arange(len(X)), seed=0)
    w = model.train(X, Y, train_idx=tr, val_idx=va)  # the paper's 4-20-2, lr = momentum = 0.5
    err = model.predict(w, X[va]) - Y[va]
    rel = np.sqrt((err ** 2).mean(axis=0)) / Y[tr].std(axis=0)
    assert (rel < 0.05).all(), rel
    assert w["loss_val"][-1] < 0.005  # normalised MSE: R^2 > 0.995
    m = model.evaluate(w, X, Y, va, tr)
    assert m["rmse_area_linear"] < 1e-3 < m["rmse_area_model"] < 0.1 * m["rmse_area_persistence"]


def test_beats_both_baselines_on_a_nonlinear_relation():
    # The next motion area grows with the size of the turn whatever its sign (a V that no
    # straight line fits); persistence ignores the turn altogether.
    rng = np.random.default_rng(1)
    n = 800
    turn = rng.uniform(-40, 40, n)
    X = np.column_stack([rng.normal(0, 0.02, n), rng.integers(-1, 2, n), rng.uniform(5, 30, n), turn])
    Y = np.column_stack([0.5 * X[:, 0] + 0.002 * np.abs(turn) + rng.normal(0, 0.002, n), np.sign(turn)])
    tr, va = model.split_blocks(np.arange(n), seed=0)
    w = model.train(X, Y, epochs=60, train_idx=tr, val_idx=va)
    m = model.evaluate(w, X, Y, va, tr)
    assert m["rmse_area_model"] < 0.5 * m["rmse_area_linear"] < 0.5 * m["rmse_area_persistence"], m
    assert m["mode_acc_model"] > 0.8 > m["mode_acc_linear"] > m["mode_acc_persistence"], m


@pytest.mark.parametrize("seed", [0, 1])
def test_annealing_settles_the_last_epochs(seed):
    X, Y = _linear_data(400, seed)
    Y = Y + np.random.default_rng(seed).normal(0, 1.0, Y.shape) * Y.std(axis=0)  # R^2 ~ 0.5
    tr, va = model.split_blocks(np.arange(400), seed=seed)
    runs = {a: model.train(X, Y, epochs=40, seed=seed, anneal=a, train_idx=tr, val_idx=va)
            for a in (True, False)}
    spread = {a: np.ptp(w["loss_train"][-10:]) for a, w in runs.items()}
    assert spread[True] < 0.5 * spread[False], spread
    np.testing.assert_array_equal(runs[True]["loss_train"][0], runs[False]["loss_train"][0])


def test_weights_shapes_and_repeatable():
    X, Y = _linear_data(200)
    tr, va = model.split_blocks(np.arange(200), seed=0)
    a = model.train(X, Y, hidden=7, epochs=5, seed=3, train_idx=tr, val_idx=va)
    b = model.train(X, Y, hidden=7, epochs=5, seed=3, train_idx=tr, val_idx=va)
    c = model.train(X, Y, hidden=7, epochs=5, seed=4, train_idx=tr, val_idx=va)
    shapes = {k: v.shape for k, v in a.items()}
    assert shapes == {"W1": (7, 4), "b1": (7,), "W2": (2, 7), "b2": (2,), "in_mean": (4,),
                      "in_std": (4,), "out_mean": (2,), "out_std": (2,), "loss_train": (5,),
                      "loss_val": (5,)}
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["W1"], c["W1"])
    model.check_weights(a)


def test_backprop_matches_autograd():
    g = torch.Generator().manual_seed(0)
    params = [torch.randn(s, generator=g) for s in [(5, 4), (5,), (2, 5), (2,)]]
    x, y = torch.randn(9, 4, generator=g), torch.randn(9, 2, generator=g)
    ours = model._backprop(params, x, y)
    leaves = [p.clone().requires_grad_() for p in params]
    loss = ((torch.sigmoid(x @ leaves[0].T + leaves[1]) @ leaves[2].T + leaves[3] - y) ** 2).mean()
    loss.backward()
    for o, leaf in zip(ours, leaves):
        torch.testing.assert_close(o, leaf.grad)


def test_predict_hand_worked():
    w = {"W1": np.zeros((1, 1)), "b1": np.zeros(1), "W2": np.array([[2.0]]), "b2": np.array([1.0]),
         "in_mean": np.zeros(1), "in_std": np.ones(1), "out_mean": np.array([10.0]),
         "out_std": np.array([3.0])}
    # h = sigmoid(0) = 0.5; y_norm = 2 * 0.5 + 1 = 2; y = 2 * 3 + 10 = 16
    np.testing.assert_allclose(model.predict(w, np.array([[5.0], [-5.0]])), [[16.0], [16.0]])
    assert model.predict(w, np.array([1.0])).shape == (1,)


def test_savez_round_trip_identical_predictions():
    X, Y = _linear_data(200)
    tr, va = model.split_blocks(np.arange(200), seed=0)
    w = model.train(X, Y, hidden=6, epochs=3, train_idx=tr, val_idx=va)
    buf = io.BytesIO()
    np.savez(buf, **w)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        back = {k: z[k] for k in z.files}
    model.check_weights(back)
    np.testing.assert_array_equal(model.predict(back, X), model.predict(w, X))


@pytest.fixture(scope="module")
def weights():
    X, Y = _linear_data(100)
    return model.train(X, Y, hidden=5, epochs=2, train_idx=np.arange(80),
                       val_idx=np.arange(80, 100))


@pytest.mark.parametrize("corrupt,match", [
    (lambda w: w.pop("b2"), r"missing entry 'b2'"),
    (lambda w: w.update(W2=w["W2"][:, :-1]), r"'W2' has shape \(2, 4\); expected \(2, 5\)"),
    (lambda w: w.update(in_mean=np.zeros(3)), r"'in_mean' has shape \(3,\)"),
    (lambda w: w["W1"].__setitem__((0, 0), np.nan), r"'W1' holds 1 non-finite"),
    (lambda w: w.update(out_std=np.array([1.0, 0.0])), r"'out_std' must be > 0"),
    (lambda w: w.update(W1=np.zeros(3)), r"'W1' must be 2-D"),
    (lambda w: w.update(loss_val=np.zeros(1)), r"'loss_val' has shape \(1,\)"),
])
def test_check_weights_names_bad_entry(weights, corrupt, match):
    w = {k: v.copy() for k, v in weights.items()}
    corrupt(w)
    with pytest.raises(ValueError, match=match):
        model.check_weights(w)


def test_train_divergence_is_reported():
    X, Y = _linear_data(200)
    with pytest.raises(ValueError, match="diverged at epoch"):
        model.train(X, Y, lr=500.0, epochs=5, train_idx=np.arange(200), val_idx=[])


def test_evaluate_baselines_hand_worked():
    X = np.array([[1, 0, 0, 0], [2, 1, 0, 0], [3, -1, 0, 0], [4, 0, 0, 0.0]])
    Y = np.array([[2, 0], [4, 1], [3, 1], [7, 0.0]])
    w = {"W1": np.zeros((1, 4)), "b1": np.zeros(1), "W2": np.zeros((2, 1)), "b2": np.zeros(2),
         "in_mean": np.zeros(4), "in_std": np.ones(4), "out_mean": np.array([5.0, 0.4]),
         "out_std": np.ones(2)}  # the model always predicts (5, 0.4)
    m = model.evaluate(w, X, Y, val_idx=[1, 2, 3], train_idx=[0, 1, 2, 3])
    assert m["rmse_area_persistence"] == pytest.approx(np.sqrt((4 + 0 + 9) / 3))
    assert m["rmse_area_model"] == pytest.approx(np.sqrt((1 + 4 + 4) / 3))
    assert m["mode_acc_persistence"] == pytest.approx(2 / 3)
    assert m["mode_acc_model"] == pytest.approx(1 / 3)


def test_loss_plot_png_decodes():
    png = model.loss_plot_png(np.linspace(1, 0.1, 20), np.linspace(1.1, 0.2, 20))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (350, 600, 3) and img.std() > 5
