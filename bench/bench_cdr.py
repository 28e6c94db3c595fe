"""The loop's messages: aqm_common.cdr against rclpy's own serialisation, side by side.

Per loop step the plant writes one ``PointStamped`` (q), one ``Clock`` and one
telemetry ``DiagnosticArray``, the controller reads that ``PointStamped`` and
writes one (the answer) and a state ``DiagnosticArray``.  This measures, in one
process, the cost of each of those with the hand-written CDR of
:mod:`aqm_common.cdr` and with rclpy's paths for the same message:

- ``hand``: ``cdr.point_stamped(...)`` etc. (bytes), then ``Publisher.publish(bytes)``
  (the ``encode`` rows: the bytes alone);
- ``serialize``: the message object built and ``rclpy.serialization.serialize_message``
  (bytes), then ``Publisher.publish(bytes)``;
- ``object``: the message object built and ``Publisher.publish(msg)`` (rclpy converts
  and serialises in C): what a plain rclpy node does;
- reading a ``PointStamped`` (the controller's sample, the plant's answer) and a
  telemetry ``DiagnosticArray`` (the tuner's): ``cdr.read_point_stamped`` and
  ``cdr.read_diagnostic_array`` against ``rclpy.serialization.deserialize_message`` (and,
  for the telemetry, ``interfaces.diagnostic_values`` of the object).

Each publisher has one matched reliable reader (a raw subscription in a second
process that spins rclpy's executor), so a publish is a real send; the CPU time is
this process's (the writer's, or the reader's for the reads).  ``--rounds`` rounds, the paths in rotating order within each round;
median and spread (min-max) over the rounds, in µs per message.

    scripts/isolated .venv/bin/python bench/bench_cdr.py [--rounds 5] [--n 3000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def telemetry_values(n: int = 24) -> list[tuple[str, str]]:
    """A plant telemetry status's size: ``n`` numeric key/values as the plant writes them."""
    return [(f"key_{i}", repr(0.1 * i + 1e-3)) for i in range(n)]


