"""Baseline AQM laws for the paper's comparisons: Hollot et al.'s PI, PIE (RFC 8033), RED.

Pure Python (no rclpy).  Each is a :class:`~aqm_pid_controller.law.Law`, so it
shares the sample guard (first sample, reset, gap, invalid samples, fail-safe)
and the output limits [p_min, p_max] with the PID; the mathematics below is
what runs on a valid sample.  docs/controller.md derives and discusses them.

Hollot et al.'s discrete PI (``law = 'pi_hollot'``)
    ``p[k] = a (q[k] - q_ref) - b (q[k-1] - q_ref) + p[k-1]``, clamped to the
    output limits, and the clamped value is the next p[k-1] (the velocity
    form's own anti-windup).  a, b are ``pi.a``, ``pi.b``, or when both are 0
    the bilinear (Tustin) discretisation of Kp + Ki/s at ``sample_period`` T:
    a = Kp + Ki T/2, b = Kp - Ki T/2.  It is a fixed-rate design: the measured
    interval does not enter (the PID law is the interval-aware one).  The
    first sample starts from p[-1] = clamp(p_ff) and q[-1] = q_ref (at rest at
    the set point); a gap sample adds only the proportional part of the
    increment, ((a + b)/2) (q[k] - q[k-1]), not the integral part
    ((a - b)/2) (e[k] + e[k-1]) over the unknown interval.  Both terms use the
    current q_ref, as the formula has one q_ref: a set-point change acts
    through the integral part only.  Take-over (bumpless start in a running
    loop): the first sample starts from p[k-1] = p* (the p in force) and
    q[k-1] = q[k], so it answers p* and the next increments follow.

PIE (``law = 'pie'``, RFC 8033 sections 4.1-4.4, 5.2 and 5.5)
    queue delay qdelay, by ``pie.qdelay_estimator``: ``sojourn`` (default), the
    plant's sojourn time of the packet that left its queue last (the sample's
    ``sojourn``: the timestamp estimate of RFC 8033 4.3, what ns-3's PieQueueDisc
    and Linux's sch_pie use by default; q/C when a sample has none, counted in
    ``sojourn_missing``); ``capacity``, q / C with the configured C (Little's law
    with the capacity for the departure rate); ``dequeue_rate``, q / avg_dq_rate,
    the departure rate measured in cycles from the plant's served-packet count (the
    sample's ``served``; RFC 8033 5.2 as ns-3's PieQueueDisc runs it, at sample
    resolution: a cycle starts when q >= dq_threshold and ends once dq_threshold
    packets have been served, avg_dq_rate <- (1 - w) avg_dq_rate + w rate; 0 delay
    until the first cycle ends).  Every T_UPDATE (``pie.t_update``)::

        p = alpha (qdelay - QDELAY_REF) + beta (qdelay - qdelay_old)
        p /= 2048, 512, 128, 32, 8, 2 if drop_prob < 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1
        if cap_drop_adjustment and drop_prob >= 0.1 and p > 0.02: p = 0.02
        drop_prob += p
        if qdelay == 0 and qdelay_old == 0: drop_prob *= 0.98      (decay)
        drop_prob = clamp(drop_prob, 0, 1)
        burst_allowance = max(0, burst_allowance - T_UPDATE)
        qdelay_old = qdelay

    and at every sample (the RFC's enqueue side, Appendix A), after the due
    updates: if drop_prob == 0 and qdelay < QDELAY_REF/2 and qdelay_old <
    QDELAY_REF/2, burst_allowance = MAX_BURST.

    The RFC's periodic timer runs on the sample clock: the due times are
    t_0 + n T_UPDATE (t_0: the first sample, or the sample after a gap); every
    due time reached by a sample (within 1 ns) is one update with that
    sample's delay, so with sample_period <= T_UPDATE there is at most one
    update per sample; at most MAX_UPDATES per sample (a longer interval
    restarts the schedule at the sample).  The published p is the probability
    with which the router would mark an arriving packet, i.e. after the RFC's
    enqueue-side rules: 0 while burst_allowance > 0 (burst tolerance, 4.4), 0
    when qdelay_old < QDELAY_REF/2 and drop_prob < 0.2 or when q <= 2 packets
    (work-conserving safeguard, 4.1), drop_prob otherwise.  The state reports
    drop_prob itself.  Initially drop_prob = qdelay_old = 0 and
    burst_allowance = MAX_BURST.  Take-over: drop_prob = p* (the p in force),
    qdelay_old = this sample's delay, burst_allowance = 0 (p* > 0: the loop is
    not in a burst); p* = 0 is the zero state.

RED (``law = 'red'``, Floyd and Jacobson 1993; gentle mode Floyd 2000)
    Per packet arrival, avg <- (1 - w_q) avg + w_q q.  Between samples the
    queue is taken as q[k] and n = C T_k packets arrive (the arrival rate
    equals the capacity C when the link is busy; RED's own idle-time rule
    uses the same count), so per sample::

        avg <- (1 - w) avg + w q[k],   w = 1 - (1 - w_q)^(C T_k)

    then p_b = 0 below min_th, max_p (avg - min_th)/(max_th - min_th) up to
    max_th, and above it 1, or in gentle mode max_p + (1 - max_p)
    (avg - max_th)/max_th up to 2 max_th and 1 beyond.  The published p is
    p_b.  RED's per-packet spacing of the marks (Floyd's count,
    p_a = p_b / (1 - count p_b), or the ``wait`` variant) depends on the
    packets since the last mark, which only the router sees: the controller
    sends with every answer the ``marking`` code a router that marks packet by
    packet needs (:func:`red_marking`; docs/controller.md), and publishes p_b,
    which is what the fluid models the paper builds on (Misra et al., Hollot et
    al.) use.  avg starts at 0; a gap sample keeps avg and averages nothing in.
    Take-over: avg = the smallest average whose p_b is the p in force
    (:func:`red_average`); p* = 0 is the zero state.
"""

