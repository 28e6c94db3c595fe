"""The noise-aware term of the cost: what the controller does with the noise of the queue samples.

The controller reads q + n, n the part of the queue samples it cannot and should not
follow (packet-level burstiness, flow churn).  With ``dp = C (dq + n)`` and ``dq = -P dp``
the noise reaches the marking probability through the control sensitivity::

    dp = C S n,    C S = C / (1 + L).

The noise model is the one measured on the packet plant (docs/tuning.md, section 6): the
sample-to-sample jumps e_k = n_k - n_{k-1} of the queue are white with rms ``noise_rms``
[packets] (their lag-1 autocorrelation is 0.07-0.19) and the noise they add up to
decorrelates over a round trip: n_k = a n_{k-1} + e_k, a = exp(-T / R0).  Its spectrum is
noise_rms^2 T / |1 - a z^-1|^2 (z = e^{jwT}), so the variance of p it causes is::

    sigma_p^2 = noise_rms^2 (T / pi) int_0^{pi/T} |C(jw) S(jw)|^2 / |1 - a e^{-jwT}|^2 dw.

(A noise white on the samples themselves, a = 0, predicts 3 to 20 times less noise
through a filtered derivative than the packet plant shows; this model is within a factor
0.6-1.7 of it for Tf up to 1 s on the robustness scenario.)

The p the noise causes is clipped at p_min = 0, which lies p0 below the operating point:
with a Gaussian sigma_p the output sits on that bound in a fraction Phi(-p0 / sigma_p) of
the samples, and each such sample is lost for the loop (and, with an anti-windup that
judges the whole output, for the integral).  The term added to the paper's cost is
therefore the noise-driven spread of p relative to that distance::

    nu = noise_weight (sigma_p / p0)^2,      J = Psi + nu,

dimensionless like Psi (p0 the design network's fluid equilibrium, 2 / W0^2).  In the
normalised gains, C = K_C / K with K_C = r1 + r0 I + (r2 - R0) Dd (K the plant
description's gain, :attr:`aqm_tuner.linear_model.LoopModel.K`), so::

    nu(x) = noise_weight noise_rms^2 / (K p0)^2 * sum_i q_i |K_C(w_i)|^2 / |1 + L(w_i)|^2

with fixed quadrature weights q_i (the trapezoidal rule times T/pi times the noise
spectrum's shape 1 / |1 - a e^{-jw_i T}|^2, on a grid of the band that does not depend on
the gains): nu is an exactly smooth function of the gains, with the gradient and Hessian
below, and is added to every peak of Psi in the minimax (:class:`NoiseAwareEvaluator`):
minimising max_k f_k + nu is minimising J.

A continuous loop (T = 0) has no band and no sample period for the noise, so the term
needs a digital loop.  Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .cost import PsiResult
from .freq import frequency_grid
from .linear_model import LoopModel

__all__ = ["NOISE_RMS_MAX", "NOISE_WEIGHT", "NOISE_WEIGHT_MAX", "NoiseTerm", "NoiseAwareEvaluator",
           "check_noise", "band_quadrature", "noise_pole", "noise_shape", "saturation_fraction"]

#: the default weight of the noise term (the ``packet`` profile's; docs/tuning.md, section 9)
NOISE_WEIGHT = 1.0
#: largest accepted noise level [packets rms at the sample period]
NOISE_RMS_MAX = 1000.0
#: largest accepted noise weight
NOISE_WEIGHT_MAX = 1000.0


def check_noise(model: LoopModel, noise_rms, noise_weight) -> tuple[float, float]:
    """Validated (noise_rms [packets], noise_weight); ValueError naming the value and range.

    noise_rms in [0, NOISE_RMS_MAX] (0: no noise term), noise_weight in
    [0, NOISE_WEIGHT_MAX]; a noise level needs a digital loop (sample_period > 0).
    """
    out = []
    for name, value, hi, what in (("noise_rms", noise_rms, NOISE_RMS_MAX,
                                   " packets rms of the queue samples' jumps at the sample period"),
                                  ("noise_weight", noise_weight, NOISE_WEIGHT_MAX, "")):
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} = {value!r} is not a number: must be in [0, {hi:g}]"
                             f"{what}") from None
        if not (math.isfinite(x) and 0.0 <= x <= hi):
            raise ValueError(f"{name} = {value!r} is out of range: must be in [0, {hi:g}]{what}")
        out.append(x)
    if out[0] > 0 and not model.sample_period > 0:
        raise ValueError(f"noise_rms = {noise_rms!r} needs a digital loop: sample_period must be "
                         f"> 0 (the noise is that of the queue samples; the continuous PID has "
                         f"no sample period and no band to integrate over)")
    return out[0], out[1]


def noise_pole(model: LoopModel) -> float:
    """a = exp(-T / R0): the noise model's correlation from one sample to the next."""
    return math.exp(-model.sample_period / model.op.R0)