def cases(node, qos):
    """{name: {path: callable doing one message}}."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    from aqm_common import cdr
    from aqm_common.interfaces import diagnostic_values

    q_pub = node.create_publisher(PointStamped, "bench_q", qos)
    c_pub = node.create_publisher(Clock, "bench_clock", qos)
    d_pub = node.create_publisher(DiagnosticArray, "bench_telemetry", qos)
    values = telemetry_values()

    def ps_obj():
        m = PointStamped()
        m.header.stamp.sec, m.header.stamp.nanosec = 12, 345678
        m.point.x, m.point.y, m.point.z = 101.25, 0.5, 0.0
        return m

    def clock_obj():
        m = Clock()
        m.clock.sec, m.clock.nanosec = 12, 345678
        return m

    def diag_obj():
        m = DiagnosticArray()
        m.header.stamp.sec, m.header.stamp.nanosec = 12, 345678
        m.status = [DiagnosticStatus(level=b"\x00", name="aqm_plant", message="", hardware_id="aqm",
                                     values=[KeyValue(key=k, value=v) for k, v in values])]
        return m

    data = cdr.point_stamped(12, 345678, "", 101.25, 0.5, 0.0)
    telemetry = cdr.diagnostic_array(12, 345678, "", 0, "aqm_plant", "", "aqm", values)

    def read_telemetry_rclpy():
        m = deserialize_message(telemetry, DiagnosticArray)
        return m.header.stamp.sec, m.header.stamp.nanosec, diagnostic_values(m)

    def read_rclpy():
        m = deserialize_message(data, PointStamped)
        return m.header.stamp.sec, m.header.stamp.nanosec, m.point.x, m.point.y, m.point.z

    return {
        "PointStamped encode": {
            "hand": lambda: cdr.point_stamped(12, 345678, "", 101.25, 0.5, 0.0),
            "serialize": lambda: serialize_message(ps_obj()),
        },
        "Clock encode": {
            "hand": lambda: cdr.clock(12, 345678),
            "serialize": lambda: serialize_message(clock_obj()),
        },
        "DiagnosticArray (24 key/values) encode": {
            "hand": lambda: cdr.diagnostic_array(12, 345678, "", 0, "aqm_plant", "", "aqm", values),
            "serialize": lambda: serialize_message(diag_obj()),
        },
        "PointStamped publish": {
            "hand": lambda: q_pub.publish(cdr.point_stamped(12, 345678, "", 101.25, 0.5, 0.0)),
            "serialize": lambda: q_pub.publish(serialize_message(ps_obj())),
            "object": lambda: q_pub.publish(ps_obj()),
        },
        "Clock publish": {
            "hand": lambda: c_pub.publish(cdr.clock(12, 345678)),
            "serialize": lambda: c_pub.publish(serialize_message(clock_obj())),
            "object": lambda: c_pub.publish(clock_obj()),
        },
        "DiagnosticArray (24 key/values) publish": {
            "hand": lambda: d_pub.publish(cdr.diagnostic_array(12, 345678, "", 0, "aqm_plant", "", "aqm",
                                                               values)),
            "serialize": lambda: d_pub.publish(serialize_message(diag_obj())),
            "object": lambda: d_pub.publish(diag_obj()),
        },
        "PointStamped read": {
            "hand": lambda: cdr.read_point_stamped(data),
            "serialize": read_rclpy,
        },
        "DiagnosticArray (24 key/values) read": {
            "hand": lambda: cdr.read_diagnostic_array(telemetry),
            "serialize": read_telemetry_rclpy,
        },
    }


READER = """
import rclpy, sys
from rclpy.executors import ExternalShutdownException
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rosgraph_msgs.msg import Clock
from aqm_common.ros import loop_qos
rclpy.init()
node = rclpy.create_node("bench_cdr_reader")
for t, name in ((PointStamped, "bench_q"), (Clock, "bench_clock"), (DiagnosticArray, "bench_telemetry")):
    node.create_subscription(t, name, lambda m: None, loop_qos(), raw=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def timed(fn, n: int) -> float:
    """µs of CPU per call over ``n`` calls."""
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--n", type=int, default=3000, help="messages per path per round")
    args = ap.parse_args(argv)

    import signal
    import subprocess

    import rclpy

    from aqm_common.ros import loop_qos
    from summary import record

    reader = subprocess.Popen([sys.executable, "-c", READER])
    rclpy.init()
    node = rclpy.create_node("bench_cdr_writer")
    table = cases(node, loop_qos())
    deadline = time.monotonic() + 10.0
    pubs = [p for p in node.publishers if p.topic_name.startswith("/bench_")]
    while time.monotonic() < deadline and any(p.get_subscription_count() < 1 for p in pubs):
        time.sleep(0.05)
    got: dict = {c: {p: [] for p in paths} for c, paths in table.items()}
    for fn in (f for paths in table.values() for f in paths.values()):
        timed(fn, 200)                    # warm-up
    for r in range(args.rounds):
        for case, paths in table.items():
            names = list(paths)
            names = names[r % len(names):] + names[:r % len(names)]
            for p in names:
                got[case][p].append(timed(paths[p], args.n))
    print(f"µs of CPU per message, median (min-max) of {args.rounds} interleaved rounds, "
          f"{args.n} messages each; one matched reliable reader per topic")
    print("| message | hand CDR (aqm_common.cdr) | rclpy serialize_message | rclpy publish(object) "
          "| serialize / hand |")
    print("|---|---|---|---|---|")
    per_step = {"hand": 0.0, "serialize": 0.0}
    # per loop step: 2 PointStamped publishes, 1 Clock, 2 DiagnosticArrays, 2 PointStamped
    # reads (sample, answer), 1 DiagnosticArray read (the tuner's telemetry); the encodes and
    # the reads: the publish of the bytes is the same for both
    weights = {"PointStamped encode": 2, "Clock encode": 1,
               "DiagnosticArray (24 key/values) encode": 2, "PointStamped read": 2,
               "DiagnosticArray (24 key/values) read": 1}
    for case, paths in got.items():
        cells = []
        for p in ("hand", "serialize", "object"):
            v = paths.get(p)
            cells.append(f"{statistics.median(v):.1f} ({min(v):.1f}-{max(v):.1f})" if v else "—")
        ratio = statistics.median(paths["serialize"]) / statistics.median(paths["hand"])
        for p in per_step:
            per_step[p] += weights.get(case, 0) * statistics.median(paths[p])
        print(f"| {case} | {' | '.join(cells)} | {ratio:.2f} |")
    print(f"per loop step, encoding and reading (2 PointStamped and 2 DiagnosticArray encodes, "
          f"1 Clock, 2 PointStamped reads, 1 DiagnosticArray read): hand {per_step['hand']:.0f} µs, serialize_message "
          f"{per_step['serialize']:.0f} µs")
    record("loop messages per step, encode and read: hand CDR (aqm_common.cdr), CPU", per_step["hand"] / 1e3, "ms",
           None, reference="rclpy serialize_message, same messages",
           reference_value=per_step["serialize"] / 1e3, reference_unit="ms",
           note=f"2 PointStamped + 2 DiagnosticArray (24 key/values) encodes, 1 Clock, "
                f"2 PointStamped + 1 DiagnosticArray reads; "
                f"median of {args.rounds} interleaved rounds", bench="cdr")
    node.destroy_node()
    rclpy.shutdown()
    reader.send_signal(signal.SIGINT)
    reader.wait(10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
