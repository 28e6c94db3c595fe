"""The plant's side of the loop protocol, as a pure state machine (no ROS).

:class:`PlantProtocol` decides when the plant publishes a sample, when it
advances its :class:`~aqm_plant.simulator.PlantSimulator` and which p it
holds; the node (:mod:`aqm_plant.node`) only wires it to ROS.  Every input
carries the wall time ``now`` [s] (``time.monotonic()`` in the node), so each
transition is unit-tested without ROS and without sleeping.

Inputs (the node calls them): :meth:`~PlantProtocol.start` once the
publishers exist, :meth:`~PlantProtocol.tick` from a periodic wall-clock timer
(period :attr:`~PlantProtocol.tick_period`), :meth:`~PlantProtocol.on_answer`
for each ``mark_probability`` message, :meth:`~PlantProtocol.set_paused` and
:meth:`~PlantProtocol.set_pause_at` for the run-time parameters.  Outputs go
to a :class:`PlantIO` (the node): the samples to publish, the controller
query, the self-pause, the end of the run and the log lines.

Phases: *new* (until :meth:`~PlantProtocol.start`), *waiting* for a controller (at most ``wait_for_controller`` s, both
timings), *settling* (``SETTLE`` s after the controller is matched, so that
its reliable readers are ready and sample 0 is not lost), *running*,
*finished*.  Running:

- lockstep (``real_time_factor`` = 0): after publishing sample k the plant
  waits for the answer stamped t_k, applies it and advances; an answer with
  another stamp updates p but does not release the wait (``late_answers``);
  without the answer for ``lockstep_timeout`` s the plant goes on with the last
  p (``lockstep_misses``; the timeout is checked at every tick, so it is
  declared at most one tick period late).  A stall of the plant itself (ticks
  more than ``RESYNC`` apart) extends the wait by the stall: it is no lateness of
  the controller, whose answer is taken next.
- real time (``real_time_factor`` > 0): sample k is due at wall time
  ``start + k * sample_period / real_time_factor``; each tick publishes the
  samples that are due (at most ``CATCH_UP`` per tick), each advance with the p
  that arrived last.  A plant more than ``RESYNC`` wall seconds behind its
  schedule (a stall: SIGSTOP, a suspended machine, a long GC) does not catch up:
  it resynchronises to the wall clock (the next sample is due now), counts the
  wall time it did not catch up (``stalls``, ``skipped_time``) and logs it once
  per stall.  Simulated time goes on from where it stopped, so the stamps stay
  continuous and the controller sees no gap.  A model that takes its samples on
  the wall clock itself (``model = linux``: the data plane did not stall with the
  node) is the exception: the samples the node missed are real, and it reads
  them, ``CATCH_UP`` per tick, instead of running behind the network from then on.
- ``paused``: simulated time stands still and nothing is published; what was
  due (sample 0, the awaited step, the sample held by ``pause_at``) happens on
  resume.  In real time the paused wall time is not caught up.  ``pause_at``
  > 0: the plant pauses by itself before publishing the first sample at or
  after that time, and clears ``pause_at``.

The protocol follows ``docs/interfaces.md`` ("Time and lockstep"); the
trajectory depends only on the answers (not on the wall clock) in lockstep,
which is what keeps the ROS loop equal to the in-process loop bit for bit.
"""

from __future__ import annotations

import enum
import math
from typing import Protocol

from aqm_common.timeutil import ns_to_sec, sec_to_ns

from .simulator import MARKING_CODES, PlantSimulator

__all__ = ["PlantIO", "PlantProtocol", "Phase", "Held", "WARN_INTERVAL", "SETTLE", "CATCH_UP",
           "RESYNC", "POLL", "MIN_TICK"]

#: wall seconds between two warnings about refused p values
WARN_INTERVAL = 5.0
#: wall seconds between the controller being matched and sample 0
SETTLE = 0.2
#: most samples published by one tick when catching up (real time)
CATCH_UP = 100
#: [wall s] real time: a plant further behind its schedule resynchronises instead of
#: catching up (issue 18, defect 4: after a 5 s SIGSTOP it caught up at 1.2-1.8x wall
#: speed for ~10 s and the loop oscillated for ~20 s)
RESYNC = 0.5
#: longest tick period [wall s]: the start-up check and the lockstep timeout are polled
POLL = 0.02
#: shortest tick period [wall s]
MIN_TICK = 1e-3


