"""The paper's PID as a delay-aware digital law: p = clamp(p_ff + u_P + u_I + u_D, p_min, p_max).

Pure Python (no rclpy).

Sign.  The paper's controller is C(s) = Kp + Ki/s + Kd s.  Linearised about the
operating point (q0, p0), the TCP/queue plant answers a marking increase with a
smaller queue: ``dq = -P(s) dp`` with P(s) = K e^{-R0 s} / D(s) and P(0) = K/2
> 0.  The controller therefore acts on ``e = q - q_ref`` (more queue, more
marking): ``dp = C(s) (dq - dq_ref)``.  Substituting,
``dq = -P C (dq - dq_ref)``, i.e. ``(1 + P C) dq = P C dq_ref``: the standard
negative-feedback loop of the paper's figure (y = dq, r = dq_ref, u = -dp),
whose characteristic equation 1 + P C = 0 is the one the paper (and the tuner)
analyses.  With e = q_ref - q, as in control_toolbox, all three gains would
have to be negative.

Discretisation (exactly :mod:`aqm_pid_controller.discretisation`, which the
tuner designs with), at sample k with the measured interval T_k = t_k - t_{k-1}::

    e_k   = q_k - q_ref
    u_P   = Kp e_k
    u_I   = u_I[k-1] + Ki T_k e_k                       backward Euler of Ki e
    d_k   = (Tf d_{k-1} + (y_k - y_{k-1})) / (Tf + T_k)  filtered backward difference
    u_D   = Kd d_k

with y = q (``derivative_on = 'measurement'``, default) or y = e (``'error'``).
``d`` [packets/s] is the filtered rate of y, stored without Kd; ``u_I`` is
stored as the integral *term* (Ki already applied, in units of p).

Limits and anti-windup (the integral's increment ``Ki T_k e_k`` is called
``inc``; ``i_lim`` clamps to [i_min, i_max]; ``v`` is the unsaturated output)::

    u_I~ = i_lim(u_I[k-1] + inc)          tentative integral term
    v    = p_ff + u_P + u_I~ + u_D
    p    = clamp(v, p_min, p_max)

    none                     u_I[k] = u_I~
    conditional_integration  if v > p_max and inc > 0, or v < p_min and inc < 0
                             (the increment would push further into saturation):
                             u_I[k] = i_lim(u_I[k-1]) (frozen) and p is recomputed
                             with it; otherwise u_I[k] = u_I~
    back_calculation         u_I[k] = i_lim(u_I~ + min(1, T_k/Tt) (p - v)): the
                             stored term is pulled back by the excess, so that
                             after Tt (or at once, when T_k >= Tt) v tracks the
                             limit; p of this sample is clamp(v)
    conditional_integration_pi, back_calculation_pi
                             the same rules judged on the PI part
                             w = p_ff + u_P + u_I~ = v - u_D instead of v (w for v,
                             clamp(w) for p in the rule and the excess): the
                             saturation the integral (with the proportional term)
                             causes, not the one the derivative's noise causes; p of
                             this sample is clamp(v) as always

``Tt = tracking_tc``, or when 0, sqrt(Kd/Ki) (Kd > 0) else Kp/Ki (Kp > 0), else
0 (i.e. T_k/Tt = inf, capped at 1), as control_toolbox's default.  The state
reports ``windup = u_I[k] - (u_I[k-1] + inc)``: how much the anti-windup and the
integral limits took from pure integration in this sample (0 when inactive).
control_toolbox's conditional rule is ``error * command <= 0``; that assumes
limits symmetric about 0, ours are [0, 1], so we test the side of the
saturation instead.

Bumpless changes (issue 17).  A parameter set (several gains at once, atomically)
takes effect on the next sample.  When it changes Kp, Kd or p_ff after a sample,
the stored integral term is re-initialised at the switch so that the new gains,
applied to the last sample's error e_{k-1} and filtered rate d_{k-1}, give the
same unsaturated output that sample had::

    u_I[k-1]' = i_lim'(u_I[k-1] + (p_ff - p_ff') + (Kp - Kp') e_{k-1} + (Kd - Kd') d_{k-1})

(primes: the new values).  The next sample then moves p by what the new gains
imply for the step from k-1 to k, ``Kp' (e_k - e_{k-1}) + Ki' T_k e_k + Kd' (d_k -
d_{k-1})`` (before the limits), not by the change of the feed-forward or of Kp e:
p is continuous within the integral limits.  Ki multiplies only new increments
(the integral is stored as its term), so a Ki change needs no re-basing; a q_ref
change is not re-based (a set-point step moves p through Kp' e_k and the new
increment, and with ``derivative_on = 'error'`` through the derivative of the
error sequence: that is the control action it asks for).  Before the first
sample (or after a reset) there is nothing to keep continuous.

Median correction (``median_rate`` r [packets/s], 0: off, the paper's law).  The
integral drives the *mean* error to zero; on a queue bounded at 0 whose samples include
empty spells no law can shorten (real TCP under a changing network) that leaves the
median well below q_ref.  With
r > 0 the set point the three terms act on is q_ref + o_k, the offset o moving by
r T_k per sample towards the side the sample is not on::

    o_k = clamp(o_{k-1} + r T_k sign(q_ref - q_k), -q_ref, q_ref)    (o_0 = 0)
    e_k = q_k - q_ref - o_k

(a stochastic-approximation median tracker: o is stationary when q is above q_ref as
often as below, i.e. at median(q) = q_ref).  It is slow by design (r T_k per sample)
and bounded, so the linear loop the tuner certifies is the one about q_ref + o; a
first or gap sample does not move it; the state reports it as ``median_offset``.  The
derivative on the error (``derivative_on = 'error'``) uses q - q_ref, without o.

First sample, gaps, resets (see :mod:`aqm_pid_controller.law`): a sample
without a preceding interval sets y_{k-1} = y_k and d = 0 (no derivative
spike) and adds no increment; a first sample starts from u_I = 0, a gap sample
keeps u_I.

Take-over (bumpless start in a running loop, :meth:`Law.take_over`): the first
sample back-computes the integral term from the p in force p*, with d = 0 and
no increment, so that ``p_ff + u_P + u_I = p*``; at an output limit any u_I
beyond it gives the same p, and the one nearest the zero state is taken::

    p_min < p* < p_max:  u_I = p* - p_ff - u_P
    p* = p_min:          u_I = min(0, p_min - p_ff - u_P)
    p* = p_max:          u_I = max(0, p_max - p_ff - u_P)

then ``u_I = i_lim(u_I)``; the answer is p* exactly unless the integral limits
cut u_I (then ``clamp(p_ff + u_P + u_I)``).

Finite state: ``d`` is kept within +-RATE_LIMIT [packets/s] (a queue bounded by
q_max <= 1e12 packets with nanosecond stamps never shows a larger rate), so
with the parameter ranges of :mod:`aqm_pid_controller.params` every term is a
finite double.
"""