from __future__ import annotations

import math
from typing import Any

from .law import MARK_INDEPENDENT, Law

__all__ = ["HollotPI", "PIE", "RED", "hollot_coefficients", "pie_scale", "red_probability",
           "red_average", "red_marking", "RED_BELOW", "RED_COUNT", "RED_WAIT", "RED_FORCED"]


def hollot_coefficients(kp: float, ki: float, sample_period: float) -> tuple[float, float]:
    """(a, b) of the bilinear (Tustin) discretisation of Kp + Ki/s at period T [s].

    s -> (2/T)(1 - z^-1)/(1 + z^-1) turns Ki/s into (Ki T/2)(1 + z^-1)/(1 - z^-1), so
    (1 - z^-1) P(z) = [(Kp + Ki T/2) - (Kp - Ki T/2) z^-1] E(z).
    """
    half = 0.5 * ki * sample_period
    return kp + half, kp - half


class HollotPI(Law):
    """Hollot, Misra, Towsley and Gong's discrete PI in velocity form."""

    name = "pi_hollot"
    PARAMETERS = ("q_ref", "p_ff")

    def _configure(self) -> None:
        v = self.values
        if v["pi.a"] == 0.0 and v["pi.b"] == 0.0:
            self.a, self.b = hollot_coefficients(v["kp"], v["ki"], v["sample_period"])
            self.derived = True
        else:
            self.a, self.b = v["pi.a"], v["pi.b"]
            self.derived = False

    def _init(self) -> None:
        self._p_prev = self.clip(self.p_ff)
        self._q_prev = None       # None: at rest at the set point
        self.e = math.nan
        self.saturated = 0.0

    def _initial_p(self) -> float:
        return self._p_prev

    def _sample(self, t: float, q: float, dt: float | None) -> float:
        e = q - self.q_ref
        if self._q_prev is None:           # first sample: e[-1] = 0
            v = self._p_prev + self.a * e
        elif dt is None:                   # after a gap: proportional part only
            v = self._p_prev + 0.5 * (self.a + self.b) * (q - self._q_prev)
        else:
            v = self.a * e - self.b * (self._q_prev - self.q_ref) + self._p_prev
        p = self.clip(v)
        self.saturated = 1.0 if v > self.p_max else (-1.0 if v < self.p_min else 0.0)
        self._p_prev = p
        self._q_prev = q
        self.e = e
        return p

    def _take_over(self, t: float, q: float, p: float) -> float:
        self._p_prev = p
        self._q_prev = q
        self.e = q - self.q_ref
        self.saturated = 0.0
        return p

    def _state(self) -> dict[str, Any]:
        return {"q_ref": self.q_ref, "error": self.e, "a": self.a, "b": self.b,
                "coefficients_derived": 1.0 if self.derived else 0.0,
                "saturated": self.saturated}