def noise_shape(model: LoopModel, omega) -> np.ndarray:
    """1 / |1 - a e^{-jwT}|^2: the noise spectrum per unit of noise_rms^2 T."""
    w = np.asarray(omega, dtype=float)
    z = np.exp(-1j * w * model.sample_period)
    return 1.0 / np.abs(1.0 - noise_pole(model) * z) ** 2


def band_quadrature(model: LoopModel, per_period: int = 16, n_log: int = 40):
    """A grid of the digital band (0, pi/T] and the weights of (T/pi) int_0^{pi/T} . / |1 - a
    e^{-jwT}|^2 dw (the noise spectrum's shape included).

    The grid resolves the loop delay's rotation (``per_period`` points per 2 pi / (R0 + tau),
    :func:`aqm_tuner.freq.frequency_grid`) and the noise spectrum's corner (``2 n_log``
    geometric points over [0.1, 30] / R0) and ends at pi/T; the weights are the trapezoidal
    rule's times T/pi times the shape (the interval below the grid's first point, 1e-6 /
    (R0 + tau), is left out).

    Returns
    -------
    (omega [rad/s], weights [1]) : ndarrays
    """
    T = model.sample_period
    end = math.pi / T
    w = frequency_grid(model, end, per_period=per_period, n_log=n_log)
    # and the noise spectrum's corner at 1/R0 (a Lorentzian in w: geometric points across it)
    R0 = model.op.R0
    corner = np.geomspace(0.1 / R0, min(30.0 / R0, end), 2 * n_log)
    w = np.unique(np.concatenate([w, corner, [end]]))
    w = w[w <= end]
    d = np.diff(w)
    q = np.zeros_like(w)
    q[:-1] += 0.5 * d
    q[1:] += 0.5 * d
    return w, q * (T / math.pi) * noise_shape(model, w)


def saturation_fraction(p0: float, sigma_p: float) -> float:
    """Phi(-p0 / sigma_p): the share of samples a Gaussian noise of rms sigma_p puts below 0
    around the operating point p0 (0 for sigma_p = 0)."""
    if not sigma_p > 0:
        return 0.0
    return 0.5 * math.erfc(p0 / (sigma_p * math.sqrt(2.0)))


