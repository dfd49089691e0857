"""Figures as PNG bytes (matplotlib, Agg): pure functions of arrays, stored by the tasks."""
from __future__ import annotations

import io

import numpy as np

__all__ = ["series_png", "map_png", "arrows_png", "trajectory_png", "to_png"]


class _Pyplot:
    """``matplotlib.pyplot`` (Agg), imported on first use: dask workers that never draw a figure
    (every per-frame task) then skip its half-second import."""

    _module = None

    def __getattr__(self, name):
        if name.startswith("__"):  # probes (copy, inspect, hasattr(x, "__wrapped__")) import nothing
            raise AttributeError(name)
        if _Pyplot._module is None:
            import matplotlib

            matplotlib.use("Agg")  # once, at first use: a backend the caller picks later stays theirs
            import matplotlib.pyplot

            _Pyplot._module = matplotlib.pyplot
        return getattr(_Pyplot._module, name)


plt = _Pyplot()


def to_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def series_png(x, y, *, title, ylabel, xlabel="frame", step=False, yticks=None, yticklabels=None) -> bytes:
    """One series over frames (the paper's Fig. 4); ``yticklabels`` names the ``yticks`` (a coded value
    such as the swimming mode reads as its name)."""
    fig, ax = plt.subplots(figsize=(7, 2.6))
    (ax.step if step else ax.plot)(x, y, lw=0.8, color="#1f5fa8")
    ax.set_title(title, fontsize=12)
    ax.set_xlabel(xlabel, fontsize=11)
    ax.set_ylabel(ylabel, fontsize=11)
    if yticks is not None:
        ax.set_yticks(yticks, yticklabels)
        ax.set_ylim(min(yticks) - 0.3, max(yticks) + 0.3)
    ax.tick_params(labelsize=10)
    ax.grid(alpha=0.3)
    return to_png(fig)


def _some(k, most):
    """Indices of at most ``most`` of ``k`` items, evenly spread, and the title's note of how many are
    drawn (a figure of tens of thousands of marks took seconds to draw and shows no more)."""
    if k <= most:
        return np.arange(k), ""
    return np.linspace(0, k - 1, most).astype(np.int64), f" ({most} of {k} drawn)"


def map_png(D, *, title, marks=None, max_side=1000, extent=None, most=2000) -> bytes:
    """A distance map as an image, darker = more similar (Fig. 5); ``marks`` (k, 2) (row, col) cells, at most
    ``most`` of them drawn; ``extent``: the rows of the map ``D`` stands for, when it is a reduced picture
    of a bigger one (its axes are then labelled in the big map's rows)."""
    D = np.asarray(D, np.float32)
    step = max(1, int(np.ceil(len(D) / max_side)))
    S = D[::step, ::step].copy()
    finite = np.isfinite(S)
    hi = np.percentile(S[finite], 99) if finite.any() else 1.0
    S[~finite] = hi
    fig, ax = plt.subplots(figsize=(5.5, 5))
    side = len(D) if extent is None else extent
    ax.imshow(S, cmap="gray", vmin=0, vmax=hi, interpolation="nearest", extent=(0, side, side, 0))
    if marks is not None and len(marks):
        pick, note = _some(len(marks), most)
        m = np.asarray(marks)[pick] * (side / max(len(D), 1))
        ax.scatter(m[:, 1], m[:, 0], s=14, facecolors="none", edgecolors="#e0301e", lw=0.9)
        title += note
    ax.set(title=title, xlabel="frame j", ylabel="frame i")
    return to_png(fig)


def arrows_png(dx, dy, *, title, most=2000) -> bytes:
    """Displacement vectors from one origin (Fig. 7a), drawn in screen orientation (y down); at most
    ``most`` of them, evenly spread."""
    fig, ax = plt.subplots(figsize=(5, 5))
    dx, dy = np.asarray(dx, float), np.asarray(dy, float)
    pick, note = _some(len(dx), most)
    dx, dy, title = dx[pick], dy[pick], title + note
    ax.quiver(np.zeros_like(dx), np.zeros_like(dy), dx, dy, angles="xy", scale_units="xy", scale=1,
              width=0.004, color="#1f5fa8", alpha=0.7)
    r = max(1.0, float(np.nanmax(np.abs(np.concatenate([dx, dy, [1.0]])))) * 1.1)
    ax.set_xlim(-r, r)
    ax.set_ylim(r, -r)
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    for q, (tx, ty) in {1: (0.6, -0.85), 2: (-0.85, -0.85), 3: (-0.85, 0.85), 4: (0.6, 0.85)}.items():
        ax.text(tx * r, ty * r, f"Q{q}", fontsize=11, color="#888")
    ax.set(title=title, xlabel="dx (px)", ylabel="dy (px, down)")
    ax.set_aspect("equal")
    return to_png(fig)


