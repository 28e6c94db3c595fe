"""The plant as a sampled system: what the node (and ``aqm simulate``) drive.

Pure Python/numpy, no ROS.  A :class:`PlantSimulator` owns the model (fluid or
per-flow), the scenario and the simulated clock (integer nanoseconds,
``t_ns = k * dt_ns``).  One loop iteration is::

    s = sim.sample()                 # telemetry at t_k (q, W, R, p, ...)
    sim.set_mark_probability(p_k, marking_k)   # the controller's answer to sample k
    sim.advance()                    # integrate t_k -> t_{k+1} = t_k + sample_period

The scenario is applied at every dt step inside :meth:`advance`.  Two
simulators built from the same values and driven with the same p sequence give
bit-identical trajectories.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np

from aqm_common.params import ParameterError, resolve, validate
from aqm_common.timeutil import ns_to_sec, sec_to_ns

from .flows import FlowModel
from .fluid import FluidModel
from .router_queue import R_MIN, QueueModel
from .params import PLANT_PARAMS, RUNTIME_PARAMS, check_plant_values, flow_options
from .scenarios import scenario_events

__all__ = ["PlantSimulator", "TELEMETRY_KEYS", "OBSERVATION_TELEMETRY", "MARKING_CODES"]

_SPECS = {s.name: s for s in PLANT_PARAMS}

#: the keys of :meth:`PlantSimulator.sample` (the per-flow model adds its own, see
#: :meth:`aqm_plant.flows.FlowModel.telemetry`)
TELEMETRY_KEYS = ("t", "q", "W", "R", "p", "p_applied", "throughput", "utilisation",
                  "arrival_rate", "drops", "N", "C", "Tp", "invalid_p", "p_clamped", "p_ignored",
                  "marking", "marking_ignored", "head_sojourn", "served", "q_mean", "arrivals",
                  "busy_time", "marks", "flows_seen", "rtt_samples", "rtt_sum")
#: the keys a router (or a passive monitor beside it) observes, for the tuner's online
#: estimate of N, C, Tp (docs/tuning.md section 17; every model publishes them)
OBSERVATION_TELEMETRY = ("t", "q", "q_mean", "arrivals", "served", "busy_time", "utilisation", "marks",
                         "drops", "flows_seen", "rtt_samples", "rtt_sum")
#: the marking codes a router that marks packet by packet knows (docs/controller.md: 0
#: independent marks with p; RED's 1 below min_th, 2 count spacing, 3 wait spacing, 4 forced)
MARKING_CODES = (0.0, 1.0, 2.0, 3.0, 4.0)


def _left(m, arrived: float, drops: float, q: float) -> float:
    """Packets that left the model's queue since it had (arrived, drops, q)."""
    return (m.arrived - arrived) - (m.drops - drops) - (m.q - q)


