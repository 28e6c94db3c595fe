"""Design rules of the baseline AQM laws for a network: Hollot's PI, PIE (default, tuned), RED.

Pure Python (no rclpy).  Each rule takes the network the controller knows
(N [flows], C [packets/s], Tp [s], q0 [packets]) and returns a small typed
result whose :meth:`controller_values` are parameters of the controller
(``aqm_pid_controller.params.SPECS``), so ``make_law(values)`` runs the law as
designed.  docs/results.md ("The baselines") derives each rule.

Hollot et al.'s PI (INFOCOM 2001; IEEE TAC 47(6), 2002)
    The linearised plant, without the queue-delay term of the round trip
    (the tuner's P(s) with exp(-R0 s) -> 1 in R0 s exp(-R0 s)), is ::

        P(s) = (C^2 / 2N) exp(-s R0) / ((s + z_tcp)(s + 1/R0)),   z_tcp = 2N / (R0^2 C),

    and the PI ``C(s) = K_PI (s/z + 1)/s``.  The rule: the zero cancels the TCP
    pole, z = z_tcp, which leaves ::

        L(s) = K_PI ((R0 C)^3 / (4 N^2)) exp(-s R0) / (s (R0 s + 1)),

    and K_PI puts the gain crossover at omega_g, |L(j omega_g)| = 1 ::

        K_PI = omega_g sqrt((omega_g R0)^2 + 1) 4 N^2 / (R0 C)^3,

    with phase margin 90 deg - atan(omega_g R0) - omega_g R0 (in degrees).  In
    the published example (N = 60, C = 3750 packets/s, Tp = 0.2 s, q0 = 175
    packets) the crossover is the TCP pole itself, omega_g = z_tcp = 0.526
    rad/s: K_PI = 9.649e-6 (published 9.64e-6, z = 0.53), phase margin 75.2 deg.
    Here ``omega_g`` is the chosen fraction of the TCP pole (1: the published
    choice) or the crossover with a given phase margin.  Kp = K_PI/z, Ki = K_PI.

PIE (RFC 8033)
    Every T_UPDATE, drop_prob += [alpha (tau - tau_ref) + beta (tau - tau_old)] / s(p)
    with tau = q / C the queue delay and s(p) the RFC's scaling divisor
    (``aqm_pid_controller.baselines.pie_scale``).  Summed over updates, near an
    operating point p0 (s constant) this is a PI on the queue ::

        p(t) = (beta / (s C)) q(t) + (alpha / (s T_UPDATE C)) int (q - C tau_ref) dt,

    i.e. Kp = beta / (s(p0) C), Ki = alpha / (s(p0) T_UPDATE C).  This is PIE with
    its ``capacity`` delay estimate; with the default ``sojourn`` estimate (the plant's
    sojourn time, as ns-3's PieQueueDisc and Linux's sch_pie run it) tau(t) =
    q(t - tau)/C, which adds a delay of about q0/C to the loop that the equivalent PI
    leaves out (docs/controller.md).  *Default*: the
    RFC's alpha = 0.125, beta = 1.25 (its auto-scaling on), tau_ref = q0/C.
    *Tuned*: alpha, beta such that this equivalent PI is a given PI designed for
    the network (the compare uses Hollot's rule with the published design's
    phase margin): alpha = Ki s(p0) T_UPDATE C, beta = Kp s(p0) C; the
    auto-scaling stays on, so away from p0 the gains scale as the RFC intends.

RED (Floyd and Jacobson 1993, gentle mode)
    Set for the case as issue 10's validation does: min_th = q0/2,
    max_th = 3 q0/2, max_p = 2 p0 (p0 = 2/W0^2 of the network), w_q = 0.002,
    gentle.  Then p_b(q0) = max_p (q0 - q0/2)/(max_th - min_th) = max_p/2 = p0:
    on the network it is set for, RED's equilibrium queue is q0.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

from aqm_common.jsonutil import to_jsonable

from .linear_model import operating_point

__all__ = ["HollotPIDesign", "PIEDesign", "REDDesign", "HOLLOT_EXAMPLE", "tcp_pole",
           "cancelled_phase_margin", "crossover_for_phase_margin", "hollot_pi", "hollot_pi_pm",
           "pie_equivalent_pi", "pie_default", "pie_tuned", "red_for_network"]

#: Hollot et al.'s published example network (N [flows], C [packets/s], Tp [s], q0 [packets])
HOLLOT_EXAMPLE = (60.0, 3750.0, 0.2, 175.0)


def _controller_default(name: str):
    from aqm_pid_controller.params import SPECS

    return next(s.default for s in SPECS if s.name == name)


def tcp_pole(N: float, C: float, R0: float) -> float:
    """The TCP window pole 2N / (R0^2 C) [rad/s] of the linearised plant."""
    return 2.0 * N / (R0 * R0 * C)


def cancelled_phase_margin(omega_g: float, R0: float) -> float:
    """Phase margin [deg] of exp(-s R0) / (s (R0 s + 1)) scaled to cross over at omega_g [rad/s]."""
    x = omega_g * R0
    return 90.0 - math.degrees(math.atan(x)) - math.degrees(x)


def crossover_for_phase_margin(phase_margin: float, R0: float) -> float:
    """The crossover omega_g [rad/s] at which the cancelled loop has ``phase_margin`` [deg].

    The margin 90 - atan(x) - x (x = omega_g R0, degrees) falls monotonically
    from 90 deg at x = 0 to 0 at x = 0.8603; solved by bisection.
    """
    if not (isinstance(phase_margin, (int, float)) and 0.0 < phase_margin < 90.0):
        raise ValueError(f"phase_margin = {phase_margin!r} deg is out of range: must be in (0, 90)")
    lo, hi = 0.0, math.pi / 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cancelled_phase_margin(mid, 1.0) > phase_margin:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi) / R0


@dataclass(frozen=True)
class HollotPIDesign:
    """Hollot et al.'s PI for one network.

    Units: N [flows], C [packets/s], Tp [s], q0 [packets], R0 [s]; z (the PI
    zero = the TCP pole) and omega_g (the crossover) [rad/s]; K_PI = Ki
    [1/(packet s)]; kp = K_PI/z [1/packet]; phase_margin [deg] of the design
    loop (after the cancellation, without the queue-delay term).
    """

    N: float
    C: float
    Tp: float
    q0: float
    R0: float
    z: float
    omega_g: float
    K_PI: float
    phase_margin: float
    rule: str

    @property
    def kp(self) -> float:
        return self.K_PI / self.z

    @property
    def ki(self) -> float:
        return self.K_PI

    def coefficients(self, sample_period: float) -> tuple[float, float]:
        """(a, b) of the discrete PI at ``sample_period`` [s] (bilinear rule, as the controller)."""
        from aqm_pid_controller.baselines import hollot_coefficients

        return hollot_coefficients(self.kp, self.ki, sample_period)

    def controller_values(self) -> dict[str, Any]:
        """``law = pi_hollot`` with kp, ki (the controller derives a, b at its sample period).

        p_ff = 0: the PI starts from p = 0, as Hollot et al.'s implementation does.
        """
        return {"law": "pi_hollot", "kp": self.kp, "ki": self.ki, "kd": 0.0, "q_ref": self.q0,
                "p_ff": 0.0, "pi.a": 0.0, "pi.b": 0.0}

    def to_dict(self) -> dict:
        return to_jsonable({**asdict(self), "kp": self.kp, "ki": self.ki})


def hollot_pi(N, C, Tp, q0, *, crossover_fraction: float = 1.0,
              crossover: float | None = None) -> HollotPIDesign:
    """Hollot et al.'s PI: zero at the TCP pole, K_PI from the crossover.

    Parameters
    ----------
    N, C, Tp, q0 : float
        The network the controller knows [flows, packets/s, s, packets].
    crossover_fraction : float
        omega_g as a fraction of the TCP pole 2N/(R0^2 C) (1: the published
        example's choice); ignored when ``crossover`` is given.
    crossover : float, optional
        omega_g [rad/s] itself.

    Returns
    -------
    HollotPIDesign
        Raises ValueError naming a bad value (a network without equilibrium,
        a crossover <= 0 or one with no phase margin left).
    """
    op = operating_point(N, C, Tp, q0)
    z = tcp_pole(op.N, op.C, op.R0)
    if crossover is None:
        if not (math.isfinite(crossover_fraction) and crossover_fraction > 0):
            raise ValueError(f"crossover_fraction = {crossover_fraction!r} is out of range: must be > 0")
        omega_g, rule = crossover_fraction * z, f"crossover at {crossover_fraction:g} x the TCP pole"
    else:
        omega_g, rule = float(crossover), "crossover given"
    if not (math.isfinite(omega_g) and omega_g > 0):
        raise ValueError(f"crossover = {omega_g!r} rad/s is out of range: must be > 0")
    pm = cancelled_phase_margin(omega_g, op.R0)
    if pm <= 0:
        raise ValueError(f"crossover = {omega_g:.6g} rad/s leaves no phase margin (R0 = {op.R0:.6g} s): "
                         f"must be below {crossover_for_phase_margin(1e-9, op.R0):.6g} rad/s")
    K_PI = omega_g * math.hypot(omega_g * op.R0, 1.0) * 4.0 * op.N ** 2 / (op.R0 * op.C) ** 3
    return HollotPIDesign(N=op.N, C=op.C, Tp=op.Tp, q0=op.q0, R0=op.R0, z=z, omega_g=omega_g,
                          K_PI=K_PI, phase_margin=pm, rule=rule)


def hollot_pi_pm(N, C, Tp, q0, *, phase_margin: float | None = None) -> HollotPIDesign:
    """Hollot's PI with the crossover at a given phase margin [deg].

    Default: the phase margin of the published design on its own network
    (75.2 deg), i.e. the published design's normalised crossover omega_g R0
    carried over to this network.
    """
    if phase_margin is None:
        phase_margin = hollot_pi(*HOLLOT_EXAMPLE).phase_margin
    op = operating_point(N, C, Tp, q0)
    d = hollot_pi(N, C, Tp, q0, crossover=crossover_for_phase_margin(phase_margin, op.R0))
    return HollotPIDesign(**{**asdict(d), "rule": f"crossover at phase margin {phase_margin:.4g} deg"})


def pie_equivalent_pi(alpha: float, beta: float, t_update: float, C: float,
                      p: float) -> tuple[float, float]:
    """(Kp [1/packet], Ki [1/(packet s)]) of PIE linearised at drop probability p.

    Kp = beta / (s(p) C), Ki = alpha / (s(p) T_UPDATE C), s the RFC 8033 divisor.
    """
    from aqm_pid_controller.baselines import pie_scale

    s = pie_scale(p)
    return beta / (s * C), alpha / (s * t_update * C)


class _LawSettings:
    """A design whose controller values are ``law``, ``C`` and the law's own ``<law>.<field>``.

    Subclasses (frozen dataclasses) name the law in :attr:`LAW` and the fields that
    are its parameters in :attr:`LAW_PARAMETERS`; their other fields describe the design.
    """

    LAW: ClassVar[str]
    LAW_PARAMETERS: ClassVar[tuple[str, ...]]

    def controller_values(self) -> dict[str, Any]:
        return {"law": self.LAW, "C": self.C,
                **{f"{self.LAW}.{name}": getattr(self, name) for name in self.LAW_PARAMETERS}}

    def to_dict(self) -> dict:
        return to_jsonable(asdict(self))


@dataclass(frozen=True)
class PIEDesign(_LawSettings):
    """PIE's parameters for one network.

    Units: alpha, beta [1/s]; target (QDELAY_REF) and t_update [s]; C the
    capacity the controller knows [packets/s]; p0 the operating point;
    scale = s(p0); kp [1/packet], ki [1/(packet s)] the equivalent PI at p0.
    """

    alpha: float
    beta: float
    target: float
    t_update: float
    C: float
    p0: float
    scale: float
    kp: float
    ki: float
    rule: str

    LAW = "pie"
    LAW_PARAMETERS = ("alpha", "beta", "target", "t_update")


def _pie(alpha, beta, N, C, Tp, q0, t_update, rule) -> PIEDesign:
    from aqm_pid_controller.baselines import pie_scale

    op = operating_point(N, C, Tp, q0)
    kp, ki = pie_equivalent_pi(alpha, beta, t_update, op.C, op.p0)
    return PIEDesign(alpha=float(alpha), beta=float(beta), target=op.q0 / op.C, t_update=t_update,
                     C=op.C, p0=op.p0, scale=pie_scale(op.p0), kp=kp, ki=ki, rule=rule)


def pie_default(N, C, Tp, q0) -> PIEDesign:
    """PIE with RFC 8033's alpha, beta, T_UPDATE (and auto-scaling); target delay q0/C [s]."""
    return _pie(_controller_default("pie.alpha"), _controller_default("pie.beta"), N, C, Tp, q0,
                _controller_default("pie.t_update"), "RFC 8033 defaults")


def pie_tuned(N, C, Tp, q0, kp: float, ki: float, *, t_update: float | None = None,
              rule: str = "equivalent PI given") -> PIEDesign:
    """PIE whose linearisation at the network's p0 is the PI (kp, ki).

    alpha = ki s(p0) T_UPDATE C, beta = kp s(p0) C [1/s]; raises ValueError
    for negative gains (PIE's alpha, beta are >= 0).
    """
    from aqm_pid_controller.baselines import pie_scale

    if not (kp >= 0 and ki >= 0):
        raise ValueError(f"kp = {kp!r}, ki = {ki!r}: PIE needs gains >= 0")
    t_update = _controller_default("pie.t_update") if t_update is None else float(t_update)
    op = operating_point(N, C, Tp, q0)
    s = pie_scale(op.p0)
    return _pie(ki * s * t_update * op.C, kp * s * op.C, N, C, Tp, q0, t_update, rule)


@dataclass(frozen=True)
class REDDesign(_LawSettings):
    """RED's parameters for one network: thresholds [packets], max_p, w_q, gentle; p0 the operating point."""

    min_th: float
    max_th: float
    max_p: float
    w_q: float
    gentle: bool
    C: float
    p0: float

    LAW = "red"
    LAW_PARAMETERS = ("min_th", "max_th", "max_p", "w_q", "gentle")


def red_for_network(N, C, Tp, q0, *, w_q: float = 0.002, gentle: bool = True) -> REDDesign:
    """RED set for the case: min_th = q0/2, max_th = 3 q0/2, max_p = min(1, 2 p0)."""
    op = operating_point(N, C, Tp, q0)
    if not op.q0 > 0:
        raise ValueError(f"q0 = {q0!r} is out of range: RED's thresholds q0/2, 3 q0/2 need q0 > 0")
    return REDDesign(min_th=0.5 * op.q0, max_th=1.5 * op.q0, max_p=min(1.0, 2.0 * op.p0),
                     w_q=float(w_q), gentle=bool(gentle), C=op.C, p0=op.p0)
