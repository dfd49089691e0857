"""Fish motion model: a 3-layer back-propagation network (paper section 3.1-3.2, 5.1.1).

The model maps the state and control at frame t to the state at frame t + delta (Eq. 4)::

    State_t   = (motion_area_t, mode_t)                                  (Eq. 2)
    Control_t = (|Position_{t+delta} - Position_t|,
                 IncludedAngle(Dir_{t+delta}, Dir_t))                    (Eq. 3)
    State_{t+delta} = BPN_Model(State_t, Control_t)                      (Eq. 4)

Training uses torch (CPU); the trained network is returned as plain numpy arrays so that
the store can save it without pickles and the player can run it in pure numpy.
Angles are degrees, counter-clockwise as seen on screen (``fishflow.geometry``).
"""
from __future__ import annotations

import io

import numpy as np

from fishflow.core.geometry import angle_diff

__all__ = [
    "make_samples",
    "split_blocks",
    "train",
    "predict",
    "check_weights",
    "evaluate",
    "loss_plot_png",
    "WEIGHT_KEYS",
]

WEIGHT_KEYS = ("W1", "b1", "W2", "b2", "in_mean", "in_std", "out_mean", "out_std",
               "loss_train", "loss_val")


def make_samples(motion, *, delta):
    """Training samples (State_t, Control_t) -> State_{t+delta} from a motion table.

    Parameters
    ----------
    motion : dict of 1-D ndarray
        ``posture.motion`` table with at least ``frame, valid, x, y, heading_deg,
        motion_area, mode``, one row per frame in frame order.
    delta : int
        Sampling interval in frames (>= 1).

    Returns
    -------
    X : ndarray of shape (n, 4), float32
        ``motion_area_t, mode_t, displacement_t, turn_deg_t``; the control is measured over
        the interval: displacement is the centroid distance from t to t + delta (pixels),
        turn_deg the signed heading change ``angle_diff(heading_{t+delta}, heading_t)``.
    Y : ndarray of shape (n, 2), float32
        ``motion_area_{t+delta}, mode_{t+delta}``.
    t : ndarray of shape (n,), int64
        Frame number (``motion['frame']``) of each sample's time t.

    Notes
    -----
    A sample is kept only where frames t and t + delta are both valid (and of one run of a
    library, where the table has a ``run`` column) and every value used is finite. The control is computed from the centroid and heading columns rather
    than from the per-frame ``displacement``/``turn_deg`` columns so that it spans exactly
    the model's interval delta (Eq. 3) whatever delta is.
    """
    delta = int(delta)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    frame = np.asarray(motion["frame"], np.int64)
    valid = np.asarray(motion["valid"], bool)
    x, y = np.asarray(motion["x"], float), np.asarray(motion["y"], float)
    heading = np.asarray(motion["heading_deg"], float)
    area = np.asarray(motion["motion_area"], float)
    mode = np.asarray(motion["mode"], float)
    n = len(frame) - delta
    if n <= 0:
        empty = np.zeros((0, 4), np.float32)
        return empty, np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
    a, b = slice(0, n), slice(delta, delta + n)
    disp = np.hypot(x[b] - x[a], y[b] - y[a])
    turn = angle_diff(heading[b], heading[a])
    X = np.stack([area[a], mode[a], disp, turn], axis=1)
    Y = np.stack([area[b], mode[b]], axis=1)
    keep = (valid[a] & valid[b] & (frame[b] - frame[a] == delta)
            & np.isfinite(X).all(axis=1) & np.isfinite(Y).all(axis=1))
    if "run" in motion:  # a library: t and t + delta must show the same fish in one run
        run = np.asarray(motion["run"], np.int64)
        keep &= run[a] == run[b]
    return X[keep].astype(np.float32), Y[keep].astype(np.float32), frame[a][keep]