class PlantSimulator:
    """The sampled plant.

    ``values`` are plant parameters (:data:`aqm_plant.params.PLANT_PARAMS`);
    missing ones take their defaults, every one is validated, and the
    cross-parameter rules of :func:`aqm_plant.params.check_plant_values` are
    checked: a refused value raises :class:`aqm_common.params.ParameterError`
    naming it.  ``native`` (``model = packet`` only): one of ns-3's own queue discs
    on the bottleneck instead of the controller's p, ``(type, attributes)`` as
    :class:`aqm_plant.packet.PacketModel` takes it (the validation's native
    reference, :mod:`aqm_bringup.native`).
    """

    def __init__(self, values: Mapping[str, Any], *,
                 native: tuple[str, Mapping[str, Any]] | None = None) -> None:
        v = resolve(PLANT_PARAMS, values)
        derived = check_plant_values(v)
        self.values = v
        self.dt_ns: int = derived["dt_ns"]
        self.sample_steps: int = derived["sample_steps"]
        self.sample_period_ns: int = self.sample_steps * self.dt_ns
        self.duration_ns: int = sec_to_ns(v["duration"])
        self.p_clamped = 0
        self.p_ignored = 0
        self.marking_ignored = 0
        # the per-flow model's stream is child 0 of the seed; the scenario uses the others
        flows_seed = np.random.SeedSequence(v["seed"]).spawn(1)[0]
        self._events = scenario_events(v)
        self._next = None
        network = {q: v[q] for q in RUNTIME_PARAMS}
        self._fetch_event()
        while self._next is not None and self._next[0] == 0:
            network.update(self._next[1])
            self._fetch_event()
        common = dict(buffer=v["buffer"], dt=v["dt"], q_init=v["q_init"], W_init=v["W_init"],
                      p_init=v["p_init"], W_max=v["W_max"], **network)
        if native is not None and v["model"] != "packet":
            raise ParameterError(f"a native ns-3 queue disc needs model = packet, not {v['model']!r}")
        if v["model"] == "fluid":
            self.model = FluidModel(**common, gain_scale=v["fluid_gain_scale"])
        elif v["model"] == "packet":   # ns-3, loaded on first use (docs/plant.md)
            from .packet import PacketModel, packet_options
            self.model = PacketModel(**common, **packet_options(v),
                                     rng=np.random.default_rng(flows_seed), native=native)
        elif v["model"] == "linux":    # kernel TCP in real time (docs/plant.md, "The Linux model")
            from .linux import LinuxModel, linux_options
            self.model = LinuxModel(**common, **linux_options(v), rng=np.random.default_rng(flows_seed))
        else:
            self.model = FlowModel(**common, Tp_spread=v["Tp_spread"],
                                   rng=np.random.default_rng(flows_seed), **flow_options(v))
        self._period = None  # (throughput, utilisation) of the last sample period
        self._period_s = ns_to_sec(self.sample_period_ns)
        self._flows = isinstance(self.model, FlowModel)
        #: the packet model measures what its link transmitted (link_use); the others serve
        #: what was admitted and has left
        self._measured_link = hasattr(self.model, "link_use")
        #: the fluid and per-flow models: the estimator's keys are formed here (the packet and
        #: Linux models measure them on their network)
        self._observed = isinstance(self.model, QueueModel)
        self._q_mean = float(self.model.q)
        self._busy_time = 0.0
        self._rtt_samples = 0.0
        self._rtt_sum = 0.0
        #: the acknowledgements on their way, by the sample period in which they arrive:
        #: period index -> [packets, their RTTs' sum] (a packet served at s is acknowledged at
        #: s + R(s), whatever the order of the sends)
        self._acks: dict[int, list[float]] = {}
        self._acked = 0                  # the periods whose acknowledgements have arrived

    # -- time ------------------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """Current simulated time [ns]."""
        return self.model.k * self.dt_ns

    @property
    def wall_clock(self) -> bool:
        """True when the model takes its samples on the wall clock itself (``model = linux``):
        the samples a stalled node missed were taken and wait to be read."""
        return getattr(self.model, "wall_clock", False)

    @property
    def finished(self) -> bool:
        """``duration`` reached (never when ``duration`` is 0)."""
        return self.duration_ns > 0 and self.t_ns >= self.duration_ns

    # -- inputs ----------------------------------------------------------------------
    def set_mark_probability(self, p: float, marking: float | None = None) -> float:
        """Set the router's mark probability (and marking code); returns the p now in force.

        A non-finite (or non-numeric) p is ignored and counted in ``p_ignored``;
        one outside [0, 1] is clamped and counted in ``p_clamped``.  ``marking``
        is the controller's marking code (``mark_probability`` ``point.y``, one of
        :data:`MARKING_CODES`; None: the code in force stays): how a router that
        marks packet by packet spaces the marks (the per-flow and packet models;
        the fluid model marks with p whatever the code).  Another value is ignored
        and counted in ``marking_ignored``.
        """
        if marking is not None:
            try:
                code = float(marking)
            except (TypeError, ValueError):
                code = math.nan
            if code in MARKING_CODES:
                self.model.marking = code
            else:
                self.marking_ignored += 1
        try:
            p = float(p)
        except (TypeError, ValueError):
            p = math.nan
        if not math.isfinite(p):
            self.p_ignored += 1
            return self.model.p
        if p < 0.0 or p > 1.0:
            self.p_clamped += 1
            p = 0.0 if p < 0.0 else 1.0
        self.model.p = p
        return p

    def set_network(self, *, N: float | None = None, C: float | None = None,
                    Tp: float | None = None) -> None:
        """Change N, C, Tp now (validated; effective from the next dt step).

        During a scenario the value holds until the scenario's next change of
        that quantity.  A refused change (:meth:`check_network`) raises
        :class:`ParameterError` and changes nothing.
        """
        checked = self.check_network(N=N, C=C, Tp=Tp)
        self.model.set_network(**checked)
        self.values.update(checked)

    def check_network(self, *, N: float | None = None, C: float | None = None,
                      Tp: float | None = None) -> dict[str, float]:
        """What :meth:`set_network` would apply (validated), without applying it.

        Raises :class:`ParameterError` naming the value and its allowed range; the
        plant is left exactly as it was.
        """
        changes = {k: x for k, x in (("N", N), ("C", C), ("Tp", Tp)) if x is not None}
        checked = {k: validate(_SPECS[k], x) for k, x in changes.items()}
        # the rules of a start-up set (what the model allocates is bounded) with the
        # change in place; the scenario's own values are part of them
        check_plant_values({**self.values, **checked}, changed=checked)
        return checked

    # -- integration -----------------------------------------------------------------
    def _fetch_event(self) -> None:
        ev = next(self._events, None)
        if ev is None:
            self._next = None
        else:
            t_ns, changes = ev
            self._next = (-(-t_ns // self.dt_ns), changes)  # first step at or after t_ns

    def advance(self) -> None:
        """Integrate one sample period (the scenario applied at each dt step).

        Measures the period's ``throughput`` [packets/s] (what the link transmitted) and
        ``utilisation`` (the share of the period it was busy): the fluid and per-flow
        models transmit what was admitted and has left, at C while busy, so the busy time
        is that over C, summed over the stretches between two changes of C; the packet
        model measures both on its link.
        """
        m = self.model
        arrived, drops, q = m.arrived, m.drops, m.q
        link = m.link_use() if self._measured_link else None
        q_sum, t0 = (m.q_sum, self.t_ns) if self._observed else (0.0, 0)
        mark = None          # (arrived, drops, q) at the last change of C in this period
        busy = 0.0           # busy time [s] before it
        left = self.sample_steps
        if self._next is None or self._next[0] > m.k + left:   # no event in this period
            m.run(left)
            left = 0
        while left > 0:
            # run up to the next event (always after step k: due events are applied)
            n = left if self._next is None else min(left, self._next[0] - m.k)
            m.run(n)
            left -= n
            while self._next is not None and self._next[0] <= m.k:
                C_before = m.C
                m.set_network(**self._next[1])
                self._fetch_event()
                if m.C != C_before and link is None:
                    busy += _left(m, *(mark or (arrived, drops, q))) / C_before
                    mark = (m.arrived, m.drops, m.q)
        T = self._period_s
        if link is not None:         # the busy time in whole ns: at most the period, exactly
            served, busy_ns = m.link_use()
            self._period = ((served - link[0]) / T, (busy_ns - link[1]) / self.sample_period_ns)
        else:
            left = _left(m, arrived, drops, q)
            throughput = left / T
            if mark is None:          # one C over the whole period
                self._period = (throughput, throughput / m.C)
                busy_s = left / m.C
            else:
                busy_s = busy + _left(m, *mark) / m.C
                self._period = (throughput, busy_s / T)
            if self._observed:
                self._observe_period(t0, q_sum, left, busy_s)

    def _observe_period(self, t0_ns: int, q_sum: float, served: float, busy_s: float) -> None:
        """The estimator's keys of the fluid and per-flow models over the period just run.

        ``q_mean``: the mean of q over the period's dt steps; ``busy_time``: the time the
        link was busy (what it served over C); the passive RTT samples: one per packet
        served, taken when its acknowledgement arrives one round trip after it was sent, each
        the round trip R(s) = q(s)/C + Tp of its send time s (the period's middle and mean
        queue; the per-flow model's Tp is its flows' Tp_i weighted by their rates), the period's
        packets acknowledged evenly over the period's length from t0 + R(s) on (t0 its start)
        and counted in the periods that interval overlaps, pro rata (the order of arrival may
        differ from the order of the sends when Tp falls faster than time passes).
        """
        m = self.model
        self._q_mean = (m.q_sum - q_sum) / self.sample_steps
        self._busy_time += busy_s
        R = self._q_mean / m.C + m.propagation_delay()
        if R < R_MIN:
            R = R_MIN
        period = self.sample_period_ns
        if served > 0.0:
            # sent evenly over [t0, t0 + period), acknowledged evenly over [t0 + R, t0 + R +
            # period): split between the two periods that interval overlaps
            first_ns = t0_ns + sec_to_ns(R)
            due, into = divmod(first_ns, period)
            share = served * (period - into) / period
            for slot_index, n in ((due, share), (due + 1, served - share)):
                if n > 0.0:
                    slot = self._acks.setdefault(slot_index, [0.0, 0.0])
                    slot[0] += n
                    slot[1] += n * R
        now = self.t_ns // period
        acks = self._acks
        while self._acked < now:
            slot = acks.pop(self._acked, None)
            self._acked += 1
            if slot is not None:
                self._rtt_samples += slot[0]
                self._rtt_sum += slot[1]

    # -- outputs ---------------------------------------------------------------------
    def sample(self) -> dict[str, float]:
        """Telemetry at ``t_ns``.

        ``t`` [s], ``q`` [packets], ``W`` (mean) window [packets], ``R`` [s],
        ``p`` the mark probability in force, ``p_applied`` the delayed signal
        p'(t - R(t)) the flows react to now, ``throughput`` [packets/s] what the link
        transmitted over the last sample period (in full packets; instantaneous at
        t = 0), ``utilisation`` the share of that period the link was busy
        (throughput / C when C held; at t = 0 the instantaneous throughput / C),
        ``arrival_rate`` [packets/s] now, ``drops`` [packets] cumulative, ``N``,
        ``C``, ``Tp`` in force, the counts of refused p values (``invalid_p`` =
        ``p_clamped`` + ``p_ignored``), ``head_sojourn`` [s], the sojourn time of
        the packet (fluid) leaving the queue now (0 with an empty queue), and ``served``
        [packets], what the link has transmitted so far (cumulative, in full packets).
        """
        m = self.model
        q, W, R, p, p_applied, arrival_rate = m.observe()
        C = m.C
        if self._period is None:
            throughput = m.departure_rate()
            utilisation = throughput / C
        else:
            throughput, utilisation = self._period
        clamped, ignored = self.p_clamped, self.p_ignored
        out = {
            "t": ns_to_sec(m.k * self.dt_ns),
            "q": q,
            "W": W,
            "R": R,
            "p": p,
            "p_applied": p_applied,
            "throughput": throughput,
            "utilisation": utilisation,
            "arrival_rate": arrival_rate,
            "drops": m.drops,
            "N": float(m.n) if self._flows else m.N,
            "C": C,
            "Tp": m.Tp,
            "invalid_p": float(clamped + ignored),
            "p_clamped": float(clamped),
            "p_ignored": float(ignored),
            "marking": m.marking,
            "marking_ignored": float(self.marking_ignored),
            "head_sojourn": m.head_sojourn(),
            "served": m.served(),
        }
        if self._observed:      # the estimator's keys (the packet and Linux models add theirs)
            out.update(q_mean=self._q_mean if self._period is not None else q, arrivals=m.arrived,
                       busy_time=self._busy_time, flows_seen=m.flows_open(self.values["flows_window"]),
                       rtt_samples=self._rtt_samples, rtt_sum=self._rtt_sum)
        extra = getattr(m, "telemetry", None)   # the models' own keys
        if extra is not None:
            out.update(extra())
        return out

    def run(self, n_samples: int,
            controller: Callable[[Mapping[str, float]], float] | None = None) -> dict[str, np.ndarray]:
        """Run ``n_samples`` loop iterations; returns each telemetry key as an array.

        ``controller(sample) -> p`` (or ``(p, marking)``) answers every sample
        (None: p stays as it is).
        The arrays hold the samples before each advance (t_0 .. t_{n-1}).
        """
        if n_samples < 0:
            raise ParameterError(f"n_samples = {n_samples!r} must be >= 0")
        rows = []
        for _ in range(n_samples):
            s = self.sample()
            rows.append(s)
            if controller is not None:
                answer = controller(s)
                if isinstance(answer, tuple):
                    self.set_mark_probability(*answer)
                else:
                    self.set_mark_probability(answer)
            self.advance()
        keys = rows[0].keys() if rows else TELEMETRY_KEYS
        return {key: np.array([r[key] for r in rows]) for key in keys}
