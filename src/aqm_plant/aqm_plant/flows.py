"""N individual TCP flows sharing the router queue: the per-flow stochastic model.

Pure numpy, no ROS.  Flow i has its own ``Tp_i`` and ``W_i``; ``R_i = q/C +
Tp_i``; ``W_i`` grows by ``dt/R_i`` per step and halves on each mark; marks are
the events of a Poisson process of rate ``x_i(t - R_i) p'(t - R_i)`` with
``x_i = W_i / R_i`` (the stochastic process the fluid model averages).  They
are generated at send time: each flow accumulates the hazard ``x_i p' dt`` of
what it sends and draws a mark when that crosses an Exp(1) threshold; the mark
reaches the flow ``round(R_i / dt)`` steps later (``R_i`` at send time).

Four TCP behaviours of the packet-level plant can be switched on (each a plant
parameter, ``flows_*``; all off when the class is built without them, the plain
AIMD model above):

- ``once_per_rtt``: at most one window reduction per round trip (TCP's CWR and
  fast-recovery states): a signal reaching a flow less than one ``R_i`` after its
  last reduction changes nothing;
- ``whole_packets``: a flow sends ``floor(W_i)`` packets per round trip, each ack
  of one adds ``1 / W_i`` (MSS^2 / cwnd), so W grows by ``floor(W_i) / W_i`` per round
  trip, and a reduction sets ``W_i = max(2, floor(W_i) / 2)`` (ssthresh = max(2 MSS,
  in flight / 2));
- ``timeouts``: a signal is a loss or a mark.  A loss (buffer overflow, or an early
  drop: p above ``drop_above``) is recovered by fast retransmit when three duplicate
  acks come back (the packets after the lost one in the window and the two of
  limited transmit, each lost with the router's drop probability) and the
  retransmission gets through; otherwise the flow sends nothing until its
  retransmission timer fires, ``max(min_rto, R_i)`` after the lost packet was sent,
  then restarts from W = 1 in slow start up to ssthresh (a retransmission lost again
  doubles the timer).  The flows also start in slow start;
- ``red_spacing``: with a RED marking code (docs/controller.md) the router spaces
  its marks as the packet plant's queue disc does: the hazard ``p`` per arriving
  packet is summed over all flows since the last mark, and the next mark falls where
  it crosses U ~ Uniform(0, 1) (Floyd's count: ``p_a = p / (1 - count p)``) or 1 + U
  (``wait``); no mark below min_th or with at most one packet queued, every packet
  when forced; the marked packet's flow is drawn in proportion to the flows' rates.

Details and the measurements that motivate them in ``docs/plant.md``.
"""

from __future__ import annotations

import math

import numpy as np

from .router_queue import R_MIN, QueueModel, interpolate, queue_step

__all__ = ["FlowModel", "MAX_FLOWS", "MAX_MARKS_IN_FLIGHT", "DUPACK_THRESHOLD", "LIMITED_TRANSMIT",
           "rto_probability"]

#: the most flows the per-flow model simulates (about 60 bytes of state each)
MAX_FLOWS = 1_000_000
#: the most marks in flight the per-flow model may have to keep, N * W_max (a flow has at
#: most about a window of marked packets in flight; 8 bytes each)
MAX_MARKS_IN_FLIGHT = 10_000_000
#: duplicate acks that trigger fast retransmit (ns-3's TcpSocketBase ReTxThreshold)
DUPACK_THRESHOLD = 3
#: new segments sent on the first duplicate acks (RFC 3042 limited transmit, on in ns-3)
LIMITED_TRANSMIT = 2
#: the smallest window a reduction leaves (ssthresh = max(2 MSS, in flight / 2)) with whole packets
SSTHRESH_FLOOR = 2.0
#: marking codes of the controller (docs/controller.md)
_INDEPENDENT, _BELOW, _COUNT, _WAIT, _FORCED = 0.0, 1.0, 2.0, 3.0, 4.0