def split_blocks(t, *, val_fraction=0.2, n_blocks=5, seed, gap=0):
    """Train/validation split by contiguous blocks of time.

    The samples, ordered by time, are cut into ``round(n_blocks / val_fraction)`` equal
    runs; ``n_blocks`` of them, chosen with ``seed``, form the validation set.

    Parameters
    ----------
    t : ndarray of shape (n,)
        Time (frame number) of each sample.
    val_fraction : float
        Fraction of samples held out, in (0, 1).
    n_blocks : int
        Number of contiguous validation blocks.
    seed : int
        Seed of the block choice.
    gap : int
        Training samples within ``gap`` frames of a validation sample are dropped; with
        ``gap = delta`` no training sample shares a frame (t or t + delta) with a
        validation sample.

    Returns
    -------
    train_idx, val_idx : ndarray of int64
        Sorted indices into ``t``.
    """
    t = np.asarray(t)
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if len(t) < 2:
        return np.arange(len(t), dtype=np.int64), np.zeros(0, np.int64)
    order = np.argsort(t, kind="stable")
    n_runs = max(int(round(n_blocks / val_fraction)), n_blocks + 1)
    runs = [r for r in np.array_split(order, n_runs) if len(r)]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(runs), size=min(n_blocks, len(runs) - 1), replace=False)
    val_idx = np.sort(np.concatenate([runs[k] for k in pick] + [np.zeros(0, np.int64)]))
    is_val = np.zeros(len(t), bool)
    is_val[val_idx] = True
    train_idx = np.flatnonzero(~is_val)
    if gap > 0 and len(val_idx):
        tv = np.sort(t[val_idx])
        pos = np.searchsorted(tv, t[train_idx])
        left, right = np.clip(pos - 1, 0, len(tv) - 1), np.clip(pos, 0, len(tv) - 1)
        near = np.minimum(np.abs(t[train_idx] - tv[left]), np.abs(t[train_idx] - tv[right]))
        train_idx = train_idx[near > gap]
    return train_idx.astype(np.int64), val_idx.astype(np.int64)


def _norm_stats(a):
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def _forward(params, x):
    W1, b1, W2, b2 = params
    h = (x @ W1.T + b1).sigmoid()
    return h, h @ W2.T + b2


def _mse(params, x, y):
    return float(((_forward(params, x)[1] - y) ** 2).mean())


def _backprop(params, x, y):
    """Gradients of the mean squared error w.r.t. (W1, b1, W2, b2) by the delta rule."""
    W2 = params[2]
    h, out = _forward(params, x)
    d_out = (out - y) * (2.0 / out.numel())
    d_hid = (d_out @ W2) * h * (1.0 - h)
    return d_hid.T @ x, d_hid.sum(0), d_out.T @ h, d_out.sum(0)