#: RFC 8033 section 4.2: (drop_prob below this, divide the adjustment by this)
_PIE_TABLE = ((1e-6, 2048.0), (1e-5, 512.0), (1e-4, 128.0), (1e-3, 32.0), (1e-2, 8.0),
              (1e-1, 2.0))


def pie_scale(drop_prob: float) -> float:
    """RFC 8033's auto-tuning divisor of the adjustment for the current drop_prob."""
    for limit, divisor in _PIE_TABLE:
        if drop_prob < limit:
            return divisor
    return 1.0


class PIE(Law):
    """Proportional Integral controller Enhanced, RFC 8033, driven by queue samples."""

    name = "pie"
    PARAMETERS = ("C", "pie.target", "pie.alpha", "pie.beta", "pie.max_burst", "pie.qdelay_estimator",
                  "pie.dq_threshold", "pie.dq_weight")

    #: RFC 8033 4.1: no random drop while the queue holds at most a couple of packets
    SAFEGUARD_PACKETS = 2.0
    #: a due time counts as reached this close before it [s] (stamps are whole ns)
    DUE_TOLERANCE = 1e-9
    #: most drop-probability updates made for one sample; a sample later than this many
    #: T_UPDATE restarts the schedule at itself (bounded work, also for stamps so large
    #: that adding T_UPDATE no longer changes them)
    MAX_UPDATES = 1000

    def _configure(self) -> None:
        v = self.values
        self.cap = v["pie.cap_drop_adjustment"]
        t_update = v["pie.t_update"]
        if getattr(self, "_anchor", None) is not None and t_update != self.t_update:
            # a new period starts at the last due time (the schedule keeps its phase)
            self._anchor += self._n * self.t_update
            self._n = 0
        self.t_update = t_update

    def _init(self) -> None:
        self.drop_prob = 0.0
        self.qdelay_old = 0.0
        self.qdelay = math.nan
        self.burst_allowance = self.max_burst
        self.updates = 0
        self._anchor: float | None = None
        self._n = 0
        #: samples whose measurement the estimator needed was missing (q/C taken instead;
        #: counted over the law's life, like invalid_samples)
        self.sojourn_missing = getattr(self, "sojourn_missing", 0)
        self.served_missing = getattr(self, "served_missing", 0)
        # the dequeue-rate estimator: the average rate [packets/s] (0: none yet) and the
        # cycle in progress, (t [s], served [packets]) at its start (None: no cycle)
        self.avg_dq_rate = 0.0
        self._cycle: tuple[float, float] | None = None
        self._served_prev: float | None = None

    def _rebase(self) -> None:
        self._anchor = None
        self._cycle = None

    def _estimate(self, t: float, q: float) -> float:
        """The queue delay [s] of this sample by the configured estimator."""
        est = self.qdelay_estimator
        if est == "sojourn":
            s = self.sojourn
            if s is not None and 0.0 <= s < math.inf:
                return float(s)
            self.sojourn_missing += 1
        elif est == "dequeue_rate":
            served = self.served
            if served is not None and 0.0 <= served < math.inf:
                self._measure_dequeue_rate(t, q, float(served))
                return q / self.avg_dq_rate if self.avg_dq_rate > 0.0 else 0.0
            self.served_missing += 1
        return q / self.C

    def _measure_dequeue_rate(self, t: float, q: float, served: float) -> None:
        """RFC 8033 5.2 (as ns-3's PieQueueDisc): a cycle starts when q >= dq_threshold and
        ends once dq_threshold packets have been served; each finished cycle's rate enters
        the average with weight dq_weight (the first one is taken as it is)."""
        if self._served_prev is not None and served < self._served_prev:
            self._cycle = None                  # the plant's count restarted
        self._served_prev = served
        thr = self.dq_threshold
        if self._cycle is None:
            if q >= thr:
                self._cycle = (t, served)
            return
        t0, s0 = self._cycle
        count = served - s0
        if count >= thr and t > t0:
            rate = count / (t - t0)
            w = self.dq_weight
            self.avg_dq_rate = rate if self.avg_dq_rate == 0.0 else (1.0 - w) * self.avg_dq_rate + w * rate
            self._cycle = (t, served) if q > thr else None

    def _update(self, qdelay: float) -> None:
        """One RFC 8033 drop-probability update (sections 4.2, 4.4, 5.5)."""
        p = self.alpha * (qdelay - self.target) + self.beta * (qdelay - self.qdelay_old)
        p /= pie_scale(self.drop_prob)
        if self.cap and self.drop_prob >= 0.1 and p > 0.02:
            p = 0.02
        dp = self.drop_prob + p
        if qdelay == 0.0 and self.qdelay_old == 0.0:
            dp *= 0.98
        dp = min(max(dp, 0.0), 1.0)
        self.burst_allowance = max(0.0, self.burst_allowance - self.t_update)
        half = 0.5 * self.target
        if (self.qdelay_estimator == "dequeue_rate" and self.avg_dq_rate > 0.0 and dp == 0.0
                and qdelay < half and self.qdelay_old < half):
            # congestion over: the next cycle measures afresh (ns-3's CalculateP, once there
            # is an estimate to forget)
            self.avg_dq_rate = 0.0
            self._cycle = None
        self.qdelay_old = qdelay
        self.drop_prob = dp
        self.updates += 1

    def _sample(self, t: float, q: float, dt: float | None) -> float:
        return self._answer(t, q, self._estimate(t, q))

    def _answer(self, t: float, q: float, qdelay: float) -> float:
        """The due updates with this sample's delay, then the published p."""
        if self._anchor is None:          # first sample, or after a gap: (re)start the timer
            self._anchor = t
            self._n = 0
        else:
            reached = t + self.DUE_TOLERANCE
            made = 0
            while self._anchor + (self._n + 1) * self.t_update <= reached:
                if made == self.MAX_UPDATES:
                    self._anchor = t
                    self._n = 0
                    break
                self._n += 1
                made += 1
                self._update(qdelay)
        self.qdelay = qdelay
        # congestion over (RFC 8033 4.4, checked on the enqueue side): full burst allowance
        half = 0.5 * self.target
        if self.drop_prob == 0.0 and qdelay < half and self.qdelay_old < half:
            self.burst_allowance = self.max_burst
        if self.burst_allowance > 0.0:
            p = 0.0
        elif ((self.qdelay_old < 0.5 * self.target and self.drop_prob < 0.2)
              or q <= self.SAFEGUARD_PACKETS):
            p = 0.0
        else:
            p = self.drop_prob
        return self.clip(p)

    def _take_over(self, t: float, q: float, p: float) -> float:
        qdelay = self._estimate(t, q)
        if p > 0.0:
            self.drop_prob = p
            self.qdelay_old = qdelay
            self.burst_allowance = 0.0
        return self._answer(t, q, qdelay)

    def _state(self) -> dict[str, Any]:
        return {"q_ref": self.target * self.C, "error": self.q - self.target * self.C,
                "qdelay": self.qdelay, "target": self.target, "qdelay_old": self.qdelay_old,
                "drop_prob": self.drop_prob, "burst_allowance": self.burst_allowance,
                "updates": float(self.updates), "avg_dq_rate": self.avg_dq_rate,
                "sojourn_missing": float(self.sojourn_missing),
                "served_missing": float(self.served_missing)}


