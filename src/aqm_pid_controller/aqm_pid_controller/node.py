"""The ``aqm_pid_controller`` node: queue samples in, one marking probability out per sample.

A thin adapter around :func:`aqm_pid_controller.registry.make_law` and
:class:`aqm_pid_controller.supervisor.LawSupervisor` (contract:
docs/interfaces.md, details: docs/controller.md):

- subscribes ``queue_length`` (geometry_msgs/PointStamped, ``point.x`` = q
  [packets], ``point.y`` = the sojourn time of the packet that left the queue
  last [s], ``point.z`` = the packets the link has served [packets],
  ``header.stamp`` = sample time) with the publisher's GID in the
  message info (:mod:`aqm_common.publisher_gid`), locks onto one publisher's
  stream (:mod:`aqm_pid_controller.streams`: another publisher's samples are
  counted and not answered) and answers every sample of that stream, valid
  or not, with one ``mark_probability`` (PointStamped, ``point.x`` = p,
  ``point.y`` = the law's marking code, ``header.stamp`` = the sample's stamp,
  a zero stamp included), computed as ``law.update(ns_to_sec(stamp_ns), q, y, z)``,
  exactly as ``aqm simulate`` does; the answer is published before any
  bookkeeping;
- a zero stamp is t = 0, the first sample of a run (a plant's sample 0); a
  zero stamp after a zero stamp (hand-published samples, e.g. ``ros2 topic
  pub``) is the node clock's time since the first of them (:meth:`ControllerNode._zero_stamp_time`),
  so that such samples are integrated over the time that really passed;
- publishes the state on ``~/state`` (diagnostic_msgs/DiagnosticArray) after
  every ``state_decimation``-th answer;
- until the first valid sample is answered, subscribes the plant's telemetry
  (``plant_telemetry_topic``) to take over from the p in force; a first sample
  stamped after t = 0 (a running loop) that comes before any telemetry is left
  unanswered, and so are the next, for up to ``takeover_wait`` (discovery
  matches the two topics in either order);
- a timer on the node clock (sim time under ``use_sim_time``) runs the stale
  check; when the fail-safe starts, its p is published once on
  ``mark_probability``, stamped with the node clock;
- parameters from :data:`aqm_pid_controller.params.SPECS`, validated by
  :class:`aqm_common.ros.NodeParameters`; an accepted set (e.g. kp, ki, kd with
  ``set_parameters_atomically``) reaches the law in one ``set_params`` call
  between two samples.
"""

from __future__ import annotations

import math
import time
from typing import Any, Mapping

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.node import Node

from aqm_common.interfaces import (CONTROLLER_NODE, CONTROLLER_STATE_TOPIC, MARK_TOPIC, QUEUE_TOPIC,
                                   diagnostic_values)
from aqm_common import cdr
from aqm_common.publisher_gid import create_subscription_with_publisher_gid, publisher_gid_supported
from aqm_common.ros import DiagnosticPublisher, NodeParameters, loop_qos, read_point_stamped, run_node
from aqm_common.timeutil import ns_to_sec, ns_to_stamp

from .params import SPECS, check
from .registry import make_law
from .supervisor import LawSupervisor

__all__ = ["ControllerNode", "main"]

#: the stale check runs every stale_timeout / STALE_CHECKS_PER_TIMEOUT (at most every 0.25 s)
STALE_CHECKS_PER_TIMEOUT = 4
#: [wall s] at most one warning about another publisher's samples per period
FOREIGN_WARN_PERIOD = 5.0
#: [wall s] a take-over that waits this long for the plant's telemetry makes its subscription
#: again (then after twice as long, ...)
TELEMETRY_RESUBSCRIBE = 1.0