@dataclass(frozen=True)
class NoiseTerm:
    """The noise-aware term nu(x) of one plant description, with its derivatives.

    Attributes
    ----------
    model : LoopModel
        A digital loop.
    noise_rms : float
        rms of the queue samples' jumps [packets] (0: the term is 0, the noise gain is
        still computed).
    noise_weight : float
        The term's weight (dimensionless).
    omega, weights : ndarray
        The band's quadrature (:func:`band_quadrature`).
    """

    model: LoopModel
    noise_rms: float
    noise_weight: float
    omega: np.ndarray
    weights: np.ndarray
    lhat: np.ndarray
    integ: np.ndarray
    deriv: np.ndarray

    def __post_init__(self):
        # d K_C / d (r0, r1, r2) on the grid, and |Lhat|^2 (for the Hessian)
        object.__setattr__(self, "_a", np.stack([self.integ, np.ones_like(self.integ),
                                                 self.deriv], axis=-1))
        object.__setattr__(self, "_la", self.lhat[:, None] * self._a)
        object.__setattr__(self, "_lhat2", self.lhat.real ** 2 + self.lhat.imag ** 2)

    @classmethod
    def of(cls, model: LoopModel, noise_rms: float = 0.0,
           noise_weight: float = NOISE_WEIGHT) -> "NoiseTerm":
        """The term on the band of ``model`` (validated by :func:`check_noise`)."""
        noise_rms, noise_weight = check_noise(model, noise_rms, noise_weight)
        if not model.sample_period > 0:
            raise ValueError("the noise term needs a digital loop (sample_period > 0)")
        w, q = band_quadrature(model)
        return cls(model, noise_rms, noise_weight, w, q, model.lhat(w), model.integral(w),
                   model.derivative(w))

    @property
    def scale(self) -> float:
        """noise_weight noise_rms^2 / (K p0)^2: nu = scale * sum_i q_i |K_C|^2 / |1 + L|^2."""
        m = self.model
        return self.noise_weight * self.noise_rms ** 2 / (m.K * m.op.p0) ** 2

    @property
    def active(self) -> bool:
        return self.scale > 0

    def _parts(self, X):
        X = np.atleast_2d(np.asarray(X, dtype=float))
        r0, r1, r2p = X[:, 0:1], X[:, 1:2], X[:, 2:3] - self.model.op.R0
        kc = r1 + r0 * self.integ[None, :] + r2p * self.deriv[None, :]
        L = self.lhat[None, :] * kc
        return kc, L

    def integrand(self, x, omega) -> np.ndarray:
        """|C(jw) S(jw)|^2 / |1 - a e^{-jwT}|^2 [1/packet^2] at gains x = (r0, r1, r2) and
        frequencies omega [rad/s] (sigma_p^2 = noise_rms^2 T/pi times its integral over the
        band; C = K_C / K)."""
        m = self.model
        w = np.asarray(omega, dtype=float)
        kc = m.controller(w, *x)
        L = m.lhat(w) * kc
        return np.abs(kc / (1.0 + L)) ** 2 / m.K ** 2 * noise_shape(m, w)

    def h2(self, X) -> np.ndarray:
        """(T/pi) int |K_C S|^2 / |1 - a e^{-jwT}|^2 dw for each row (r0, r1, r2) of X."""
        kc, L = self._parts(X)
        g = (kc.real ** 2 + kc.imag ** 2) / ((1.0 + L.real) ** 2 + L.imag ** 2)
        return g @ self.weights

    def gain(self, x) -> float:
        """rms of p per packet rms of the queue samples' jumps [1/packet]: the H2 norm of C S
        weighted by the noise spectrum's shape."""
        return math.sqrt(float(self.h2(x)[0])) / self.model.K

    def value(self, x) -> float:
        """nu at x = (r0, r1, r2)."""
        return self.scale * float(self.h2(x)[0]) if self.active else 0.0

    def values(self, X) -> np.ndarray:
        """nu for each row of X."""
        X = np.atleast_2d(X)
        return self.scale * self.h2(X) if self.active else np.zeros(len(X))

    def derivatives(self, x):
        """(nu, gradient (3,), Hessian (3, 3)) at x = (r0, r1, r2).

        With K_C linear in x (d K_C / dx = a = (I, 1, Dd)) and L = Lhat K_C::

            N = |K_C|^2,  dN = 2 Re(conj(K_C) a),  d2N = 2 Re(conj(a) a')
            D = |1 + L|^2, dD = 2 Re(conj(1 + L) Lhat a),  d2D = 2 |Lhat|^2 Re(conj(a) a')
            g = N / D,  dg = (dN - g dD) / D,  d2g = (d2N - g d2D - dg dD' - dD dg') / D
        """
        if not self.active:
            return 0.0, np.zeros(3), np.zeros((3, 3))
        kc, L = self._parts(x)
        kc, L = kc[0], L[0]
        a = self._a                                                                  # (n, 3)
        N = kc.real ** 2 + kc.imag ** 2
        one = 1.0 + L
        D = one.real ** 2 + one.imag ** 2
        g = N / D
        dN = 2.0 * (np.conj(kc)[:, None] * a).real
        dD = 2.0 * (np.conj(one)[:, None] * self._la).real
        dg = (dN - g[:, None] * dD) / D[:, None]
        q = self.weights * self.scale
        # sum_i q_i d2g_i without the (n, 3, 3) stack: d2N - g d2D = 2 (1 - g |Lhat|^2) Re(conj(a) a')
        c = 2.0 * q / D * (1.0 - g * self._lhat2)
        hess = ((np.conj(a) * c[:, None]).T @ a).real
        cross = ((q / D)[:, None] * dg).T @ dD
        return float(g @ q), q @ dg, hess - cross - cross.T


class NoiseAwareEvaluator:
    """A :class:`aqm_tuner.cost.PsiEvaluator` with the noise term added: the cost J = Psi + nu.

    Every value the minimax sees (Psi, each peak, their derivatives) carries nu, so
    :func:`aqm_tuner.minimax.minimise_psi` minimises J unchanged; ``inner`` is the plain
    evaluator (the paper's Psi) and ``noise`` the term.
    """

    def __init__(self, inner, noise: NoiseTerm):
        self.inner = inner
        self.noise = noise
        self.model = inner.model
        self.weights = inner.weights

    def evaluate(self, x, *, relative_floor: float = 0.0) -> PsiResult:
        R = self.inner.evaluate(x, relative_floor=relative_floor)
        nu = self.noise.value(x)
        return PsiResult(psi=R.psi + nu, omega=R.omega, limit=R.limit, peak_omegas=R.peak_omegas,
                         peak_values=R.peak_values + nu, omega_checked=R.omega_checked)

    def psi_grid(self, X) -> np.ndarray:
        return self.inner.psi_grid(X) + self.noise.values(X)

    def limit_derivatives(self, x):
        lim = self.inner.limit_derivatives(x)
        if lim is None:
            return None
        nu, g, H = self.noise.derivatives(x)
        return lim[0] + nu, lim[1] + g, lim[2] + H

    def derivatives(self, x, omega):
        f, g, H = self.inner.derivatives(x, omega)
        nu, gn, Hn = self.noise.derivatives(x)
        return f + nu, g + gn[None, :], H + Hn[None, :, :]

    def peak_derivatives(self, x, omega):
        f, g, H = self.inner.peak_derivatives(x, omega)
        nu, gn, Hn = self.noise.derivatives(x)
        return f + nu, g + gn[None, :], H + Hn[None, :, :]