def red_probability(avg: float, min_th: float, max_th: float, max_p: float,
                    gentle: bool) -> float:
    """RED's marking probability p_b for the average queue avg [packets]."""
    if avg < min_th:
        return 0.0
    if avg < max_th:
        return max_p * (avg - min_th) / (max_th - min_th)
    if gentle and avg < 2.0 * max_th:
        return max_p + (1.0 - max_p) * (avg - max_th) / max_th
    return 1.0


def red_average(p: float, min_th: float, max_th: float, max_p: float, gentle: bool) -> float:
    """The smallest average queue [packets] whose p_b (:func:`red_probability`) is ``p``.

    ``p`` in [0, 1].  Without gentle mode p_b jumps from max_p to 1 at max_th; a
    ``p`` in that jump gets the nearer of the two ends (just below max_th, or
    max_th).  ``p = 0`` gives 0 (RED's initial average).
    """
    if p <= 0.0:
        return 0.0
    if p < max_p:
        return min_th + (p / max_p) * (max_th - min_th)
    if gentle:
        if max_p >= 1.0:
            return max_th
        return max_th * (1.0 + (p - max_p) / (1.0 - max_p))
    if p - max_p < 1.0 - p:
        return math.nextafter(max_th, -math.inf) if max_th > min_th else max_th
    return max_th