class PlantIO(Protocol):
    """What the protocol asks of the node."""

    def publish_sample(self, t_ns: int, sample: dict[str, float]) -> None:
        """Publish sample ``t_ns``: telemetry (``sample``), ``queue_length``, then ``/clock``."""

    def controller_matched(self) -> bool:
        """A controller is connected (a reader of the samples and a writer of answers)."""

    def pause_by_itself(self) -> None:
        """``pause_at`` was reached: set the parameters ``paused`` = true, ``pause_at`` = 0."""

    def finish(self, summary: str) -> None:
        """``duration`` reached: log ``summary``, flush, end the process (status 0)."""

    def log(self, level: str, text: str) -> None:
        """Log ``text`` at ``level`` (``"info"`` or ``"warning"``)."""


class Phase(enum.Enum):
    NEW = "not started"
    WAITING = "waiting for a controller"
    SETTLING = "settling"
    RUNNING = "running"
    FINISHED = "finished"


class Held(enum.Enum):
    """What ``paused`` holds back until resume."""

    NOTHING = 0
    PUBLISH = 1   # publish the sample at the current time (sample 0, or the pause_at sample)
    STEP = 2      # lockstep: advance, then publish the next sample


class PlantProtocol:
    """The plant's loop protocol around a simulator (see the module docstring).

    Parameters
    ----------
    sim : PlantSimulator
        The plant; the protocol calls ``sample``, ``set_mark_probability``,
        ``advance`` and reads ``t_ns``, ``finished``, ``sample_period_ns``.
    io : PlantIO
        Where samples, queries, the self-pause, the end and log lines go.
    real_time_factor : float
        0 for lockstep, > 0 for k times the wall clock.
    lockstep_timeout : float
        Lockstep: wall seconds to wait for the answer to one sample.
    wait_for_controller : float
        Wall seconds to wait at start-up for a controller (0: do not wait).
    paused, pause_at : bool, float
        The start-up values of the node's parameters of the same names
        (``pause_at`` [s] of simulated time, 0 for never).
    controller : str
        What a controller is, for the log (the node names its topics).
    """

    def __init__(self, sim: PlantSimulator, io: PlantIO, *, real_time_factor: float,
                 lockstep_timeout: float, wait_for_controller: float, paused: bool = False,
                 pause_at: float = 0.0, controller: str = "a controller") -> None:
        self.sim = sim
        self.io = io
        self.real_time_factor = float(real_time_factor)
        self.lockstep = self.real_time_factor == 0.0
        self.lockstep_timeout = float(lockstep_timeout)
        self.wait_for_controller = float(wait_for_controller)
        self.controller = controller
        self.paused = bool(paused)
        self.pause_at = 0.0
        self._pause_at_ns = 0
        self.set_pause_at(pause_at)
        self.phase = Phase.NEW
        self.held = Held.NOTHING
        #: stamp [ns] of the sample whose answer lockstep waits for (None: not waiting)
        self.awaiting_ns: int | None = None
        self._deadline = math.inf
        self._wait_started = 0.0
        self._settle_until = 0.0
        self._wall_start = 0.0     # real time: wall time at which sample 0 is due
        self._last_tick: float | None = None   # wall time of the previous tick
        self._interval = (0.0 if self.lockstep
                          else ns_to_sec(sim.sample_period_ns) / self.real_time_factor)
        # counters (published with the telemetry)
        self.samples = 0
        self.lockstep_misses = 0
        self.late_answers = 0
        #: real time: stalls resynchronised, and the wall time [s] they did not catch up
        self.stalls = 0
        self.skipped_time = 0.0
        self._q_sum = 0.0
        self._util_sum = 0.0
        self._bad_since_warn = 0
        self._last_warn = -math.inf

    # -- configuration -------------------------------------------------------------
    @property
    def tick_period(self) -> float:
        """Period [wall s] of the node's timer that calls :meth:`tick`.

        Real time: the sample interval (``sample_period / real_time_factor``);
        lockstep: a quarter of ``lockstep_timeout``; both at most ``POLL`` and at
        least ``MIN_TICK``.
        """
        period = self._interval if not self.lockstep else self.lockstep_timeout / 4.0
        return min(max(period, MIN_TICK), POLL)

    @property
    def done(self) -> bool:
        return self.phase is Phase.FINISHED

    def set_pause_at(self, pause_at: float) -> None:
        """The ``pause_at`` parameter [s of simulated time]; 0 for never."""
        self.pause_at = float(pause_at)
        self._pause_at_ns = sec_to_ns(self.pause_at) if self.pause_at > 0.0 else 0

    # -- inputs ----------------------------------------------------------------------
    def start(self, now: float) -> None:
        """Begin: wait for a controller (if ``wait_for_controller`` > 0), else run."""
        if self.wait_for_controller > 0.0:
            self.phase = Phase.WAITING
            self._wait_started = now
            self.io.log("info", f"waiting up to {self.wait_for_controller:g} s for a controller: "
                        f"{self.controller}")
            self._check_controller(now)
        else:
            self._begin(now)

    def tick(self, now: float) -> None:
        """The periodic timer: start-up wait, settling, lockstep timeout, real-time pacing."""
        phase = self.phase
        last, self._last_tick = self._last_tick, now
        if phase is Phase.RUNNING:
            if self.lockstep:
                if (self.awaiting_ns is not None and last is not None
                        and now - last > RESYNC + self.tick_period):
                    # the plant itself stalled (SIGSTOP, a suspended machine): its own stall is
                    # no lateness of the controller, whose answer may be waiting to be taken
                    self._deadline += now - last
                if self.awaiting_ns is not None and now >= self._deadline:
                    self.lockstep_misses += 1
                    self.awaiting_ns = None
                    self._step_unless_paused(now)
            elif not self.paused and self.held is Held.NOTHING:
                self._pace(now)
        elif phase is Phase.WAITING:
            self._check_controller(now)
        elif phase is Phase.SETTLING and now >= self._settle_until:
            self._begin(now)

    def on_answer(self, stamp_ns: int, p: float, now: float, marking: float | None = None) -> None:
        """An answer on ``mark_probability``: p (and the marking code) applied whatever its stamp.

        In lockstep the answer stamped like the awaited sample releases the wait;
        one with another stamp is counted in ``late_answers``.  A bad p (outside
        [0, 1], non-finite) is clamped or ignored by the simulator and warned
        about at most once every ``WARN_INTERVAL`` s.
        """
        if self.phase is Phase.FINISHED:
            return
        sim = self.sim
        before = sim.p_clamped + sim.p_ignored + sim.marking_ignored
        sim.set_mark_probability(p, marking)
        if sim.p_clamped + sim.p_ignored + sim.marking_ignored != before:
            self._warn_bad_p(p, marking, now)
        if self.awaiting_ns is None:
            return
        if stamp_ns == self.awaiting_ns:
            self.awaiting_ns = None
            self._step_unless_paused(now)
        else:
            self.late_answers += 1

    def set_paused(self, paused: bool, now: float) -> None:
        """The ``paused`` parameter changed; on resume, what was held back happens now."""
        paused = bool(paused)
        if paused == self.paused:
            return
        self.paused = paused
        t = ns_to_sec(self.sim.t_ns)
        self.io.log("info", ("paused" if paused else "resumed") + f" at t = {t:g} s")
        if paused or self.phase is not Phase.RUNNING:
            return   # during the start-up wait, _begin sees the flag
        held, self.held = self.held, Held.NOTHING
        if held is Held.PUBLISH:
            self._publish(now)
        elif held is Held.STEP:
            self._step(now)
        if not self.lockstep and not self.done:
            self._restart_wall_clock(now)

    # -- start-up ----------------------------------------------------------------------
    def _check_controller(self, now: float) -> None:
        matched = self.io.controller_matched()
        waited = now - self._wait_started
        if not matched and waited < self.wait_for_controller:
            return
        if matched:
            self.io.log("info", f"controller found after {waited:.2f} s")
            self.phase = Phase.SETTLING
            self._settle_until = now + SETTLE
            return
        after = ("each unanswered sample waits lockstep_timeout and counts as a miss"
                 if self.lockstep else
                 f"p stays at {self.sim.model.p:g} until a controller answers")
        self.io.log("warning", f"no controller after {waited:.1f} s; starting anyway ({after})")
        self._begin(now)

    def _begin(self, now: float) -> None:
        self.phase = Phase.RUNNING
        if self.paused:
            self.io.log("info", "paused: sample 0 waits until `paused` is set false")
            self.held = Held.PUBLISH
            return
        self._publish(now)
        if not self.lockstep:
            self._restart_wall_clock(now)

    # -- lockstep ------------------------------------------------------------------------
    def _step_unless_paused(self, now: float) -> None:
        if self.paused:
            self.held = Held.STEP
        else:
            self._step(now)

    def _step(self, now: float) -> None:
        """Advance one sample period, then publish the next sample (or finish, or pause)."""
        self.sim.advance()
        if self.sim.finished:   # samples are t = 0 .. duration - sample_period
            self._finish()
            return
        if self._pause_due():
            return
        self._publish(now)

    def _pause_due(self) -> bool:
        """``pause_at`` reached: pause now (clearing it) and hold the sample; True if so."""
        at_ns = self._pause_at_ns
        if at_ns <= 0 or self.sim.t_ns < at_ns:
            return False
        at = self.pause_at
        self.paused = True
        self.set_pause_at(0.0)
        self.held = Held.PUBLISH
        self.io.log("info", f"pause_at = {at:g} s reached: paused at t = "
                    f"{ns_to_sec(self.sim.t_ns):g} s")
        self.io.pause_by_itself()
        return True

    # -- real time ---------------------------------------------------------------------
    def _restart_wall_clock(self, now: float) -> None:
        """The sample at the current time is due now (no catch-up for what went before)."""
        k = self.sim.t_ns // self.sim.sample_period_ns
        self._wall_start = now - k * self._interval

    def _pace(self, now: float) -> None:
        sim = self.sim
        elapsed = (now - self._wall_start) * self.real_time_factor
        due = int(elapsed * 1e9 // sim.sample_period_ns)
        k = sim.t_ns // sim.sample_period_ns
        # a model on the wall clock (linux) took the samples the node missed: read them
        if (due - k) * self._interval > RESYNC and not sim.wall_clock:
            self._resync(now, k)
            due = k + 1
        for _ in range(min(due - k, CATCH_UP)):
            sim.advance()
            if sim.finished:
                self._finish()
                return
            if self._pause_due():
                return
            self._publish(now)

    def _resync(self, now: float, k: int) -> None:
        """After a stall: sample k + 1 is due now; what the schedule skipped is counted, once."""
        start = now - (k + 1) * self._interval
        skipped = start - self._wall_start
        self._wall_start = start
        self.stalls += 1
        self.skipped_time += skipped
        self.io.log("warning", f"stalled: {skipped:.3f} s of wall time behind the schedule at "
                    f"t = {ns_to_sec(self.sim.t_ns):g} s; resynchronised to the wall clock "
                    f"instead of catching up (simulated time goes on from there; "
                    f"{self.stalls} stall(s), {self.skipped_time:.3f} s skipped in all)")

    # -- output --------------------------------------------------------------------------
    def _publish(self, now: float) -> None:
        sim = self.sim
        t_ns = sim.t_ns
        s = sim.sample()
        self.samples += 1
        self._q_sum += s["q"]
        self._util_sum += s["utilisation"]
        s["samples"] = float(self.samples)
        s["lockstep_misses"] = float(self.lockstep_misses)
        s["late_answers"] = float(self.late_answers)
        s["stalls"] = float(self.stalls)
        s["skipped_time"] = self.skipped_time
        if self.lockstep:
            self.awaiting_ns = t_ns
            self._deadline = now + self.lockstep_timeout
        self.io.publish_sample(t_ns, s)

    def _warn_bad_p(self, p: float, marking: float | None, now: float) -> None:
        self._bad_since_warn += 1
        if now - self._last_warn < WARN_INTERVAL:
            return
        sim = self.sim
        if isinstance(p, float) and 0.0 <= p <= 1.0:
            what = (f"with marking code {marking!r} (ignored: not one of "
                    f"{', '.join(f'{c:g}' for c in MARKING_CODES)})")
        else:
            what = "ignored (not finite)" if not math.isfinite(p) else "clamped to [0, 1]"
        codes = f", {sim.marking_ignored} marking codes ignored" if sim.marking_ignored else ""
        self.io.log("warning", f"mark_probability {p!r} {what}; {self._bad_since_warn} refused "
                    f"value(s) since the last warning, {sim.p_clamped} clamped and "
                    f"{sim.p_ignored} ignored in all{codes}")
        self._last_warn = now
        self._bad_since_warn = 0

    def summary(self) -> str:
        """The one-line summary of the run so far."""
        s = self.sim.sample()
        n = max(self.samples, 1)
        return (f"finished at t = {s['t']:g} s: {self.samples} samples, mean q = "
                f"{self._q_sum / n:.2f} packets (last {s['q']:.2f}), mean utilisation = "
                f"{self._util_sum / n:.3f}, drops = {s['drops']:.1f} packets, lockstep misses = "
                f"{self.lockstep_misses}, refused p = {int(s['invalid_p'])}")

    def _finish(self) -> None:
        self.phase = Phase.FINISHED
        self.awaiting_ns = None
        self.held = Held.NOTHING
        self.io.finish(self.summary())