from __future__ import annotations

import math
from typing import Any

from .law import Law, clamp
from .params import TIME_LIMIT

__all__ = ["PID", "default_tracking_tc", "RATE_LIMIT"]

#: bound of the filtered rate d [packets/s] (2 q_max per nanosecond for the largest q_max)
RATE_LIMIT = 2e21

_CONDITIONAL = ("conditional_integration", "conditional_integration_pi")
_BACK_CALCULATION = ("back_calculation", "back_calculation_pi")
_PI_PART = ("conditional_integration_pi", "back_calculation_pi")


def default_tracking_tc(kp: float, ki: float, kd: float) -> float:
    """control_toolbox's default tracking time constant [s], at most TIME_LIMIT; 0 when
    undefined (Ki = 0)."""
    if ki <= 0.0:
        return 0.0
    if kd > 0.0:
        tt = math.sqrt(kd / ki)
    elif kp > 0.0:
        tt = kp / ki
    else:
        return 0.0
    return min(tt, TIME_LIMIT)


class PID(Law):
    """The paper's PID with measured-interval discretisation, anti-windup and bumpless changes."""

    name = "pid"
    PARAMETERS = ("kp", "ki", "kd", "q_ref", "p_ff", "anti_windup", "i_min", "i_max")

    def _configure(self) -> None:
        v = self.values
        self.tf = v["derivative_filter_tc"]
        self.on_measurement = v["derivative_on"] == "measurement"
        self.tracking_tc = v["tracking_tc"] or default_tracking_tc(self.kp, self.ki, self.kd)
        self.median_rate = v["median_rate"]

    def _init(self) -> None:
        self.u_i = 0.0          # stored integral term u_I[k-1] [p]
        self.offset = 0.0       # the median correction o of the set point [packets]
        self.d = 0.0            # filtered rate of y, d_{k-1} [packets/s]
        self._q_prev = 0.0      # q_{k-1} and the q_ref it was compared with
        self._q_ref_prev = 0.0
        self.e = math.nan
        self.u_p = self.u_d = self.u_i_used = math.nan
        self.saturated = 0.0
        self.windup = 0.0

    def _initial_p(self) -> float:
        return self.clip(self.p_ff)

    def set_params(self, changed) -> None:
        """:meth:`Law.set_params`, then the bumpless re-initialisation of the integral term
        (the module docstring): a change of Kp, Kd or p_ff leaves the last sample's
        unsaturated output as it was, so p is continuous at the switch."""
        p_ff, kp, kd = self.p_ff, self.kp, self.kd
        super().set_params(changed)
        if self._t_prev is None or self._takeover is not None or (
                p_ff == self.p_ff and kp == self.kp and kd == self.kd):
            return              # no sample yet (or a take-over pending), or no such change
        delta = (p_ff - self.p_ff) + (kp - self.kp) * self.e + (kd - self.kd) * self.d
        self.u_i = self._i_lim(self.u_i + delta)

    def _i_lim(self, x: float) -> float:
        return clamp(x, self.i_min, self.i_max)

    def _sample(self, t: float, q: float, dt: float | None) -> float:
        if dt is not None and self.median_rate > 0.0 and q != self.q_ref:
            step = self.median_rate * dt
            self.offset = clamp(self.offset + (step if q < self.q_ref else -step),
                                -self.q_ref, self.q_ref)
        e = q - self.q_ref - self.offset
        u_p = self.kp * e
        # derivative: filtered backward difference of y (q or e)
        if dt is None:
            d = 0.0
            inc = 0.0
        else:
            if self.on_measurement:
                dy = q - self._q_prev
            else:
                dy = (q - self.q_ref) - (self._q_prev - self._q_ref_prev)
            num = self.tf * self.d + dy
            den = self.tf + dt
            # num/den, bounded without forming an infinity (den > 0)
            d = num / den if abs(num) <= RATE_LIMIT * den else math.copysign(RATE_LIMIT, num)
            inc = self.ki * dt * e
        u_d = self.kd * d
        u_i_prev = self.u_i
        u_i = self._i_lim(u_i_prev + inc)
        v = self.p_ff + u_p + u_i + u_d
        p = self.clip(v)
        u_i_next = u_i
        aw = self.anti_windup
        # the output whose saturation the strategy judges: all of it, or (the *_pi
        # strategies) its PI part, without the derivative term that carries the noise
        w = v - u_d if aw in _PI_PART else v
        wc = self.clip(w)
        if w != wc:
            if aw in _CONDITIONAL:
                if (w > wc and inc > 0.0) or (w < wc and inc < 0.0):
                    u_i = u_i_next = self._i_lim(u_i_prev)
                    v = self.p_ff + u_p + u_i + u_d
                    p = self.clip(v)
            elif aw in _BACK_CALCULATION and dt is not None:
                tt = self.tracking_tc
                gain = 1.0 if tt <= dt else dt / tt
                u_i_next = self._i_lim(u_i + gain * (wc - w))
        self.saturated = 1.0 if v > self.p_max else (-1.0 if v < self.p_min else 0.0)
        self.windup = u_i_next - (u_i_prev + inc)
        self.u_i = u_i_next
        self.d = d
        self._q_prev = q
        self._q_ref_prev = self.q_ref
        self.e = e
        self.u_p = u_p
        self.u_i_used = u_i
        self.u_d = u_d
        return p

    def _take_over(self, t: float, q: float, p: float) -> float:
        e = q - self.q_ref
        u_p = self.kp * e
        base = self.p_ff + u_p
        lo, hi = self.p_min, self.p_max
        if lo < p < hi:
            u_i = p - base
        elif lo == hi:
            u_i = 0.0
        elif p <= lo:
            u_i = min(0.0, lo - base)
        else:
            u_i = max(0.0, hi - base)
        limited = self._i_lim(u_i)
        v = base + limited
        out = p if limited == u_i else self.clip(v)
        self.saturated = 1.0 if v > hi else (-1.0 if v < lo else 0.0)
        self.windup = 0.0
        self.u_i = self.u_i_used = limited
        self.d = 0.0
        self._q_prev = q
        self._q_ref_prev = self.q_ref
        self.e = e
        self.u_p = u_p
        self.u_d = 0.0
        return out

    def _state(self) -> dict[str, Any]:
        return {
            "q_ref": self.q_ref, "error": self.e, "u_p": self.u_p, "u_i": self.u_i_used,
            "u_d": self.u_d, "p_ff": self.p_ff, "kp": self.kp, "ki": self.ki, "kd": self.kd,
            "saturated": self.saturated, "windup": self.windup, "integral": self.u_i,
            "derivative_rate": self.d, "tracking_tc": self.tracking_tc,
            "median_offset": self.offset,
        }
