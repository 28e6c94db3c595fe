"""The packet-level plant: N real TCP flows through one bottleneck router on ns-3.

No ROS.  :class:`PacketModel` has the interface of the other models
(:class:`aqm_plant.router_queue.QueueModel`: ``run(n)`` steps of ``dt``, ``q``, ``p``,
``mean_window()``, ``arrival_rate()``, ``R``, ``drops``, ``set_network``), so
:class:`aqm_plant.simulator.PlantSimulator`, the node and the in-process loop drive
it unchanged.  The network is built by the C++ helper ``packet_plant.cpp``,
compiled at run time through the ns-3 Python bindings (:mod:`aqm_plant.packet_ns3`):

    S (N TCP senders) --access--> R (the queue disc) --bottleneck--> D (receivers)

The bottleneck serves ``C`` frames/s, a frame being one full-sized TCP segment with
its headers (``packet_size`` bytes); the round-trip propagation delay is ``Tp``; the
router holds at most ``buffer`` packets (queue disc plus a one-packet device queue);
the queue disc marks ECN-capable packets with the probability p set before each
sample period (spaced by the controller's marking code: RED's count or wait, or
independently) and drops the others.  ns-3 keeps one simulation per process: building
a second model ends the first.  Every choice is stated in ``docs/plant.md``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from aqm_common.params import ParameterError
from aqm_common.timeutil import sec_to_ns

from . import packet_ns3
from .flows import FlowModel

__all__ = ["PacketModel", "HEADER_BYTES", "TCP_VARIANTS", "mss_of", "check_packet_values",
           "packet_options"]

#: bytes of a full frame that are not TCP payload: PPP 2 + IPv4 20 + TCP 20 + timestamp option 12
HEADER_BYTES = 2 + 20 + 20 + 12
TCP_VARIANTS = ("newreno", "cubic")
#: the cumulative counters of the helper, as the telemetry names them
_COUNTERS = (("arrivals", "arrivals"), ("marks", "marks"), ("early_drops", "early_drops"),
             ("overflow_drops", "overflow_drops"), ("departures", "tx_starts"),
             ("timeouts", "timeouts"), ("fast_recoveries", "recoveries"),
             ("ecn_reductions", "cwr"), ("rtt_samples", "rtt_samples"))

_current = None   # the PacketModel whose simulation is alive in this process


def mss_of(packet_size: int) -> int:
    """TCP payload [bytes] of a full frame of ``packet_size`` bytes."""
    return int(packet_size) - HEADER_BYTES


def check_real_network_values(values: Mapping[str, Any], who: str, model: str) -> None:
    """What a plant of real TCP flows (``model`` = packet or linux; ``who`` names it in the
    message) cannot do: start with a queue, or send the flows over different paths.

    Raises :class:`ParameterError` naming the value.
    """
    if values["q_init"] != 0.0:
        raise ParameterError(f"q_init = {values['q_init']!r} packets: {who} starts with an empty queue "
                             f"(q_init must be 0 with model = {model})")
    if values["Tp_spread"] != 0.0:
        raise ParameterError(f"Tp_spread = {values['Tp_spread']!r} s: {who} sends every flow over one "
                             f"path (Tp_spread must be 0 with model = {model})")


def check_packet_values(values: Mapping[str, Any]) -> None:
    """The rules a plant parameter set must follow for ``model = packet`` (cheap: no ns-3).

    Raises :class:`ParameterError` naming the value.
    """
    check_real_network_values(values, "the packet model", "packet")
    if values["buffer"] < 2.0:
        raise ParameterError(f"buffer = {values['buffer']!r} packets: the packet model needs at least 2 "
                             "(a queue disc of buffer - 1 packets and a one-packet device queue)")
    if mss_of(values["packet_size"]) < 1:
        raise ParameterError(f"packet_size = {values['packet_size']!r} bytes leaves no TCP payload "
                             f"after {HEADER_BYTES} bytes of headers")


def _attribute_text(value: Any) -> str:
    """A Python value as the text ns-3 parses for an attribute (booleans as true/false)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def packet_options(values: Mapping[str, Any]) -> dict[str, Any]:
    """The :class:`PacketModel` keyword arguments that come from the ``packet_*`` plant parameters."""
    return dict(sample_period=values["sample_period"], tcp=values["packet_tcp"],
                ecn=values["packet_ecn"], drop_above=values["packet_drop_above"],
                packet_size=values["packet_size"], start_spread=values["packet_start_spread"],
                seed=values["seed"], flows_window=values["flows_window"],
                rto=values.get("packet_rto", "ns3"))


