"""The ``aqm_plant`` node: ROS 2 wiring of :class:`PlantSimulator` and :class:`PlantProtocol`.

Publishes, for every sample k (in this order): the telemetry ``~/telemetry``
(DiagnosticArray; with every ``telemetry_decimation``-th sample), ``queue_length`` (PointStamped, x = q, stamp t_k) and then
``/clock`` = t_k (after the sample: the controller computes with the sample's
stamp, so the clock is off the loop's critical path; the telemetry stays before
the sample, where a controller starting while the loop runs takes over from
its p); subscribes ``mark_probability`` (PointStamped, x = p, y = the
marking code, stamp = the sample it answers).  When a sample is published, when the plant advances and
which p it holds (lockstep, real-time pacing, the start-up wait for the
controller, ``paused`` / ``pause_at``) is decided by the pure
:class:`aqm_plant.protocol.PlantProtocol`; this module holds the parameters,
publishers, the subscription and one steady-clock timer.

The timer runs on the steady wall clock (never on ``/clock``, which the plant
publishes itself).  Contract: ``docs/interfaces.md``; mathematics and the
protocol: ``docs/plant.md``.
"""

from __future__ import annotations

import math
import time

from geometry_msgs.msg import PointStamped
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg

from aqm_common import cdr
from aqm_common.interfaces import MARK_TOPIC, PLANT_NODE, PLANT_TELEMETRY_TOPIC, QUEUE_TOPIC
from aqm_common.params import ParameterError
from aqm_common.ros import (DiagnosticPublisher, NodeParameters, end_of_run, loop_qos,
                            read_point_stamped, run_node)
from aqm_common.timeutil import ns_to_sec, ns_to_stamp

from .params import PLANT_PARAMS, RUNTIME_PARAMS
from .protocol import PlantProtocol
from .simulator import PlantSimulator

#: the longest the plant waits at the end of a run for its reliable subscribers to have
#: every sample [s] (a recorder on a loaded machine can be a thousand samples behind; the
#: wait ends as soon as all are acknowledged)
ACK_WAIT = 30.0


class PlantNode(Node):
    """The plant node; see the module docstring."""

    def __init__(self, **kwargs) -> None:
        # kwargs: rclpy's Node options (context, cli_args, ...), for a composed stack
        super().__init__(PLANT_NODE, **kwargs)
        self.sim: PlantSimulator | None = None
        self.params = NodeParameters(self, PLANT_PARAMS, check=self._check,
                                     apply=self._on_parameters)
        v = self.params.values
        self.sim = PlantSimulator(v)
        qos = loop_qos()
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", qos)
        self._telemetry = DiagnosticPublisher(self, PLANT_TELEMETRY_TOPIC, PLANT_NODE)
        self._telemetry_every = v["telemetry_decimation"]
        self._q_pub = self.create_publisher(PointStamped, QUEUE_TOPIC, qos)
        # the loop's messages as their CDR bytes (aqm_common.cdr: rclpy's message objects cost
        # more than the sends themselves)
        self._p_sub = self.create_subscription(PointStamped, MARK_TOPIC, self._on_mark, qos, raw=True)
        self.loop = PlantProtocol(
            self.sim, self, real_time_factor=v["real_time_factor"],
            lockstep_timeout=v["lockstep_timeout"], wait_for_controller=v["wait_for_controller"],
            paused=v["paused"], pause_at=v["pause_at"],
            controller=(f"a subscriber on '{self._q_pub.topic_name}' and a publisher on "
                        f"'{self._p_sub.topic_name}'"))
        rtf = v["real_time_factor"]
        self.get_logger().info(
            f"{v['model']} model, N = {v['N']:g}, C = {v['C']:g} packets/s, Tp = {v['Tp']:g} s, "
            f"scenario {v['scenario']}, dt = {v['dt']:g} s, sample period = "
            f"{ns_to_sec(self.sim.sample_period_ns):g} s, "
            + ("lockstep" if rtf == 0.0 else f"{rtf:g} x real time"))
        self._timer = self.create_timer(self.loop.tick_period, self._on_tick,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.loop.start(time.monotonic())

    # -- parameters ------------------------------------------------------------------
    def _check(self, candidate, changed) -> str | None:
        """Veto a run-time network change the plant cannot take (nothing is applied)."""
        if (self.sim is not None and self.sim.values["model"] == "linux" and self.loop.samples > 0
                and (changed.get("paused") or changed.get("pause_at"))):
            return ("model = linux runs the kernel's flows on the wall clock: it cannot pause once "
                    "sample 0 is out (paused and pause_at apply before the start only)")
        network = {k: changed[k] for k in RUNTIME_PARAMS if k in changed}
        if self.sim is None or not network:
            return None      # start-up: PlantSimulator checks every value
        try:
            self.sim.check_network(**network)
        except ParameterError as exc:
            return str(exc)
        return None

    def _on_parameters(self, changed) -> None:
        network = {k: changed[k] for k in RUNTIME_PARAMS if k in changed}
        if network:
            self.sim.set_network(**network)
            text = ", ".join(f"{k} = {x:g}" for k, x in network.items())
            self.get_logger().info(f"{text} from t = {ns_to_sec(self.sim.t_ns):g} s on")
        if "pause_at" in changed:
            self.loop.set_pause_at(changed["pause_at"])
        if "paused" in changed:
            self.loop.set_paused(changed["paused"], time.monotonic())

    # -- inputs ----------------------------------------------------------------------
    def _on_mark(self, data: bytes) -> None:
        stamp_ns, p, marking, _z = read_point_stamped(data)
        self.loop.on_answer(stamp_ns, p, time.monotonic(), marking)

    def _on_tick(self) -> None:
        self.loop.tick(time.monotonic())

    # -- PlantIO: what the protocol asks of the node -------------------------------------
    def controller_matched(self) -> bool:
        return (self._q_pub.get_subscription_count() > 0
                and self._p_sub.get_publisher_count() > 0)

    def publish_sample(self, t_ns: int, sample: dict[str, float]) -> None:
        sec, nanosec = ns_to_stamp(t_ns)
        if (self.loop.samples - 1) % self._telemetry_every == 0:
            self._telemetry.publish(t_ns, sample)
        # point.y, point.z: what PIE's estimators need (docs/interfaces.md); NaN from a model
        # that has none
        self._q_pub.publish(cdr.point_stamped(sec, nanosec, "", sample["q"],
                                              sample.get("head_sojourn", math.nan),
                                              sample.get("served", math.nan)))
        # after the sample: what the controller answers does not depend on its clock
        self._clock_pub.publish(cdr.clock(sec, nanosec))

    def pause_by_itself(self) -> None:
        self.set_parameters_atomically([Parameter("paused", value=True),
                                        Parameter("pause_at", value=0.0)])

    def finish(self, summary: str) -> None:
        """``duration`` reached: the summary, then the end of the run (:func:`end_of_run`:
        the process exits with status 0)."""
        self._timer.cancel()
        self.get_logger().info(summary)
        # let the last samples reach reliable subscribers before the process ends
        deadline = time.monotonic() + ACK_WAIT
        for pub in (self._q_pub, self._clock_pub, self._telemetry):
            pub.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
        end_of_run(self)

    def log(self, level: str, text: str) -> None:
        # (two call sites: rclpy's logger keeps one severity per call site)
        if level == "warning":
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    def close(self) -> None:
        self._timer.cancel()


def main(args=None) -> int:
    return run_node(PlantNode, args=args)


if __name__ == "__main__":
    raise SystemExit(main())