def train(X, Y, *, hidden=20, epochs=200, lr=0.5, momentum=0.5, batch_size=32, seed=0,
          anneal=True, train_idx, val_idx):
    """Train the back-propagation motion model (Eq. 4; section 5.1.1).

    Parameters
    ----------
    X : ndarray of shape (n, I)
        Inputs (``make_samples``: I = 4).
    Y : ndarray of shape (n, O)
        Targets (O = 2).
    hidden : int
        Hidden units H (paper: 20).
    epochs : int
        Passes over the training set (paper: 200).
    lr, momentum : float
        Stochastic gradient descent learning rate and momentum (paper: 0.5 and 0.5).
    batch_size : int
        Mini-batch size.
    seed : int
        Seed of the weight initialisation and the batch order.
    anneal : bool
        Lower the learning rate linearly from ``lr`` in the first epoch to ``lr / epochs``
        in the last (else keep it at ``lr``).
    train_idx, val_idx : ndarray of int
        Rows of X/Y to train on and to validate on (``split_blocks``); ``val_idx`` may be
        empty, then ``loss_val`` is NaN.

    Returns
    -------
    dict of ndarray
        ``W1 (H, I), b1 (H,), W2 (O, H), b2 (O,)`` float32; ``in_mean, in_std (I,)``,
        ``out_mean, out_std (O,)`` float64; ``loss_train, loss_val (epochs,)`` float64,
        the mean squared error on normalised targets after each epoch.

    Raises
    ------
    ValueError
        If ``train_idx`` is empty or the training loss becomes non-finite.

    Notes
    -----
    Network: normalised input -> sigmoid hidden layer -> linear output, loss = mean
    squared error on normalised targets. Gradients are back-propagated explicitly (the
    generalised delta rule of [4] in the paper); the update is PyTorch's SGD with
    momentum, ``v = momentum * v + grad; w -= lr_e * v`` with ``lr_e`` the epoch's rate.
    Inputs and targets are standardised with the training rows' mean and std. Runs
    single-threaded, so the same seed gives identical weights.

    At a constant ``lr = momentum = 0.5`` the weights after the last epoch carry the
    mini-batch noise of the last steps: the validation error of the motion area then
    varies by up to ~25 % with the seed alone. Annealing (the default) lets the last epochs
    settle, and the result no longer depends on which epoch training stops at.
    """
    import torch

    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    train_idx = np.asarray(train_idx, np.int64)
    val_idx = np.asarray(val_idx, np.int64)
    if len(train_idx) == 0:
        raise ValueError("train_idx is empty: no training samples")
    in_mean, in_std = _norm_stats(X[train_idx])
    out_mean, out_std = _norm_stats(Y[train_idx])
    xn = torch.from_numpy(((X - in_mean) / in_std).astype(np.float32))
    yn = torch.from_numpy(((Y - out_mean) / out_std).astype(np.float32))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(int(seed))
        sizes = [(hidden, X.shape[1]), (Y.shape[1], hidden)]
        params = []
        for n_out, n_in in sizes:  # PyTorch's default Linear init bounds, seeded locally
            bound = 1.0 / np.sqrt(n_in)
            for shape in ((n_out, n_in), (n_out,)):
                params.append(torch.empty(shape).uniform_(-bound, bound, generator=gen))
        W1, b1, W2, b2 = params
        velocity = [torch.zeros_like(p) for p in params]
        tr = torch.from_numpy(train_idx)
        va = torch.from_numpy(val_idx)
        loss_train = np.zeros(epochs)
        loss_val = np.full(epochs, np.nan)
        for e in range(epochs):
            lr_e = lr * (1.0 - e / epochs) if anneal else lr
            perm = tr[torch.randperm(len(tr), generator=gen)]
            xe, ye = xn[perm], yn[perm]
            for k in range(0, len(perm), batch_size):
                grads = _backprop(params, xe[k:k + batch_size], ye[k:k + batch_size])
                for p, v, g in zip(params, velocity, grads):
                    v.mul_(momentum).add_(g)
                    p.sub_(lr_e * v)
            loss_train[e] = _mse(params, xn[tr], yn[tr])
            if not np.isfinite(loss_train[e]):
                raise ValueError(f"training diverged at epoch {e + 1} (lr={lr}, momentum="
                                 f"{momentum}, batch_size={batch_size}): lower lr or raise "
                                 f"batch_size")
            if len(va):
                loss_val[e] = _mse(params, xn[va], yn[va])
    finally:
        torch.set_num_threads(threads)
    return {
        "W1": W1.numpy().copy(), "b1": b1.numpy().copy(),
        "W2": W2.numpy().copy(), "b2": b2.numpy().copy(),
        "in_mean": in_mean, "in_std": in_std,
        "out_mean": out_mean, "out_std": out_std,
        "loss_train": loss_train, "loss_val": loss_val,
    }


def check_weights(weights):
    """Raise ``ValueError`` naming the entry if ``weights`` is not a usable model.

    Checks that every key of ``WEIGHT_KEYS`` is present, that shapes agree
    (``W1 (H, I), b1 (H,), W2 (O, H), b2 (O,), in_* (I,), out_* (O,)``, losses 1-D of one
    length), that parameters are finite and that the stds are positive. Loss curves may
    hold NaN (no validation set).
    """
    missing = [k for k in WEIGHT_KEYS if k not in weights]
    if missing:
        raise ValueError(f"model weights: missing entr{'y' if len(missing) == 1 else 'ies'} "
                         f"{', '.join(map(repr, missing))}; expected keys {list(WEIGHT_KEYS)}")
    w = {k: np.asarray(weights[k]) for k in WEIGHT_KEYS}
    if w["W1"].ndim != 2 or w["W2"].ndim != 2:
        bad = "W1" if w["W1"].ndim != 2 else "W2"
        raise ValueError(f"model weights: {bad!r} must be 2-D, got shape {w[bad].shape}")
    (H, I), O = w["W1"].shape, w["W2"].shape[0]
    expected = {"b1": (H,), "W2": (O, H), "b2": (O,), "in_mean": (I,), "in_std": (I,),
                "out_mean": (O,), "out_std": (O,)}
    for k, shape in expected.items():
        if w[k].shape != shape:
            raise ValueError(f"model weights: {k!r} has shape {w[k].shape}; expected {shape} "
                             f"for a {I}-{H}-{O} network")
    for k in ("loss_train", "loss_val"):
        if w[k].ndim != 1 or len(w[k]) != len(w["loss_train"]):
            raise ValueError(f"model weights: {k!r} has shape {w[k].shape}; expected "
                             f"({len(w['loss_train'])},) (one value per epoch)")
    for k in WEIGHT_KEYS[:8]:
        if not np.issubdtype(w[k].dtype, np.floating):
            raise ValueError(f"model weights: {k!r} has dtype {w[k].dtype}; expected float")
        if not np.isfinite(w[k]).all():
            raise ValueError(f"model weights: {k!r} holds {np.count_nonzero(~np.isfinite(w[k]))} "
                             f"non-finite value(s) (NaN/inf)")
    for k in ("in_std", "out_std"):
        if (w[k] <= 0).any():
            raise ValueError(f"model weights: {k!r} must be > 0, got {w[k].tolist()}")


