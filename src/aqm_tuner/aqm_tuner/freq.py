"""Frequency grids and the loop's precomputed frequency responses.

The gains enter the loop linearly, ``L = Lhat (r1 + r0 I + (r2 - R0) Dd)``, so
``Lhat``, ``I`` and ``Dd`` are computed once per grid and a batch of gains costs
one broadcast multiply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .linear_model import LoopModel

__all__ = ["FrequencyData", "frequency_grid", "band_grid", "loop_gain_bound", "loop_gain_bound_end",
           "unity_gain_end"]


def frequency_grid(model: LoopModel, omega_end: float, *, per_period: int = 16,
                   n_log: int = 40, omega_low: float | None = None) -> np.ndarray:
    """Grid on (0, omega_end]: logarithmic at low frequency, then uniform.

    Parameters
    ----------
    model : LoopModel
    omega_end : float
        Last frequency [rad/s].
    per_period : int
        Points per period 2 pi / (R0 + tau) of the delay's rotation (the uniform part).
    n_log : int
        Logarithmic points up to 0.5 / (R0 + tau).
    omega_low : float, optional
        First point [rad/s] (default 1e-6 / (R0 + tau)); omega = 0 itself is
        handled by the callers (limits).  Beyond the knee 0.5 / (R0 + tau) (an
        extension of a grid) the grid is ``omega_low`` and the uniform part's points
        above it.

    Returns
    -------
    ndarray
        Strictly ascending frequencies [rad/s].
    """
    h = model.total_delay
    lo = omega_low if omega_low is not None else 1e-6 / h
    knee = min(0.5 / h, omega_end)
    step = 2.0 * math.pi / (per_period * h)
    # (a log part from a first point beyond the knee would run backwards: issue 18, item 11)
    parts = [np.geomspace(lo, knee, n_log) if lo < knee else np.array([float(lo)])]
    if omega_end > knee:
        n = max(2, int(math.ceil((omega_end - knee) / step)) + 1)
        uniform = np.linspace(knee, omega_end, n)[1:]
        parts.append(uniform[uniform > lo])
    w = np.concatenate(parts)
    return w[w <= omega_end * (1 + 1e-15)]


def loop_gain_bound(model: LoopModel, omega, r0max: float, r1max: float, r2pmax: float):
    """An upper bound of |L(jw)| valid for all gains in a box.

    Parameters
    ----------
    model : LoopModel
    omega : float or ndarray
        [rad/s] (below pi/T for a digital loop).
    r0max, r1max, r2pmax : float
        Bounds of |r0|, |r1|, |r2 - R0|.

    Returns
    -------
    ndarray
        The bound; inf where its denominator is not positive.

    Notes
    -----
    |L| = |K C| / |D(jw)| with |D(jw)| >= sqrt((b w^2 - 2)^2 + a^2 w^2) - R0 w,
    |I| <= c_I / w (c_I = 1 continuous, pi/2 digital below Nyquist) and
    |Dd| <= min(w, 1/Tf) (continuous) or <= w (digital).
    """
    w = np.asarray(omega, dtype=float)
    b, a, R0 = model.b, model.a, model.op.R0
    den = np.sqrt((b * w * w - 2.0) ** 2 + (a * w) ** 2) - R0 * w
    cI = 1.0 if model.sample_period == 0 else math.pi / 2
    Tf = model.derivative_filter_tc
    dmax = np.minimum(w, 1.0 / Tf) if (model.sample_period == 0 and Tf > 0) else w
    num = r1max + r0max * cI / w + r2pmax * dmax
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, np.inf)


def loop_gain_bound_end(model: LoopModel, omega: np.ndarray, r0max: float, r1max: float,
                        r2pmax: float, level: float) -> float:
    """The first grid frequency past the last one where :func:`loop_gain_bound` is >= ``level``.

    Parameters
    ----------
    model : LoopModel
    omega : ndarray
        Increasing grid [rad/s] (below pi/T for a digital loop).
    r0max, r1max, r2pmax : float
        Bounds of |r0|, |r1|, |r2 - R0|.
    level : float
        The loop gain that matters.

    Returns
    -------
    float
        [rad/s]: ``omega[0]`` when the bound is below ``level`` on the whole
        grid, ``omega[-1]`` when it is not below at the grid's end.
    """
    bnd = loop_gain_bound(model, omega, r0max, r1max, r2pmax)
    above = np.nonzero(~(bnd < level))[0]
    if above.size == 0:
        return float(omega[0])
    if above[-1] + 1 < omega.size:
        return float(omega[above[-1] + 1])
    return float(omega[-1])


def unity_gain_end(model: LoopModel, r0max: float, r1max: float, r2pmax: float,
                   level: float = 0.5) -> float:
    """A frequency beyond which |L| < ``level`` for all gains in the bound box [rad/s].

    Parameters
    ----------
    model : LoopModel
    r0max, r1max, r2pmax : float
        Bounds of |r0|, |r1|, |r2 - R0|.
    level : float

    Returns
    -------
    float
        For a digital loop at most its band end pi/T.  The bound of
        :func:`loop_gain_bound` behaves like c / w for large w, so once below
        ``level`` on the tail of a fine geometric grid it stays below.

    Raises
    ------
    ValueError
        When the bound does not roll off (not a strictly proper loop).
    """
    band_end = model.omega_nyquist
    w = np.geomspace(0.1 / model.total_delay, min(1e7 / model.total_delay, band_end), 2000)
    bnd = loop_gain_bound(model, w, r0max, r1max, r2pmax)
    above = np.nonzero(~(bnd < level))[0]
    if above.size == 0:
        return float(w[0])
    if above[-1] == w.size - 1:
        if model.sample_period > 0:
            return band_end
        raise ValueError("loop gain does not roll off: the loop is not strictly proper")
    return float(w[above[-1] + 1])


def band_grid(model: LoopModel, omega_resolved: float, *, per_period: int, n_log: int,
              n_tail: int = 48) -> np.ndarray:
    """Grid on (0, omega_resolved] resolving the delay's rotation, then to the band end.

    Parameters
    ----------
    model : LoopModel
    omega_resolved : float
        End of the delay-resolving part [rad/s] (where the loop gain is small).
    per_period, n_log : int
        As :func:`frequency_grid`.
    n_tail : int
        Geometric points from ``omega_resolved`` to pi/T (digital loop only).

    Returns
    -------
    ndarray
        For a continuous loop :func:`frequency_grid` up to ``omega_resolved``; a
        digital loop's grid goes on to pi/T (included).
    """
    band_end = model.omega_nyquist
    top = min(omega_resolved, band_end)
    w = frequency_grid(model, top, per_period=per_period, n_log=n_log)
    if model.sample_period > 0 and w[-1] < band_end:
        w = np.concatenate([w, np.geomspace(w[-1], band_end, n_tail + 1)[1:]])
        w[-1] = band_end
    return w


@dataclass(frozen=True)
class FrequencyData:
    """Loop responses on a grid: ``omega`` [rad/s], ``lhat``, ``integ`` (I), ``deriv`` (Dd)."""

    model: LoopModel
    omega: np.ndarray
    lhat: np.ndarray
    integ: np.ndarray
    deriv: np.ndarray

    @classmethod
    def on(cls, model: LoopModel, omega) -> "FrequencyData":
        w = np.asarray(omega, dtype=float)
        return cls(model, w, model.lhat(w), model.integral(w), model.derivative(w))

    def loops(self, X: np.ndarray) -> np.ndarray:
        """L(jw) for each row (r0, r1, r2) of X: shape (len(X), len(omega))."""
        X = np.atleast_2d(X)
        r0, r1, r2p = X[:, 0:1], X[:, 1:2], X[:, 2:3] - self.model.op.R0
        return self.lhat[None, :] * (r1 + r0 * self.integ[None, :] + r2p * self.deriv[None, :])
