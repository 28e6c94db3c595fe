"""The Linux plant: N kernel TCP flows through a userspace bottleneck, in real time.

No ROS.  :class:`LinuxModel` has the interface of the other models
(:mod:`aqm_plant.router_queue`: ``run(n)`` steps of ``dt``, ``q``, ``p``, ``marking``,
``observe()``, ``set_network``, ...), so :class:`aqm_plant.simulator.PlantSimulator`, the
node, ``aqm simulate`` and the sweeps drive it unchanged, but its time is the wall clock:
``run(n)`` returns when the data plane has taken the sample ``n`` steps later (or, inside
a sample period, when that wall time has come).  The network (:mod:`aqm_plant.linux_net`)
is built when the model is made; the flows start, and the data plane takes sample 0, at
the first use of the model (``observe()``, the plant's sample 0).

Samples are taken by the data plane at t0 + k T exactly (at real-time priority where it is
allowed); p goes to the data plane the moment it is set (the node: when the answer
arrives).  The flows' windows and round-trip times come from the senders' ``TCP_INFO``,
polled every sample period.  Every choice and the telemetry: docs/plant.md, "The Linux model".
"""

from __future__ import annotations

import math
import os
import time
import weakref
from typing import Any, Mapping

import numpy as np

from aqm_common.params import ParameterError
from aqm_common.timeutil import sec_to_ns

from . import linux_net
from .packet import check_real_network_values
from .linux_net import CMD_SET_P, CMD_SET_RATE, CMD_SET_TP, Network, NetworkError, Sample

__all__ = ["LinuxModel", "LinuxUnavailable", "TCP_VARIANTS", "C_MAX", "check_linux_values",
           "linux_options", "missing", "SKIP_REASON"]

TCP_VARIANTS = ("reno", "cubic", "bbr")
#: the highest capacity the data plane is allowed to serve [packets/s] (docs/plant.md: its timing)
C_MAX = 20000.0
#: how long to wait for a sample beyond its due time before the data plane counts as dead [s]
SAMPLE_TIMEOUT = 10.0


class LinuxUnavailable(ParameterError):
    """``model = linux`` cannot run here (the message names what is missing)."""


def missing() -> str | None:
    """Why the Linux plant cannot run here (one line), or None."""
    return linux_net.missing()


#: what the tests that need the Linux plant say when they skip
SKIP_REASON = "the Linux plant cannot run here: {}"


def check_linux_values(values: Mapping[str, Any]) -> None:
    """The rules a plant parameter set follows for ``model = linux`` (cheap: builds nothing).

    Raises :class:`ParameterError` naming the value.
    """
    rtf = values["real_time_factor"]
    if rtf != 1.0:
        what = "lockstep (0)" if rtf == 0.0 else f"{rtf:g} x real time"
        raise ParameterError(
            f"real_time_factor = {rtf!r} ({what}): model = linux runs the kernel's TCP on the wall "
            "clock, real_time_factor must be 1 (aqm run: --real-time-factor 1; otherwise --set "
            "aqm_plant.real_time_factor=1)")
    if values["pause_at"] != 0.0:
        raise ParameterError(f"pause_at = {values['pause_at']!r} s: the Linux plant cannot pause once it runs "
                             "(its flows are the kernel's, on the wall clock); pause_at must be 0 with "
                             "model = linux")
    check_real_network_values(values, "the Linux plant", "linux")
    if values["buffer"] < 1.0:
        raise ParameterError(f"buffer = {values['buffer']!r} packets: the Linux plant needs at least 1")
    cs = [("C", values["C"])] + [(f"step_C_values[{i}]", c) for i, c in enumerate(values["step_C_values"])
                                 if values["scenario"] == "steps"]
    for name, c in cs:
        if c > C_MAX:
            raise ParameterError(f"{name} = {c!r} packets/s is out of range for model = linux: must be "
                                 f"<= {C_MAX:g} (the data plane serves every packet in real time)")


def linux_options(values: Mapping[str, Any]) -> dict[str, Any]:
    """The :class:`LinuxModel` keyword arguments of the plant parameters it shares and its own."""
    return dict(sample_period=values["sample_period"], tcp=values["linux_tcp"], ecn=values["packet_ecn"],
                drop_above=min(values["packet_drop_above"], values["linux_ecn_overload"]), mtu=values["linux_mtu"],
                start_spread=values["packet_start_spread"], seed=values["seed"],
                rt_priority=values["linux_rt_priority"], pin=values["linux_pin"])