def predict(weights, X):
    """Next state ``(motion_area, mode)`` for inputs X, in pure numpy.

    Parameters
    ----------
    weights : mapping of ndarray
        As returned by ``train`` (or reloaded with ``np.load``).
    X : ndarray of shape (n, I) or (I,)

    Returns
    -------
    ndarray of shape (n, O), float64 (``(O,)`` for a single input row)
    """
    X = np.asarray(X, np.float64)
    single = X.ndim == 1
    xn = (np.atleast_2d(X) - weights["in_mean"]) / weights["in_std"]
    h = 1.0 / (1.0 + np.exp(-(xn @ np.asarray(weights["W1"], np.float64).T + weights["b1"])))
    y = (h @ np.asarray(weights["W2"], np.float64).T + weights["b2"]) * weights["out_std"] \
        + weights["out_mean"]
    return y[0] if single else y


def _rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def _mode_accuracy(pred_mode, true_mode):
    return float(np.mean(np.clip(np.round(pred_mode), -1, 1) == np.round(true_mode)))


def evaluate(weights, X, Y, val_idx, train_idx):
    """Validation metrics of the model against two baselines.

    Parameters
    ----------
    weights : mapping of ndarray
    X : ndarray of shape (n, 4)
    Y : ndarray of shape (n, 2)
    val_idx, train_idx : ndarray of int
        The split used for training; the linear baseline is fitted on ``train_idx``.

    Returns
    -------
    dict of float
        ``rmse_area_model``, ``rmse_area_persistence`` (State_{t+delta} = State_t),
        ``rmse_area_linear`` (least squares with intercept), the same three for
        ``mode_acc_*`` (rounded predicted mode equals the true mode), and ``n_val``,
        ``n_train``.
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    val_idx, train_idx = np.asarray(val_idx, np.int64), np.asarray(train_idx, np.int64)
    if len(val_idx) == 0:
        raise ValueError("val_idx is empty: nothing to evaluate on")
    xv, yv = X[val_idx], Y[val_idx]
    model = predict(weights, xv)
    persist = xv[:, :2]
    design = np.column_stack([X[train_idx], np.ones(len(train_idx))])
    coef, *_ = np.linalg.lstsq(design, Y[train_idx], rcond=None)
    linear = np.column_stack([xv, np.ones(len(xv))]) @ coef
    out = {"n_val": float(len(val_idx)), "n_train": float(len(train_idx))}
    for name, p in (("model", model), ("persistence", persist), ("linear", linear)):
        out[f"rmse_area_{name}"] = _rmse(p[:, 0], yv[:, 0])
        out[f"mode_acc_{name}"] = _mode_accuracy(p[:, 1], yv[:, 1])
    return out


def loss_plot_png(loss_train, loss_val):
    """PNG bytes of the training and validation error per epoch (the paper's Fig. 10)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    epochs = np.arange(1, len(loss_train) + 1)
    ax.plot(epochs, loss_train, label="training")
    if np.isfinite(np.asarray(loss_val, float)).any():
        ax.plot(epochs, loss_val, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean squared error (normalised)")
    ax.set_title("Motion model training error per epoch")
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
