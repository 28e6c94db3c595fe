"""The weighted mixed sensitivity Psi = sup_w |W1 S|^2 + |W2 T|^2, computed accurately.

With L = P C, S = 1/(1 + L), T = L/(1 + L)::

    f(w) = (|W1(jw)|^2 + |W2(jw)|^2 |L(jw)|^2) / |1 + L(jw)|^2,   Psi = sup_{w >= 0} f(w).

Weights are rational, ``(numerator, denominator)`` coefficient arrays in
descending powers of s (numpy.polyval / python-control order); the defaults
are the paper's W1 = (1 + 0.01 s)/(0.01 + s) and W2 = s + 1.

Accuracy (docs/tuning.md, "Computing Psi"):

* peaks: f is sampled on a grid resolving the loop delay's rotation; every
  local maximum of f and every local minimum of |1 + L|^2 (a sharp resonance
  shows there even when f's peak falls between grid points) is refined by
  safeguarded parabolic interpolation to ~1e-12 relative;
* w -> infinity: for the continuous ideal PID |L| ~ |K Kd| / (b w), so with
  W2 = s + 1 the term |W2 T|^2 tends to (rho2 (r2 - R0) / b)^2, not 0.  The
  limit is computed in closed form and the tail is bounded: for w >= w_T a
  smooth non-oscillating envelope U(w) >= f(w) is below the largest peak found,
  so no larger value exists beyond the sampled range;
* digital loop: the band ends at the Nyquist frequency pi/T (included).

Pure numpy; no state beyond the immutable :class:`Weights` and :class:`PsiEvaluator`.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from .freq import FrequencyData, frequency_grid, loop_gain_bound, loop_gain_bound_end
from .linear_model import DOMAIN, LoopModel
from .numerics import parabola_vertex

__all__ = [
    "DEFAULT_W1",
    "DEFAULT_W2",
    "Weights",
    "weights",
    "PsiResult",
    "PsiEvaluator",
    "psi",
]

DEFAULT_W1 = ((0.01, 1.0), (1.0, 0.01))
DEFAULT_W2 = ((1.0, 1.0), (1.0,))


def _poly(name: str, coeffs) -> np.ndarray:
    try:
        c = np.atleast_1d(np.asarray(coeffs, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {coeffs!r} is not a list of numbers") from None
    if c.ndim != 1 or c.size == 0 or not np.all(np.isfinite(c)):
        raise ValueError(f"{name} = {coeffs!r} must be a non-empty list of finite numbers")
    cmax = DOMAIN.weight_coefficient_max
    big = np.nonzero(np.abs(c) > cmax)[0]
    if big.size:
        raise ValueError(f"{name} = {list(map(float, c))!r}: coefficient {float(c[big[0]])!r} is "
                         f"out of range: must be in [-{cmax:g}, {cmax:g}], the design domain "
                         f"(docs/tuning.md, section 14)")
    c = np.trim_zeros(c, "f")
    if c.size == 0:
        raise ValueError(f"{name} = {[float(x) for x in np.atleast_1d(coeffs)]!r} is the zero polynomial")
    return c


def _horner(c, s):
    y = c[0] + 0 * s
    for ck in c[1:]:
        y = y * s + ck
    return y


@dataclass(frozen=True)
class Weights:
    """W1 (on S) and W2 (on T) as numerator/denominator coefficients, descending powers of s.

    Attributes
    ----------
    w1_num, w1_den, w2_num, w2_den : tuple of float
        Coefficients of W(s) = num(s)/den(s), s in rad/s (W dimensionless).
    """

    w1_num: tuple
    w1_den: tuple
    w2_num: tuple
    w2_den: tuple

    def mag2(self, omega):
        """(|W1(jw)|^2, |W2(jw)|^2)."""
        s = 1j * np.asarray(omega, dtype=float)
        a = _horner(self.w1_num, s) / _horner(self.w1_den, s)
        b = _horner(self.w2_num, s) / _horner(self.w2_den, s)
        return a.real ** 2 + a.imag ** 2, b.real ** 2 + b.imag ** 2

    @property
    def w1_excess(self) -> int:
        """deg num - deg den of W1."""
        return len(self.w1_num) - len(self.w1_den)

    @property
    def w2_excess(self) -> int:
        return len(self.w2_num) - len(self.w2_den)

    def leading(self):
        """|lead num / lead den| of W1 and W2."""
        return (abs(self.w1_num[0] / self.w1_den[0]), abs(self.w2_num[0] / self.w2_den[0]))

    def to_dict(self) -> dict:
        """{w1: [num, den], w2: [num, den]}."""
        return {"w1": [list(self.w1_num), list(self.w1_den)],
                "w2": [list(self.w2_num), list(self.w2_den)]}


def weights(w1=DEFAULT_W1, w2=DEFAULT_W2) -> Weights:
    """Validated :class:`Weights`.

    Parameters
    ----------
    w1, w2 : pair of sequences of float
        ``((num...), (den...))``, descending powers of s.

    Returns
    -------
    Weights

    Raises
    ------
    ValueError
        For coefficients that are not finite numbers, a zero polynomial, or
        denominator roots on the imaginary axis (allowed: a simple root at
        s = 0 in W1, since S vanishes at w = 0 because of the integrator; W2
        must be finite at w = 0, where T = 1).
    """
    out = []
    for label, w in (("w1", w1), ("w2", w2)):
        try:
            num, den = w
        except (TypeError, ValueError):
            raise ValueError(f"{label} = {w!r} must be a pair (numerator, denominator)") from None
        num = _poly(f"{label} numerator", num)
        den = _poly(f"{label} denominator", den)
        for part, c in (("zero", num), ("pole", den)):
            mags = np.abs(np.roots(c)) if c.size > 1 else np.zeros(0)
            mags = mags[mags > 1e-12 * (1 + mags)]
            bad = mags[(mags < DOMAIN.corner_min) | (mags > DOMAIN.corner_max)]
            if bad.size:
                raise ValueError(
                    f"{label} has a {part} at |s| = {float(bad[0]):.4g} rad/s: out of range: its "
                    f"corner frequencies must be in [{DOMAIN.corner_min:g}, {DOMAIN.corner_max:g}] "
                    f"rad/s (a pole at s = 0 in w1 is allowed), the design domain "
                    f"(docs/tuning.md, section 14)")
        roots = np.roots(den) if den.size > 1 else np.zeros(0)
        on_axis = roots[np.abs(roots.real) <= 1e-12 * (1 + np.abs(roots))]
        at_zero = np.count_nonzero(np.abs(on_axis) <= 1e-12)
        if on_axis.size > at_zero or at_zero > (1 if label == "w1" else 0):
            raise ValueError(
                f"{label} denominator {[float(v) for v in den]!r} has poles on the imaginary axis "
                f"(allowed: one pole at s = 0 in w1 only)")
        out += [tuple(num), tuple(den)]
    return Weights(*out)


@dataclass(frozen=True)
class PsiResult:
    """Psi, where it is attained, and the peaks found (used by the optimiser).

    Attributes
    ----------
    psi : float
        sup_w f(w) (dimensionless).
    omega : float
        Frequency of the supremum [rad/s]; inf when it is the limit.
    limit : float
        lim_{w -> inf} f (continuous loop); nan for a digital loop.
    peak_omegas : ndarray
        Refined local maxima [rad/s], by decreasing value.
    peak_values : ndarray
        f at them.
    omega_checked : float
        f was resolved on [0, omega_checked] [rad/s]; beyond, a proven envelope is below psi.
    """

    psi: float
    omega: float
    limit: float
    peak_omegas: np.ndarray
    peak_values: np.ndarray
    omega_checked: float

    def to_dict(self) -> dict:
        """{psi, psi_peak_omega, psi_limit, omega_checked}."""
        return {"psi": self.psi, "psi_peak_omega": self.omega, "psi_limit": self.limit,
                "omega_checked": self.omega_checked}


def _mag2_poly(c) -> np.ndarray:
    """Coefficients (descending) in x = w^2 of |p(jw)|^2 for the real polynomial p."""
    c = np.asarray(c, float)
    n = c.size - 1
    neg = c * (-1.0) ** (n - np.arange(n + 1))          # p(-s)
    prod = np.polymul(c, neg)                            # p(s) p(-s): even in s
    even = prod[::-1][0::2]                              # ascending coefficients of s^(2k)
    return (even * (-1.0) ** np.arange(even.size))[::-1]  # s^(2k) = (-x)^k


def _brent_max(f, a: float, b: float, c: float, iterations: int):
    """(w, 1/f(w)) at the maximum of f on [a, c] from the bracket's best point b (scalar)."""
    ga, gb, gc = 1.0 / f(a), 1.0 / f(b), 1.0 / f(c)
    w, gw, v, gv = a, ga, c, gc
    gr = 0.381966011250105
    for _ in range(iterations):
        d1, d2 = b - w, b - v
        num = d1 * d1 * (gb - gv) - d2 * d2 * (gb - gw)
        den = d1 * (gb - gv) - d2 * (gb - gw)
        u = b - 0.5 * num / den if den != 0.0 else math.nan
        if abs(u - b) <= 1e-8 * abs(b) or c - a <= 1e-12 * abs(b):
            break
        ok = math.isfinite(u) and a < u < c
        if ok and w != b and v != b and w != v:
            A = ((gw - gb) / (w - b) - (gv - gb) / (v - b)) / (w - v)
            if A > 0 and A * (u - b) ** 2 <= 1e-15 * gb:
                break
        if not ok:
            u = b + gr * (c - b) if c - b > b - a else b - gr * (b - a)
        gu = 1.0 / f(u)
        if gu < gb:
            if u > b:
                a = b
            else:
                c = b
            v, gv, w, gw, b, gb = w, gw, b, gb, u, gu
        else:
            if u > b:
                c = u
            else:
                a = u
            if gu < gw:
                v, gv, w, gw = w, gw, u, gu
            elif gu < gv:
                v, gv = u, gu
    return b, gb


