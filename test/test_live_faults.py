"""The live loop under the faults issue 18's probe found, asserted on the recording.

- ``test_strays_from_another_node_leave_the_lockstep_run_unchanged``: defect 1 as a
  node test: a second node publishes the probe's stray queue samples (a stamp 10 s in
  the past, one 10 s in the future, one of 2^31 - 1 s) during a lockstep run; the
  trajectory equals ``aqm simulate`` bit for bit, no reset, no lost sample.
"""

import math
import time

import numpy as np
import pytest

from aqm_common.interfaces import QUEUE_TOPIC
from aqm_common.ros import loop_qos, time_msg
from aqm_common.rosclient import BackgroundNode
from aqm_common.timeutil import sec_to_ns
from aqm_bringup.closed_loop import simulate
from aqm_bringup.orchestrate import Event, StackRun
from aqm_bringup.stack_config import find_config, load_stack_config
from aqm_bringup.trace import trace_from_mcap

pytestmark = pytest.mark.ros

CONFIG = find_config("paper_example.yaml")
T = 0.01
#: the probe's strays: (label, stamp [s] from the simulated time now, q)
STRAYS = [("10 s in the past", lambda t: t - 10.0, 0.0),
          ("10 s in the future", lambda t: t + 10.0, 500.0),
          ("2^31 - 1 s", lambda t: float(2**31 - 1), 100.0)]


class Probe:
    """A node of the test's own that publishes on the loop's queue topic."""

    def __init__(self, domain_id: int) -> None:
        from geometry_msgs.msg import PointStamped

        self.bg = BackgroundNode("aqm_probe", domain_id)
        self._type = PointStamped
        self.pub = self.bg.node.create_publisher(PointStamped, QUEUE_TOPIC, loop_qos())
        self.sent: list[tuple[str, float]] = []

    def stray(self, label: str, stamp: float, q: float, subscribers: int = 2,
              timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        while self.pub.get_subscription_count() < subscribers:   # the controller and the recorder
            if time.monotonic() > deadline:
                return "not matched"
            time.sleep(0.01)
        msg = self._type()
        msg.header.stamp = time_msg(sec_to_ns(stamp))
        msg.point.x = q
        self.pub.publish(msg)
        self.sent.append((label, stamp))
        return f"sent {label} (stamp {stamp!r} s)"

    def close(self) -> None:
        self.bg.close()


def stray_events(probe: Probe, times) -> list[Event]:
    def make(label, when, q):
        return lambda run: probe.stray(label, when(run._t_sim), q)
    return [Event(at, f"stray: {label}", make(label, when, q))
            for at, (label, when, q) in zip(times, STRAYS)]


def test_strays_from_another_node_leave_the_lockstep_run_unchanged(ros_env, tmp_path):
    duration = 20.0
    over = {"aqm_plant": {"duration": duration}}
    probe = Probe(int(ros_env["ROS_DOMAIN_ID"]))
    try:
        run = StackRun(CONFIG, tmp_path, ros_env, overrides=over, duration=duration,
                       events=stray_events(probe, (12.0, 14.0, 16.0)), log=lambda line: None)
        outcome = run.run()
    finally:
        probe.close()
    assert [e.outcome.split(" ")[0] for e in outcome.events] == ["sent"] * 3, outcome.events
    trace = trace_from_mcap(outcome.mcap)
    n = int(round(duration / T))
    # the strays are on the wire (recorded), never answered
    assert outcome.counts["/queue_length"] == n + 3
    assert outcome.counts["/mark_probability"] == n
    # bit for bit the in-process loop: the strays changed nothing
    ref = simulate(load_stack_config(CONFIG, over)).trace
    assert len(trace) == len(ref) == n
    for key in ("q", "p", "W"):
        assert np.array_equal(ref[key], trace[key]), key
    # and the controller says so: three foreign samples, no reset, nothing held or lost
    assert trace["ctl.foreign_samples"][-1] == 3.0
    assert trace["ctl.resets"][-1] == 0.0 and trace["ctl.gaps"][-1] == 0.0
    assert trace["ctl.held_samples"][-1] == 0.0 and trace["ctl.lost_samples"][-1] == 0.0
    assert trace["ctl.stream_locks"][-1] == 1.0
    assert np.all(np.isfinite(trace["ctl.integral"])) and not math.isnan(trace["p"][-1])


def test_the_queue_subscription_gives_each_publishers_gid(ros_env):
    """aqm_common.publisher_gid: rclpy Jazzy's message info has no GID; ours has, per publisher."""
    from geometry_msgs.msg import PointStamped

    from aqm_common.publisher_gid import create_subscription_with_publisher_gid, publisher_gid_supported

    assert publisher_gid_supported() is None
    bg = BackgroundNode("aqm_gid_probe", int(ros_env["ROS_DOMAIN_ID"]))
    try:
        got = []
        sub = create_subscription_with_publisher_gid(bg.node, PointStamped, "gid_test",
                                                     lambda m, i: got.append((m.point.x, i)), loop_qos())
        other = rclpy_node(bg, "aqm_gid_other")
        pubs = [bg.node.create_publisher(PointStamped, "gid_test", loop_qos()),
                other.create_publisher(PointStamped, "gid_test", loop_qos())]
        deadline = time.monotonic() + 10.0
        while sub.get_publisher_count() < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(6):
            msg = PointStamped()
            msg.point.x = float(k)
            pubs[k % 2].publish(msg)
        while len(got) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [x for x, _ in got] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        gids = [i["publisher_gid"] for _, i in got]
        assert gids[0::2] == [gids[0]] * 3 and gids[1::2] == [gids[1]] * 3 and gids[0] != gids[1]
        assert [i["publication_sequence_number"] for _, i in got] == [1, 1, 2, 2, 3, 3]
        endpoints = {bytes(e.endpoint_gid)[:16] for e in bg.node.get_publishers_info_by_topic("/gid_test")}
        assert set(gids) == endpoints
        other.destroy_node()
        bg.node.destroy_subscription(sub)
    finally:
        bg.close()


def rclpy_node(bg: BackgroundNode, name: str):
    import rclpy

    node = rclpy.create_node(name, context=bg.context)
    bg.executor.add_node(node)
    return node
