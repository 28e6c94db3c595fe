"""Start points of the design's search: points spread over stable cells, the best of them
that pass the stability test, and a few far apart (docs/tuning.md, section 7).  Pure numpy
(matplotlib's path test only for a non-convex cell).
"""

from __future__ import annotations

import numpy as np

from .decay import shifted_counts
from .geometry import is_convex, next_vertices, polygon_centroid
from .linear_model import LoopModel
from .stability import decide_unstable, ideal_companion, ideal_slices

__all__ = ["start_points", "slice_start_points", "stable_best", "pick_distinct"]


def _cell_points(cell: np.ndarray, per_cell: int) -> np.ndarray:
    """Points spread over one cell ([r2, r0] vertices): its centroid and more inside.

    A convex cell (every ideal-PID polygon) gets points on the rays from its
    centroid to its vertices and edge midpoints, inside by convexity; any other
    cell a lattice over its bounding box, kept by
    :meth:`matplotlib.path.Path.contains_points`.
    """
    c = polygon_centroid(cell)
    if is_convex(cell):
        mids = 0.5 * (cell + next_vertices(cell))
        ends = np.vstack([cell, mids])
        t = (np.arange(per_cell // 2) + 1.0) / (per_cell // 2 + 1)
        pts = c + (ends[None, :, :] - c) * t[:, None, None]
        return np.vstack([c[None, :], pts.reshape(-1, 2)])
    from matplotlib.path import Path

    x0, x1 = cell[:, 0].min(), cell[:, 0].max()
    y0, y1 = cell[:, 1].min(), cell[:, 1].max()
    gx, gy = np.meshgrid(np.linspace(x0, x1, per_cell + 2)[1:-1],
                         np.linspace(y0, y1, per_cell + 2)[1:-1])
    cand = np.column_stack([gx.ravel(), gy.ravel()])
    return np.vstack([c[None, :], cand[Path(cell).contains_points(cand)]])


def start_points(cells_by_r1, per_cell: int = 7) -> np.ndarray:
    """(r0, r1, r2) start points spread over stable cells.

    Parameters
    ----------
    cells_by_r1 : dict
        {r1: [polygon of [r2, r0] vertices, ...]}.
    per_cell : int
        Density: about per_cell (convex) or per_cell^2 (other cells) points per cell.

    Returns
    -------
    ndarray, shape (n, 3)
        Rows (r0, r1, r2).
    """
    pts = []
    for r1, cells in cells_by_r1.items():
        for cell in cells:
            P = _cell_points(np.asarray(cell, float), per_cell)
            pts.append(np.column_stack([P[:, 1], np.full(len(P), float(r1)), P[:, 0]]))
    return np.vstack(pts) if pts else np.zeros((0, 3))


def slice_start_points(model: LoopModel, r1_low: float, r1_high: float,
                        count: int = 16) -> np.ndarray:
    """Start points over the whole stable set: the polygons of ``count`` r1 slices.

    For a filtered/digital PID the polygons are the ideal companion's (same
    network and loop delay; exact and cheap); :func:`stable_best` keeps the
    points the true loop's stability test accepts.
    """
    scout = model if model.ideal else ideal_companion(model)
    r1s = r1_low + (r1_high - r1_low) * (np.arange(count) + 0.5) / count
    return start_points({sl.r1: sl.cells for sl in ideal_slices(scout, r1s)})


def stable_best(model: LoopModel, X: np.ndarray, values: np.ndarray, want: int = 40,
                 sigma: float = 0.0, also=None):
    """Indices of the best (lowest ``values``) rows of X that are stable for ``model``
    (and have every root left of Re s = -sigma when ``sigma`` > 0, and pass
    ``also(rows) -> bool mask`` when given).

    For the ideal PID the start points lie inside certified polygons (all
    stable); otherwise they are checked in order of value, in chunks.
    """
    order = np.argsort(values)
    if model.ideal and sigma == 0 and also is None:
        return order[:want]
    keep = []
    for k in range(0, len(order), want):
        idx = order[k:k + want]
        ok = np.ones(len(idx), bool)
        if not model.ideal:
            ok &= decide_unstable(model, X[idx]) == 0
        if sigma > 0:
            ok[ok] = shifted_counts(model, X[idx[ok]], sigma) == 0
        if also is not None and ok.any():
            ok[ok] = also(X[idx[ok]])
        keep += list(idx[ok])
        if len(keep) >= want:
            break
    return np.array(keep[:want], dtype=int)


def pick_distinct(X, values, k, scale, min_dist=0.2) -> list:
    """Indices of up to k lowest ``values`` whose rows of X are far apart.

    Parameters
    ----------
    X : ndarray, shape (n, 3)
    values : ndarray, shape (n,)
    k : int
    scale : ndarray, shape (3,)
        Per-coordinate scale of the distance.
    min_dist : float
        Minimum pairwise distance in units of ``scale``.

    Returns
    -------
    list of int
    """
    order = np.argsort(values)
    chosen = []
    for i in order:
        if not np.isfinite(values[i]):
            break
        if all(np.linalg.norm((X[i] - X[j]) / scale) > min_dist for j in chosen):
            chosen.append(i)
        if len(chosen) >= k:
            break
    return chosen