class PsiEvaluator:
    """Psi and its derivatives for one loop model and one pair of weights.

    Build once per design; every method is a pure function of the gains
    ``x = (r0, r1, r2)`` (thread-safe: no mutable state after construction).
    ``gain_box``: |r0|, |r1|, |r2 - R0| bounds used to choose the base grid.
    """

    def __init__(self, model: LoopModel, wts: Weights, gain_box=(10.0, 10.0, 10.0),
                 per_period: int = 16):
        self.model = model
        self.weights = wts
        self.digital = model.sample_period > 0
        if not self.digital and wts.w1_excess > 0:
            raise ValueError("w1 must be proper (deg numerator <= deg denominator): "
                             "otherwise |W1 S| grows without bound")
        self.per_period = per_period
        r0m, r1m, r2m = gain_box
        h = model.total_delay
        band_end = model.omega_nyquist          # inf for the continuous loop
        # the base grid resolves the delay's rotation where the loop gain can matter
        # (|L| >= 0.05 for some gains of the box); beyond, f is within a smooth
        # envelope of |W1|^2 + |W2|^2 |L|^2 that evaluate() checks on the tail grid
        w = np.geomspace(0.1 / h, min(1e6 / h, band_end), 1500)
        top = loop_gain_bound_end(model, w, r0m, r1m, r2m, 0.05)
        top = min(max(top, 6 * math.pi / h), band_end)
        self.omega_base = top
        grid = frequency_grid(model, top, per_period=per_period, n_log=60)
        if self.digital and grid[-1] < top:
            grid = np.append(grid, top)
        self.grid = FrequencyData.on(model, grid)
        self.w1, self.w2 = wts.mag2(grid)
        # tail: the envelope grid (up to the band end pi/T of a digital loop), with the
        # weights' pole and zero frequencies (and a lightly damped pole's neighbourhood)
        tail_end = band_end if self.digital else 1e7 / h
        self._band_end = band_end
        self._cap = band_end if self.digital else 4000.0 / h
        if self.digital:
            # the band end pi/T is a candidate of every evaluation: its responses once
            self._band_end_w = np.array([band_end])
            self._band_end_responses = self._responses(self._band_end_w)
        if top < tail_end:
            tw = [np.geomspace(top, tail_end, 400 if self.digital else 1200)]
            for c in (wts.w1_num, wts.w1_den, wts.w2_num, wts.w2_den):
                if len(c) > 1:
                    for z in np.roots(c):
                        mag = abs(z)
                        if mag > 0:
                            zeta = min(1.0, abs(z.real) / mag)
                            tw.append(mag * (1 + np.linspace(-3, 3, 13) * max(zeta, 1e-3)))
            tw = np.sort(np.concatenate(tw))
            tw = tw[np.concatenate([[True], tw[1:] != tw[:-1]])]   # np.unique, no masked-array check
            self._tail_w = tw[(tw >= top) & (tw <= tail_end)]
            self._tail_w1, self._tail_w2 = wts.mag2(self._tail_w)
        else:
            self._tail_w = None
        # |W(jw)|^2 = P(w^2) / Q(w^2): real polynomials in w^2 (for scalar_f)
        self._mag2_polys = tuple(tuple(float(v) for v in _mag2_poly(c)) for c in (
            wts.w1_num, wts.w1_den, wts.w2_num, wts.w2_den))
        rho1, rho2 = wts.leading()
        self._lim_w1 = 0.0 if wts.w1_excess < 0 else rho1 ** 2
        self._rho2 = rho2
        self._limit_affine()            # refuses weights for which Psi is infinite

    # -- pointwise -------------------------------------------------------------
    def _responses(self, omega):
        m = self.model
        w = np.asarray(omega, dtype=float)
        w1, w2 = self.weights.mag2(w)
        return m.lhat(w), m.integral(w), m.derivative(w), w1, w2

    def f_at(self, x, omega, responses=None):
        """f(w) at gains x = (r0, r1, r2) for an array of frequencies (``responses``: those
        of :meth:`_responses` at ``omega``, when known)."""
        lh, I, Dd, w1, w2 = self._responses(omega) if responses is None else responses
        r0, r1, r2 = x
        L = lh * (r1 + r0 * I + (r2 - self.model.op.R0) * Dd)
        return (w1 + w2 * np.abs(L) ** 2) / np.abs(1.0 + L) ** 2

    def f_batch(self, X) -> np.ndarray:
        """f on the base grid for each row of X: (len(X), n_grid)."""
        L = self.grid.loops(X)
        return (self.w1[None, :] + self.w2[None, :] * (L.real ** 2 + L.imag ** 2)) / (
            (1.0 + L.real) ** 2 + L.imag ** 2)

    def psi_grid(self, X) -> np.ndarray:
        """max of f on the base grid (a lower bound of Psi; for screening many points)."""
        F = self.f_batch(X)
        out = F.max(axis=1)
        lim = self.limit_batch(X)
        return np.maximum(out, np.nan_to_num(lim, nan=0.0))

    # -- the limit w -> infinity --------------------------------------------------
    def _limit_affine(self):
        """f_inf = c + (q . x + q0)^2 : returns (c, q, q0) or None (digital)."""
        if self.digital:
            return None
        m = self.model
        e2 = self.weights.w2_excess
        rho = self._rho2 / m.b
        R0 = m.op.R0
        zero = np.zeros(3)
        if m.derivative_filter_tc == 0.0:
            # |L| ~ |r2 - R0| / (b w):  |W2 L|^2 -> rho2^2 (r2 - R0)^2 / b^2 if e2 == 1
            if e2 > 1:
                raise ValueError("w2 has relative degree > 1: |W2 T| grows without bound "
                                 "for a PID without derivative filter")
            if e2 == 1:
                return self._lim_w1, np.array([0.0, 0.0, rho]), -rho * R0
            return self._lim_w1, zero, 0.0
        Tf = m.derivative_filter_tc
        # |L| ~ |r1 + (r2 - R0)/Tf| / (b w^2)
        if e2 > 2:
            raise ValueError("w2 has relative degree > 2: |W2 T| grows without bound")
        if e2 == 2:
            return self._lim_w1, np.array([0.0, rho, rho / Tf]), -rho * R0 / Tf
        return self._lim_w1, zero, 0.0

    def limit(self, x) -> float:
        """lim_{w -> inf} f(w) (nan for a digital loop: its band ends at pi/T)."""
        aff = self._limit_affine()
        if aff is None:
            return math.nan
        c, q, q0 = aff
        return float(c + (np.dot(q, x) + q0) ** 2)

    def limit_batch(self, X):
        aff = self._limit_affine()
        X = np.atleast_2d(X)
        if aff is None:
            return np.full(len(X), np.nan)
        c, q, q0 = aff
        return c + (X @ q + q0) ** 2

    def limit_derivatives(self, x):
        """(value, gradient, Hessian) of the limit, or None."""
        aff = self._limit_affine()
        if aff is None:
            return None
        c, q, q0 = aff
        v = np.dot(q, x) + q0
        return c + v * v, 2.0 * v * q, 2.0 * np.outer(q, q)

    # -- the tail envelope ------------------------------------------------------
    def _tail_start(self, x, level: float) -> float:
        """Smallest tail-grid w with U(w') < level for all tail w' >= w.

        U(w) = (|W1|^2 + |W2|^2 l^2) / (1 - l)^2 >= f(w) where the loop-gain bound
        l(w) < 1 (:func:`aqm_tuner.freq.loop_gain_bound`, valid below pi/T for a
        digital loop).
        """
        m = self.model
        r0, r1, r2 = x
        w = self._tail_w
        ell = loop_gain_bound(m, w, abs(r0), abs(r1), abs(r2 - m.op.R0))
        with np.errstate(divide="ignore", invalid="ignore"):
            U = np.where(ell < 1, (self._tail_w1 + self._tail_w2 * ell ** 2) / (1 - ell) ** 2, np.inf)
        suffix = np.maximum.accumulate(U[::-1])[::-1]
        ok = np.nonzero(suffix < level)[0]
        return float(w[ok[0]]) if ok.size else math.inf

    # -- peaks ---------------------------------------------------------------------
    def scalar_f(self, x):
        """f(w) at gains x for one float w, in plain Python complex arithmetic.

        The same function as :meth:`f_at` (the implemented PID's responses of
        :mod:`aqm_pid_controller.discretisation`, written out; tested equal to
        rounding): the one-dimensional peak refinement calls it a few dozen
        times per Psi, where numpy's per-call overhead on one-element arrays
        would dominate.
        """
        m = self.model
        r0, r1, r2 = (float(v) for v in x)
        r2p = r2 - m.op.R0
        R0, a, b, h = m.op.R0, m.a, m.b, m.total_delay
        T, Tf = m.sample_period, m.derivative_filter_tc
        pn1, pd1, pn2, pd2 = self._mag2_polys
        exp = cmath.exp
        sin = math.sin

        def horner(c, s):
            y = c[0]
            for ck in c[1:]:
                y = y * s + ck
            return y

        def f(w: float) -> float:
            jw = 1j * w
            D = (2.0 - b * w * w) + a * jw + R0 * jw * exp(-R0 * jw)
            lh = exp(-h * jw) / D
            if T == 0.0:
                I = 1.0 / jw
                Dd = jw / (1.0 + Tf * jw)
            else:
                x_ = w * T
                omz = 2.0 * sin(0.5 * x_) ** 2 + 1j * sin(x_)        # 1 - exp(-j w T)
                I = T / omz
                Dd = omz / (T + Tf * omz)
            L = lh * (r1 + r0 * I + r2p * Dd)
            x2 = w * w
            Lr, Li = L.real, L.imag
            return (horner(pn1, x2) / horner(pd1, x2)
                    + horner(pn2, x2) / horner(pd2, x2) * (Lr * Lr + Li * Li)) \
                / ((1.0 + Lr) ** 2 + Li * Li)
        return f

    def _refine(self, x, lo, mid, hi, iterations: int = 60):
        """Maximise f on brackets [lo, hi] around mid (each bracket on its own).

        Brent-style safeguarded parabolic interpolation on 1/f through the three
        best points: near a resonance f ~ A / (eps^2 + c^2 (w - w0)^2), so 1/f
        is nearly quadratic and the steps converge superlinearly; golden-section
        steps when a parabolic step leaves the bracket.  Stops when the step is
        below 1e-8 relative or the parabola cannot lower 1/f by more than 1e-15
        of its value (the rounding level of f).  Scalar (:meth:`scalar_f`).
        """
        f = self.scalar_f(x)
        bs, fs = [], []
        for a, b, c in zip(np.atleast_1d(lo), np.atleast_1d(mid), np.atleast_1d(hi)):
            bb, gb = _brent_max(f, float(a), float(b), float(c), iterations)
            bs.append(bb)
            fs.append(1.0 / gb)
        return np.array(bs), np.array(fs)

    def _refine_vectorised(self, x, lo, mid, hi, iterations: int = 60):
        """Maximise f on brackets [lo, hi] around mid, vectorised.

        Brent-style safeguarded parabolic interpolation on 1/f through the three
        best points: near a resonance f ~ A / (eps^2 + c^2 (w - w0)^2), so 1/f
        is nearly quadratic and the steps converge superlinearly; golden-section
        steps when a parabolic step leaves the bracket.
        """
        a, b, c = (np.array(v, float) for v in (lo, mid, hi))
        ga, gb, gc = (1.0 / self.f_at(x, v) for v in (a, b, c))
        # b: best, w: second, v: third point (for the parabola); [a, c]: bracket
        w, gw, v, gv = a.copy(), ga.copy(), c.copy(), gc.copy()
        gr = 0.381966011250105
        active = np.ones(b.shape, bool)
        for _ in range(iterations):
            d1, d2 = b - w, b - v
            num = d1 * d1 * (gb - gv) - d2 * d2 * (gb - gw)
            den = d1 * (gb - gv) - d2 * (gb - gw)
            with np.errstate(divide="ignore", invalid="ignore"):
                u = b - 0.5 * num / den
                # curvature of the parabola: the step can lower 1/f by at most A (u - b)^2
                A = ((gw - gb) / (w - b) - (gv - gb) / (v - b)) / (w - v)
                gain = A * (u - b) ** 2
            done = ((np.abs(u - b) <= 1e-8 * np.abs(b)) | (c - a <= 1e-12 * np.abs(b))
                    | ((A > 0) & (u > a) & (u < c) & (gain <= 1e-15 * gb)))
            active &= ~done
            if not active.any():
                break
            bad = ~np.isfinite(u) | (u <= a) | (u >= c)
            gold = np.where(c - b > b - a, b + gr * (c - b), b - gr * (b - a))
            u = np.where(active, np.where(bad, gold, u), b)
            gu = 1.0 / self.f_at(x, u)
            better = active & (gu < gb)
            worse = active & ~better
            right = u > b
            # bracket
            a = np.where(better & right, b, np.where(worse & ~right, u, a))
            c = np.where(better & ~right, b, np.where(worse & right, u, c))
            # the three best points
            second = worse & (gu < gw)
            third = worse & ~second & (gu < gv)
            v = np.where(better | second, w, np.where(third, u, v))
            gv = np.where(better | second, gw, np.where(third, gu, gv))
            w = np.where(better, b, np.where(second, u, w))
            gw = np.where(better, gb, np.where(second, gu, gw))
            b = np.where(better, u, b)
            gb = np.where(better, gu, gb)
        return b, 1.0 / gb

    def _peaks_on(self, x, w, F, den, floor: float = 0.0):
        """Refined local maxima from grid values F (and local minima of den = |1 + L|^2).

        Only candidates that can reach ``floor`` are refined: a local maximum of
        F counts with its grid value, a local minimum of den with the value the
        parabola through its three samples predicts (a resonance sharper than
        the grid still shows as a dip of den), both with a factor 2 of margin.
        """
        n = len(w)
        if n < 3:
            return np.zeros(0), np.zeros(0)
        kmax = np.nonzero((F[1:-1] >= F[:-2]) & (F[1:-1] >= F[2:]))[0] + 1
        kmin = np.nonzero((den[1:-1] <= den[:-2]) & (den[1:-1] <= den[2:]))[0] + 1
        if floor > 0 and kmin.size:
            # value at the vertex of the parabola through (w, den) at k-1, k, k+1
            _, vmin = parabola_vertex(w[kmin - 1], w[kmin], w[kmin + 1],
                                      den[kmin - 1], den[kmin], den[kmin + 1])
            num = F[kmin] * den[kmin]
            pred = num / np.maximum(vmin, 1e-300)
            pred = np.where(np.isfinite(pred), pred, np.inf)
            kmin = kmin[pred >= 0.5 * floor]
        if floor > 0 and kmax.size:
            kmax = kmax[F[kmax] >= 0.5 * floor]
        # the sorted union of the two (np.union1d, without its masked-array check)
        idx = np.sort(np.concatenate([kmax, kmin]))
        if idx.size == 0:
            return np.zeros(0), np.zeros(0)
        idx = idx[np.concatenate([[True], idx[1:] != idx[:-1]])].astype(int)
        return self._refine(x, w[idx - 1], w[idx], w[idx + 1])

    def evaluate(self, x, *, relative_floor: float = 0.0) -> PsiResult:
        """Psi at x = (r0, r1, r2) with all its peaks (peaks below relative_floor * Psi dropped)."""
        x = np.asarray(x, dtype=float)
        g = self.grid
        L = g.loops(x[None, :])[0]
        den = (1.0 + L.real) ** 2 + L.imag ** 2
        F = (self.w1 + self.w2 * (L.real ** 2 + L.imag ** 2)) / den
        wp, fp = self._peaks_on(x, g.omega, F, den, floor=F.max())
        cand_w = [wp, g.omega[[0, -1]]]
        cand_f = [fp, F[[0, -1]]]
        lim = self.limit(x)
        checked = g.omega[-1]
        if self._tail_w is not None:
            best = max(float(np.max(fp)) if fp.size else 0.0, float(F.max()))
            # extend the resolved range until the tail envelope is below the best value
            top = self._tail_start(x, best)
            cap = self._cap
            start = g.omega[-1]
            while top > start and start < cap:
                stop = min(top, cap, 4 * start)
                we = frequency_grid(self.model, stop, per_period=self.per_period, n_log=2,
                                    omega_low=start)
                we = we[we > start * (1 - 1e-12)]
                if self.digital and we[-1] < stop:
                    we = np.append(we, stop)
                Fe = self.f_at(x, we)
                lh, I, Dd, _, _ = self._responses(we)
                Le = lh * (x[1] + x[0] * I + (x[2] - self.model.op.R0) * Dd)
                dene = np.abs(1 + Le) ** 2
                wq, fq = self._peaks_on(x, we, Fe, dene, floor=best)
                cand_w += [wq, we[[-1]]]
                cand_f += [fq, Fe[[-1]]]
                best = max(best, float(np.max(fq)) if fq.size else 0.0, float(Fe.max()))
                start = we[-1]
                top = self._tail_start(x, best)
            checked = start
            if self.digital and start < self._band_end:
                # the band end pi/T is part of the digital band
                cand_w.append(self._band_end_w)
                cand_f.append(self.f_at(x, self._band_end_w, self._band_end_responses))
        cw = np.concatenate(cand_w)
        cf = np.concatenate(cand_f)
        i = int(np.argmax(cf))
        psi_v, psi_w = float(cf[i]), float(cw[i])
        if np.isfinite(lim) and lim >= psi_v:
            psi_v, psi_w = lim, math.inf
        keep = cf >= relative_floor * psi_v
        order = np.argsort(-cf[keep])
        return PsiResult(psi=psi_v, omega=psi_w, limit=lim, peak_omegas=cw[keep][order],
                         peak_values=cf[keep][order], omega_checked=float(checked))

    # -- derivatives for the optimiser --------------------------------------------
    def derivatives(self, x, omega):
        """f, gradient (len(omega), 3) and Hessian (len(omega), 3, 3) w.r.t. (r0, r1, r2)."""
        lh, I, Dd, w1, w2 = self._responses(omega)
        r0, r1, r2 = x
        L = lh * (r1 + r0 * I + (r2 - self.model.op.R0) * Dd)
        dL = np.stack([lh * I, lh, lh * Dd], axis=-1)          # dL/dx, (n, 3)
        u, v = L.real, L.imag
        N = w1 + w2 * (u * u + v * v)
        Dn = (1 + u) ** 2 + v * v
        f = N / Dn
        Du, Dv = 2 * (1 + u), 2 * v
        fu = (2 * w2 * u - f * Du) / Dn
        fv = (2 * w2 * v - f * Dv) / Dn
        fuu = (2 * w2 - 2 * fu * Du - 2 * f) / Dn
        fvv = (2 * w2 - 2 * fv * Dv - 2 * f) / Dn
        fuv = (-fu * Dv - fv * Du) / Dn
        Ju, Jv = dL.real, dL.imag                                 # (n, 3)
        grad = fu[:, None] * Ju + fv[:, None] * Jv
        hess = (fuu[:, None, None] * Ju[:, :, None] * Ju[:, None, :]
                + fvv[:, None, None] * Jv[:, :, None] * Jv[:, None, :]
                + fuv[:, None, None] * (Ju[:, :, None] * Jv[:, None, :]
                                        + Jv[:, :, None] * Ju[:, None, :]))
        return f, grad, hess


    def peak_derivatives(self, x, omega):
        """Like :meth:`derivatives`, with the Hessian of the moving peak (envelope).

        At a local maximum w_k(x) of f, Psi_k(x) = f(x, w_k(x)) has gradient
        f_x and Hessian f_xx - f_xw f_wx / f_ww (f_ww < 0): the peak's motion
        adds curvature that the fixed-w Hessian misses.  f_xw and f_ww come from
        central differences of the analytic derivatives in w.  Frequencies where
        f_ww >= 0 (band ends, not a maximum) keep the fixed-w Hessian.
        """
        w = np.asarray(omega, dtype=float)
        d = 1e-5 * w
        n = w.size
        fa, ga, Ha = self.derivatives(x, np.concatenate([w, w + d, w - d]))   # one call
        f, g, H = fa[:n], ga[:n], Ha[:n]
        fp, gp = fa[n:2 * n], ga[n:2 * n]
        fm, gm = fa[2 * n:], ga[2 * n:]
        fww = (fp - 2 * f + fm) / (d * d)
        fxw = (gp - gm) / (2 * d)[:, None]
        peak = fww < 0
        corr = np.where(peak[:, None, None],
                        -fxw[:, :, None] * fxw[:, None, :] / np.where(peak, fww, -1.0)[:, None, None],
                        0.0)
        return f, g, H + corr


def psi(model: LoopModel, r0: float, r1: float, r2: float, wts: Weights | None = None) -> PsiResult:
    """Psi at one point (builds a :class:`PsiEvaluator`; reuse one for many points).

    Parameters
    ----------
    model : LoopModel
    r0, r1, r2 : float
        Normalised gains.
    wts : Weights, optional
        Default: the paper's weights.

    Returns
    -------
    PsiResult
    """
    wts = wts or weights()
    R0 = model.op.R0
    ev = PsiEvaluator(model, wts, gain_box=(abs(r0), abs(r1), abs(r2 - R0)))
    return ev.evaluate((r0, r1, r2))
