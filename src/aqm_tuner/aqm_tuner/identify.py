"""The plant's frequency response measured in closed loop, and the linearised model fitted to it.

Pure numpy (no rclpy, no scipy): what ``aqm calibrate`` computes from a run, usable on
any record of ``q`` and ``p`` (an in-process experiment, a recording) that carries a
known periodic excitation.

The experiment (docs/tuning.md, section 16): a stabilising controller holds the queue
near q0 and a periodic excitation ``r`` (:class:`Multisine`) is added to its output, so
``p = p_ff + C (q - q0) + r``.  With the plant ``delta q = -P delta p + v`` (the
project's sign: more marking, a shorter queue) and ``v`` the queue's noise,

    delta q = (-P r + v) / (1 + P C),        delta p = (r + C v) / (1 + P C).

``v`` reaches ``p`` through the controller, so ``q`` and ``p`` are correlated through
the noise: the ratio of their cross and auto spectra (the "direct" estimate) is biased
towards ``-1/C``.  The excitation is not: it is known, and uncorrelated with ``v``.  The
estimate here is the *joint input-output* one through the excitation (Pintelon and
Schoukens, System Identification: A Frequency Domain Approach, 2nd ed., 2012, ch. 2
and 7): at each excited line, the spectra of ``q`` and ``p`` averaged over M whole
periods of the excitation, ``P = -Q / P_p`` (equal to ``-S_qr / S_pr``, since ``r`` is
the same in every period), consistent in closed loop.  Its variance comes from the
period-to-period scatter of ``Q`` and ``P_p`` (their covariance included), to first
order; the 95 % region of a line is a disc whose radius uses the F(2, 2M - 2)
quantile (the variance is estimated from M periods).

:func:`fit_plant` fits the fluid model's linearisation
(:mod:`aqm_tuner.linear_model`), scaled, delayed and with the TCP pole moved, to the
measured lines by weighted least squares:

    P(s) = gain_factor * pole_factor * K e^{-R0 s} / D_b(s) * e^{-s (hold + extra_delay)},
    D_b(s) = (R0 s + 1)(W0 R0 s + b (1 + e^{-R0 s})) + 1 - e^{-R0 s},   b = pole_factor,

which is the fluid plant for gain_factor = pole_factor = 1 (``D_1 = D``); P(0) =
gain_factor K / 2, so ``gain_factor`` is the static gain K_real / K_fluid; ``pole_factor``
scales the rate at which a window recovers (the TCP pole 2 b / (W0 R0)) and leaves the
high-frequency gain at gain_factor * pole_factor times the fluid one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Mapping, Sequence

import numpy as np

from .linear_model import OperatingPoint

__all__ = ["Multisine", "odd_multisine", "FrequencyResponse", "QueueNoise", "closed_loop_response",
           "queue_noise", "plant_response", "Estimate", "ModelFit", "fit_plant", "t_quantile",
           "f2_quantile", "FIT_PARAMETERS", "LEVEL"]

#: the confidence level of every interval here
LEVEL = 0.95
#: the parameters :func:`fit_plant` can fit, and the value each has in the fluid model
FIT_PARAMETERS = {"gain_factor": 1.0, "pole_factor": 1.0, "extra_delay": 0.0}


# ---------------------------------------------------------------------------- quantiles
def _t_two_sided(t: float, nu: int) -> float:
    """P(|T| <= t) for Student's t with an integer number of degrees of freedom ``nu``
    (Abramowitz and Stegun 26.7.3 and 26.7.4: finite sums in theta = atan(t / sqrt(nu)))."""
    theta = math.atan(t / math.sqrt(nu))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if nu % 2:
        term, total = math.cos(theta), 0.0
        if nu > 1:
            total = term
            for j in range(2, nu - 1, 2):          # 2/3 cos^3, 2 4/(3 5) cos^5, ...
                term *= c2 * j / (j + 1)
                total += term
        return 2.0 / math.pi * (theta + s * total)
    term, total = 1.0, 1.0
    for j in range(1, nu - 2, 2):                  # 1/2 cos^2, 1 3/(2 4) cos^4, ...
        term *= c2 * j / (j + 1)
        total += term
    return s * total


def t_quantile(prob: float, dof: float) -> float:
    """Student's t quantile for ``prob`` in (0.5, 1).

    Exact (bisection of the closed-form distribution function) for an integer dof up
    to 1000; above, or for a non-integer dof, the Cornish-Fisher expansion
    (Abramowitz and Stegun 26.7.5), within 1e-9 there; the normal quantile for an
    infinite dof.
    """
    z = NormalDist().inv_cdf(prob)
    if not math.isfinite(dof):
        return z
    if float(dof).is_integer() and 1 <= dof <= 1000:
        nu, target = int(dof), 2.0 * prob - 1.0
        lo, hi = 0.0, 1.0
        while _t_two_sided(hi, nu) < target:
            hi *= 2.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _t_two_sided(mid, nu) < target else (lo, mid)
            if hi - lo <= 1e-13 * hi:
                break
        return 0.5 * (lo + hi)
    n = float(dof)
    g1 = (z ** 3 + z) / 4
    g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96
    g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384
    g4 = (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160
    return z + g1 / n + g2 / n ** 2 + g3 / n ** 3 + g4 / n ** 4


def f2_quantile(prob: float, dof: float) -> float:
    """The quantile of the F(2, dof) distribution (exact: its CDF is 1 - (1 + 2x/dof)^(-dof/2))."""
    return dof / 2.0 * ((1.0 - prob) ** (-2.0 / dof) - 1.0)


# ---------------------------------------------------------------------------- the excitation
@dataclass(frozen=True)
class Multisine:
    """A periodic excitation: a sum of cosines at whole harmonics of one period, sampled.

    ``r[n] = sum_i amplitudes[i] cos(2 pi harmonics[i] n / period_samples + phases[i])``
    at the sample times ``n * sample_period``; periodic in ``n`` with ``period_samples``.

    Attributes
    ----------
    sample_period : float
        T [s].
    period_samples : int
        Samples per period (the period is ``period_samples * T`` [s]).
    harmonics : tuple of int
        The excited lines, as multiples of the base frequency 2 pi / period.
    amplitudes : tuple of float
        Cosine amplitude of each line [unit of p].
    phases : tuple of float
        [rad].
    """

    sample_period: float
    period_samples: int
    harmonics: tuple
    amplitudes: tuple
    phases: tuple

    def __post_init__(self) -> None:
        n = self.period_samples
        if not (isinstance(n, int) and n >= 4):
            raise ValueError(f"period_samples = {n!r} is out of range: must be an integer >= 4")
        if not (math.isfinite(self.sample_period) and self.sample_period > 0):
            raise ValueError(f"sample_period = {self.sample_period!r} s is out of range: must be > 0")
        if not (len(self.harmonics) == len(self.amplitudes) == len(self.phases) >= 1):
            raise ValueError("a multisine needs one amplitude and one phase per harmonic (at least one)")
        if len(set(self.harmonics)) != len(self.harmonics) or not all(
                isinstance(k, int) and 1 <= k < n / 2 for k in self.harmonics):
            raise ValueError(f"harmonics = {list(self.harmonics)!r} must be distinct integers in "
                             f"[1, {n / 2:g}) (below the Nyquist line of {n} samples per period)")

    @property
    def period(self) -> float:
        """[s]."""
        return self.period_samples * self.sample_period

    @property
    def omega(self) -> np.ndarray:
        """The excited frequencies [rad/s]."""
        return 2.0 * math.pi * np.asarray(self.harmonics, dtype=float) / self.period

    def signal(self) -> np.ndarray:
        """One period, ``period_samples`` values."""
        X = np.zeros(self.period_samples // 2 + 1, dtype=complex)
        X[list(self.harmonics)] = (np.asarray(self.amplitudes) * np.exp(1j * np.asarray(self.phases))
                                   * self.period_samples / 2.0)
        return np.fft.irfft(X, self.period_samples)

    def values(self, n_samples: int, start: int = 0) -> np.ndarray:
        """``r`` at sample indices ``start .. start + n_samples - 1`` (periodic)."""
        one = self.signal()
        return one[(np.arange(n_samples) + start) % self.period_samples]

    @property
    def rms(self) -> float:
        return float(math.sqrt(0.5 * sum(a * a for a in self.amplitudes)))

    @property
    def peak(self) -> float:
        return float(np.max(np.abs(self.signal())))

    def to_dict(self) -> dict:
        return {"sample_period": self.sample_period, "period": self.period,
                "period_samples": self.period_samples, "harmonics": list(self.harmonics),
                "omega": self.omega.tolist(), "amplitudes": list(self.amplitudes),
                "phases": list(self.phases), "rms": self.rms, "peak": self.peak}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Multisine":
        return cls(float(d["sample_period"]), int(d["period_samples"]), tuple(int(k) for k in d["harmonics"]),
                   tuple(float(a) for a in d["amplitudes"]), tuple(float(p) for p in d["phases"]))


def odd_multisine(sample_period: float, period: float, omega_max: float, lines: int, rms: float,
                  seed: int = 0, iterations: int = 200) -> Multisine:
    """An odd multisine of ``lines`` log-spaced lines from 2 pi / period to ``omega_max``, rms ``rms``.

    Only odd harmonics are excited, so the even-order distortion of the plant (the
    largest part of its nonlinearity: q ~ p^(-1/2)) falls on lines that are not
    excited instead of biasing the estimate.  Equal amplitudes; the phases start
    random (seeded) and are set by clipping iterations (Van der Ouderaa, Schoukens and
    Renneboog 1988) to a low crest factor, so that the excitation's peaks stay close
    to its rms.  Raises ValueError naming the value when fewer than ``lines`` odd
    harmonics fit below ``omega_max`` or below the Nyquist line.
    """
    n = int(round(period / sample_period))
    if abs(n * sample_period - period) > 1e-9 * period or n < 4:
        raise ValueError(f"period = {period!r} s is not a whole number (>= 4) of sample_period = "
                         f"{sample_period!r} s samples")
    w1 = 2.0 * math.pi / period
    k_max = min(int(math.floor(omega_max / w1 + 1e-9)), (n - 1) // 2)
    odd = list(range(1, k_max + 1, 2))
    if lines < 1 or len(odd) < lines:
        raise ValueError(f"lines = {lines!r} is out of range: {len(odd)} odd harmonics of 2 pi / "
                         f"{period:g} s = {w1:.4g} rad/s lie below omega_max = {omega_max:.4g} rad/s")
    chosen: list[int] = []
    for i, x in enumerate(np.geomspace(1.0, odd[-1], lines)):
        # the odd harmonic nearest to x, above the last one taken, leaving room for the rest
        k = max(2 * int(round((x - 1) / 2)) + 1, chosen[-1] + 2 if chosen else 1)
        chosen.append(min(k, odd[-1] - 2 * (lines - 1 - i)))
    amp = rms * math.sqrt(2.0 / lines)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2 * math.pi, lines)
    best = None
    for _ in range(max(1, iterations)):
        m = Multisine(sample_period, n, tuple(chosen), (amp,) * lines, tuple(float(p) for p in phases))
        x = m.signal()
        crest = np.max(np.abs(x)) / m.rms
        if best is None or crest < best[0]:
            best = (crest, m)
        limit = 0.9 * np.max(np.abs(x))
        phases = np.angle(np.fft.rfft(np.clip(x, -limit, limit))[chosen])
    return best[1]


# ---------------------------------------------------------------------------- the estimate
@dataclass(frozen=True)
class FrequencyResponse:
    """The plant's frequency response at the excited lines, with its uncertainty.

    Attributes
    ----------
    omega : ndarray
        [rad/s].
    response : ndarray of complex
        P(j omega) [packets per unit of p], the project's sign (delta q = -P delta p):
        the fluid model's is K/2 > 0 at omega = 0.
    variance : ndarray
        E|P_hat - P|^2 of each line (first order).
    periods : int
        M, the periods averaged.
    snr_q, snr_p : ndarray
        |mean| / std of the mean of the spectra of q and p at each line.
    """

    omega: np.ndarray
    response: np.ndarray
    variance: np.ndarray
    periods: int
    snr_q: np.ndarray
    snr_p: np.ndarray

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.variance)

    def radius(self, level: float = LEVEL) -> np.ndarray:
        """Radius of the disc around each line that holds the true response with probability ``level``."""
        return np.sqrt(f2_quantile(level, 2 * self.periods - 2) * self.variance)

    def magnitude_interval(self, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray]:
        """The magnitude's interval of each line: |P| -+ the disc's radius (at least 0)."""
        mag, rad = np.abs(self.response), self.radius(level)
        return np.maximum(mag - rad, 0.0), mag + rad

    def phase_interval(self, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray]:
        """The phase's interval [rad] of each line: the angles the disc spans (-+ pi if it holds 0)."""
        mag, rad = np.abs(self.response), self.radius(level)
        half = np.where(rad < mag, np.arcsin(np.minimum(rad / np.where(mag > 0, mag, 1.0), 1.0)), math.pi)
        ph = np.angle(self.response)
        return ph - half, ph + half


