"""Distance between fish images (paper section 4.1, Eqs. 5-6): the GEMM kernel of a map tile and the gate.

Pure numpy kernels. A tile of the map is one BLAS GEMM,
``D_ij = sqrt(max(|a_i|^2 + |b_j|^2 - 2 a_i . b_j, 0))``, on mean-centred float32
features (Video Textures, Schödl et al. 2000). ``fishflow.core.tileplan`` says which tiles make a map
and builds one in memory, ``fishflow.core.dynfilter`` filters it, ``fishflow.core.knn`` keeps each
row's k cheapest transition candidates instead of the map, and ``fishflow.runtime.tiling`` runs the
same tiles as dask tasks over zarr arrays.

Gating (Eq. 6): a pair (i, j) is compared only if both frames have the same orientation
bin and swimming mode (6-b) and their motion areas differ by at most a threshold (6-c).
Every other cell holds ``MAX``, which is ``+inf`` here rather than the float32 maximum,
so a gated cell can never pass a threshold or a minimum, and the dynamics filter keeps it
infinite without overflow. Sorting the rows by ``gate_order`` groups equal
(bin, mode) frames together, so whole tiles fail and are never computed.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX",
    "METHODS",
    "Gate",
    "center",
    "centred_sq_norms",
    "choose_method",
    "clamp_root",
    "column_mean",
    "distance_tile",
    "from_gate_order",
    "gate_order",
    "gate_pass",
    "mirror_lower",
    "norms_sum",
    "sq_norms",
    "tile_distances",
]

MAX = np.float32(np.inf)


@dataclass(frozen=True, eq=False)
class Gate:
    """Per-row motion parameters for Eq. 6, in feature-row order.

    Parameters
    ----------
    orientation_bin, mode : ndarray of shape (n,), int
        Head orientation bin (0..23) and swimming mode (-1, 0, +1) of each row.
    motion_area : ndarray of shape (n,), float
        Motion area of each row (``posture.motion_area``: signed, divided by the squared body
        length, so dimensionless).
    area_threshold : float
        Largest allowed ``|MA(i) - MA(j)|`` (Eq. 6-c), in the same units.
    """

    orientation_bin: np.ndarray
    mode: np.ndarray
    motion_area: np.ndarray
    area_threshold: float

    def order(self):
        """``gate_order`` of these rows."""
        return gate_order(self.orientation_bin, self.mode, self.motion_area)

    def take(self, rows):
        """``(orientation_bin, mode, motion_area)`` of ``rows``."""
        return (np.asarray(self.orientation_bin)[rows], np.asarray(self.mode)[rows],
                np.asarray(self.motion_area)[rows])


def center(X):
    """Mean-centred float32 copy of ``X`` (n, F), C order.

    Centring leaves distances unchanged but shrinks ``|a|^2`` so the float32 GEMM form
    loses less precision to cancellation.
    """
    X = np.asarray(X, np.float32)
    return np.ascontiguousarray(X - column_mean(X))


def column_mean(X):
    """The float32 column mean of ``X`` (n, F), accumulated in float64: the one vector every tile of
    a map subtracts (the features task stores it as ``features.mean``)."""
    return np.asarray(X, np.float32).mean(axis=0, dtype=np.float64).astype(np.float32)


def sq_norms(X, *, chunk=256):
    """Squared row norms of ``X`` (n, F), returned as float32.

    Float32 dot products over ``chunk`` columns at a time, added in float64: 0.43 ms for
    1120 x 2304 against 1.8 ms for a float64 ``einsum``, with a largest relative error of
    1.0e-7 at F = 2304 and 1.8e-7 at F = 257, against up to 8.2e-7 for a float32 sum over all
    columns at once and 5.9e-8 (the final rounding) for float64 (measured, normal rows).
    The GEMM form cancels most for near-duplicate frames, so the norms must stay close to
    exact; up to ``chunk`` columns the sum runs in float64 throughout.
    """
    X = np.asarray(X, np.float32)
    if X.ndim != 2 or X.shape[1] <= chunk:
        return np.einsum("ij,ij->i", X, X, dtype=np.float64).astype(np.float32)
    total = np.zeros(len(X), np.float64)
    for k in range(0, X.shape[1], chunk):
        part = X[:, k:k + chunk]
        total += np.vecdot(part, part)
    return total.astype(np.float32)


def centred_sq_norms(X, centre, *, rows=1024):
    """``sq_norms(X - centre)``, ``rows`` rows at a time (no centred copy of all of ``X``): the values a
    tile takes of its own rows, row by row (the ``features`` task stores them as ``features.sq_norms``)."""
    X = np.asarray(X, np.float32)
    centre = np.asarray(centre, np.float32)
    out = np.empty(len(X), np.float32)
    for r0 in range(0, len(X), rows):
        out[r0:r0 + rows] = sq_norms(X[r0:r0 + rows] - centre)
    return out


def _blas():
    """scipy's BLAS wrappers (``ssyrk``, ``sgemm``), imported on first use: commands that build no map
    do not load scipy.linalg."""
    from scipy.linalg import blas
    return blas


BAND = 128  # rows per band of the passes after the GEMM, so each band's cells stay in cache


def norms_sum(a_sq, b_sq, *, lower=False):
    """The (p, q) float32 array ``a_sq[i] + b_sq[j]``, band by band (no (p, q) temporary): the ``C`` a
    tile's GEMM adds ``-2 A B^T`` to (:func:`distance_tile`). ``lower`` (a square diagonal tile): only
    the lower triangle, diagonal included, and ``MAX`` above it."""
    a_sq, b_sq = np.asarray(a_sq, np.float32), np.asarray(b_sq, np.float32)
    G = np.empty((len(a_sq), len(b_sq)), np.float32)
    for r0 in range(0, len(G), BAND):
        r1 = min(len(G), r0 + BAND)
        if not lower:
            np.add(a_sq[r0:r1, None], b_sq[None, :], out=G[r0:r1])
            continue
        np.add(a_sq[r0:r1, None], b_sq[None, :r1], out=G[r0:r1, :r1])
        G[r0:r1, r1:] = MAX
        G[r0:r1, r0:r1][_strict_upper(r1 - r0)] = MAX
    return G


def clamp_root(G, *, lower=False):
    """``G = sqrt(max(G, 0))`` in place, band by band; ``lower``: only the lower triangle, diagonal
    included (a diagonal tile, whose other triangle is mirrored or left ``MAX``).

    A float32 array of contiguous rows goes through OpenCV's max and sqrt, in place on each band's
    view (the same values: IEEE square roots): 0.56-0.58 against 1.25 ms a 1000-row diagonal tile.
    ``G`` must hold no NaN: OpenCV's max turns it into 0 (:func:`distance_tile` checks its rows' norms).
    """
    fast = G.ndim == 2 and G.dtype == np.float32 and G.strides[1] == G.itemsize and G.strides[0] > 0
    if fast:
        import cv2
    for r0 in range(0, len(G), BAND):
        g = G[r0:r0 + BAND, :r0 + BAND] if lower else G[r0:r0 + BAND]
        if fast and g.shape[1] >= 8:  # OpenCV reads an array of up to 4 values as a scalar
            cv2.max(g, 0.0, dst=g)  # rows of float32 in forward order: OpenCV writes into g itself
            cv2.sqrt(g, dst=g)
        else:
            np.maximum(g, 0.0, out=g)
            np.sqrt(g, out=g)
    return G


def distance_tile(A, B, a_sq, b_sq, *, diagonal=False, mirror=True):
    """Euclidean distances between the rows of ``A`` (p, F) and ``B`` (q, F).

    Parameters
    ----------
    A, B : ndarray, float32, C order
        Feature rows; for a diagonal tile, ``B`` is ``A`` (only ``A`` is read).
    a_sq, b_sq : ndarray of shape (p,) and (q,)
        Squared row norms (``sq_norms``).
    diagonal : bool
        The tile lies on the map's diagonal (``B`` is ``A``): BLAS then runs a symmetric rank-k
        update, half the work of a GEMM, the other triangle is mirrored (``mirror``), so the tile
        is exactly symmetric, and its diagonal is set to exactly 0, which float32 rounding would otherwise
        leave as noise.
    mirror : bool
        For a diagonal tile: fill the upper triangle from the lower one. ``False`` leaves ``MAX``
        above the diagonal, the form a ``symmetric`` store output keeps (a reader mirrors it,
        :func:`fishflow.store.read_symmetric`), which saves the mirror's pass over the tile
        (1.0-1.3 ms of a 1000-row tile) where the map is written.

    Returns
    -------
    ndarray of shape (p, q), float32
        ``sqrt(max(a_sq + b_sq - 2 A B^T, 0))``.

    Notes
    -----
    The norms' sum ``a_sq[i] + b_sq[j]`` is formed first and handed to BLAS as ``C`` with
    ``beta = 1``, ``alpha = -2``, so the GEMM adds ``-2 a.b`` to it in the same pass that writes
    it (``-2`` scales exactly, so a fused multiply-add rounds as a multiply and an add do): the
    additions round alike in whichever tile a pair falls (full or gated map, any tile side);
    the GEMM's own rounding can still differ with the BLAS kernel a row meets (1.8e-5 relative
    measured with numpy 2.4's OpenBLAS 0.3.30). A C-order (p, q) tile is the Fortran-order
    (q, p) array BLAS fills, so no copy is made on the way in or out.
    """
    blas = _blas()
    A = np.ascontiguousarray(A, np.float32)
    B = A if diagonal else np.ascontiguousarray(B, np.float32)
    p, q = len(A), len(B)
    if not (np.isfinite(a_sq).all() and np.isfinite(b_sq).all()):
        raise ValueError("feature rows with NaN or infinite values (their squared norms are not finite): "
                         "their distances are undefined")
    G = norms_sum(a_sq, b_sq, lower=diagonal)
    if p and q and A.shape[1]:
        if diagonal:
            # G.T (Fortran order) is G's transpose; ssyrk fills its upper triangle with A A^T, that
            # is G's lower triangle, diagonal included
            out = blas.ssyrk(-2.0, A.T, beta=1.0, c=G.T, trans=1, overwrite_c=1)
        else:
            # G.T = -2 B A^T + G.T: a = B.T read transposed gives B, b = A.T
            out = blas.sgemm(-2.0, B.T, A.T, beta=1.0, c=G.T, trans_a=1, overwrite_c=1)
        if not np.shares_memory(out, G):  # f2py copied C instead of filling it: take its result
            G[...] = out.T
    clamp_root(G, lower=diagonal)
    if diagonal:
        if mirror:
            mirror_lower(G)
        np.fill_diagonal(G, 0.0)
    return G


@functools.cache
def _strict_upper(k):
    return np.triu(np.ones((k, k), bool), 1)


def mirror_lower(G):
    """Copy the lower triangle of the square ``G`` onto its upper one, in place, band by band: the
    panel right of each band's diagonal block as one transposed copy, the block's own upper triangle
    through a mask (2.8-3.5 ms for 1000 x 1000 by index arrays, 1.0-1.3 ms so, on the 2-core VM)."""
    p = len(G)
    for r0 in range(0, p, BAND):
        r1 = min(p, r0 + BAND)
        G[r0:r1, r1:] = G[r1:, r0:r1].T
        blk = G[r0:r1, r0:r1]
        np.copyto(blk, blk.T.copy(), where=_strict_upper(r1 - r0))
    return G


def tile_distances(A, B=None, *, passing=None):
    """One tile of the map from centred features; ``B=None`` means the diagonal tile of ``A``.

    ``passing`` (p, q) bool marks the pairs that pass the gate; the others are set to ``MAX``.
    """
    diagonal = B is None
    B = A if diagonal else B
    a_sq = sq_norms(A)
    D = distance_tile(A, B, a_sq, a_sq if diagonal else sq_norms(B), diagonal=diagonal)
    if passing is not None:
        D[~passing] = MAX
    return D


def gate_order(orientation_bin, mode, motion_area):
    """Permutation of the rows sorted by (orientation bin, mode, motion area).

    Equal (bin, mode) rows become contiguous and, inside a group, similar motion areas
    sit together, so the pairs that pass Eq. 6 cluster in a few tiles near the diagonal.

    Returns
    -------
    ndarray of shape (n,), int64
        ``rows[order]`` is the gate order; the sort is stable.
    """
    return np.lexsort((np.asarray(motion_area), np.asarray(mode), np.asarray(orientation_bin)))


def gate_pass(bin_i, mode_i, area_i, bin_j, mode_j, area_j, *, area_threshold):
    """Which pairs pass Eq. 6: same bin and mode (6-b) and close motion areas (6-c).

    Returns
    -------
    ndarray of shape (len(bin_i), len(bin_j)), bool
    """
    same = np.equal.outer(np.asarray(bin_i), np.asarray(bin_j))
    same &= np.equal.outer(np.asarray(mode_i), np.asarray(mode_j))
    same &= np.abs(np.subtract.outer(np.asarray(area_i, float), np.asarray(area_j, float))) <= area_threshold
    return same


def from_gate_order(D, order):
    """Reorder a map computed in gate order (``order``) back to feature-row order."""
    inv = np.argsort(order)
    return D[np.ix_(inv, inv)]


METHODS = ("auto", "dense", "knn")


def choose_method(n, method="auto", dense_max_rows=5000):
    """How transitions are found over ``n`` rows: ``"dense"`` (the whole map, stored, for the paper's
    figures) or ``"knn"`` (a k-nearest-neighbour table, memory O(n k)); ``"auto"`` is dense up to
    ``dense_max_rows`` rows."""
    if method not in METHODS:
        raise ValueError(f"distance.method must be one of {', '.join(METHODS)}; got {method!r}")
    if method == "auto":
        return "dense" if n <= dense_max_rows else "knn"
    return method
