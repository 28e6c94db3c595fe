"""Online estimation of the network (N, C, Tp) from what a router can observe.

Pure Python (floats; no rclpy, no :mod:`aqm_plant`): a :class:`NetworkEstimator`
takes one :class:`NetworkObservation` per telemetry sample (cumulative counters of
the bottleneck and a few instantaneous values, :data:`OBSERVATION_KEYS`) and
returns a :class:`NetworkEstimate`: the link capacity C [packets/s], the number of
flows N (two routes: the flows counted in a window, and the window equation
``p W0^2 = 2`` with ``W0 = R C / N``, i.e. ``N = R C sqrt(p / 2)``) and the
propagation delay ``Tp = R - q/C`` [s], each with a standard error, an interval and
a state (``live``, ``held``: no information for ``hold_time`` s, the last estimate
is kept; ``starting``: not enough information yet).

Every quantity is a ratio of exponentially discounted sums of per-sample increments,
``theta = sum w_k a_k / sum w_k b_k`` (C: packets served over busy time; the signal
fraction: marks and drops over arrivals; R: the RTT samples' sum over their count;
...), with the discount ``exp(-dt / tc)`` applied only by samples that carry
information about that quantity: a sample without any (an idle link says nothing
about C) leaves the sums, and so the estimate, exactly as they were.  An RTT sample is
the round trip of a packet that entered the queue one round trip before the sample: each
period's samples are paired with the queue of that time (a short history of q).  The standard
error is the delta-method (linearised) standard error of a ratio estimator,
``sqrt(sum w_k^2 e_k^2) / sum w_k b_k`` with the residuals ``e_k = a_k - theta b_k``,
inflated by ``(1 + rho) / (1 - rho)`` for the residuals' lag-1 autocorrelation rho
(the AR(1) effective-sample-size correction; rho clipped to [0, 0.98]), and never
below the resolution of the measurement.  Why each quantity is observable by a real
router, and the mathematics, are in docs/tuning.md, section 17.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Mapping, NamedTuple

from aqm_common.params import ParamSpec, resolve, validate

__all__ = ["NetworkObservation", "NetworkEstimate", "Estimate", "Network", "NetworkEstimator",
           "EstimatorSettings", "ESTIMATOR_PARAMS", "OBSERVATION_KEYS", "ObservationKey",
           "ESTIMATE_KEYS", "STARTING", "LIVE", "HELD", "STATE_CODES", "BUSY_MIN",
           "MIN_EFFECTIVE_SAMPLES", "RHO_MAX", "RTT_RESOLUTION", "FLOW_RESOLUTION", "QUEUE_HISTORY",
           "MAX_VALUE", "FLOWS_ROUTES"]

NAN = math.nan

# -- the observation contract ------------------------------------------------------------------


@dataclass(frozen=True)
class ObservationKey:
    """One telemetry key the estimator reads (the contract the plants publish).

    Attributes
    ----------
    name : str
        The telemetry key (and the :class:`NetworkObservation` field).
    unit : str
    kind : str
        ``counter`` (cumulative since the plant started; the estimator uses the
        change between two samples, so a lost sample loses nothing) or
        ``instant`` (the value at the sample time, or over the last sample period).
    meaning : str
    today : str
        Which plants publish it before issue 17 (``fluid``, ``flows``, ``packet``).
    """

    name: str
    unit: str
    kind: str
    meaning: str
    today: str


#: the telemetry keys of :class:`NetworkObservation` (docs/tuning.md, section 17: the contract)
OBSERVATION_KEYS = (
    ObservationKey("t", "s", "instant", "sample time", "fluid, flows, packet"),
    ObservationKey("q", "packets", "instant", "queue length at t", "fluid, flows, packet"),
    ObservationKey("q_mean", "packets", "instant",
                   "time average of q over the last sample period", "packet"),
    ObservationKey("arrivals", "packets", "counter",
                   "packets that arrived at the bottleneck queue (marked, dropped or queued)",
                   "packet"),
    ObservationKey("served", "packets", "counter",
                   "what the bottleneck link has transmitted, in full packets (bytes over the "
                   "packet size: a short frame counts for its share)", "(issue 18: every model)"),
    ObservationKey("busy_time", "s", "counter",
                   "time the bottleneck link was transmitting (a fluid link serving r < C "
                   "counts r/C of the time)", ""),
    ObservationKey("utilisation", "", "instant",
                   "share of the last sample period the link was busy (used when busy_time is "
                   "not published)", "fluid, flows, packet (issue 18: the busy share on every model)"),
    ObservationKey("marks", "packets", "counter", "packets the router marked (ECN CE)",
                   "flows (marks delivered to the flows), packet"),
    ObservationKey("drops", "packets", "counter",
                   "packets the router dropped (early drops and overflow)", "fluid, flows, packet"),
    ObservationKey("flows_seen", "flows", "instant",
                   "flows open at the router now (5-tuples from their first packet to their FIN or "
                   "RST, or until silent flows_window s)",
                   ""),
    ObservationKey("rtt_samples", "count", "counter",
                   "passive RTT samples taken (one per acknowledged segment a TCP-timestamp "
                   "monitor matches)", "packet"),
    ObservationKey("rtt_sum", "s", "counter", "sum of those RTT samples", ""),
)

_COUNTERS = ("arrivals", "served", "busy_time", "marks", "drops", "rtt_samples", "rtt_sum")


def _num(x: Any) -> float:
    """``x`` as a float; NaN for anything that is not a real number (a missing key, a string)."""
    if isinstance(x, bool):
        return NAN
    try:
        return float(x)
    except (TypeError, ValueError):
        return NAN


@dataclass(frozen=True)
class NetworkObservation:
    """What the router (or a passive monitor beside it) observed at one sample time.

    Every field is a float; NaN means "not published" (that quantity then gets no
    information from this sample).  Counters are cumulative (:data:`OBSERVATION_KEYS`).

    Attributes
    ----------
    t : float
        Sample time [s].
    q, q_mean : float
        Queue at t, and its time average over the last sample period [packets].
    arrivals, served, marks, drops : float
        Cumulative packet counts at the bottleneck (served: in full packets).
    busy_time : float
        Cumulative time the bottleneck link was transmitting [s].
    utilisation : float
        Busy share of the last sample period (the busy time when ``busy_time`` is NaN).
    flows_seen : float
        Distinct flows seen arriving in the plant's flow window [flows].
    rtt_samples, rtt_sum : float
        Cumulative count of passive RTT samples and their sum [s].
    """

    t: float
    q: float = NAN
    q_mean: float = NAN
    arrivals: float = NAN
    served: float = NAN
    busy_time: float = NAN
    utilisation: float = NAN
    marks: float = NAN
    drops: float = NAN
    flows_seen: float = NAN
    rtt_samples: float = NAN
    rtt_sum: float = NAN

    @classmethod
    def from_telemetry(cls, values: Mapping[str, Any]) -> "NetworkObservation":
        """The observation in a plant's telemetry (key/values by :data:`OBSERVATION_KEYS`).

        Missing or non-numeric values are NaN; other keys (the simulated ``N``, ``C``,
        ``Tp`` among them) are ignored: they never enter the estimate.
        """
        return cls(*(_num(values.get(k.name, NAN)) for k in OBSERVATION_KEYS))


# -- parameters -----------------------------------------------------------------------------------

#: how the estimate's N is formed: the counted flows, or the window equation
FLOWS_ROUTES = ("count", "window")
_TC = {"min": 0.01, "max": 3600.0}

#: the estimator's parameters (ROS names; the tuner node registers them in phase 2)
ESTIMATOR_PARAMS = [
    ParamSpec("estimate.capacity_tc", 1.0, "time constant of the capacity estimate C (packets "
              "served over busy time), counted over samples in which the link was busy", "s", **_TC),
    ParamSpec("estimate.flows_tc", 1.0, "time constant of the counted flows N (flows_seen), over "
              "samples with arrivals", "s", **_TC),
    ParamSpec("estimate.signal_tc", 5.0, "time constant of the signal fraction p (marks and drops "
              "per arrival) of the window-equation N = R C sqrt(p/2), over samples with the link "
              "busy", "s", **_TC),
    ParamSpec("estimate.delay_tc", 2.0, "time constant of the RTT R and of Tp = R - q/C, over "
              "samples with RTT samples", "s", **_TC),
    ParamSpec("estimate.hold_time", 0.5, "a quantity without information for this long is "
              "'held' (its last estimate kept)", "s", min=0.0, min_exclusive=True, max=3600.0),
    ParamSpec("estimate.flows", "count", "the N of the estimate: 'count' (flows seen in a window) "
              "or 'window' (the window equation N = R C sqrt(p/2))", choices=FLOWS_ROUTES),
    ParamSpec("estimate.z", 1.96, "half-width of the intervals in standard errors (1.96: 95 % "
              "for a normal error)", min=0.1, max=10.0),
]
_SPECS = {s.name: s for s in ESTIMATOR_PARAMS}


class _SpecSettings:
    """Base of a frozen settings dataclass whose field ``f`` is the parameter ``PREFIX + f``
    of ``SPECS``: every field validated (and coerced) by its spec on construction
    (:class:`ParameterError` naming the parameter, value and range), and
    :meth:`from_values` from parameter values by their ROS names."""

    PREFIX: ClassVar[str] = ""
    SPECS: ClassVar[tuple] = ()

    def __post_init__(self) -> None:
        specs = {s.name: s for s in self.SPECS}
        for f in fields(self):
            object.__setattr__(self, f.name, validate(specs[self.PREFIX + f.name], getattr(self, f.name)))

    @classmethod
    def from_values(cls, values: Mapping[str, Any]):
        """From parameter values by their ROS names (others ignored, missing ones default)."""
        own = [s for s in cls.SPECS if s.name.startswith(cls.PREFIX)]
        v = resolve(own, {k: x for k, x in values.items() if k.startswith(cls.PREFIX)})
        return cls(**{k[len(cls.PREFIX):]: x for k, x in v.items()})


@dataclass(frozen=True)
class EstimatorSettings(_SpecSettings):
    """The estimator's parameters (validated: :class:`ParameterError` names value and range).

    Attributes
    ----------
    capacity_tc, flows_tc, signal_tc, delay_tc : float
        Time constants [s] of C, the counted N, the signal fraction p and of R, Tp.
    hold_time : float
        No information for longer than this [s]: the quantity is ``held``.
    flows : str
        ``count`` or ``window``: which N is the estimate's ``N``.
    z : float
        Interval half-width in standard errors.
    """

    capacity_tc: float = _SPECS["estimate.capacity_tc"].default
    flows_tc: float = _SPECS["estimate.flows_tc"].default
    signal_tc: float = _SPECS["estimate.signal_tc"].default
    delay_tc: float = _SPECS["estimate.delay_tc"].default
    hold_time: float = _SPECS["estimate.hold_time"].default
    flows: str = _SPECS["estimate.flows"].default
    z: float = _SPECS["estimate.z"].default

    PREFIX: ClassVar[str] = "estimate."
    SPECS: ClassVar[tuple] = tuple(ESTIMATOR_PARAMS)

    def check_sample_period(self, sample_period: float) -> str | None:
        """``None``, or why these settings do not fit a telemetry period [s].

        Every time constant must span at least two samples (else a window holds one
        sample and has no standard error), and ``hold_time`` at least one period.
        """
        for name in ("capacity_tc", "flows_tc", "signal_tc", "delay_tc"):
            v = getattr(self, name)
            if v < 2.0 * sample_period:
                return (f"estimate.{name} = {v!r} s is out of range: must be >= 2 sample periods "
                        f"= {2.0 * sample_period:g} s (the telemetry's sample_period = "
                        f"{sample_period:g} s)")
        if self.hold_time < sample_period:
            return (f"estimate.hold_time = {self.hold_time!r} s is out of range: must be >= the "
                    f"sample_period = {sample_period:g} s")
        return None


# -- results ---------------------------------------------------------------------------------------

STARTING, LIVE, HELD = "starting", "live", "held"
#: numeric codes of the states (the ``*_state`` keys of ``~/network_estimate``)
STATE_CODES = {STARTING: 0.0, LIVE: 1.0, HELD: 2.0}
_SEVERITY = {LIVE: 0, HELD: 1, STARTING: 2}


class Estimate(NamedTuple):
    """One estimated quantity (a named tuple: cheap to make at the telemetry rate).

    Attributes
    ----------
    value : float
        The estimate (NaN before the first information).
    se : float
        Its standard error (same unit; NaN with the value).
    low, high : float
        ``value -+ z se`` (z: :attr:`EstimatorSettings.z`).
    state : str
        ``live``; ``held`` (no information for ``hold_time`` s: the last estimate is
        kept); ``starting`` (fewer than :data:`MIN_EFFECTIVE_SAMPLES` informative
        samples in the window: the value is provisional, or NaN).
    age : float
        Time since the last sample that informed it [s] (inf before the first).
    """

    value: float
    se: float
    low: float
    high: float
    state: str
    age: float

    @property
    def live(self) -> bool:
        return self.state == LIVE

    def covers(self, x: float) -> bool:
        """``x`` lies in [low, high]."""
        return self.low <= x <= self.high

    def to_dict(self) -> dict:
        return {"value": self.value, "se": self.se, "low": self.low, "high": self.high,
                "state": self.state, "age": self.age}


@dataclass(frozen=True)
class Network:
    """A network as the tuner designs for it: N [flows], C [packets/s], Tp [s]."""

    N: float
    C: float
    Tp: float

    def to_dict(self) -> dict:
        return {"N": self.N, "C": self.C, "Tp": self.Tp}

    def __str__(self) -> str:
        return f"N = {self.N:.4g}, C = {self.C:.4g} packets/s, Tp = {self.Tp:.4g} s"


#: the keys of :meth:`NetworkEstimate.values` (``~/network_estimate``, docs/tuning.md section 17)
_QUANTITIES = ("N", "C", "Tp", "N_count", "N_window", "R", "p")
ESTIMATE_KEYS = ("t",) + tuple(f"{q}{s}" for q in _QUANTITIES
                               for s in ("", "_se", "_low", "_high", "_state", "_age")) + (
    "q_mean", "utilisation", "samples", "restarts")


@dataclass(frozen=True)
class NetworkEstimate:
    """The estimate after one observation (:meth:`NetworkEstimator.update`).

    Attributes
    ----------
    t : float
        Time of the observation [s].
    N : Estimate
        Flows [flows]: ``N_count`` or ``N_window`` (:attr:`EstimatorSettings.flows`).
    C : Estimate
        Capacity [packets/s]: packets served per busy second.
    Tp : Estimate
        Propagation delay [s]: ``R - q/C`` over the RTT samples (at least 0).
    N_count, N_window : Estimate
        The two routes to N: flows counted in a window; ``R C sqrt(p/2)``.
    R : Estimate
        Mean passive RTT [s].
    p : Estimate
        Signal fraction (marks and drops per arrival) while the link was busy.
    q_mean : float
        Mean queue over the RTT samples' window [packets].
    utilisation : float
        Busy fraction of the link over the capacity window (NaN without busy_time).
    samples, restarts : int
        Observations taken; plant restarts seen (time or a counter going back).
    """

    t: float
    N: Estimate
    C: Estimate
    Tp: Estimate
    N_count: Estimate
    N_window: Estimate
    R: Estimate
    p: Estimate
    q_mean: float
    utilisation: float
    samples: int
    restarts: int

    @property
    def network(self) -> Network:
        """The estimated network (N, C, Tp values)."""
        return Network(self.N.value, self.C.value, self.Tp.value)

    @property
    def live(self) -> bool:
        """N, C and Tp are all live."""
        return self.N.live and self.C.live and self.Tp.live

    def not_live(self) -> tuple[str, ...]:
        """The names of N, C, Tp that are not live."""
        return tuple(q for q in ("N", "C", "Tp") if not getattr(self, q).live)

    def values(self) -> dict[str, float]:
        """Numeric key/values (:data:`ESTIMATE_KEYS`): the ``~/network_estimate`` contract."""
        out = {"t": self.t}
        for q in _QUANTITIES:
            e = getattr(self, q)
            out[q] = e.value
            out[q + "_se"] = e.se
            out[q + "_low"] = e.low
            out[q + "_high"] = e.high
            out[q + "_state"] = STATE_CODES[e.state]
            out[q + "_age"] = e.age
        out.update(q_mean=self.q_mean, utilisation=self.utilisation, samples=float(self.samples),
                   restarts=float(self.restarts))
        return out

    def summary(self) -> str:
        """One line: the network with its intervals and the states that are not live."""
        def part(name, e, unit, fmt):
            s = f"{name} = {e.value:{fmt}} +- {e.se:{fmt}}{unit}"
            return s if e.live else f"{s} ({e.state}, {e.age:.3g} s)"
        return ", ".join((part("N", self.N, "", ".4g"), part("C", self.C, " packets/s", ".4g"),
                          part("Tp", self.Tp, " s", ".4g")))


# -- the estimator ----------------------------------------------------------------------------------

#: a sample informs the signal fraction p of the window route only while the link was
#: busy at least this fraction of its period (the window equation holds for flows whose
#: bottleneck is this link; an unsaturated link does not set their windows)
BUSY_MIN = 0.9
#: informative samples (effective number, with the discount) before a quantity is live
MIN_EFFECTIVE_SAMPLES = 10.0
#: largest lag-1 autocorrelation of the residuals used in the AR(1) correction
RHO_MAX = 0.98
#: resolution of a passive RTT sample [s] (TCP timestamps tick every 1 ms in Linux and ns-3)
RTT_RESOLUTION = 1e-3
#: resolution of a flow count [flows]
FLOW_RESOLUTION = 0.5
#: how far back the queue is kept [s]: an RTT sample is paired with the queue one round trip
#: before it (an RTT longer than this is paired with the oldest queue kept)
QUEUE_HISTORY = 60.0
#: the largest value an observation may carry (a counter of 1e18 packets is 3800 years of a
#: 100 Gb/s link): a value outside [0, MAX_VALUE], or not finite, counts as not published
MAX_VALUE = 1e18


#: the standard deviation of a uniform quantisation error of one step
_UNIFORM_SD = 1.0 / math.sqrt(12.0)


def _valid(x: float) -> float:
    return x if 0.0 <= x <= MAX_VALUE else NAN


class _Window:
    """Exponentially discounted sums of one ratio ``sum w a / sum w b``, their second
    moments and lag-1 products (plain floats: a few hundred ns per update)."""

    __slots__ = ("A", "B", "Saa", "Sab", "Sbb", "Laa", "Lab", "Lba", "Lbb", "pa", "pb",
                 "W", "W2", "t_info")

    def __init__(self) -> None:
        self.A = self.B = self.Saa = self.Sab = self.Sbb = 0.0
        self.Laa = self.Lab = self.Lba = self.Lbb = 0.0
        self.pa = self.pb = 0.0
        self.W = self.W2 = 0.0
        self.t_info = -math.inf

    def add(self, a: float, b: float, lam: float, t: float) -> None:
        l2 = lam * lam
        pa, pb = self.pa, self.pb
        self.A = lam * self.A + a
        self.B = lam * self.B + b
        self.Saa = l2 * self.Saa + a * a
        self.Sab = l2 * self.Sab + a * b
        self.Sbb = l2 * self.Sbb + b * b
        self.Laa = l2 * self.Laa + a * pa
        self.Lab = l2 * self.Lab + a * pb
        self.Lba = l2 * self.Lba + b * pa
        self.Lbb = l2 * self.Lbb + b * pb
        self.pa, self.pb = a, b
        self.W = lam * self.W + 1.0
        self.W2 = l2 * self.W2 + 1.0
        self.t_info = t

    def value(self) -> float:
        if not self.B > 0.0:
            return NAN
        v = self.A / self.B
        return v if -MAX_VALUE <= v <= MAX_VALUE else NAN

    def se(self, theta: float) -> float:
        """Delta-method standard error of the ratio at ``theta``, AR(1)-corrected."""
        B = self.B
        if not B > 0.0:
            return NAN
        scale = self.Saa + theta * theta * self.Sbb
        v = self.Saa - 2.0 * theta * self.Sab + theta * theta * self.Sbb
        if not v > 1e-12 * scale:        # the residuals vanish (to rounding)
            return 0.0
        c = self.Laa - theta * (self.Lab + self.Lba) + theta * theta * self.Lbb
        rho = c / v
        rho = 0.0 if rho < 0.0 else (RHO_MAX if rho > RHO_MAX else rho)
        se = math.sqrt(v * (1.0 + rho) / (1.0 - rho)) / B
        return se if se <= MAX_VALUE else NAN

    def state(self, t: float, hold_time: float) -> str:
        if not self.B > 0.0 or self.W * self.W < MIN_EFFECTIVE_SAMPLES * self.W2:
            return STARTING
        return HELD if t - self.t_info > hold_time else LIVE


def _estimate(value: float, se: float, state: str, age: float, z: float) -> Estimate:
    return Estimate(value, se, value - z * se, value + z * se, state, age)


def _worst(*states: str) -> str:
    return max(states, key=_SEVERITY.__getitem__)


class NetworkEstimator:
    """Online estimate of N, C, Tp from a stream of :class:`NetworkObservation` s.

    Parameters
    ----------
    settings : EstimatorSettings, optional
        Time constants, hold time, the N route, the interval width (defaults if None).

    ``update(obs)`` takes the next observation and returns the
    :class:`NetworkEstimate` (the module docstring and docs/tuning.md, section 17,
    say how each quantity is formed).  An observation whose time does not advance is
    ignored (the previous estimate is returned again); one whose time or a counter
    goes back is a plant restart: the counters are taken as the new baseline and the
    estimates are kept.
    """

    def __init__(self, settings: EstimatorSettings | None = None) -> None:
        self.settings = settings if settings is not None else EstimatorSettings()
        s = self.settings
        self._tc = (s.capacity_tc, s.flows_tc, s.signal_tc, s.delay_tc)
        self._cap = _Window()      # departures / busy time
        self._util = _Window()     # busy time / time
        self._flows = _Window()    # flows_seen dt / dt
        self._signal = _Window()   # (marks + drops) / arrivals, link busy
        self._rtt_busy = _Window() # rtt_sum / rtt_samples over the same samples and time constant
        self._rtt = _Window()      # rtt_sum / rtt_samples
        self._queue = _Window()    # rtt_samples q / rtt_samples
        self._tp = _Window()       # (rtt_sum - rtt_samples q/C) / rtt_samples
        self._last: dict[str, float] = {}
        self._t = NAN
        # the queue's recent history [(time, packets)], to pair each RTT sample with the queue
        # its packet found one round trip before the sample
        self._hist_t: list[float] = []
        self._hist_q: list[float] = []
        self._head = 0
        self.samples = 0
        self.restarts = 0
        self._result: NetworkEstimate | None = None

    def reset(self) -> None:
        """Forget everything (a new network: the estimates start again)."""
        self.__init__(self.settings)

    # ----------------------------------------------------------------------------------
    def update(self, obs: NetworkObservation) -> NetworkEstimate:
        """Take one observation; return the estimate after it."""
        t = obs.t
        if not -MAX_VALUE <= t <= MAX_VALUE or t == self._t:   # no time, or a repeated sample
            return self._result if self._result is not None else self._make(t)
        first = self._t != self._t
        d = None if first else self._deltas(obs)
        if d is None:     # the first sample, or a restart (time or a counter went back): a baseline
            if not first:
                self.restarts += 1
                self._last.clear()
                self._hist_t, self._hist_q, self._head = [], [], 0
            self._baseline(obs)
            self._remember(t, NAN, obs)
            self._t = t
            self.samples += 1
            self._result = self._make(t)
            return self._result
        dt = t - self._t
        self._remember(t, dt, obs)
        self._t = t
        self.samples += 1
        exp = math.exp
        lam_c, lam_n, lam_p, lam_r = (exp(-dt / tc) for tc in self._tc)
        dep, busy, arr = d["served"], d["busy_time"], d["arrivals"]
        if busy != busy:          # no busy-time counter: the period's busy share
            u = _valid(obs.utilisation)
            busy = min(u, 1.0) * dt if u <= 1.0 + 1e-9 else NAN
        # utilisation and capacity: what the link served while it was busy
        if busy == busy:
            self._util.add(busy, dt, lam_c, t)
            if busy > 0.0 and dep == dep:
                self._cap.add(dep, busy, lam_c, t)
        # the counted flows, while anything arrives
        fs = _valid(obs.flows_seen)
        if fs == fs and arr > 0.0:
            self._flows.add(fs * dt, dt, lam_n, t)
        # the signal fraction while the link is busy, and the RTT over the same samples (the
        # window route: the equilibrium's p and R averaged alike)
        signals = d["marks"] + d["drops"]
        n_rtt, s_rtt = d["rtt_samples"], d["rtt_sum"]
        if arr > 0.0 and signals == signals and busy == busy and busy >= BUSY_MIN * dt:
            self._signal.add(signals, arr, lam_p, t)
            if n_rtt > 0.0 and s_rtt == s_rtt:
                self._rtt_busy.add(s_rtt, n_rtt, lam_p, t)
        # RTT, the queue its packets found (one round trip before the samples), Tp = R - q/C
        q = self._queue_at(t - 0.5 * dt - s_rtt / n_rtt) if n_rtt > 0.0 and s_rtt == s_rtt else NAN
        if q == q:
            self._rtt.add(s_rtt, n_rtt, lam_r, t)
            self._queue.add(n_rtt * q, n_rtt, lam_r, t)
            C = self._cap.value()
            if q == 0.0:
                self._tp.add(s_rtt, n_rtt, lam_r, t)
            elif C > 0.0:
                self._tp.add(s_rtt - n_rtt * q / C, n_rtt, lam_r, t)
        self._result = self._make(t)
        return self._result

    def _remember(self, t: float, dt: float, obs: NetworkObservation) -> None:
        """Keep the queue: the period's mean at its middle, else the sample at t."""
        q = _valid(obs.q_mean)
        at = t - 0.5 * dt
        if q != q or at != at:
            q, at = _valid(obs.q), t
        if q != q:
            return
        ht, hq = self._hist_t, self._hist_q
        if ht and at <= ht[-1]:
            return
        ht.append(at)
        hq.append(q)
        head = self._head
        while head < len(ht) - 1 and ht[head] < t - QUEUE_HISTORY:
            head += 1
        if head > 4096 and head > len(ht) // 2:      # compact now and then
            del ht[:head], hq[:head]
            head = 0
        self._head = head

    def _queue_at(self, x: float) -> float:
        """The queue at time x, linearly interpolated in the history (held at its ends)."""
        ht, hq, head = self._hist_t, self._hist_q, self._head
        n = len(ht)
        if n == head or x != x:
            return NAN
        if x <= ht[head]:
            return hq[head]
        if x >= ht[-1]:
            return hq[-1]
        i = bisect_right(ht, x, head, n)
        t0, t1 = ht[i - 1], ht[i]
        q0 = hq[i - 1]
        return q0 + (hq[i] - q0) * (x - t0) / (t1 - t0)

    def _deltas(self, obs: NetworkObservation) -> dict[str, float] | None:
        """Counter changes since the last sample (NaN where unknown); None if the time or a
        counter went back (a restart).  The newest value of each counter is kept."""
        if obs.t < self._t:
            return None
        out = {}
        last = self._last
        back = False
        for name in _COUNTERS:
            x = _valid(getattr(obs, name))
            if x != x:
                out[name] = NAN
                continue
            prev = last.get(name, NAN)
            if prev == prev and x < prev:
                back = True
            out[name] = x - prev
            last[name] = x
        return None if back else out

    def _baseline(self, obs: NetworkObservation) -> None:
        for name in _COUNTERS:
            x = _valid(getattr(obs, name))
            if x == x:
                self._last[name] = x

    @property
    def last(self) -> NetworkEstimate | None:
        """The newest estimate (None before the first observation)."""
        return self._result

    # ----------------------------------------------------------------------------------
    def _quantity(self, w: _Window, t: float, floor: float = 0.0) -> tuple[float, float, str, float]:
        value = w.value()
        se = w.se(value)
        if se == se and se < floor:
            se = floor
        if not se <= MAX_VALUE:        # a floor over a vanishing window (a busy time of 1e-313 s)
            se = NAN
        return value, se, w.state(t, self.settings.hold_time), t - w.t_info

    def _make(self, t: float) -> NetworkEstimate:
        z = self.settings.z
        # C, floored at the quantisation of whole packets over the busy window: the departures
        # counted in a window differ from C times its busy time by the part of one packet in
        # service at its start, uniform in [0, 1): a standard deviation of 1/sqrt(12) packets
        cap = self._cap
        C, C_se, C_state, C_age = self._quantity(cap, t, _UNIFORM_SD / cap.B if cap.B > 0.0 else 0.0)
        Nc, Nc_se, Nc_state, Nc_age = self._quantity(self._flows, t, FLOW_RESOLUTION)
        R, R_se, R_state, R_age = self._quantity(self._rtt, t, RTT_RESOLUTION * _UNIFORM_SD)
        p, p_se, p_state, p_age = self._quantity(self._signal, t)
        Tp_raw, Tp_se, Tp_state, Tp_age = self._quantity(self._tp, t, RTT_RESOLUTION * _UNIFORM_SD)
        q_mean = self._queue.value()
        # Tp = R - q/C: the capacity's error too (delta method)
        if C > 0.0 and q_mean == q_mean and C_se == C_se:
            Tp_se = math.sqrt(Tp_se * Tp_se + (q_mean / C * C_se / C) ** 2)
        Tp = max(Tp_raw, 0.0) if Tp_raw == Tp_raw else NAN
        # the window equation: N = R C sqrt(p / 2), R and p over the same (busy) samples
        Rb, Rb_se, Rb_state, Rb_age = self._quantity(self._rtt_busy, t, RTT_RESOLUTION * _UNIFORM_SD)
        if p > 0.0 and Rb > 0.0 and C > 0.0:
            Nw = Rb * C * math.sqrt(0.5 * p)
            Nw_se = Nw * math.sqrt((Rb_se / Rb) ** 2 + (C_se / C) ** 2 + (0.5 * p_se / p) ** 2)
        else:
            Nw, Nw_se = NAN, NAN
        Nw_state = _worst(Rb_state, C_state, p_state) if p > 0.0 else STARTING
        Nw_age = max(Rb_age, C_age, p_age)
        N_count = _estimate(Nc, Nc_se, Nc_state, Nc_age, z)
        N_window = _estimate(Nw, Nw_se, Nw_state, Nw_age, z)
        u = self._util.value()
        return NetworkEstimate(
            t=t, N=N_count if self.settings.flows == "count" else N_window,
            C=_estimate(C, C_se, C_state, C_age, z),
            Tp=_estimate(Tp, Tp_se, Tp_state, Tp_age, z),
            N_count=N_count, N_window=N_window,
            R=_estimate(R, R_se, R_state, R_age, z),
            p=_estimate(p, p_se, p_state, p_age, z),
            q_mean=q_mean, utilisation=u, samples=self.samples, restarts=self.restarts)