@dataclass(frozen=True)
class QueueNoise:
    """The queue's noise: what is left of q when the excitation's (periodic) response is removed.

    Attributes
    ----------
    noise_rms : float
        [packets]: the rms of a white noise at the sample period whose sample-to-sample
        steps are those of the residual, rms(steps) / sqrt 2: what the controller's
        proportional and derivative terms see of the noise at high frequency.
    noise_rms_low, noise_rms_high : float
        Its interval (from the scatter of the periods' values, t quantile with M - 1 dof).
    queue_rms : float
        [packets]: the rms of the residual itself (the slow fluctuations included).
    """

    noise_rms: float
    noise_rms_low: float
    noise_rms_high: float
    queue_rms: float


def _periods(x: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or x.size < 2 * n or x.size % n:
        raise ValueError(f"the record has {x.size} samples: it must hold a whole number (at least 2) "
                         f"of periods of {n} samples")
    return x.reshape(-1, n)


def closed_loop_response(q, p, excitation: Multisine) -> FrequencyResponse:
    """The plant's response from ``p`` to ``q`` at the excited lines (the joint input-output estimate).

    ``q`` [packets] and ``p`` (the marking probability applied, excitation included)
    are sampled records of M >= 2 whole periods, sample 0 at phase 0 of the
    excitation (``excitation.values(n, 0)`` was added at those samples).  See the
    module docstring for the estimator and its variance.
    """
    n = excitation.period_samples
    Q = np.fft.rfft(_periods(q, n), axis=1)[:, list(excitation.harmonics)]
    Pp = np.fft.rfft(_periods(p, n), axis=1)[:, list(excitation.harmonics)]
    M = Q.shape[0]
    Qm, Pm = Q.mean(axis=0), Pp.mean(axis=0)
    if np.any(Pm == 0):
        raise ValueError("the record's p has no component at an excited line: was the excitation applied?")
    G = -Qm / Pm
    vq = np.sum(np.abs(Q - Qm) ** 2, axis=0) / (M - 1) / M           # variance of the means
    vp = np.sum(np.abs(Pp - Pm) ** 2, axis=0) / (M - 1) / M
    cqp = np.sum((Q - Qm) * np.conj(Pp - Pm), axis=0) / (M - 1) / M
    rel = vq / np.abs(Qm) ** 2 + vp / np.abs(Pm) ** 2 - 2.0 * np.real(cqp / (Qm * np.conj(Pm)))
    var = np.abs(G) ** 2 * np.maximum(rel, 0.0)
    with np.errstate(divide="ignore"):
        snr_q = np.abs(Qm) / np.sqrt(vq)
        snr_p = np.abs(Pm) / np.sqrt(vp)
    return FrequencyResponse(excitation.omega, G, var, M, snr_q, snr_p)


def queue_noise(q, period_samples: int, level: float = LEVEL) -> QueueNoise:
    """The queue's noise in a record of M >= 2 whole periods of a periodic excitation.

    The residual is ``q`` less its mean over the periods at each phase (the
    excitation's response, its harmonics and the mean queue), scaled by
    sqrt(M / (M - 1)) (the mean over M periods took that part of the noise's variance).
    """
    x = _periods(q, period_samples)
    M = x.shape[0]
    e = (x - x.mean(axis=0)) * math.sqrt(M / (M - 1))
    steps = np.diff(e.ravel())
    per_period = np.sqrt(0.5 * np.mean(np.diff(e, axis=1) ** 2, axis=1))
    noise = float(math.sqrt(0.5 * np.mean(steps ** 2)))
    half = t_quantile(0.5 + level / 2, M - 1) * float(np.std(per_period, ddof=1)) / math.sqrt(M)
    return QueueNoise(noise, max(noise - half, 0.0), noise + half, float(math.sqrt(np.mean(e ** 2))))


# ---------------------------------------------------------------------------- the model and its fit
def plant_response(op: OperatingPoint, omega, *, gain_factor: float = 1.0, pole_factor: float = 1.0,
                   extra_delay: float = 0.0, hold: float = 0.0):
    """The fitted model's P(j omega) [packets per unit of p] (module docstring).

    ``hold`` [s] is the part of the loop delay the sampled loop adds by itself (half a
    sample period), ``extra_delay`` [s] what the fit adds.  With the three factors at
    their fluid values this is :meth:`aqm_tuner.linear_model.LoopModel.plant` (derived
    coefficients) times e^{-j omega hold}.
    """
    s = 1j * np.asarray(omega, dtype=float)
    R0, W0 = op.R0, op.W0
    e = np.exp(-R0 * s)
    D = (R0 * s + 1.0) * (W0 * R0 * s + pole_factor * (1.0 + e)) + 1.0 - e
    return gain_factor * pole_factor * op.K * e / D * np.exp(-s * (hold + extra_delay))


@dataclass(frozen=True)
class Estimate:
    """A fitted value with its standard error and its interval at :data:`LEVEL`."""

    value: float
    std: float
    low: float
    high: float

    def to_dict(self) -> dict:
        return {"value": self.value, "std": self.std, "low": self.low, "high": self.high}

    @classmethod
    def of(cls, value: float, std: float, quantile: float) -> "Estimate":
        return cls(float(value), float(std), float(value - quantile * std), float(value + quantile * std))


@dataclass(frozen=True)
class ModelFit:
    """The weighted least-squares fit of :func:`plant_response` to a :class:`FrequencyResponse`.

    Attributes
    ----------
    parameters : dict
        Name -> :class:`Estimate` of every parameter of the model (the fixed ones with
        std 0 at their fluid value).
    free : tuple of str
        The parameters fitted.
    chi2 : float
        Sum over the lines of |P_hat - P_model|^2 / (variance / 2) (each of the real and
        imaginary parts has half the line's variance).
    dof : int
        2 x lines - free parameters.
    scale : float
        sqrt(max(1, chi2 / dof)): the standard errors are scaled by it (a model that
        does not explain the scatter of the lines is given wider intervals).
    correlation : ndarray
        The free parameters' correlation matrix.
    hold : float
        [s], the sampled loop's own delay the model includes.
    """

    parameters: dict
    free: tuple
    chi2: float
    dof: int
    scale: float
    correlation: np.ndarray
    hold: float

    def value(self, name: str) -> float:
        return self.parameters[name].value

    def response(self, op: OperatingPoint, omega):
        return plant_response(op, omega, hold=self.hold, **{k: e.value for k, e in self.parameters.items()})

    def to_dict(self) -> dict:
        return {"free": list(self.free), "parameters": {k: e.to_dict() for k, e in self.parameters.items()},
                "chi2": self.chi2, "dof": self.dof, "scale": self.scale,
                "correlation": np.asarray(self.correlation).tolist()}


def fit_plant(frf: FrequencyResponse, op: OperatingPoint, *, hold: float = 0.0,
              free: Sequence[str] = ("gain_factor", "extra_delay"), level: float = LEVEL,
              max_delay: float | None = None) -> ModelFit:
    """Fit the ``free`` parameters of :func:`plant_response` to the measured lines.

    Weighted least squares on the complex response (each line weighted by the inverse
    of its variance: the maximum-likelihood fit for circular Gaussian errors).  The
    delay is started from the best of a grid over [-R0, max_delay] (default 3 R0 +
    1 s; the gain factor solved in closed form at each point), then all free
    parameters are refined by Gauss-Newton steps (Levenberg damping).  Intervals:
    standard error from the Jacobian times :attr:`ModelFit.scale`, and Student's t
    quantile with ``dof`` degrees of freedom.
    """
    unknown = [k for k in free if k not in FIT_PARAMETERS]
    if unknown or not free or len(set(free)) != len(free):
        raise ValueError(f"free = {list(free)!r}: give distinct names of {', '.join(FIT_PARAMETERS)}")
    w = np.asarray(frf.omega, dtype=float)
    G = np.asarray(frf.response)
    dof = 2 * w.size - len(free)
    if dof < 1:
        raise ValueError(f"{w.size} lines cannot fit {len(free)} parameters")
    # the weights; a noiseless record (zero variance) is fitted unweighted, its intervals from the misfit
    var = np.asarray(frf.variance, dtype=float)
    floor = 1e-18 * np.max(np.abs(G)) ** 2
    var = np.where(np.isfinite(var) & (var > floor), var, np.nan)
    if np.all(np.isnan(var)):
        var = np.full(w.size, float(np.mean(np.abs(G) ** 2)) * 1e-12)
    var = np.where(np.isnan(var), np.nanmin(var), var)
    sw = np.sqrt(2.0 / var)
    names = list(free)
    fixed = dict(FIT_PARAMETERS)

    def model(theta):
        pars = {**fixed, **dict(zip(names, theta))}
        return plant_response(op, w, hold=hold, **pars)

    def residual(theta):
        r = (G - model(theta)) * sw
        return np.concatenate([r.real, r.imag])

    # start: the delay on a grid, the gain factor in closed form at each delay
    hi = 3.0 * op.R0 + 1.0 if max_delay is None else float(max_delay)
    step = 0.05 / max(float(np.max(w)), 1e-9)
    best = None
    base = plant_response(op, w, hold=hold)
    for tau in np.arange(-op.R0, hi + step, step):
        A = base * np.exp(-1j * w * tau)
        wt = sw ** 2
        kappa = float(np.sum(wt * np.real(np.conj(A) * G)) / np.sum(wt * np.abs(A) ** 2))
        chi = float(np.sum(wt * np.abs(G - kappa * A) ** 2))
        if best is None or chi < best[0]:
            best = (chi, kappa, tau)
    start = {"gain_factor": best[1], "extra_delay": best[2], "pole_factor": 1.0}
    theta = np.array([start[k] for k in names], dtype=float)
    lam = 1e-3
    r = residual(theta)
    cost = float(r @ r)
    for _ in range(200):
        J = _jacobian(residual, theta, r)
        A = J.T @ J
        g = J.T @ r
        try:
            delta = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-30), -g)
        except np.linalg.LinAlgError:
            break
        trial = theta + delta
        if "pole_factor" in names and trial[names.index("pole_factor")] <= 0:
            lam *= 10.0
            continue
        rt = residual(trial)
        ct = float(rt @ rt)
        if ct <= cost:
            converged = abs(cost - ct) <= 1e-12 * max(cost, 1e-300) or np.all(
                np.abs(delta) <= 1e-10 * np.maximum(np.abs(theta), 1e-3))
            theta, r, cost = trial, rt, ct
            lam = max(lam / 10.0, 1e-12)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                break
    J = _jacobian(residual, theta, r)
    chi2 = cost
    scale = math.sqrt(max(1.0, chi2 / dof))
    try:
        cov = np.linalg.inv(J.T @ J) * scale ** 2
    except np.linalg.LinAlgError:
        cov = np.full((len(names), len(names)), np.nan)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    tq = t_quantile(0.5 + level / 2, dof)
    params = {k: Estimate(v, 0.0, v, v) for k, v in FIT_PARAMETERS.items()}
    for i, k in enumerate(names):
        params[k] = Estimate.of(theta[i], std[i], tq)
    return ModelFit(params, tuple(names), float(chi2), int(dof), float(scale), corr, float(hold))


def _jacobian(fun, theta: np.ndarray, f0: np.ndarray) -> np.ndarray:
    J = np.empty((f0.size, theta.size))
    for j in range(theta.size):
        h = 1e-7 * max(1.0, abs(theta[j]))
        t = theta.copy()
        t[j] += h
        J[:, j] = (fun(t) - f0) / h
    return J