def rto_probability(window: int, p_drop: float) -> float:
    """Probability that a loss in a window of ``window`` packets ends in a retransmission timeout.

    The lost packet is equally likely at each of the ``window`` positions; the packets
    after it and the :data:`LIMITED_TRANSMIT` new ones each get through with
    probability ``1 - p_drop`` and each brings back a duplicate ack; fast retransmit
    needs :data:`DUPACK_THRESHOLD` of them, and its retransmission must get through
    too.  Otherwise the timer fires.

    Parameters
    ----------
    window : int
        packets in flight when the packet was lost (at least 1).
    p_drop : float
        probability that the router drops a packet now (in [0, 1]).

    Returns
    -------
    float
        P(timeout) in [0, 1].
    """
    w = max(1, int(window))
    ok = 1.0 - float(p_drop)
    fast = 0.0
    for after in range(w):                      # packets sent after the lost one
        n = after + LIMITED_TRANSMIT
        # P(at least DUPACK_THRESHOLD of n get through)
        fast += sum(math.comb(n, j) * ok ** j * (1.0 - ok) ** (n - j) for j in range(DUPACK_THRESHOLD, n + 1))
    return 1.0 - ok * fast / w

class FlowModel(QueueModel):
    """N individual TCP flows sharing the router queue (see the module docstring).

    ``N`` is rounded to the nearest integer (at least 1).  Flow i's propagation
    delay is ``Tp + Tp_spread * (u_i - 1/2)`` (at least 0) with ``u_i`` evenly
    spread in (0, 1) for the initial flows.  A run-time increase of N adds flows
    with the current mean window and a uniform random ``u``; a decrease removes
    the most recently added flows (their marks in flight are discarded).
    ``rng`` is a ``numpy.random.Generator``: runs with the same generator state
    are identical.

    ``once_per_rtt``, ``whole_packets``, ``timeouts``, ``red_spacing`` switch the
    TCP behaviours of the module docstring on (all off by default: the plain AIMD
    model); ``min_rto`` [s] is the smallest retransmission timeout and
    ``drop_above`` the p above which the router drops instead of marking (1: it
    always marks), as the packet model's queue disc.
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float,
                 q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0,
                 W_max: float = 1000.0, Tp_spread: float = 0.0,
                 rng: np.random.Generator | None = None, once_per_rtt: bool = False,
                 whole_packets: bool = False, timeouts: bool = False, red_spacing: bool = False,
                 min_rto: float = 1.0, drop_above: float = 1.0) -> None:
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.Tp_spread = float(Tp_spread)
        self.once_per_rtt, self.whole_packets = bool(once_per_rtt), bool(whole_packets)
        self.timeouts_on, self.red_spacing = bool(timeouts), bool(red_spacing)
        self.min_rto, self.drop_above = float(min_rto), float(drop_above)
        #: the plain model: the original vectorised loop (bit for bit as before the switches)
        self._plain = not (self.once_per_rtt or self.whole_packets or self.timeouts_on or self.red_spacing
                           or self.drop_above < 1.0)
        n = self._checked_count(N)
        self.W = np.full(n, float(W_init))
        self.u = (np.arange(n) + 0.5) / n
        self.E = self.rng.standard_exponential(n)  # hazard left until the next mark
        self.marks = 0
        #: losses that reached their flows, and what they ended in; early (AQM) drops
        self.timeouts = 0
        self.fast_recoveries = 0
        self.early_drops = 0
        self._init_tcp_state(n)
        self._acc = 0.0                             # RED spacing: hazard since the last mark
        self._drop_debt = 0.0                       # early drops not yet taken from the inflow
        self._thr = float(self.rng.random()) if self.red_spacing else 1.0
        self._pending: dict[int, list[np.ndarray]] = {}
        self._pending_loss: dict[int, list[int]] = {}
        self._tmp = np.empty(n)
        #: the router's drop probability, per step (timeouts: the ack clock of the flows)
        self._pd: list[float] = []
        super().__init__(N=N, C=C, Tp=Tp, buffer=buffer, dt=dt, q_init=q_init,
                         W_init=W_init, p_init=p_init, W_max=W_max)
        self._update_tp()

    def _rings(self):
        return super()._rings() + [(self._pd, self._pd[(self.k - 1) % self._L] if self.k else 0.0)]

    def _init_tcp_state(self, n: int) -> None:
        #: the step before which a signal cannot reduce the window again (once_per_rtt)
        self.hold = np.zeros(n, dtype=np.int64)
        #: the step at which the retransmission timer fires (-1: not waiting for it)
        self.rto_at = np.full(n, -1, dtype=np.int64)
        self.backoff = np.zeros(n, dtype=np.int64)
        #: slow start below it (timeouts: the flows start in slow start)
        self.ssthresh = np.full(n, math.inf if self.timeouts_on else 0.0)
        #: the step since which a flow waiting for its retransmission timer has sent nothing
        self.idle_since = np.zeros(n, dtype=np.int64)

    @staticmethod
    def flow_count(N: float) -> int:
        """The number of flows the per-flow model simulates for a (real) N."""
        return max(1, int(round(N)))

    @property
    def marks_per_step(self) -> int:
        """The most marks one flow generates in one step (bounds the work and the marks
        in flight): after ``ceil(log2(W_max))`` halvings a window is at its floor 1, so
        one more (for safety) and any further mark from the same step change nothing but
        the ``marks`` count."""
        return max(1, math.ceil(math.log2(self.W_max))) + 1

    @classmethod
    def _checked_count(cls, N: float) -> int:
        if not N < MAX_FLOWS + 0.5:
            raise ValueError(f"N = {N!r} flows: the per-flow model simulates at most {MAX_FLOWS}")
        return cls.flow_count(N)

    def history_steps(self, C: float, Tp: float) -> float:
        """The longest round trip in dt steps: the flow with the largest ``Tp_i``."""
        return (self.buffer / C + Tp + self.Tp_spread / 2.0) / self.dt

    @property
    def n(self) -> int:
        """The number of flows now."""
        return self.W.size

    def _update_tp(self) -> None:
        self.Tp_i = np.maximum(self.Tp + self.Tp_spread * (self.u - 0.5), 0.0)
        self._clip_R = bool(self.Tp_i.min() < R_MIN)

    def set_network(self, N=None, C=None, Tp=None) -> None:
        n = None if N is None else self._checked_count(N)
        super().set_network(N=N, C=C, Tp=Tp)
        if n is not None:
            self._resize(n)
        self._update_tp()

    def _resize(self, n_new: int) -> None:
        n = self.n
        if n_new > n:
            extra = n_new - n
            self.W = np.concatenate([self.W, np.full(extra, float(self.W.mean()))])
            self.u = np.concatenate([self.u, self.rng.random(extra)])
            self.E = np.concatenate([self.E, self.rng.standard_exponential(extra)])
            self.hold = np.concatenate([self.hold, np.zeros(extra, dtype=np.int64)])
            self.rto_at = np.concatenate([self.rto_at, np.full(extra, -1, dtype=np.int64)])
            self.backoff = np.concatenate([self.backoff, np.zeros(extra, dtype=np.int64)])
            self.ssthresh = np.concatenate([self.ssthresh, np.zeros(extra)])
            self.idle_since = np.concatenate([self.idle_since, np.zeros(extra, dtype=np.int64)])
        elif n_new < n:
            self.W, self.u, self.E = self.W[:n_new], self.u[:n_new], self.E[:n_new]
            self.hold, self.rto_at = self.hold[:n_new], self.rto_at[:n_new]
            self.backoff, self.ssthresh = self.backoff[:n_new], self.ssthresh[:n_new]
            self.idle_since = self.idle_since[:n_new]
            for step, lists in self._pending.items():
                self._pending[step] = [idx[idx < n_new] for idx in lists]
            for step, flows in self._pending_loss.items():
                self._pending_loss[step] = [i for i in flows if i < n_new]
        self._tmp = np.empty(n_new)

    def _windows(self) -> np.ndarray:
        """What each flow has in flight per round trip [packets]: 0 while it waits for its
        retransmission timer, ``floor(W_i)`` with whole packets, else ``W_i``."""
        w = np.floor(self.W) if self.whole_packets else self.W
        if self.timeouts_on:
            w = np.where(self.rto_at >= 0, 0.0, w)
        return w

    def arrival_rate(self) -> float:
        """Sum of W_i / R_i [packets/s] (of the packets in flight: see :meth:`_windows`)."""
        R = self.q / self.C + self.Tp_i
        if self._clip_R:
            R = np.maximum(R, R_MIN)
        w = self.W if self._plain else self._windows()
        return float(np.sum(w / R))

    def mean_window(self) -> float:
        return float(self.W.mean())

    def flows_open(self, window: float) -> float:
        """Flows open at the router now, as its connection tracking counts them [flows]: every
        flow (W >= 1: it sends all the time) but those that have waited for their
        retransmission timer longer than ``window`` [s] (silent that long: gone)."""
        if not self.timeouts_on:
            return float(self.n)
        cut = self.k - max(1, int(round(window / self.dt)))
        return float(self.n - np.count_nonzero((self.rto_at >= 0) & (self.idle_since <= cut)))

    def propagation_delay(self) -> float:
        """The round trip without queueing of the packets acknowledged now [s]: the flows'
        ``Tp_i`` weighted by what each sends (its acks' share), Tp without a spread."""
        if self.Tp_spread == 0.0:
            return self.Tp
        R = self.q / self.C + self.Tp_i
        if self._clip_R:
            R = np.maximum(R, R_MIN)
        x = (self.W if self._plain else self._windows()) / R
        total = float(x.sum())
        return float(np.dot(x, self.Tp_i) / total) if total > 0.0 else self.Tp

    def telemetry(self) -> dict[str, float]:
        """The keys only the per-flow model has (cumulative counts)."""
        out = {"marks": float(self.marks)}
        if not self._plain:
            out.update(timeouts=float(self.timeouts), fast_recoveries=float(self.fast_recoveries),
                       early_drops=float(self.early_drops))
        return out

    def run(self, n: int) -> None:
        """Advance ``n`` steps of ``dt`` (explicit Euler for q and the windows)."""
        if n <= 0:
            return
        if not self._plain:
            self._run_tcp(n)
            return
        W, E, Tp_i, tmp = self.W, self.E, self.Tp_i, self._tmp
        pe_ring, y_ring, L = self._pe, self._yr, self._L
        pending = self._pending
        rng = self.rng
        dt, inv_dt = self.dt, 1.0 / self.dt
        C, B, W_max = self.C, self.buffer, self.W_max
        invC = 1.0 / C
        clip_R = self._clip_R
        cap = self.marks_per_step
        p = self.p
        q, k, df, y = self.q, self.k, self.df, self._y
        arrived, drops, marks = self.arrived, self.drops, self.marks
        qs = self.q_sum
        served = dt * C
        for _ in range(n):
            qs += q
            y_ring[k % L] = y
            # marks sent earlier that reach their flows now
            due = pending.pop(k, None)
            if due is not None:
                idx = due[0] if len(due) == 1 else np.concatenate(due)
                if idx.size:
                    if idx.size == 1 or np.unique(idx).size == idx.size:
                        W[idx] *= 0.5
                    else:  # a flow with two marks arriving in the same step
                        np.multiply.at(W, idx, 0.5)
                    np.maximum(W, 1.0, out=W)
                    marks += idx.size
            pe = p + (1.0 - p) * df if df else p
            pe_ring[k % L] = pe
            R = q * invC + Tp_i
            if clip_R:
                np.maximum(R, R_MIN, out=R)
            np.divide(W, R, out=tmp)           # x_i = W_i / R_i
            a = float(tmp.sum())
            if pe > 0.0:
                tmp *= pe * dt                 # hazard of what is sent in this step
                E -= tmp
                rounds = 0
                while E.min() <= 0.0:          # again: more than one mark in one step
                    idx = np.flatnonzero(E <= 0.0)
                    if rounds == cap:
                        # more marks from this step would only hold W at 1 when they
                        # arrive: not generated (the hazard left restarts at Exp(1))
                        E[idx] = rng.standard_exponential(idx.size)
                        break
                    delay = np.rint(R[idx] * inv_dt).astype(np.intp)
                    np.maximum(delay, 1, out=delay)
                    for d in np.unique(delay):
                        pending.setdefault(k + int(d), []).append(idx[delay == d])
                    E[idx] += rng.standard_exponential(idx.size)
                    rounds += 1
            np.divide(dt, R, out=R)            # additive increase dt / R_i
            W += R
            np.minimum(W, W_max, out=W)
            inflow = a * dt
            arrived += inflow
            q, dropped, df = queue_step(q, inflow, served, B)
            drops += dropped
            y += inflow - dropped
            k += 1
        self.q, self.k, self.df, self._y = q, k, df, y
        self.arrived, self.drops, self.marks = arrived, drops, marks
        self.q_sum = qs

    # -- the TCP behaviours (any switch on) ------------------------------------------------
    def _drop_probability(self, p: float, df: float) -> float:
        """Probability that the router drops a packet now: early drops above drop_above, overflow."""
        early = p if p > self.drop_above else 0.0
        return early + (1.0 - early) * df

    def _react(self, i: int, loss: bool, k: int, R_i: float, p_drop: float) -> None:
        """A signal (a mark, or a loss if ``loss``) reaches flow ``i`` at step ``k``."""
        if self.timeouts_on and self.rto_at[i] >= 0:
            return                              # waiting for the timer: nothing to reduce
        if self.once_per_rtt and k < self.hold[i]:
            return                              # one reduction per round trip
        W = self.W
        w = math.floor(W[i]) if self.whole_packets else W[i]
        floor = SSTHRESH_FLOOR if self.whole_packets else 1.0
        new = max(floor, w / 2.0)
        if loss and self.timeouts_on:
            if self.rng.random() < rto_probability(max(1, math.floor(W[i])), p_drop):
                # no fast retransmit: idle until the timer, counted from the lost packet's send time
                rto = max(self.min_rto, R_i)
                self.rto_at[i] = k + max(1, int(round((rto - R_i) / self.dt)))
                self.idle_since[i] = k
                self.backoff[i] = 0
                self.ssthresh[i] = new
                return
            self.fast_recoveries += 1
        W[i] = new
        if self.timeouts_on:
            self.ssthresh[i] = new
        if self.once_per_rtt:
            self.hold[i] = k + max(1, int(round(R_i / self.dt)))

    def _fire_timers(self, k: int, R: np.ndarray, p_drop: float) -> None:
        """Retransmission timers due at step ``k``: W = 1, slow start (or wait twice as long
        if the retransmission is dropped again)."""
        for i in np.flatnonzero(self.rto_at == k):
            self.timeouts += 1
            self.W[i] = 1.0                       # cwnd = 1 segment when the timer fires
            if self.rng.random() < p_drop:        # the retransmission is lost too: back off
                self.backoff[i] += 1
                rto = max(self.min_rto, float(R[i])) * 2.0 ** self.backoff[i]
                self.rto_at[i] = k + max(1, int(round(rto / self.dt)))
                continue
            self.rto_at[i] = -1
            self.backoff[i] = 0
            if self.once_per_rtt:
                self.hold[i] = k + max(1, int(round(float(R[i]) / self.dt)))

    def _send_signal(self, i: int, loss: bool, k: int, R_i: float) -> None:
        d = max(1, int(round(R_i / self.dt)))
        target = self._pending_loss if loss else self._pending
        target.setdefault(k + d, []).append(i if loss else np.array([i], dtype=np.intp))

    def _run_tcp(self, n: int) -> None:
        """:meth:`run` with the TCP behaviours switched on (signals handled one by one: a few
        per round trip and flow, so a Python loop over them costs little)."""
        W, E, Tp_i = self.W, self.E, self.Tp_i
        pe_ring, y_ring, L = self._pe, self._yr, self._L
        rng = self.rng
        dt = self.dt
        C, B, W_max = self.C, self.buffer, self.W_max
        invC = 1.0 / C
        p = self.p
        code = self.marking if self.red_spacing else _INDEPENDENT
        q, k, df = self.q, self.k, self.df
        served = dt * C
        qs = self.q_sum
        for _ in range(n):
            qs += q
            y_ring[k % L] = self._y
            R = q * invC + Tp_i
            if self._clip_R:
                np.maximum(R, R_MIN, out=R)
            p_drop = self._drop_probability(p, df)
            if self.timeouts_on and (self.rto_at >= 0).any():
                self._fire_timers(k, R, p_drop)
            for i in self._pending_loss.pop(k, ()):
                self._react(i, True, k, float(R[i]), p_drop)
            due = self._pending.pop(k, None)
            if due is not None:
                for idx in due:
                    for i in idx:
                        self.marks += 1
                        self._react(int(i), False, k, float(R[i]), p_drop)
            pe = p + (1.0 - p) * df if df else p
            pe_ring[k % L] = pe
            x = self._windows() / R                  # packets/s each flow sends
            if self.timeouts_on:
                # the ack clock: a flow sends as its acks return, and a dropped packet
                # brings none back (the drop probability one round trip ago)
                self._pd[k % L] = p_drop
                x *= 1.0 - interpolate(self._pd, L, k, k - (q * invC + self.Tp) / dt, p_drop)
            a = float(x.sum())
            # 1. signals drawn flow by flow: independent marks (and early drops) with p, overflow
            h_mark = p if code == _INDEPENDENT else 0.0
            h = h_mark + (1.0 - h_mark) * df
            loss_share = 0.0 if h <= 0.0 else (1.0 if h_mark > self.drop_above else (1.0 - h_mark) * df / h)
            early = 0
            if h > 0.0:
                E -= x * (h * dt)
                if E.min() <= 0.0:
                    for i in np.flatnonzero(E <= 0.0):
                        while E[i] <= 0.0:
                            loss = loss_share >= 1.0 or (loss_share > 0.0 and rng.random() < loss_share)
                            if loss and h_mark > self.drop_above:
                                early += 1
                            self._send_signal(int(i), loss, k, float(R[i]))
                            E[i] += rng.standard_exponential()
            # 2. RED's spacing of its marks over all arriving packets (one count at the router)
            if code != _INDEPENDENT and a > 0.0:
                if code == _BELOW or q <= 1.0:
                    self._acc = 0.0
                else:
                    packets = a * dt
                    self._acc += (1.0 if code == _FORCED else p) * packets
                    cum = None
                    while self._acc >= (1.0 if code == _FORCED else self._thr):
                        self._acc -= 1.0 if code == _FORCED else self._thr
                        self._thr = rng.random() + (1.0 if code == _WAIT else 0.0)
                        if cum is None:
                            cum = np.cumsum(x)
                        i = min(int(np.searchsorted(cum, rng.random() * a, side="right")), x.size - 1)
                        loss = p > self.drop_above
                        early += int(loss)
                        self._send_signal(i, loss, k, float(R[i]))
            # 3. the windows: slow start below ssthresh, else one packet per round trip
            active = self.rto_at < 0 if self.timeouts_on else None
            growth = dt / R
            if self.whole_packets:                   # MSS^2/cwnd per acked packet: floor(W)/W per RTT
                growth *= np.floor(W) / W
            if self.timeouts_on:
                growth = np.where(W < self.ssthresh, W * growth, growth)
                growth[~active] = 0.0
            W += growth
            np.minimum(W, W_max, out=W)
            inflow = a * dt
            self.arrived += inflow
            self.early_drops += early
            # an early drop never joins the queue: a whole packet, taken from this step's
            # inflow and, what is left of it, from the next steps'
            debt = self._drop_debt + early
            taken = debt if debt < inflow else inflow
            self._drop_debt = debt - taken
            inflow_q = inflow - taken
            q, dropped, df = queue_step(q, inflow_q, served, B)
            self.drops += dropped + early
            self._y += inflow_q - dropped
            k += 1
        self.q, self.k, self.df = q, k, df
        self.q_sum = qs
