"""The controller's wrapper side around a law: fail-safe, statistics, lost samples, take-over.

Pure Python (no rclpy); the node (:mod:`aqm_pid_controller.node`) wires it to
its topics and timer, and the unit tests drive it directly.  The law
(:class:`aqm_pid_controller.law.Law`) keeps the sample guard, its parameters
and its mathematics, and is what ``aqm simulate`` runs; what only a live
controller needs is here, as ros2_control's control_toolbox keeps it in its
ROS wrapper rather than in the PID:

- the stale-input fail-safe: :meth:`LawSupervisor.check_stale` (from the node's
  timer, on the node's clock) switches to the fail-safe when no valid sample
  has arrived for longer than ``stale_timeout``; ``failsafe = 'hold'`` keeps
  the last p, ``'value'`` holds ``failsafe_p``; the next valid sample ends it.
  The fail-safe changes only the answer, never the law's state, so the node
  and ``aqm simulate`` compute the same p from the same samples.
- statistics over the last :data:`WINDOW` samples: the measured sample
  interval and the latency from the callback's entry to the published answer
  (last, mean, median, p99, min, max; the summary is recomputed every
  :data:`REFRESH` samples).
- the lock on the plant's stream (:class:`aqm_pid_controller.streams.StreamLock`):
  samples of another publisher are counted and ignored (not answered), a
  discontinuity of the locked stream reaches the law only when it persists;
  lost samples are the gaps in the publication sequence numbers of the locked
  stream (Fast DDS fills them in the message info of every sample): samples
  the middleware dropped before the controller took them.
- the take-over: a controller that starts while a loop runs takes over from
  the p the plant applies (its telemetry key ``p``) instead of from the zero
  state, so that its first answer is that p (:meth:`Law.take_over`).  The
  plant's first sample (telemetry ``samples`` = 1) is a fresh loop: nothing to
  take over.
- the decimation of the state topic (``state_decimation``).

One sample in the node::

    p = sup.answer(t, q, sequence=seq, publisher=gid, now=received,
                   sojourn=y, served=z)      # the decision
    if p is None: return                   # another publisher's sample: no answer
    ...publish p...
    sup.answered(arrival, received)        # bookkeeping after the answer is out
    if sup.state_due(): ...publish sup.state()...
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

from .law import Law
from .streams import ACCEPT, FOREIGN, StreamLock

__all__ = ["LawSupervisor", "WindowStats", "WINDOW", "REFRESH", "SEQUENCE_UNSUPPORTED"]

#: samples in the statistics window
WINDOW = 1000
#: the window summary (mean, median, p99, min, max) is recomputed every REFRESH samples
REFRESH = 64
#: rmw's value for "this middleware gives no sequence numbers" (rclpy may also give None)
SEQUENCE_UNSUPPORTED = 2**64 - 1

_NAN = float("nan")


class WindowStats:
    """Running statistics of one quantity over the last ``window`` values."""

    __slots__ = ("_values", "_new", "_summary", "last", "count")

    def __init__(self, window: int = WINDOW) -> None:
        self._values: deque[float] = deque(maxlen=window)
        self._new = 0
        self._summary: dict[str, float] | None = None
        #: the most recent value (nan before the first)
        self.last = _NAN
        #: values recorded in total
        self.count = 0

    def add(self, x: float) -> None:
        self._values.append(x)
        self.last = x
        self.count += 1
        self._new += 1

    def summary(self, refresh: bool = False) -> dict[str, float]:
        """``mean``, ``median``, ``p99``, ``min``, ``max`` over the window (nan when empty).

        Recomputed when ``refresh`` is true, when it was never computed, or
        after :data:`REFRESH` new values; otherwise the cached summary.
        """
        if refresh or self._summary is None or self._new >= REFRESH:
            values = sorted(self._values)
            n = len(values)
            if n == 0:
                self._summary = {"mean": _NAN, "median": _NAN, "p99": _NAN, "min": _NAN,
                                 "max": _NAN}
            else:
                mid = n // 2
                median = values[mid] if n % 2 else 0.5 * (values[mid - 1] + values[mid])
                # nearest-rank percentile: the smallest value >= 99 % of the window
                p99 = values[max(0, math.ceil(0.99 * n) - 1)]
                self._summary = {"mean": math.fsum(values) / n, "median": median, "p99": p99,
                                 "min": values[0], "max": values[-1]}
            self._new = 0
        return self._summary


class LawSupervisor:
    """A law as a live controller runs it: fail-safe, statistics, lost samples, take-over.

    ``law``: the law to run (its ``values`` carry ``stale_timeout``,
    ``failsafe``, ``failsafe_p`` and ``state_decimation``).
    """

    def __init__(self, law: Law, window: int = WINDOW) -> None:
        self.law = law
        self.dt_stats = WindowStats(window)
        self.latency_stats = WindowStats(window)
        self.failsafe_entries = 0
        self.streams = StreamLock(law.values["stale_timeout"])
        #: the p in force the law took over from at its first sample (nan: it started fresh)
        self.takeover_p = _NAN
        self._failsafe = False
        self._arrival_prev: float | None = None
        self._valid = False
        self._offered: float | None = None
        self._takeover_open = True
        #: [wall s] until when the first samples wait for the plant's telemetry (None: not waiting)
        self._takeover_deadline: float | None = None
        #: samples left unanswered while waiting for the take-over (state ``takeover_held``)
        self.takeover_held = 0
        self.awaiting_takeover = False
        self._telemetry_heard = False
        self._answers = 0
        self._configure()

    # ----------------------------------------------------------------- parameters
    def _configure(self) -> None:
        v = self.law.values
        self.stale_timeout = v["stale_timeout"]
        streams = getattr(self, "streams", None)
        if streams is not None:
            streams.stale_timeout = self.stale_timeout
        self.failsafe_value = v["failsafe_p"] if v["failsafe"] == "value" else None
        self.state_decimation = v["state_decimation"]
        self.takeover_wait = v["takeover_wait"]

    def set_params(self, changed: Mapping[str, Any]) -> None:
        """The law's :meth:`~Law.set_params` (all or nothing), then this side's values.

        A new fail-safe value applies at once while the fail-safe is active.
        """
        self.law.set_params(changed)
        self._configure()

    # ----------------------------------------------------------------- one sample
    def answer(self, t: float, q: float, sequence: int | None = None, publisher: Any = None,
               now: float = 0.0, sojourn: float | None = None,
               served: float | None = None, telemetry_expected: bool = False) -> float | None:
        """The answer to the queue sample q [packets] stamped t [s]: p in [p_min, p_max], or None.

        ``publisher``: the sample's publisher (its GID; None when unknown),
        ``now`` [wall s, monotonic]: its arrival, ``sequence``: the
        publication sequence number of its message (None or
        :data:`SEQUENCE_UNSUPPORTED` when the middleware gives none).
        ``sojourn`` [s] and ``served`` [packets]: the plant's measurements with the
        sample (``queue_length`` ``point.y`` and ``point.z``), for :meth:`Law.update`.
        The :class:`~aqm_pid_controller.streams.StreamLock` judges it first: None
        for another publisher's sample (it is not to be answered); None too
        (:attr:`awaiting_takeover` true) while a controller that joined a
        running loop waits for the p in force: the law's first sample is
        stamped after t = 0, no telemetry was heard yet, the node expects
        some (``telemetry_expected``: a plant publishes it) and less than
        ``takeover_wait`` has passed on ``now``'s clock since the first such
        sample (the plant keeps its p meanwhile; afterwards the law starts from
        the zero state); the held p
        for a discontinuity of the locked stream that has not yet persisted;
        otherwise the law's answer.  An invalid sample is answered with the
        held p (the fail-safe value while the fail-safe is active); a valid one
        ends the fail-safe.
        """
        if sequence == SEQUENCE_UNSUPPORTED:
            sequence = None
        law = self.law
        self.awaiting_takeover = False
        verdict = self.streams.judge(publisher, t, law.admissible(t, q), now, sequence)
        if verdict != ACCEPT:
            self._valid = False
            return None if verdict == FOREIGN else self.p
        first = self._takeover_open and law.samples == 0
        self.awaiting_takeover = (first and not self._telemetry_heard and telemetry_expected
                                  and t > 0.0 and self._wait_for_takeover(now))
        if self.awaiting_takeover:
            self.takeover_held += 1
            self._valid = False
            return None
        if first and self._offered is not None:
            law.take_over(self._offered)
        p = law.update(t, q, sojourn, served)
        self._valid = law.kind != "invalid"
        if self._valid:
            if first:
                self._takeover_open = False
                if self._offered is not None:
                    self.takeover_p = self._offered
            if law.kind == "step":
                self.dt_stats.add(law.dt)
            self._failsafe = False
            return p
        return self.p

    def _wait_for_takeover(self, now: float) -> bool:
        if self._takeover_deadline is None:
            self._takeover_deadline = now + self.takeover_wait
        return now < self._takeover_deadline

    @property
    def takeover_waited_in_vain(self) -> bool:
        """The first samples waited ``takeover_wait`` for the plant's telemetry and none came."""
        return self._takeover_deadline is not None and not self._telemetry_heard

    @property
    def lost_samples(self) -> int:
        """Queue samples of the locked streams the middleware dropped (sequence gaps)."""
        return self.streams.lost_samples

    def answered(self, arrival: float | None, received: float | None = None,
                 now: float | None = None) -> None:
        """After the answer is out: the sample's arrival [s, the stale check's clock] and latency.

        ``received`` and ``now`` are ``time.perf_counter()`` at the callback's
        entry and after the answer was published; their difference is the
        latency.  A valid sample is a sign of life for :meth:`check_stale`;
        ``arrival`` None (the clock has not started) is none.
        """
        if self._valid and arrival is not None:
            self._arrival_prev = arrival
        if received is not None and now is not None:
            self.latency_stats.add(now - received)
        self._answers += 1

    def state_due(self) -> bool:
        """Whether the state of the last answer is to be published (every ``state_decimation``-th,
        the first answer included)."""
        return (self._answers - 1) % self.state_decimation == 0

    # ----------------------------------------------------------------- fail-safe
    def check_stale(self, now: float) -> float | None:
        """Enter the fail-safe if no valid sample arrived for more than ``stale_timeout`` before ``now``.

        ``now`` is on the clock of the ``arrival`` times given to
        :meth:`answered`.  Returns the fail-safe p when the fail-safe starts
        (the node publishes it once), else None.  Before the first valid
        sample there is nothing to be stale.
        """
        if self._failsafe or self._arrival_prev is None:
            return None
        if now - self._arrival_prev > self.stale_timeout:
            self._failsafe = True
            self.failsafe_entries += 1
            return self.p
        return None

    @property
    def failsafe(self) -> bool:
        """The fail-safe is active."""
        return self._failsafe

    @property
    def p(self) -> float:
        """The held output: the fail-safe value while it is active (``failsafe: value``),
        else the law's last answer."""
        if self._failsafe and self.failsafe_value is not None:
            return self.failsafe_value
        return self.law.p

    # ----------------------------------------------------------------- take-over
    def offer_takeover(self, telemetry: Mapping[str, Any]) -> None:
        """The plant's telemetry (key/values as floats): remember its p in force.

        Used by the law's first sample (:meth:`Law.take_over`).  Ignored once
        that sample was answered, for the plant's first sample (``samples`` =
        1: a fresh loop, no p has been applied yet) and for a ``p`` that is
        not a number in [0, 1].
        """
        if not self._takeover_open:
            return
        self._telemetry_heard = True      # whatever it says: no need to wait for it (answer())
        p = telemetry.get("p")
        if not isinstance(p, float) or not 0.0 <= p <= 1.0:
            return
        samples = telemetry.get("samples")
        if isinstance(samples, float) and samples <= 1.0:
            return
        self._offered = p

    @property
    def takeover_open(self) -> bool:
        """Still waiting for the law's first valid sample (the node keeps its subscription
        to the plant's telemetry only this long)."""
        return self._takeover_open

    # ----------------------------------------------------------------- state
    def state(self) -> dict[str, Any]:
        """The law's state with this side's keys (docs/interfaces.md, controller state)."""
        dts = self.dt_stats.summary()
        lat = self.latency_stats.summary()
        return {**self.law.state(), "p": self.p,
                "dt_mean": dts["mean"], "dt_min": dts["min"], "dt_max": dts["max"],
                "latency": self.latency_stats.last, "latency_mean": lat["mean"],
                "latency_median": lat["median"], "latency_p99": lat["p99"],
                "latency_max": lat["max"], "failsafe": 1.0 if self._failsafe else 0.0,
                "failsafe_entries": float(self.failsafe_entries),
                "lost_samples": float(self.streams.lost_samples), **self.streams.state(),
                "takeover_p": self.takeover_p, "takeover_held": float(self.takeover_held)}