class PacketModel:
    """N TCP flows through one bottleneck on ns-3 (see the module docstring).

    Parameters
    ----------
    N, C, Tp
        flows (rounded, at least 1), bottleneck rate [packets/s], round-trip
        propagation delay [s]; all three change at run time (:meth:`set_network`).
    buffer
        packets the router holds (rounded, at least 2): queue disc ``buffer - 1``
        plus a one-packet device queue.
    dt
        the step of :meth:`run` [s] (the model itself is event driven).
    sample_period
        the period over which the rates, R and the signal fraction are measured [s]
        (a whole number of dt steps).
    W_init, W_max
        initial congestion window and the receive/send buffers [packets].
    p_init
        mark probability until the first :attr:`p` is set.
    tcp, ecn, drop_above, packet_size, start_spread
        congestion control (``newreno`` or ``cubic``), ECN negotiated, p above
        which the queue disc drops instead of marking, frame size [bytes], the
        initial flows start at uniform random times in [0, start_spread] [s].
    seed
        the ns-3 run number (``seed + 1``) and ``rng`` draw the start times.
    flows_window
        the ``flows_seen`` telemetry key: the flows open at the router now (by 5-tuple,
        from their first packet to their FIN or RST, or until silent ``flows_window`` seconds)
        [s] (issue 17's flow count).
    native
        None (the project's queue disc, driven by :attr:`p`), or ``(type, attributes)``:
        one of ns-3's own queue discs on the same network instead (``"ns3::PieQueueDisc"``,
        ``"ns3::RedQueueDisc"``; attributes as name -> value, written as ns-3 parses
        attribute texts; its ``MaxSize`` is ``buffer - 1`` packets).  It decides every
        packet itself: :attr:`p` and :attr:`marking` are kept but not used.  The native
        reference of the validation (:mod:`aqm_bringup.native`).
    """

    def __init__(self, *, N: float, C: float, Tp: float, buffer: float, dt: float,
                 sample_period: float, q_init: float = 0.0, W_init: float = 1.0, p_init: float = 0.0,
                 W_max: float = 1000.0, tcp: str = "newreno", ecn: bool = True,
                 drop_above: float = 1.0, packet_size: int = 1500, start_spread: float = 1.0,
                 seed: int = 0, flows_window: float = 2.0, rto: str = "ns3",
                 rng: np.random.Generator | None = None,
                 native: tuple[str, Mapping[str, Any]] | None = None) -> None:
        global _current
        check_packet_values(dict(q_init=q_init, Tp_spread=0.0, buffer=buffer, packet_size=packet_size))
        if tcp not in TCP_VARIANTS:
            raise ParameterError(f"packet_tcp = {tcp!r} is not one of {', '.join(TCP_VARIANTS)}")
        lib = packet_ns3.load()
        if _current is not None:
            _current.close()
        self.dt = float(dt)
        self._dt_ns = sec_to_ns(dt)
        self.sample_steps = max(1, int(round(sample_period / dt)))
        self.buffer = float(max(2, int(round(buffer))))
        self.W_max = float(W_max)
        self.packet_size = int(packet_size)
        self.mss = mss_of(packet_size)
        self.k = 0
        self._C, self._Tp = float(C), float(Tp)
        rng = rng if rng is not None else np.random.default_rng(seed)
        n = FlowModel.flow_count(N)
        cfg = lib.PlantConfig()
        cfg.flows = n
        cfg.C = self._C
        cfg.Tp = self._Tp
        cfg.buffer = int(self.buffer)
        cfg.frame_bytes = self.packet_size
        cfg.mss = self.mss
        cfg.initial_cwnd = max(1, int(round(W_init)))
        cfg.max_window = max(1, int(math.ceil(W_max)))
        cfg.cubic = tcp == "cubic"
        cfg.ecn = bool(ecn)
        cfg.drop_above = float(drop_above)
        cfg.seed = int(seed)
        cfg.flows_window = float(flows_window)
        if rto not in ("ns3", "linux"):
            raise ParameterError(f"packet_rto = {rto!r} is not allowed: must be one of 'ns3', 'linux'")
        cfg.rto_linux = rto == "linux"
        starts = rng.uniform(0.0, float(start_spread), n) if start_spread > 0 else np.zeros(n)
        import cppyy

        cfg.start_times = cppyy.gbl.std.vector["double"]([float(t) for t in starts])
        if native is not None:
            disc, attributes = native
            cfg.native_disc = str(disc)
            cfg.native_names = cppyy.gbl.std.vector["std::string"]([str(k) for k in attributes])
            cfg.native_values = cppyy.gbl.std.vector["std::string"]([_attribute_text(v) for v in attributes.values()])
        self._initial_window = float(cfg.initial_cwnd)
        self._plant = lib.Plant()
        self._plant.Build(cfg)
        self._alive = True
        _current = self
        self.p = p_init
        self._cur = self._snapshot()   # the counters now
        self._now = self._cur          # ... at the end of the last sample period
        self._then = None              # ... one sample period before that
        self._windows = None           # Windows() at step k, read when first asked for
        self._R = self._Tp + 1.0 / self._C   # the smallest RTT, until TCP has measured one

    # -- ns-3's one simulation per process ------------------------------------------------
    def close(self) -> None:
        """End this model's simulation (``Simulator::Destroy``); later use raises an error."""
        global _current
        if self._alive:
            self._plant.Destroy()
            self._alive = False
        if _current is self:
            _current = None

    def _check(self) -> None:
        if not self._alive:
            raise RuntimeError("this packet model's simulation has ended: ns-3 runs one simulation "
                               "per process, and a newer PacketModel (or close()) ended this one")

    # -- inputs ---------------------------------------------------------------------------
    @property
    def p(self) -> float:
        """The mark probability the queue disc applies now (read back from the simulator)."""
        return float(self._plant.GetProbability())

    @p.setter
    def p(self, value: float) -> None:
        self._check()
        self._plant.SetProbability(float(value))

    @property
    def marking(self) -> float:
        """The marking code the queue disc applies now (docs/controller.md; read back)."""
        return float(self._plant.GetMarking())

    @marking.setter
    def marking(self, code: float) -> None:
        self._check()
        self._plant.SetMarking(int(code))

    def set_network(self, N: float | None = None, C: float | None = None,
                    Tp: float | None = None) -> None:
        """New N (flows start now or the newest stop), C, Tp, effective now."""
        self._check()
        if N is not None:
            self._plant.SetFlows(FlowModel.flow_count(N))
        if C is not None:
            self._C = float(C)
            self._plant.SetRate(self._C)
        if Tp is not None:
            self._Tp = float(Tp)
            self._plant.SetTp(self._Tp)

    @property
    def N(self) -> float:
        """Flows now (started or waiting for their start time)."""
        return float(self._plant.ActiveFlows())

    @property
    def C(self) -> float:
        return self._C

    @property
    def Tp(self) -> float:
        return self._Tp

    # -- time -----------------------------------------------------------------------------
    def run(self, n: int) -> None:
        """Advance ``n`` steps of ``dt`` (ns-3 runs every event up to that time)."""
        if n <= 0:
            return
        self._check()
        self.k += n
        self._plant.RunUntil(self.k * self._dt_ns)
        self._cur = self._snapshot()
        self._windows = None
        if self.k % self.sample_steps == 0:
            self._then, self._now = self._now, self._cur
            samples = self._now["rtt_samples"] - self._then["rtt_samples"]
            if samples > 0:
                self._R = (self._now["rtt_sum"] - self._then["rtt_sum"]) / samples

    def _snapshot(self) -> dict[str, float]:
        c = self._plant.GetCounters()
        snap = {name: float(getattr(c, field)) for name, field in _COUNTERS}
        snap["rtt_sum"] = float(c.rtt_sum)
        snap["sojourn_sum"] = float(c.sojourn_sum)
        snap["head_sojourn"] = float(c.head_sojourn)
        snap["busy_ns"] = int(c.busy_ns)
        snap["busy_bytes"] = float(c.busy_bytes)
        snap["q_integral"] = float(c.q_integral)
        snap["t"] = self.k * self.dt
        return snap

    def _delta(self, key: str) -> float:
        return self._now[key] - self._then[key] if self._then is not None else 0.0

    def _rate(self, key: str) -> float:
        """Change of a counter per second over the last sample period (0 before the first)."""
        if self._then is None:
            return 0.0
        return (self._now[key] - self._then[key]) / (self._now["t"] - self._then["t"])

    # -- outputs --------------------------------------------------------------------------
    @property
    def q(self) -> float:
        """Packets waiting at the router now: queue disc plus device queue."""
        return float(self._plant.QueueLength())

    @property
    def arrived(self) -> float:
        """Packets that arrived at the router so far."""
        return self._cur["arrivals"]

    @property
    def drops(self) -> float:
        """Packets dropped by the router so far (early drops plus overflow)."""
        return self._cur["early_drops"] + self._cur["overflow_drops"]

    def _flows(self):
        if self._windows is None:
            self._windows = self._plant.Windows()
        return self._windows

    @property
    def R(self) -> float:
        """Mean of the RTT samples the senders took in the last sample period [s].

        Held when a period had none; ``Tp + 1/C`` before the first.
        """
        return self._R

    def mean_window(self) -> float:
        """Mean congestion window of the established flows [packets] (the initial one before any)."""
        w = self._flows()
        return float(w.cwnd) if w.flows else self._initial_window

    def arrival_rate(self) -> float:
        """Packets/s that arrived at the router over the last sample period (0 before the first)."""
        return self._rate("arrivals")

    def departure_rate(self) -> float:
        """Packets/s whose transmission started over the last sample period (0 before the first)."""
        return self._rate("departures")

    def link_use(self) -> tuple[float, int]:
        """What the bottleneck has transmitted so far: (packets, busy time [ns]).

        Packets in full frames (bytes / ``packet_size``: a SYN or an RST counts for its
        share of a frame), the frame on the wire for its part transmitted so far; the
        busy time is the time spent transmitting, so its growth over a period, divided by
        the period, is the share of the period the link was busy (at most 1).
        """
        return self._cur["busy_bytes"] / self.packet_size, self._cur["busy_ns"]

    def served(self) -> float:
        """Packets the bottleneck has transmitted so far, in full frames (:meth:`link_use`)."""
        return self._cur["busy_bytes"] / self.packet_size

    def head_sojourn(self) -> float:
        """The sojourn time of the last packet that left the router [s]: from its arrival to
        the start of its transmission; 0 when no packet waited behind it (ns-3's PieQueueDisc
        and Linux's sch_pie measure the same at their dequeue)."""
        return self._cur["head_sojourn"]

    def native_queue_delay(self) -> float:
        """With ns-3's PieQueueDisc (``native``): the queue delay it computes with now [s]; else NaN."""
        return float(self._plant.NativeQueueDelay())

    def p_applied(self) -> float:
        """The congestion signal the router applied over the last sample period.

        Marks plus drops per arriving packet; the p in force when no packet arrived.
        """
        arrivals = self._delta("arrivals")
        if arrivals <= 0.0:
            return self.p
        signals = self._delta("marks") + self._delta("early_drops") + self._delta("overflow_drops")
        return signals / arrivals

    def observe(self) -> tuple[float, float, float, float, float, float]:
        """``(q, W, R, p, p_applied, arrival_rate)`` now, for the telemetry (the model interface
        of :mod:`aqm_plant.router_queue`)."""
        return (self.q, self.mean_window(), self.R, self.p, self.p_applied(), self.arrival_rate())

    def frames(self) -> tuple[int, int, int]:
        """Frames sent on the bottleneck so far: (all, full-sized, their bytes with the PPP header)."""
        c = self._plant.GetCounters()
        return int(c.tx_starts), int(c.tx_full), int(c.tx_bytes)

    def telemetry(self) -> dict[str, float]:
        """The keys only the packet model has (counts cumulative; rates over the last sample period)."""
        w = self._flows()
        out = {name: self._cur[name] for name, _ in _COUNTERS}
        out["W_inflight"] = float(w.in_flight) if w.flows else 0.0
        out["flows_established"] = float(w.flows)
        departures = self._delta("departures")
        out["q_mean"] = self._rate("q_integral") if self._then is not None else self.q
        out["sojourn"] = self._delta("sojourn_sum") / departures if departures > 0 else 0.0
        # what the online estimator reads (docs/tuning.md section 17): the link's busy time and the
        # senders' RTT samples' sum (cumulative), the flows open at the router
        out["busy_time"] = self._cur["busy_ns"] * 1e-9
        out["rtt_sum"] = self._cur["rtt_sum"]
        out["flows_seen"] = float(self._plant.FlowsSeen())
        return out
