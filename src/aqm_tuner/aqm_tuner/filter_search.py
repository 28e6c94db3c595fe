"""The derivative filter chosen by the design: a one-dimensional search over Tf.

The filter time constant Tf enters the loop non-linearly (the derivative's response
Dd = (1 - z^-1) / (T + Tf (1 - z^-1))), so it is not a coordinate of the
parameter-space method: each Tf has its own stable set and its own certified optimum
of the cost J (Psi plus the noise term).  :func:`choose_filter` minimises the optimal
cost over Tf in a stated range [lo, hi]:

1. designs at ``grid`` values of Tf spread geometrically over the range: the full
   design (the global search over the stable set) at the middle one, then outwards
   each a certified local descent started from its neighbour's optimum (the same
   normalised gains: they do not depend on Tf), the full search again where that
   descent fails;
2. golden-section refinement of log Tf in the bracket around the best of them, each
   design a certified local descent started from the nearest design's gains;
3. the design with the lowest cost, whose certificate is that of the filter chosen.

The optimum followed from the middle is the one continued along Tf (the optima of
neighbouring filters are close; the trials are in the result, ``FilterSearch.trials``).

A retune (a previous design with the same settings) skips the grid: the refinement
runs in a bracket of one grid step around the previous Tf, every design warm-started.
The design at each Tf is the caller's (``design_at``), so this module does not depend
on :mod:`aqm_tuner.design`.  Pure Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from .linear_model import DOMAIN

__all__ = ["FilterSearch", "check_filter_range", "choose_filter", "GRID", "ITERATIONS",
           "RETUNE_ITERATIONS"]

#: designs spread over the range, and golden-section steps after them (a retune: fewer)
GRID = 5
ITERATIONS = 6
RETUNE_ITERATIONS = 4
_GOLD = 0.381966011250105


def check_filter_range(value) -> tuple[float, float] | None:
    """The derivative filter range (lo, hi) [s] validated, or None (a fixed filter).

    ``None`` (or an empty sequence, or (0, 0)) is a fixed filter; otherwise
    0 < lo < hi <= DOMAIN.derivative_filter_max.  ValueError naming the value and range.
    """
    if value is None:
        return None
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"derivative_filter_range = {value!r} must be two numbers (lo, hi) [s]"
                         ) from None
    if not vals or vals == [0.0, 0.0]:
        return None
    hi_max = DOMAIN.derivative_filter_max
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals) \
            or not 0.0 < vals[0] < vals[1] <= hi_max:
        raise ValueError(f"derivative_filter_range = {value!r} is out of range: must be (lo, hi) "
                         f"with 0 < lo < hi <= {hi_max:g} s (the design chooses Tf in it; "
                         f"(0, 0): the fixed derivative_filter_tc)")
    return vals[0], vals[1]


@dataclass(frozen=True)
class FilterSearch:
    """How the derivative filter was chosen.

    Attributes
    ----------
    range : tuple of float
        (lo, hi) [s], the range searched.
    chosen : float
        The Tf of the design [s].
    trials : tuple of (float, float)
        Every (Tf [s], cost) designed, in the order they were designed (cost inf:
        that Tf had no certified design).
    warm_start : bool
        A retune's search near the previous design's Tf (no grid of full designs).
    """

    range: tuple
    chosen: float
    trials: tuple = field(default_factory=tuple)
    warm_start: bool = False

    def to_dict(self) -> dict:
        return {"range": list(self.range), "chosen": self.chosen,
                "trials": [[tf, c if math.isfinite(c) else "inf"] for tf, c in self.trials],
                "designs": len(self.trials), "warm_start": self.warm_start}


def choose_filter(design_at: Callable, lo: float, hi: float, *, previous_tf: float | None = None,
                  grid: int = GRID, iterations: int = ITERATIONS,
                  retune_iterations: int = RETUNE_ITERATIONS):
    """The design with the lowest cost over Tf in [lo, hi].

    Parameters
    ----------
    design_at : callable
        ``design_at(tf, start) -> result or None``: the certified design for the filter
        ``tf`` [s]; ``start`` is None (the full search) or an earlier result whose gains
        start one local descent.  The result has ``cost`` (float) and is returned as is.
    lo, hi : float
        The range [s], 0 < lo < hi.
    previous_tf : float, optional
        A retune: the previous design's Tf, inside the range; its result is
        ``design_at(previous_tf, "previous")``'s (the caller's warm start).
    grid, iterations, retune_iterations : int

    Returns
    -------
    (result, FilterSearch)
        ``result`` None when no Tf gave a design.
    """
    trials: list[tuple[float, float]] = []
    done: dict[float, object] = {}

    def run(tf: float, start):
        tf = min(max(tf, lo), hi)             # exp(log(hi)) may round beyond hi
        res = design_at(tf, start)
        cost = float(res.cost) if res is not None else math.inf
        trials.append((tf, cost))
        done[tf] = res
        return cost

    def nearest(u: float):
        best = None
        for tf, res in done.items():
            if res is not None and (best is None or abs(math.log(tf) - u) < abs(math.log(best[0]) - u)):
                best = (tf, res)
        return None if best is None else best[1]

    ulo, uhi = math.log(lo), math.log(hi)
    step = (uhi - ulo) / max(grid - 1, 1)
    warm = previous_tf is not None and lo <= previous_tf <= hi
    if warm:
        u0 = math.log(previous_tf)
        c0 = run(previous_tf, "previous")
        a, b = max(ulo, u0 - step), min(uhi, u0 + step)
        best_u, best_c = u0, c0
        n_iter = retune_iterations
    if not warm or not math.isfinite(best_c):
        warm = False
        us = [ulo + k * step for k in range(grid)] if grid > 1 else [0.5 * (ulo + uhi)]
        mid = len(us) // 2
        costs = [math.inf] * len(us)
        costs[mid] = run(math.exp(us[mid]), None)
        for order in (range(mid + 1, len(us)), range(mid - 1, -1, -1)):
            for i in order:
                costs[i] = run(math.exp(us[i]), nearest(us[i]))
        k = min(range(len(us)), key=lambda i: costs[i])
        best_u, best_c = us[k], costs[k]
        if not math.isfinite(best_c):
            return None, FilterSearch((lo, hi), math.nan, tuple(trials))
        a, b = us[max(k - 1, 0)], us[min(k + 1, len(us) - 1)]
        n_iter = iterations
    # golden section on [a, b] around best_u (kept as one of the interior points)
    x1, x2 = a + _GOLD * (b - a), b - _GOLD * (b - a)
    f1 = run(math.exp(x1), nearest(x1)) if n_iter > 0 else math.inf
    f2 = run(math.exp(x2), nearest(x2)) if n_iter > 1 else math.inf
    for _ in range(max(n_iter - 2, 0)):
        if f1 <= f2:
            b, x2, f2 = x2, x1, f1
            x1 = a + _GOLD * (b - a)
            f1 = run(math.exp(x1), nearest(x1))
        else:
            a, x1, f1 = x1, x2, f2
            x2 = b - _GOLD * (b - a)
            f2 = run(math.exp(x2), nearest(x2))
    tf, res = min(((tf, r) for tf, r in done.items() if r is not None),
                  key=lambda item: float(item[1].cost))
    return res, FilterSearch((lo, hi), tf, tuple(trials), warm_start=warm)