def _pin_cpu() -> int:
    """The CPU the data plane is pinned to: the last one this process may run on."""
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError, ValueError):
        return -1


class LinuxModel:
    """N kernel TCP flows through the userspace bottleneck (see the module docstring).

    Parameters
    ----------
    N, C, Tp
        flows (rounded, at least 1), the bottleneck's rate [packets of ``mtu`` bytes per
        second], the round-trip propagation delay [s] (the data plane's delay line); all
        three change at run time.
    buffer
        packets waiting at most (the one in service not counted).
    dt, sample_period
        the step of :meth:`run` and the period of the data plane's samples [s].
    W_init
        the senders' initial window (``initcwnd`` of their route) [packets].
    p_init
        the probability in force until the first :attr:`p` is set.
    tcp, ecn, drop_above, mtu, start_spread
        congestion control (reno, cubic, bbr, set per socket), ECN negotiated, p above which
        the data plane drops instead of marking, the links' MTU [bytes], the initial flows
        start at uniform random times in [0, start_spread] s.
    seed, rng
        the data plane's draws; ``rng`` draws the start times.
    rt_priority, pin
        the data plane's SCHED_FIFO priority (0: normal scheduling) and whether it is pinned
        to the last CPU; both only where allowed (the telemetry says what it got).
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float, sample_period: float,
                 q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0, W_max: float = 1000.0,
                 tcp: str = "reno", ecn: bool = True, drop_above: float = 1.0, mtu: int = 1000,
                 start_spread: float = 1.0, seed: int = 0, rt_priority: int = 50, pin: bool = True,
                 rng: np.random.Generator | None = None) -> None:
        if q_init != 0.0:
            raise ParameterError(f"q_init = {q_init!r}: the Linux plant starts with an empty queue")
        if tcp not in TCP_VARIANTS:
            raise ParameterError(f"linux_tcp = {tcp!r} is not one of {', '.join(TCP_VARIANTS)}")
        why = missing()
        if why is not None:
            raise LinuxUnavailable(why)
        self.dt = float(dt)
        self._dt_ns = sec_to_ns(dt)
        self.sample_steps = max(1, int(round(sample_period / dt)))
        self._period_ns = self.sample_steps * self._dt_ns
        self.buffer = float(max(1, int(round(buffer))))
        self.k = 0
        self._C, self._Tp = float(C), float(Tp)
        self._n = self.flow_count(N)
        self._W_init = float(max(1, int(round(W_init))))
        self._marking = 0
        self._p = float(p_init)
        self._spread = float(start_spread)
        self._mtu = int(mtu)
        self._rng = rng if rng is not None else np.random.default_rng(seed)
        try:
            self.net = Network(buffer=int(self.buffer), mtu=int(mtu), C=self._C, Tp=self._Tp, seed=int(seed),
                               drop_above=float(drop_above), ecn=bool(ecn), cc=tcp,
                               initial_window=int(self._W_init), sample_period=self._period_ns * 1e-9,
                               rt_priority=int(rt_priority), cpu=_pin_cpu() if pin else -1)
        except (NetworkError, OSError) as exc:
            raise LinuxUnavailable(f"model = linux: the network could not be built: {exc}") from None
        self._finalizer = weakref.finalize(self, self.net.close)
        self.net.command(CMD_SET_P, self._p, code=0)
        self._t0_ns: int | None = None
        self._cur: Sample | None = None
        self._prev: Sample | None = None
        self._read_late = 0.0
        self.samples_lost = 0
        self._rtt_samples = 0.0     # the passive RTT samples (count, sum [s]) of _take
        self._rtt_sum = 0.0

    @staticmethod
    def flow_count(N: float) -> int:
        return max(1, int(round(N)))

    # -- life ------------------------------------------------------------------------------
    def close(self) -> None:
        """Kill the network's processes now (their namespaces go with them)."""
        self._finalizer()

    def flow_table(self) -> list[dict]:
        """Every flow now: the senders' TCP_INFO joined with the receivers' (``rx_*``) on the ports."""
        tx, rx = self.net.flow_table("senders"), self.net.flow_table("receivers")
        by_port = {r["peer_port"]: r for r in rx}
        out = []
        for row in tx:
            peer = by_port.get(row["local_port"], {})
            out.append({**row, **{f"rx_{k}": v for k, v in peer.items()}})
        return out

    def pids(self) -> dict[str, int]:
        """The processes of the network (data plane, senders, receivers)."""
        return self.net.pids()

    def _ensure_started(self) -> None:
        if self._t0_ns is not None:
            return
        self._t0_ns = time.monotonic_ns()
        offsets = (self._rng.uniform(0.0, self._spread, self._n) if self._spread > 0
                   else np.zeros(self._n))
        self.net.start(self._t0_ns, list(offsets))
        self._take(0)

    def _take(self, index: int) -> None:
        """Read the data plane's samples up to ``index`` (waits for it when it is not taken yet)."""
        while self._cur is None or self._cur.index < index:
            due = self._t0_ns + index * self._period_ns
            timeout = max(0.0, (due - time.monotonic_ns()) * 1e-9) + SAMPLE_TIMEOUT
            try:
                s = self.net.next_sample(timeout)
            except NetworkError as exc:
                raise RuntimeError(f"model = linux: {exc}") from None
            if self._cur is not None and s.index > self._cur.index + 1:
                self.samples_lost += s.index - self._cur.index - 1
            self._prev, self._cur = self._cur, s
        self._read_late = (time.monotonic_ns() - (self._t0_ns + index * self._period_ns)) * 1e-9
        self.net.poll_status()
        # the passive RTT samples (issue 17's estimator): one per packet the bottleneck sent in
        # the period, each the senders' mean smoothed RTT (TCP_INFO's tcpi_rtt) as a stand-in for
        # a TCP-timestamp monitor at the router (docs/plant.md, "The Linux model")
        rtt = self.net.status("senders").get("rtt")
        sent = self._delta("departed_bytes") / self._mtu
        if rtt is not None and sent > 0.0:
            self._rtt_samples += sent
            self._rtt_sum += sent * float(rtt)

    # -- inputs ----------------------------------------------------------------------------
    @property
    def p(self) -> float:
        """The probability in force now (the last one sent to the data plane)."""
        return self._p

    @p.setter
    def p(self, value: float) -> None:
        self._p = float(value)
        self.net.command(CMD_SET_P, self._p, code=self._marking)

    @property
    def marking(self) -> float:
        return float(self._marking)

    @marking.setter
    def marking(self, code: float) -> None:
        self._marking = int(code)
        self.net.command(CMD_SET_P, self._p, code=self._marking)

    def set_network(self, N: float | None = None, C: float | None = None, Tp: float | None = None) -> None:
        """New N (flows start now, or the newest are reset), C (the service rate), Tp (the delay line)."""
        if N is not None:
            self._n = self.flow_count(N)
            if self._t0_ns is not None:
                self.net.tell("senders", {"cmd": "flows", "n": self._n})
        if C is not None:
            self._C = float(C)
            self.net.command(CMD_SET_RATE, self._C)
        if Tp is not None:
            self._Tp = float(Tp)
            self.net.command(CMD_SET_TP, self._Tp)

    @property
    def N(self) -> float:
        """Flows now (open or waiting for their start time)."""
        flows = self.net.status("senders").get("flows")
        return float(self._n if flows is None or self._t0_ns is None else flows)

    @property
    def C(self) -> float:
        return self._C

    @property
    def Tp(self) -> float:
        return self._Tp

    #: its samples are taken on the wall clock by the data plane, which never stalls with the
    #: node: a node that fell behind reads the samples it missed (they are real), it does not
    #: resynchronise past them (:class:`aqm_plant.protocol.PlantProtocol`)
    wall_clock = True

    # -- time ------------------------------------------------------------------------------
    def run(self, n: int) -> None:
        """Advance ``n`` steps of ``dt`` of the wall clock: wait for that sample (or that time)."""
        if n <= 0:
            return
        self._ensure_started()
        self.k += n
        if self.k % self.sample_steps == 0:
            self._take(self.k // self.sample_steps)
        else:      # inside a sample period (a scenario's change): its wall time
            wait = self._t0_ns + self.k * self._dt_ns - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)

    # -- outputs ---------------------------------------------------------------------------
    def _sample(self) -> Sample:
        self._ensure_started()
        return self._cur

    def _delta(self, key: str) -> float:
        if self._prev is None:
            return 0.0
        return float(getattr(self._cur, key) - getattr(self._prev, key))

    def _span(self) -> float:
        """Seconds between the last two samples (0 before the second)."""
        if self._prev is None:
            return 0.0
        return (self._cur.index - self._prev.index) * self._period_ns * 1e-9

    def _rate(self, key: str) -> float:
        span = self._span()
        return self._delta(key) / span if span > 0 else 0.0

    @property
    def q(self) -> float:
        return float(self._sample().q)

    @property
    def arrived(self) -> float:
        return float(self._sample().arrivals)

    @property
    def drops(self) -> float:
        s = self._sample()
        return float(s.early_drops + s.overflow_drops)

    @property
    def R(self) -> float:
        """Mean smoothed RTT of the established flows (``tcpi_rtt``) [s]; ``Tp + 1/C`` before any."""
        rtt = self.net.status("senders").get("rtt")
        return float(rtt) if rtt is not None else self._Tp + 1.0 / self._C

    def mean_window(self) -> float:
        cwnd = self.net.status("senders").get("cwnd")
        return float(cwnd) if cwnd is not None else self._W_init

    def arrival_rate(self) -> float:
        return self._rate("arrivals")

    def departure_rate(self) -> float:
        return self._rate("departures")

    def p_applied(self) -> float:
        arrivals = self._delta("arrivals")
        if arrivals <= 0:
            return self._sample().p
        return (self._delta("marks") + self._delta("early_drops") + self._delta("overflow_drops")) / arrivals

    def served(self) -> float:
        """Packets the bottleneck has transmitted so far, in full packets (bytes over the MTU)."""
        return float(self._sample().departed_bytes) / self._mtu

    def head_sojourn(self) -> float:
        """The queue delay PIE's default estimator reads [s]: the mean sojourn time (arrival
        to the start of transmission) of the packets that left the queue in the last sample
        period (the data plane reports the sum; over 10 ms it differs from the last packet's
        by at most that period's change of the delay), 0 with an empty queue."""
        if self._sample().q <= 0:
            return 0.0
        departures = self._delta("departures")
        return self._delta("sojourn_ns") * 1e-9 / departures if departures > 0 else 0.0

    def observe(self) -> tuple[float, float, float, float, float, float]:
        s = self._sample()
        return (float(s.q), self.mean_window(), self.R, s.p, self.p_applied(), self.arrival_rate())

    def telemetry(self) -> dict[str, float]:
        """The keys the Linux model adds (and ``throughput``/``utilisation`` as it measures them)."""
        s = self._sample()
        st, rc = self.net.status("senders"), self.net.status("receivers")
        span = self._span()
        departures = self._delta("departures")
        out = {
            "throughput": departures / span if span > 0 else 0.0,
            "utilisation": self._delta("busy_ns") * 1e-9 / span if span > 0 else 0.0,
            "arrivals": float(s.arrivals), "marks": float(s.marks), "early_drops": float(s.early_drops),
            "overflow_drops": float(s.overflow_drops), "departures": float(s.departures),
            "ect_arrivals": float(s.ect_arrivals),
            "q_mean": self._delta("q_integral") * 1e-9 / span if span > 0 else float(s.q),
            "sojourn": self._delta("sojourn_ns") * 1e-9 / departures if departures > 0 else 0.0,
            "service_lateness": self._delta("late_sum_ns") * 1e-9 / departures if departures > 0 else 0.0,
            "service_lateness_max": s.late_max_ns * 1e-9,
            "tick_lateness": s.tick_late_ns * 1e-9,
            "read_lateness": self._read_late,
            "lost_slots": float(s.lost_slots),
            "samples_lost": float(self.samples_lost),
            "dataplane_realtime": float(self.net.realtime),
            "timeouts": float(st.get("TCPTimeouts", 0)),
            "fast_recoveries": float(st.get("TCPSackRecovery", 0) + st.get("TCPRenoRecovery", 0)),
            "ecn_reductions": float(st.get("cwr_entries", 0)),
            "loss_entries": float(st.get("loss_entries", 0)),
            "delivered_ce": float(st.get("delivered_ce", 0)),
            "retransmissions": float(st.get("total_retrans", 0)),
            "W_inflight": float(st["inflight"]) if st.get("inflight") is not None else 0.0,
            "flows_established": float(st.get("established", 0)),
            # what the online estimator reads (docs/tuning.md section 17): the link's busy time,
            # the flows a router would count (here its connections, as the senders report them)
            # and the passive RTT samples (see _take)
            "busy_time": s.busy_ns * 1e-9, "flows_seen": float(st.get("established", 0)),
            "rtt_samples": self._rtt_samples, "rtt_sum": self._rtt_sum,
            "flows_ecn": float(st.get("ecn", 0)),
            "receivers_ecn": float(rc.get("ecn", 0)),
        }
        return out
