"""Task ``train_model``: the 4-20-2 motion model by back-propagation (paper section 3, Fig. 10)."""
from __future__ import annotations

import time

from ..core import model
from ..engine.registry import task
from ..errors import FishflowError


def _train(X, Y, train_idx, val_idx, kw):
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        w = model.train(X, Y, train_idx=train_idx, val_idx=val_idx, **kw)
    except ValueError as e:  # training diverged: the parameters, not a bug
        raise FishflowError(f"train_model: {e} (model.lr={kw['lr']}, model.momentum={kw['momentum']}, "
                            f"model.batch_size={kw['batch_size']})") from None
    return w, time.perf_counter() - t0


@task("train_model", inputs=("motion",), outputs={"weights": "arrays", "plot_loss": "png"},
      sections=("model", "posture"))
def train_model(ctx):
    """The fish's motion model: State(t+delta) from State(t) and Control(t) (Eqs. 2-4), by back-propagation."""
    p, delta = ctx.params["model"], ctx.params["posture"].delta
    X, Y, t = model.make_samples(ctx.input("motion"), delta=delta)
    if len(X) < 20:
        raise FishflowError(f"only {len(X)} training samples (valid frame pairs delta={delta} apart): too few "
                            "to train the motion model")
    train_idx, val_idx = model.split_blocks(t, val_fraction=p.val_fraction, n_blocks=p.n_blocks, seed=p.seed,
                                            gap=delta)
    kw = dict(hidden=p.hidden, epochs=p.epochs, lr=p.lr, momentum=p.momentum, batch_size=p.batch_size,
              seed=p.seed, anneal=p.anneal)
    (w, secs), = ctx.compute([ctx.delayed(_train, X, Y, train_idx, val_idx, kw, part="fit")], progress=False)
    ctx.out.write_arrays("weights", w)
    ctx.out.write_bytes("plot_loss", model.loss_plot_png(w["loss_train"], w["loss_val"]))
    ctx.metric("train_seconds", secs)
    ctx.metric("samples", len(X))
    for k, v in model.evaluate(w, X, Y, val_idx, train_idx).items():
        ctx.metric(k, v)
    if len(w["loss_train"]) >= 20:  # Fig. 10: the error has flattened after about 20 epochs
        ctx.metric("loss_epoch20_over_final", float(w["loss_train"][19] / w["loss_train"][-1]))
