"""Operating point and linearised TCP/AQM plant, and the loop the tuner designs for.

The fluid model of N TCP flows through one router (Misra, Gong, Towsley 2000;
Hollot, Misra, Towsley, Gong 2002), linearised about its equilibrium, is::

    delta q = -P(s) delta p,    P(s) = K exp(-R0 s) / D(s),
    D(s) = b s^2 + a s + 2 + R0 s exp(-R0 s),

with q the queue [packets], p the marking probability, and

    R0 = q0/C + Tp [s],  W0 = R0 C / N [packets],  p0 = 2 / W0^2,  K = N W0^3 / 2,
    a = (W0 + 1) R0,     b = W0 R0^2   ("derived": the linearisation, see docs/tuning.md)
                         b = W0 R0     ("paper": the number the paper uses in its example).

The term ``R0 s exp(-R0 s)`` comes from the queue dependence of the round-trip
time R(t) = q(t)/C + Tp; the linearisation is derived in docs/tuning.md.

The loop the tuner designs for adds to P the delay ``tau = sample_period/2 +
latency + extra_delay`` (zero-order hold, measured or configured latency, and a
calibrated extra delay) and uses the frequency response of the PID as implemented
(:mod:`aqm_pid_controller.discretisation`)::

    L(jw) = kappa P(jw) exp(-j w tau) (Kp + Ki I(w) + Kd Dd(w)),

``kappa = gain_factor`` the calibration's static gain correction K_real / K_fluid
(1 for the fluid model).  :class:`LoopModel` is this whole plant description, one
frozen object (:func:`loop_model` validates and builds it; :meth:`LoopModel.fluid`
is the same loop on the uncalibrated fluid plant).

In the normalised coordinates of the parameter-space method,
``r0 = K' Ki, r1 = K' Kp, r2 = K' Kd + R0`` with ``K' = kappa K`` (:attr:`LoopModel.K`),
the loop is ``L = Lhat(w) (r1 + r0 I(w) + (r2 - R0) Dd(w))`` with
``Lhat = kappa P exp(-j w tau) / K'``: the gain factor only rescales the gains, the
stable set and the cost in r are those of the fluid plant with the same loop delay.

Everything here is pure numpy; frequencies ``omega`` are in rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from aqm_pid_controller.discretisation import derivative_response, hold_delay, integral_response

__all__ = [
    "OperatingPoint",
    "operating_point",
    "COEFFICIENTS",
    "DesignDomain",
    "DOMAIN",
    "Gains",
    "NormalisedGains",
    "LoopModel",
    "CharacteristicParts",
    "loop_model",
    "gains_from_r",
    "r_from_gains",
]

#: the two coefficient conventions for b (the s^2 coefficient of D(s))
COEFFICIENTS = ("derived", "paper")


@dataclass(frozen=True)
class OperatingPoint:
    """Equilibrium of the fluid model (Hollot et al. 2002).

    Attributes
    ----------
    N : float
        Number of TCP flows [flows] (input).
    C : float
        Link capacity [packets/s] (input).
    Tp : float
        Propagation delay [s] (input).
    q0 : float
        Queue set point [packets] (input).
    R0 : float
        Round-trip time q0/C + Tp [s].
    W0 : float
        Congestion window R0 C / N [packets].
    p0 : float
        Marking probability 2 / W0^2 (dimensionless, in (0, 1]).
    K : float
        The plant's static gain factor N W0^3 / 2 [packets]; P(0) = K / 2.
    """

    N: float
    C: float
    Tp: float
    q0: float
    R0: float
    W0: float
    p0: float
    K: float

    def to_dict(self) -> dict:
        """{R0, W0, p0, K, N, C, Tp, q0} as floats."""
        return {"R0": self.R0, "W0": self.W0, "p0": self.p0, "K": self.K,
                "N": self.N, "C": self.C, "Tp": self.Tp, "q0": self.q0}


@dataclass(frozen=True)
class Gains:
    """PID gains as the controller takes them.

    Attributes
    ----------
    Kp : float
        Proportional gain [1/packet] (marking probability per packet of queue error).
    Ki : float
        Integral gain [1/(packet s)].
    Kd : float
        Derivative gain [s/packet].
    """

    Kp: float
    Ki: float
    Kd: float

    @classmethod
    def from_r(cls, r: "NormalisedGains", op: "OperatingPoint") -> "Gains":
        """The gains of normalised gains ``r`` at the operating point ``op``."""
        return cls(*(float(v) for v in gains_from_r(r.r0, r.r1, r.r2, op)))

    def to_dict(self) -> dict:
        """{Kp, Ki, Kd} as floats."""
        return {"Kp": self.Kp, "Ki": self.Ki, "Kd": self.Kd}


@dataclass(frozen=True)
class NormalisedGains:
    """The parameter-space coordinates of a PID (the paper's r0, r1, r2; dimensionless).

    ``r0 = K Ki``, ``r1 = K Kp``, ``r2 = K Kd + R0`` with K [packets] and R0 [s]
    of the operating point (:func:`gains_from_r`).
    """

    r0: float
    r1: float
    r2: float

    @classmethod
    def of(cls, x) -> "NormalisedGains":
        """From a sequence (r0, r1, r2)."""
        r0, r1, r2 = (float(v) for v in x)
        return cls(r0, r1, r2)

    def as_array(self) -> np.ndarray:
        """``np.array([r0, r1, r2])``."""
        return np.array([self.r0, self.r1, self.r2])

    def to_dict(self) -> dict:
        """{r0, r1, r2} as floats."""
        return {"r0": self.r0, "r1": self.r1, "r2": self.r2}


@dataclass(frozen=True)
class DesignDomain:
    """The inputs for which one design takes at most a few seconds (docs/tuning.md, section 14).

    A design's cost grows with the window W0 (the stable region and the number
    of peaks of Psi grow with it), with the round trip R0 and the loop delay
    against the weights' time scales, and with the number of sample periods in
    the loop delay; outside these ranges :func:`loop_model` (and so every
    design, the node's parameter check and ``aqm``) refuses the input with the
    range in the message.

    Attributes
    ----------
    R0_min, R0_max : float
        Round-trip time q0/C + Tp [s].
    W0_max : float
        Window R0 C / N [packets] (the lower end sqrt 2 is the equilibrium's).
    latency_max : float
        Extra loop latency [s].
    delay_ratio_max : float
        Largest loop delay tau = T/2 + latency + extra_delay relative to R0.
    sample_period_min : float
        Shortest sample period [s] of a digital loop (0 is the continuous PID).
    derivative_filter_max : float
        Longest derivative filter time constant [s].
    gain_factor_min, gain_factor_max : float
        Range of the calibrated static gain factor kappa = K_real / K_fluid.
    extra_delay_max : float
        Longest calibrated extra loop delay [s] (the total loop delay is bounded
        by ``delay_ratio_max`` as well).
    weight_coefficient_max : float
        Largest |coefficient| of a weight polynomial.
    corner_min, corner_max : float
        Range of |pole| and |zero| of the weights [rad/s] (a pole at 0 in W1 is allowed).
    """

    R0_min: float = 0.01
    R0_max: float = 10.0
    W0_max: float = 100.0
    latency_max: float = 10.0
    delay_ratio_max: float = 20.0
    sample_period_min: float = 1e-4
    derivative_filter_max: float = 10.0
    gain_factor_min: float = 0.1
    gain_factor_max: float = 10.0
    extra_delay_max: float = 10.0
    weight_coefficient_max: float = 1e6
    corner_min: float = 1e-4
    corner_max: float = 1e4


#: the design domain every loop model is checked against
DOMAIN = DesignDomain()


def _number(name: str, value, rule: str, ok) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is not a number: must be {rule}") from None
    if not (math.isfinite(x) and ok(x)):
        raise ValueError(f"{name} = {value!r} is out of range: must be {rule}")
    return x


def operating_point(N, C, Tp, q0) -> OperatingPoint:
    """The equilibrium (R0, W0, p0, K) of a network.

    Parameters
    ----------
    N : float
        Number of TCP flows [flows], > 0.
    C : float
        Link capacity [packets/s], > 0.
    Tp : float
        Propagation delay [s], >= 0.
    q0 : float
        Queue set point [packets], >= 0 (q0 and Tp not both 0).

    Returns
    -------
    OperatingPoint

    Raises
    ------
    ValueError
        Naming the value and the allowed range, for a value out of range or
        not finite, or a network without a TCP equilibrium: p0 = 2 / W0^2 must
        be <= 1 (W0 >= sqrt 2 packets), otherwise the flows cannot be held at
        q0 by marking.  (The ranges a design can handle in a few seconds are
        narrower: :mod:`aqm_tuner.params`.)
    """
    N = _number("N", N, "> 0 (number of TCP flows)", lambda x: x > 0)
    C = _number("C", C, "> 0 packets/s (link capacity)", lambda x: x > 0)
    Tp = _number("Tp", Tp, ">= 0 s (propagation delay)", lambda x: x >= 0)
    q0 = _number("q0", q0, ">= 0 packets (queue set point)", lambda x: x >= 0)
    R0 = q0 / C + Tp
    if not R0 > 0:
        raise ValueError(f"R0 = q0/C + Tp = {R0!r} s is out of range: must be > 0 "
                         f"(q0 = {q0!r} and Tp = {Tp!r} cannot both be 0)")
    if not math.isfinite(R0):
        raise ValueError(f"R0 = q0/C + Tp = {R0!r} s is out of range: must be > 0 and finite "
                         f"(q0 = {q0!r}, C = {C!r}, Tp = {Tp!r})")
    W0 = R0 * C / N
    if not W0 >= math.sqrt(2.0):
        p0_text = f"{2.0 / (W0 * W0):.6g}" if W0 > 1e-150 else "inf"
        raise ValueError(
            f"no TCP equilibrium for N = {N!r}, C = {C!r}, Tp = {Tp!r}, q0 = {q0!r}: "
            f"W0 = R0 C / N = {W0:.6g} packets needs p0 = 2 / W0^2 = {p0_text} > 1; "
            f"must be W0 >= sqrt(2) (fewer flows, more capacity, or a longer queue)")
    p0 = 2.0 / (W0 * W0)
    K = N * W0 * W0 * W0 / 2.0          # may be inf for an absurd W0: loop_model refuses it
    return OperatingPoint(N=N, C=C, Tp=Tp, q0=q0, R0=R0, W0=W0, p0=p0, K=K)


def gains_from_r(r0: float, r1: float, r2: float, op: OperatingPoint) -> tuple[float, float, float]:
    """The PID gains of normalised gains.

    Parameters
    ----------
    r0, r1, r2 : float
        Normalised gains (dimensionless).
    op : OperatingPoint

    Returns
    -------
    (Kp, Ki, Kd) : tuple of float
        [1/packet], [1/(packet s)], [s/packet]: Kp = r1/K, Ki = r0/K, Kd = (r2 - R0)/K.
    """
    return r1 / op.K, r0 / op.K, (r2 - op.R0) / op.K


def r_from_gains(kp: float, ki: float, kd: float, op: OperatingPoint) -> tuple[float, float, float]:
    """The normalised gains of PID gains.

    Parameters
    ----------
    kp, ki, kd : float
        [1/packet], [1/(packet s)], [s/packet].
    op : OperatingPoint

    Returns
    -------
    (r0, r1, r2) : tuple of float
        r0 = K Ki, r1 = K Kp, r2 = K Kd + R0 (dimensionless).
    """
    return op.K * ki, op.K * kp, op.K * kd + op.R0


@dataclass(frozen=True)
class LoopModel:
    """The plant description: the linearised plant, its calibration, the loop delay and the
    implemented PID (everything the design, the certificate and the tuner node need).

    Build it with :func:`loop_model` (which validates every value); immutable;
    methods are pure functions of ``omega`` (scalar or array, rad/s).

    Attributes
    ----------
    op : OperatingPoint
        The network (N, C, Tp, q0) and its fluid equilibrium (R0, W0, p0, K).
    coefficients : {"derived", "paper"}
        The coefficient convention of D(s).
    b, a : float
        The s^2 and s coefficients of D(s) [s^2, s].
    sample_period : float
        Controller sample period T [s] (0: the continuous PID).
    latency : float
        Configured extra loop latency [s].
    derivative_filter_tc : float
        Derivative filter time constant Tf [s].
    gain_factor : float
        Calibration: the static gain factor kappa = K_real / K_fluid multiplying
        the plant's gain (1: the fluid model).
    extra_delay : float
        Calibration: an effective delay [s] added to the loop delay (0: the fluid model).
    """

    op: OperatingPoint
    coefficients: str
    b: float
    a: float
    sample_period: float = 0.0
    latency: float = 0.0
    derivative_filter_tc: float = 0.0
    gain_factor: float = 1.0
    extra_delay: float = 0.0

    # -- structure -------------------------------------------------------------
    @property
    def tau(self) -> float:
        """Extra loop delay [s]: hold (half a sample period), latency and the calibrated
        extra delay."""
        return hold_delay(self.sample_period) + self.latency + self.extra_delay

    @property
    def K(self) -> float:
        """The plant's static gain factor in force [packets]: gain_factor * N W0^3 / 2
        (the normalised gains are r = K (Ki, Kp) and K Kd + R0 with this K)."""
        return self.gain_factor * self.op.K

    @property
    def calibrated(self) -> bool:
        """True when a gain factor or an extra delay corrects the fluid model."""
        return self.gain_factor != 1.0 or self.extra_delay != 0.0

    def fluid(self) -> "LoopModel":
        """The same network and loop on the fluid model (gain factor 1, no extra delay)."""
        return replace(self, gain_factor=1.0, extra_delay=0.0) if self.calibrated else self

    def with_derivative_filter(self, derivative_filter_tc: float) -> "LoopModel":
        """The same plant description with another derivative filter time constant Tf [s]
        (validated: [0, DOMAIN.derivative_filter_max])."""
        tf = _number("derivative_filter_tc", derivative_filter_tc,
                     f"in [0, {DOMAIN.derivative_filter_max:g}] s",
                     lambda x: 0 <= x <= DOMAIN.derivative_filter_max)
        return replace(self, derivative_filter_tc=tf)

    def gains(self, r) -> "Gains":
        """The PID gains (Kp, Ki, Kd) of normalised gains ``r`` (NormalisedGains or
        (r0, r1, r2)) on this plant: Kp = r1/K, Ki = r0/K, Kd = (r2 - R0)/K."""
        r0, r1, r2 = (r.r0, r.r1, r.r2) if isinstance(r, NormalisedGains) else r
        K = self.K
        return Gains(float(r1 / K), float(r0 / K), float((r2 - self.op.R0) / K))

    def normalised(self, kp: float, ki: float, kd: float) -> "NormalisedGains":
        """The normalised gains of PID gains [1/packet, 1/(packet s), s/packet] on this plant."""
        K = self.K
        return NormalisedGains(float(K * ki), float(K * kp), float(K * kd + self.op.R0))

    @property
    def ideal(self) -> bool:
        """True for the continuous PID without derivative filter: I = 1/(jw), Dd = jw."""
        return self.sample_period == 0.0 and self.derivative_filter_tc == 0.0

    @property
    def omega_nyquist(self) -> float:
        """Upper end of the design band [rad/s]: pi / T for a digital loop, inf otherwise."""
        return math.pi / self.sample_period if self.sample_period > 0 else math.inf

    @property
    def total_delay(self) -> float:
        """R0 + tau [s], the delay of the control input through the loop."""
        return self.op.R0 + self.tau

    # -- frequency responses -----------------------------------------------------
    def denominator(self, omega):
        """D(jw) = -b w^2 + j a w + 2 + j R0 w exp(-j R0 w) (dimensionless)."""
        w = np.asarray(omega, dtype=float)
        R0 = self.op.R0
        return (2.0 - self.b * w * w) + 1j * self.a * w + 1j * R0 * w * np.exp(-1j * R0 * w)

    def plant(self, omega):
        """kappa P(jw) [packets per unit of marking probability] (calibrated when kappa != 1)."""
        w = np.asarray(omega, dtype=float)
        return self.K * np.exp(-1j * self.op.R0 * w) / self.denominator(w)

    def inverse_loop_plant(self, omega):
        """K / (kappa P(jw) exp(-j w tau)) = D(jw) exp(j w (R0 + tau)) (K = :attr:`K`)."""
        w = np.asarray(omega, dtype=float)
        return self.denominator(w) * np.exp(1j * self.total_delay * w)

    def lhat(self, omega):
        """kappa P(jw) exp(-j w tau) / K: the loop per unit of normalised controller."""
        w = np.asarray(omega, dtype=float)
        return np.exp(-1j * self.total_delay * w) / self.denominator(w)

    def integral(self, omega):
        """I(w) of the implemented integrator [s] (1/(jw) for the continuous PID)."""
        return integral_response(omega, self.sample_period)

    def derivative(self, omega):
        """Dd(w) of the implemented derivative [1/s] (jw for the continuous ideal PID)."""
        return derivative_response(omega, self.sample_period, self.derivative_filter_tc)

    def controller(self, omega, r0: float, r1: float, r2: float):
        """K C(jw) = r1 + r0 I(w) + (r2 - R0) Dd(w) (normalised controller)."""
        return r1 + r0 * self.integral(omega) + (r2 - self.op.R0) * self.derivative(omega)

    def loop(self, omega, r0: float, r1: float, r2: float):
        """L(jw) = kappa P(jw) exp(-j w tau) C(jw)."""
        return self.lhat(omega) * self.controller(omega, r0, r1, r2)

    # -- time-domain form ---------------------------------------------------------
    def quasi_polynomial(self, r0: float, r1: float, r2: float):
        """The closed loop's characteristic quasi-polynomial as ``[(delay, coeffs), ...]``.

        ``chi(s) = sum_k p_k(s) exp(-s h_k)`` (coefficients in descending powers
        of s, as numpy.polyval), with the delay-free term first.  For the
        continuous loop (``sample_period = 0``) its zeros are exactly the closed
        loop's poles:  ``chi = s (1 + Tf s) D(s) + exp(-s (R0 + tau)) K N_C(s)``.

        For a digital loop (``sample_period = T > 0``) there is no such entire
        function; this returns the *continuous surrogate* in which the backward-
        Euler integrator and the filtered backward difference are replaced by
        their phase-exact delay forms ``exp(s T/2) / s`` and
        ``s exp(-s T/2) / (1 + Tf s)``; its frequency response equals the design
        model's to O((w T)^2) below the Nyquist frequency (docs/tuning.md).
        """
        R0, b, a = self.op.R0, self.b, self.a
        Tf = self.derivative_filter_tc
        T = self.sample_period
        h = self.total_delay
        r2p = r2 - R0
        # s D(s) = b s^3 + a s^2 + 2 s  +  R0 s^2 exp(-R0 s);  times (1 + Tf s)
        filt = np.array([Tf, 1.0]) if Tf > 0 else np.array([1.0])
        sD0 = np.polymul(filt, [b, a, 2.0, 0.0])
        sD1 = np.polymul(filt, [R0, 0.0, 0.0])
        terms: dict[float, np.ndarray] = {}

        def add(delay: float, coeffs) -> None:
            key = float(delay)
            terms[key] = np.polyadd(terms.get(key, np.zeros(1)), np.asarray(coeffs, float))

        add(0.0, sD0)
        add(R0, sD1)
        # controller numerator times K: (r1 s + r0 phi_I)(1 + Tf s) + r2p s^2 phi_D,
        # with phi_I = exp(sT/2) and phi_D = exp(-sT/2) in the surrogate (1 when T = 0)
        half = 0.5 * T
        add(h, np.polymul(filt, [r1, 0.0]))
        add(h - half, np.polymul(filt, [r0]))
        add(h + half, [r2p, 0.0, 0.0])
        out = []
        for delay in sorted(terms):
            c = np.trim_zeros(terms[delay], "f")
            if c.size and np.any(c != 0):
                out.append((delay, c))
        return out

    def characteristic_parts(self) -> "CharacteristicParts":
        """chi(s) split by gain: ``F + r0 A0 + r1 A1 + (r2 - R0) A2`` (the terms of
        :meth:`quasi_polynomial`, continuous surrogate for a digital loop)."""
        R0, b, a = self.op.R0, self.b, self.a
        Tf = self.derivative_filter_tc
        h = self.total_delay
        half = 0.5 * self.sample_period
        filt = np.array([Tf, 1.0]) if Tf > 0 else np.array([1.0])
        F = ((0.0, np.polymul(filt, [b, a, 2.0, 0.0])), (R0, np.polymul(filt, [R0, 0.0, 0.0])))
        return CharacteristicParts(F=F, A0=((h - half, filt),),
                                   A1=((h, np.polymul(filt, [1.0, 0.0])),),
                                   A2=((h + half, np.array([1.0, 0.0, 0.0])),))

    def to_dict(self) -> dict:
        """The loop: {sample_period, latency, derivative_filter_tc, tau} [s] (tau includes
        the calibrated extra delay)."""
        return {"sample_period": self.sample_period, "latency": self.latency,
                "derivative_filter_tc": self.derivative_filter_tc, "tau": self.tau}

    def calibration_dict(self) -> dict:
        """The calibration: {gain_factor, extra_delay [s], K [packets] (the gain in force),
        calibrated}."""
        return {"gain_factor": self.gain_factor, "extra_delay": self.extra_delay,
                "K": self.K, "calibrated": self.calibrated}

    def description(self) -> dict:
        """Every input of :func:`loop_model` (the plant description as plain values):
        ``loop_model(**model.description())`` rebuilds this model."""
        op = self.op
        return {"N": op.N, "C": op.C, "Tp": op.Tp, "q0": op.q0,
                "coefficients": self.coefficients, "sample_period": self.sample_period,
                "latency": self.latency, "derivative_filter_tc": self.derivative_filter_tc,
                "gain_factor": self.gain_factor, "extra_delay": self.extra_delay}


@dataclass(frozen=True)
class CharacteristicParts:
    """The characteristic quasi-polynomial as an affine function of the gains.

    ``chi(s) = F(s) + r0 A0(s) + r1 A1(s) + (r2 - R0) A2(s)``, each part a sum of
    ``polyval(coeffs, s) exp(-s delay)`` over its ``(delay [s], coeffs)`` terms
    (coefficients in descending powers of s [rad/s]).
    """

    F: tuple
    A0: tuple
    A1: tuple
    A2: tuple

    def evaluate(self, s, derivative: int = 0):
        """(F, A0, A1, A2) at complex ``s`` (array), or their ``derivative``-th derivatives."""
        return self.derivatives(s, derivative)[derivative]

    def derivatives(self, s, up_to: int = 0):
        """[(F, A0, A1, A2) and their derivatives of order 1..up_to] at complex ``s``.

        d^k/ds^k [p(s) e^{-s h}] = e^{-s h} sum_j C(k, j) p^(j)(s) (-h)^(k-j); the
        polynomial values p^(j)(s) and the delay factors are computed once for all k.
        """
        s = np.asarray(s, dtype=complex)
        out = [[None] * 4 for _ in range(up_to + 1)]
        exps = {}                       # exp(-h s) once per delay (F and A0 share R0)
        for idx, part in enumerate(self._coefficient_chains(up_to)):
            acc = [np.zeros_like(s) for _ in range(up_to + 1)]
            for h, chain in part:
                e = exps.get(h)
                if e is None:
                    e = exps[h] = np.exp(-h * s)
                vals = [np.polyval(cj, s) if cj.size else np.zeros_like(s) for cj in chain]
                for k in range(up_to + 1):
                    tot = vals[0] * (-h) ** k
                    for j in range(1, k + 1):
                        tot = tot + math.comb(k, j) * vals[j] * (-h) ** (k - j)
                    acc[k] = acc[k] + tot * e
            for k in range(up_to + 1):
                out[k][idx] = acc[k]
        return [tuple(v) for v in out]

    def max_delay(self) -> float:
        """The largest delay of any term [s]."""
        return max(h for part in (self.F, self.A0, self.A1, self.A2) for h, _ in part)

    def _coefficient_chains(self, up_to: int):
        """Per part (F, A0, A1, A2), per term: (delay, (p, p', ..., p^(up_to))) as float
        arrays (empty past the degree), made once per ``up_to``: the parts do not change
        between calls (max_decay's determinant and its root refinement call
        :meth:`derivatives` a dozen times)."""
        cache = self.__dict__.setdefault("_chains", {})     # not a field: frozen, eq, hash unaffected
        got = cache.get(up_to)
        if got is None:
            parts = []
            for part in (self.F, self.A0, self.A1, self.A2):
                terms = []
                for h, c in part:
                    chain, cj = [], np.asarray(c, float)
                    for _ in range(up_to + 1):
                        chain.append(cj)
                        cj = np.polyder(cj) if cj.size > 1 else np.zeros(0)
                    terms.append((h, tuple(chain)))
                parts.append(tuple(terms))
            got = cache[up_to] = tuple(parts)
        return got


def loop_model(N, C, Tp, q0, *, coefficients: str = "derived", sample_period: float = 0.0,
               latency: float = 0.0, derivative_filter_tc: float = 0.0,
               gain_factor: float = 1.0, extra_delay: float = 0.0) -> LoopModel:
    """The :class:`LoopModel` (the plant description) for a network, a loop and a
    calibration; validates every input.

    Parameters
    ----------
    N, C, Tp, q0 : float
        The network: flows, capacity [packets/s], propagation delay [s], queue
        set point [packets] (:func:`operating_point`).
    coefficients : {"derived", "paper"}
        The s^2 coefficient b of D(s): W0 R0^2 (the linearisation) or W0 R0
        (the value in the paper's numerical example).
    sample_period : float
        Controller sample period T [s]; 0 is the continuous PID.  At most R0.
    latency : float
        Extra loop delay [s], >= 0.
    derivative_filter_tc : float
        Derivative filter time constant Tf [s], >= 0.
    gain_factor : float
        Calibrated static gain factor kappa = K_real / K_fluid in
        [DOMAIN.gain_factor_min, DOMAIN.gain_factor_max] (1: the fluid model).
    extra_delay : float
        Calibrated extra loop delay [s] in [0, DOMAIN.extra_delay_max] (0: the fluid
        model); part of the loop delay tau, which the design domain bounds.

    Returns
    -------
    LoopModel

    Raises
    ------
    ValueError
        Naming the bad value and its allowed range.
    """
    op = operating_point(N, C, Tp, q0)
    if coefficients not in COEFFICIENTS:
        raise ValueError(f"coefficients = {coefficients!r} is not allowed: must be one of "
                         + ", ".join(repr(c) for c in COEFFICIENTS))
    dom = DOMAIN
    sample_period = _number("sample_period", sample_period, ">= 0 s (0: continuous PID)",
                            lambda x: x >= 0)
    latency = _number("latency", latency, f"in [0, {dom.latency_max:g}] s",
                      lambda x: 0 <= x <= dom.latency_max)
    derivative_filter_tc = _number("derivative_filter_tc", derivative_filter_tc,
                                   f"in [0, {dom.derivative_filter_max:g}] s",
                                   lambda x: 0 <= x <= dom.derivative_filter_max)
    gain_factor = _number("gain_factor", gain_factor,
                          f"in [{dom.gain_factor_min:g}, {dom.gain_factor_max:g}] (K_real / "
                          f"K_fluid; 1: the fluid model)",
                          lambda x: dom.gain_factor_min <= x <= dom.gain_factor_max)
    extra_delay = _number("extra_delay", extra_delay,
                          f"in [0, {dom.extra_delay_max:g}] s (0: the fluid model)",
                          lambda x: 0 <= x <= dom.extra_delay_max)
    if not dom.R0_min <= op.R0 <= dom.R0_max:
        raise ValueError(
            f"R0 = q0/C + Tp = {op.R0:.6g} s is out of range: must be in [{dom.R0_min:g}, "
            f"{dom.R0_max:g}] s, the design domain (q0 = {op.q0:g} packets, C = {op.C:g} "
            f"packets/s, Tp = {op.Tp:g} s; docs/tuning.md, section 14)")
    if op.W0 > dom.W0_max:
        raise ValueError(
            f"W0 = R0 C / N = {op.W0:.6g} packets is out of range: must be in [sqrt(2), "
            f"{dom.W0_max:g}] packets, the design domain (N = {op.N:g} flows, C = {op.C:g} "
            f"packets/s, R0 = {op.R0:.6g} s: more flows or less capacity; docs/tuning.md, "
            f"section 14)")
    if sample_period > 0 and sample_period > op.R0:
        raise ValueError(f"sample_period = {sample_period!r} s is out of range: must be <= R0 = "
                         f"{op.R0:.6g} s (the loop must be sampled faster than its round trip)")
    tau = hold_delay(sample_period) + latency + extra_delay
    if tau > dom.delay_ratio_max * op.R0:
        name, value = ("extra_delay", extra_delay) if extra_delay > 0 else ("latency", latency)
        terms = "latency + extra_delay" if extra_delay > 0 else "latency"
        raise ValueError(
            f"{name} = {value!r} s is out of range: the loop delay tau = sample_period/2 + "
            f"{terms} = {tau:.6g} s must be <= {dom.delay_ratio_max:g} R0 = "
            f"{dom.delay_ratio_max * op.R0:.6g} s, the design domain (docs/tuning.md, section 14)")
    if 0 < sample_period < dom.sample_period_min:
        raise ValueError(f"sample_period = {sample_period!r} s is out of range: must be 0 "
                         f"(continuous PID) or in [{dom.sample_period_min:g}, R0 = {op.R0:.6g}] s, "
                         f"the design domain (docs/tuning.md, section 14)")
    b = op.W0 * op.R0 ** 2 if coefficients == "derived" else op.W0 * op.R0
    a = (op.W0 + 1.0) * op.R0
    return LoopModel(op=op, coefficients=coefficients, b=b, a=a, sample_period=sample_period,
                     latency=latency, derivative_filter_tc=derivative_filter_tc,
                     gain_factor=gain_factor, extra_delay=extra_delay)
