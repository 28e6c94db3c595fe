"""A bare rclpy ping-pong between two processes: the middleware's round-trip rate.

The reference of the ROS loop's steps per second (``bench_loop.py``): the same
message type (geometry_msgs/PointStamped) and QoS (the loop's: reliable,
keep-last 10000), and each end answers from its subscription callback, as the
plant and the controller do, with plain rclpy: its ``SingleThreadedExecutor`` and
message objects (the nodes run :class:`aqm_common.executor.LoopExecutor` and write
CDR bytes since issue 19; the reference stays what any rclpy user writes).  Nothing
else happens per round trip.

    python bench/pingpong.py pong [--executor single|events]
    python bench/pingpong.py ping --seconds 5 [--executor single|events]

``ping`` waits for its peer, lets the match settle, prints ``start`` when it begins
to count, counts round trips for ``--seconds`` and prints one JSON line
``{"round_trips": n, "seconds": s, "rate": n / s, "cpu_seconds": c}`` (``c``: its
own CPU time over the count; ``bench_loop.py`` reads the pong's from /proc at the
two lines); ``pong`` echoes until SIGINT.  Run both in one isolated
environment (``scripts/isolated``, the same ``ROS_DOMAIN_ID``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def make_executor(kind: str):
    """rclpy's SingleThreadedExecutor or the experimental EventsExecutor (Jazzy)."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("role", choices=("ping", "pong"))
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--executor", choices=("single", "events"), default="single")
    args = ap.parse_args(argv)

    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.executors import ExternalShutdownException

    from aqm_common.ros import loop_qos

    rclpy.init()
    node = rclpy.create_node(f"bench_{args.role}")
    qos = loop_qos()
    out_topic, in_topic = ("ping", "pong") if args.role == "ping" else ("pong", "ping")
    pub = node.create_publisher(PointStamped, out_topic, qos)
    msg = PointStamped()
    state = {"n": 0, "start": 0.0, "end": 0.0, "running": False}
    executor = make_executor(args.executor)

    if args.role == "pong":
        def on_msg(m):
            pub.publish(m)
    else:
        def on_msg(m):
            if not state["running"]:
                return
            state["n"] += 1
            now = time.perf_counter()
            if now >= state["end"]:
                state["running"] = False
                state["end"] = now
                executor.create_task(lambda: None)   # wake the spin loop below
                return
            msg.point.x = float(state["n"])
            pub.publish(msg)

    sub = node.create_subscription(PointStamped, in_topic, on_msg, qos)
    executor.add_node(node)
    try:
        if args.role == "pong":
            executor.spin()
            return 0
        deadline = time.monotonic() + 60.0
        while not (pub.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                print("error: no peer within 60 s", file=sys.stderr)
                return 1
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
        print("start", flush=True)
        cpu0 = time.process_time()
        state.update(running=True, start=time.perf_counter())
        state["end"] = state["start"] + args.seconds
        pub.publish(msg)
        while state["running"]:
            executor.spin_once(timeout_sec=0.1)
        cpu = time.process_time() - cpu0
        seconds = state["end"] - state["start"]
        print(json.dumps({"round_trips": state["n"], "seconds": seconds,
                          "rate": state["n"] / seconds, "cpu_seconds": cpu}), flush=True)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        executor.shutdown()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