class ControllerNode(Node):
    """Runs one control law on the queue samples it receives."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(CONTROLLER_NODE, **kwargs)
        self.params = NodeParameters(self, SPECS, check=check, apply=self._apply)
        self.sup = LawSupervisor(make_law(self.params.values))
        self.law = self.sup.law
        qos = loop_qos()
        self._mark_pub = self.create_publisher(PointStamped, MARK_TOPIC, qos)
        self._state_pub = DiagnosticPublisher(self, CONTROLLER_STATE_TOPIC, CONTROLLER_NODE)
        self._clock = self.get_clock()
        #: node clock [ns] at the zero-stamped sample that began a run (None: none pending)
        self._zero_base_ns: int | None = None
        self._telemetry_sub = None
        #: [wall s, perf_counter] when the telemetry subscription was (re)made, and how long a
        #: take-over waits for it before it is made again (doubled each time: a match that
        #: takes longer must not be cut short again and again)
        self._telemetry_made = 0.0
        self._telemetry_retry = TELEMETRY_RESUBSCRIBE
        topic = self.params["plant_telemetry_topic"]
        if topic:
            # created before the queue subscription: when both are ready in one wake-up,
            # the executor takes the telemetry first
            self._subscribe_telemetry()
        # the samples and answers as their CDR bytes (aqm_common.cdr: rclpy's message objects
        # cost more than the sends themselves)
        self._sub = create_subscription_with_publisher_gid(self, PointStamped, QUEUE_TOPIC,
                                                           self._on_queue, qos, raw=True)
        no_gid = publisher_gid_supported()
        if no_gid is not None:
            self.get_logger().warning(f"no publisher GID with the queue samples ({no_gid}): "
                                      "every publisher on the topic counts as one stream")
        self._locks = 0
        self._foreign_warned = -math.inf
        self._timer = None
        self._make_timer()
        takeover = (f", take-over from {self._telemetry_sub.topic_name}"
                    if self._telemetry_sub is not None else "")
        self.get_logger().info(
            f"law {self.law.name!r} on {self._sub.topic_name} -> {self._mark_pub.topic_name}, "
            f"state on {self._state_pub.topic}{takeover}")

    # ----------------------------------------------------------------- samples
    def _on_queue(self, data: bytes, info) -> None:
        received = time.perf_counter()
        stamp_ns, q, sojourn, served = read_point_stamped(data)
        if stamp_ns == 0:
            t = self._zero_stamp_time()
        else:
            t = ns_to_sec(stamp_ns)
            self._zero_base_ns = None
        sup = self.sup
        failsafe = sup.failsafe
        telemetry = self._telemetry_sub
        p = sup.answer(t, q, info.get("publication_sequence_number"),
                       info.get("publisher_gid"), received, sojourn, served,
                       telemetry is not None and telemetry.get_publisher_count() > 0)
        if p is None:
            if sup.awaiting_takeover:     # joined a running loop: the plant keeps its p meanwhile
                if sup.takeover_held == 1:
                    self.get_logger().info(
                        f"joined a running loop (first sample at t = {t!r} s): waiting up to "
                        f"takeover_wait = {sup.takeover_wait!r} s for the p in force on "
                        f"{telemetry.topic_name} before the first answer")
                elif received - self._telemetry_made > self._telemetry_retry:
                    self.get_logger().info(
                        f"no telemetry on {telemetry.topic_name} {self._telemetry_retry:g} s "
                        "after subscribing: subscribing again (a fresh announcement)")
                    self._telemetry_retry *= 2.0
                    self._subscribe_telemetry()
            else:         # another publisher's sample: counted, not answered
                self._warn_foreign(info.get("publisher_gid"), received)
            return
        self._publish(stamp_ns, p)
        # everything below comes after the answer is out; the arrival on the node clock, unless
        # that clock has not started (sim time before the first /clock: 0), which would make
        # the first /clock look like a silence since t = 0 (a restarted controller entered the
        # fail-safe for a few ms at its first /clock)
        now_ns = self._clock.now().nanoseconds
        sup.answered(ns_to_sec(now_ns) if now_ns > 0 else None, received, time.perf_counter())
        if sup.state_due():
            self._publish_state(stamp_ns)
        if failsafe and not sup.failsafe:
            self.get_logger().info("valid queue samples again: fail-safe ended")
        if self._telemetry_sub is not None and not sup.takeover_open:
            self._end_takeover()
        if sup.streams.locks != self._locks:
            self._log_lock(info.get("publisher_gid"))

    def _log_lock(self, gid) -> None:
        streams = self.sup.streams
        first = self._locks == 0
        self._locks = streams.locks
        who = gid.hex() if isinstance(gid, bytes) else "unknown (no GID)"
        if first:
            self.get_logger().info(f"locked onto the queue samples of publisher {who}")
        else:
            self.get_logger().warning(f"publisher {who} took over {self._sub.topic_name} "
                                      f"(stream {streams.locks})")

    def _warn_foreign(self, gid, now: float) -> None:
        """Say that another publisher's samples are ignored: the first, then at most every 5 s."""
        if now - self._foreign_warned < FOREIGN_WARN_PERIOD:
            return
        self._foreign_warned = now
        who = gid.hex() if isinstance(gid, bytes) else "unknown"
        self.get_logger().warning(
            f"ignored a queue sample of publisher {who}: locked onto another publisher's stream "
            f"({self.sup.streams.foreign_samples} foreign samples so far)")

    def _zero_stamp_time(self) -> float:
        """The law's time [s] of a zero-stamped sample.

        The first zero stamp (after none or after a non-zero stamp) is t = 0:
        a plant's sample 0, answered with its own stamp 0 so the plant pairs
        it.  Each further zero stamp is the node clock's time since that
        first one (hand-published samples).
        """
        now_ns = self._clock.now().nanoseconds
        if self._zero_base_ns is None:
            self._zero_base_ns = now_ns
            return 0.0
        return ns_to_sec(now_ns - self._zero_base_ns)

    def _publish(self, stamp_ns: int, p: float) -> None:
        sec, nanosec = ns_to_stamp(stamp_ns)
        self._mark_pub.publish(cdr.point_stamped(sec, nanosec, "", p, self.law.marking, 0.0))

    def _publish_state(self, stamp_ns: int) -> None:
        sup = self.sup
        if sup.failsafe:
            self._state_pub.publish(stamp_ns, sup.state(), "fail-safe: queue input stale", 1)
        else:
            self._state_pub.publish(stamp_ns, sup.state(), self.law.name)

    # ----------------------------------------------------------------- take-over
    def _subscribe_telemetry(self) -> None:
        """(Re)make the telemetry subscription.  Made again while a take-over waits: the plant's
        samples reach us but its telemetry does not, i.e. the plant has not matched our reader
        (its announcement went out before discovery had matched the two participants and waits
        for a heartbeat); a new reader is announced to a participant already matched."""
        if self._telemetry_sub is not None:
            self.destroy_subscription(self._telemetry_sub)
        self._telemetry_sub = self.create_subscription(
            DiagnosticArray, self.params["plant_telemetry_topic"], self._on_telemetry, loop_qos())
        self._telemetry_made = time.perf_counter()

    def _on_telemetry(self, msg: DiagnosticArray) -> None:
        self.sup.offer_takeover(diagnostic_values(msg))

    def _end_takeover(self) -> None:
        sup = self.sup
        p = sup.takeover_p
        if not math.isnan(p):
            self.get_logger().info(f"took over from the plant's p in force, p = {p!r}"
                                   + (f" ({sup.takeover_held} samples unanswered until its "
                                      "telemetry came)" if sup.takeover_held else ""))
        elif sup.takeover_waited_in_vain:
            self.get_logger().warning(
                f"no telemetry from the plant on {self._telemetry_sub.topic_name} within "
                f"takeover_wait = {sup.takeover_wait!r} s ({sup.takeover_held} samples "
                "unanswered): started from the zero state")
        self.destroy_subscription(self._telemetry_sub)
        self._telemetry_sub = None

    # ----------------------------------------------------------------- fail-safe
    def _make_timer(self) -> None:
        if self._timer is not None:
            self.destroy_timer(self._timer)
        period = min(self.sup.stale_timeout / STALE_CHECKS_PER_TIMEOUT, 0.25)
        self._timer = self.create_timer(period, self._on_timer)

    def _on_timer(self) -> None:
        now_ns = self._clock.now().nanoseconds
        p = self.sup.check_stale(ns_to_sec(now_ns))
        if p is not None:
            self.get_logger().warning(
                f"no valid queue sample for more than stale_timeout = {self.sup.stale_timeout!r} s:"
                f" fail-safe ({self.law.values['failsafe']}), p = {p!r}")
            self._publish(now_ns, p)
            self._publish_state(now_ns)

    # ----------------------------------------------------------------- parameters
    def _apply(self, changed: Mapping[str, Any]) -> None:
        self.sup.set_params(changed)
        if "stale_timeout" in changed:
            self._make_timer()
        self.get_logger().info("parameters set: " + ", ".join(
            f"{k} = {v!r}" for k, v in changed.items()))
        if self.sup.failsafe and ("failsafe" in changed or "failsafe_p" in changed):
            # a new fail-safe value applies now, not only after the next stale period
            self._publish(self._clock.now().nanoseconds, self.sup.p)


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``aqm_pid_controller`` executable."""
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