def trajectory_png(x, y, *, goals, legal, mode=None, title, size=None, reach=None) -> bytes:
    """A fish path with goals A, B, C ... and the legal area (Figs. 11-12); colour by mode if given;
    ``reach`` (px, one body length): the circle around each goal within which it counts as reached."""
    fig, ax = plt.subplots(figsize=(7, 6))
    x, y = np.asarray(x, float), np.asarray(y, float)
    if mode is None:
        ax.plot(x, y, lw=1.2, color="#1f5fa8", label="fish path")
    else:
        mode = np.asarray(mode)
        for name, colour in (("video", "#1f5fa8"), ("nn", "#e0301e")):
            sel = np.where(mode == name, 1.0, np.nan)
            ax.plot(x * sel, y * sel, lw=1.6, color=colour,
                    label="video loops" if name == "video" else "neural network")
    x0, y0, x1, y1 = legal
    ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", color="#666",
                               label="legal area"))
    for k, (gx, gy) in enumerate(goals):
        ax.plot(gx, gy, "o", color="#f0a000", ms=9, label="goal" if k == 0 else None)
        if reach:
            ax.add_patch(plt.Circle((gx, gy), reach, fill=False, color="#f0a000", lw=1,
                                    label="reached within (1 body length)" if k == 0 else None))
        ax.text(gx + 6, gy - 6, chr(ord("A") + k % 26), fontsize=12, weight="bold")
    if len(x):
        ax.plot(x[0], y[0], "s", color="k", ms=6, label="start")
    # under the tank, in rows: beside it, the legend took a third of the width and shrank the tank
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=10, frameon=False)
    ax.tick_params(labelsize=10)
    if size is not None:
        ax.set_xlim(0, size[0])
        ax.set_ylim(size[1], 0)
    else:
        ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=12)
    ax.set_xlabel("x (px)", fontsize=11)
    ax.set_ylabel("y (px)", fontsize=11)
    return to_png(fig)


def tank_png(x, y, fish, *, legal, size, goals=None, title="The tank: trajectories and occupancy") -> bytes:
    """Each fish's path in its own colour beside the occupancy of the tank (the share of frames fish spent in
    each cell of a 24 x 18 grid over the frame), with the goals handed out."""
    fig, (ax, ay) = plt.subplots(1, 2, figsize=(13, 5))
    x, y, fish = np.asarray(x, float), np.asarray(y, float), np.asarray(fish, np.int64)
    cmap = plt.get_cmap("tab20")
    for i in np.unique(fish):
        sel = fish == i
        ax.plot(x[sel], y[sel], lw=0.7, color=cmap(int(i) % 20))
    x0, y0, x1, y1 = legal
    for a in (ax, ay):
        a.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", color="grey"))
        a.set_xlim(0, size[0])
        a.set_ylim(size[1], 0)
        a.set_aspect("equal")
    if goals is not None and len(goals):
        g = np.asarray(goals, float).reshape(-1, 2)
        ax.scatter(g[:, 0], g[:, 1], marker="x", color="k", s=30, label="goals handed out")
        ax.legend(loc="upper right", fontsize=8)
    h, _, _ = np.histogram2d(x, y, bins=(24, 18), range=((0, size[0]), (0, size[1])))
    im = ay.imshow(h.T / max(h.sum(), 1), extent=(0, size[0], size[1], 0), cmap="viridis")
    fig.colorbar(im, ax=ay, label="share of fish-frames")
    ax.set_title(f"{len(np.unique(fish))} fish")
    ay.set_title("occupancy")
    fig.suptitle(title)
    return to_png(fig)