#: ``marking`` codes of RED (every other law sends 0: independent marks with p)
RED_BELOW = 1.0    # avg < min_th: no marks; the router resets its count (count = -1)
RED_COUNT = 2.0    # between: p_a = p_b / (1 - count p_b) (p_a = 1 once count p_b >= 1)
RED_WAIT = 3.0     # between, wait: p_a = 0 / p_b/(2 - count p_b) / 1 for count p_b < 1 / < 2 / >= 2
RED_FORCED = 4.0   # avg >= max_th (gentle: >= 2 max_th): mark every packet; count = 0


def red_marking(avg: float, min_th: float, max_th: float, gentle: bool, spacing: str) -> float:
    """The ``marking`` code a per-packet router needs with p_b for the average ``avg``.

    ``spacing``: ``'count'`` (Floyd and Jacobson 1993), ``'wait'`` (ns-3's Wait
    option) or ``'none'`` (0: the router marks every packet independently with
    p_b).  Codes: :data:`RED_BELOW`, :data:`RED_COUNT`, :data:`RED_WAIT`,
    :data:`RED_FORCED`; docs/controller.md says what the router does with each.
    """
    if spacing == "none":
        return MARK_INDEPENDENT
    if avg < min_th:
        return RED_BELOW
    if avg >= (2.0 * max_th if gentle else max_th):
        return RED_FORCED
    return RED_WAIT if spacing == "wait" else RED_COUNT


class RED(Law):
    """Random Early Detection's marking probability p_b from the averaged queue."""

    name = "red"
    PARAMETERS = ("C", "red.w_q", "red.min_th", "red.max_th", "red.max_p", "red.gentle",
                  "red.spacing")

    def _configure(self) -> None:
        self._log1m_wq = math.log1p(-self.w_q) if self.w_q < 1.0 else 0.0

    def _init(self) -> None:
        self.avg = 0.0
        self.p_b = 0.0
        self.w = 0.0
        self.marking = red_marking(0.0, self.min_th, self.max_th, self.gentle, self.spacing)

    def _output(self) -> float:
        self.marking = red_marking(self.avg, self.min_th, self.max_th, self.gentle, self.spacing)
        return self.clip(self.p_b)

    def _sample(self, t: float, q: float, dt: float | None) -> float:
        if dt is not None:
            if self.w_q >= 1.0:
                self.w = 1.0
            else:
                # 1 - (1 - w_q)^n for n = C dt arrivals, accurate for small w_q
                self.w = -math.expm1(self.C * dt * self._log1m_wq)
            self.avg += self.w * (q - self.avg)
        else:
            self.w = 0.0
        self.p_b = red_probability(self.avg, self.min_th, self.max_th, self.max_p, self.gentle)
        return self._output()

    def _take_over(self, t: float, q: float, p: float) -> float:
        if p <= 0.0:
            return self._sample(t, q, None)
        self.avg = red_average(p, self.min_th, self.max_th, self.max_p, self.gentle)
        self.w = 0.0
        p_b = red_probability(self.avg, self.min_th, self.max_th, self.max_p, self.gentle)
        # p itself where p_b can take it (the inverse is exact up to rounding)
        self.p_b = p if abs(p_b - p) <= 1e-12 else p_b
        return self._output()

    def _state(self) -> dict[str, Any]:
        return {"avg": self.avg, "p_b": self.p_b, "w": self.w, "min_th": self.min_th,
                "max_th": self.max_th, "max_p": self.max_p}
