"""Retune latency: from the call on the tuner until the new gains are live in the controller.

Starts the real ``aqm_pid_controller`` and ``aqm_tuner`` processes and retunes for a
network near the current one (N steps by a few flows: 47, 50, 53, 50, ...), by both paths:

- ``SetParameters N``: the call is answered at once (the cheap check); the design runs
  in the tuner's worker and is pushed;
- ``~/retune`` (Trigger): with ``auto_push`` off, N is set first (designed, not pushed),
  then the Trigger call designs for the current values, pushes and waits for the
  controller's confirmation.

Per retune it measures

- ``call``: until the call returns;
- ``live``: until the controller announces the new kp, ki, kd on ``/parameter_events``
  (one event: one atomic set);
- ``design``: the design's own time, as the tuner reports it in its result (``seconds``)
  for that generation, measured in the same run;

and prints median and max of each side by side, with ``live - design`` (what the path
around the design costs: check, hand-over to the worker, push, confirmation).
Target (issue 11): live <= 0.3 s median, <= 0.5 s max for both paths.
Run:  scripts/isolated .venv/bin/python bench/bench_retune.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

from rosutil import Probe, start_node, wait_until  # noqa: E402

from aqm_common.interfaces import diagnostic_values  # noqa: E402
from aqm_common.rosenv import ros_environment  # noqa: E402
from summary import record  # noqa: E402

TARGET_MEDIAN, TARGET_MAX = 0.3, 0.5
FLOWS = (47.0, 50.0, 53.0, 50.0)


class Watch:
    """The controller's parameter events and the tuner's results, with receive times."""

    def __init__(self, probe) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.msg import ParameterEvent

        from aqm_common.ros import latched_qos

        self.cond = threading.Condition()
        self.events: list[tuple[float, dict]] = []
        self.designs: dict[int, dict] = {}
        self.generation = 0
        probe.node.create_subscription(ParameterEvent, "/parameter_events", self._on_event, 100)
        probe.node.create_subscription(DiagnosticArray, "/aqm_tuner/result", self._on_result,
                                       latched_qos())

    def _on_event(self, ev) -> None:
        if ev.node != "/aqm_pid_controller":
            return
        vals = {p.name: p.value.double_value for p in ev.changed_parameters}
        if "kp" in vals:
            with self.cond:
                self.events.append((time.perf_counter(), vals))
                self.cond.notify_all()

    def _on_result(self, msg) -> None:
        from aqm_tuner.push import design_from_result

        v = diagnostic_values(msg)
        design = design_from_result(v)
        with self.cond:
            if design is not None:
                self.designs[int(v["generation"])] = design
            self.generation = int(v["generation"])
            self.cond.notify_all()

    def wait(self, predicate, timeout: float = 30.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)


def call(client, request, timeout: float = 30.0):
    """Call a service; the answer as soon as it arrives (no polling)."""
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _f: done.set())
    if not done.wait(timeout):
        raise TimeoutError(f"{client.srv_name} did not answer within {timeout} s")
    return future.result()


def set_request(**values):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    return SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                             for k, v in values.items()])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10, help="retunes per path")
    ap.add_argument("--verbose", action="store_true", help="print every retune")
    args = ap.parse_args()

    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import Trigger

    tmp = Path(tempfile.mkdtemp(prefix="bench_retune."))
    env = ros_environment(int(os.environ.get("ROS_DOMAIN_ID", "57")), str(tmp))
    ctl = start_node("aqm_pid_controller", env, tmp)
    tun = start_node("aqm_tuner", env, tmp, params={"sample_period": 0.01})
    rows: list[tuple[str, float, float, float]] = []
    try:
        with Probe(env, "bench_retune") as probe:
            watch = Watch(probe)
            set_client = probe.node.create_client(SetParameters, "/aqm_tuner/set_parameters")
            retune = probe.node.create_client(Trigger, "/aqm_tuner/retune")
            if not (set_client.wait_for_service(timeout_sec=30) and retune.wait_for_service(timeout_sec=30)):
                print("the tuner's services did not appear within 30 s", file=sys.stderr)
                return 1
            if not wait_until(lambda: watch.events, 30):
                print("the tuner did not push its first design within 30 s", file=sys.stderr)
                return 1

            def measure(path: str, start_call) -> None:
                before = len(watch.events)
                generation = watch.generation + 1
                t0 = time.perf_counter()
                res = start_call()
                t_call = time.perf_counter() - t0
                ok = res.results[0].successful if path.startswith("Set") else res.success
                assert ok, res
                assert watch.wait(lambda: len(watch.events) > before and generation in watch.designs)
                t_live, changed = watch.events[before]
                assert {"kp", "ki", "kd"} <= set(changed), changed
                d = watch.designs[generation]
                rows.append((path, t_call, t_live - t0, d["seconds"]))
                if args.verbose:
                    print(f"  {path:<18} N={d['operating_point']['N']:g} live {1e3 * (t_live - t0):6.0f} ms"
                          f"  design {1e3 * d['seconds']:6.0f} ms  warm start "
                          f"{d['search'].get('warm_start')}", flush=True)

            for i in range(args.repeats):
                n_flows = FLOWS[i % len(FLOWS)]
                measure("SetParameters N", lambda: call(set_client, set_request(N=n_flows)))
            assert call(set_client, set_request(auto_push=False)).results[0].successful
            for i in range(args.repeats):
                n_flows = FLOWS[(i + 1) % len(FLOWS)]
                # the new network is designed but not pushed; the Trigger designs it again and pushes
                generation = watch.generation + 1
                assert call(set_client, set_request(N=n_flows)).results[0].successful
                assert watch.wait(lambda: generation in watch.designs)
                measure("~/retune Trigger", lambda: call(retune, Trigger.Request()))
    finally:
        tun.stop()
        ctl.stop()

    def ms(xs):
        return f"{1e3 * statistics.median(xs):7.0f} {1e3 * max(xs):6.0f}"

    print(f"retune latency [ms], {args.repeats} retunes per path, N in {FLOWS} "
          "(real controller and tuner processes)")
    print(f"{'path':<18} {'call med':>8} {'max':>6}  {'live med':>8} {'max':>6}  "
          f"{'design med':>10} {'max':>6}  {'live-design med':>15} {'max':>6}  target met")
    for name in ("SetParameters N", "~/retune Trigger"):
        r = [x for x in rows if x[0] == name]
        calls, lives, designs = [x[1] for x in r], [x[2] for x in r], [x[3] for x in r]
        around = [x[2] - x[3] for x in r]
        met = statistics.median(lives) <= TARGET_MEDIAN and max(lives) <= TARGET_MAX
        print(f"{name:<18} {ms(calls)}  {ms(lives)}  {ms(designs):>17}  {ms(around):>22}  {met}")
        for what, value, target, ref in (("median", statistics.median(lives), TARGET_MEDIAN,
                                          statistics.median(designs)),
                                         ("max", max(lives), TARGET_MAX, max(designs))):
            record(f"retune by {name}: new gains live, {what}", value, "s", target,
                   reference="the design's own time (tuner's report)", reference_value=ref,
                   note=f"{args.repeats} retunes, N in {FLOWS}, warm start", bench="retune")
    print(f"target: new gains live <= {1e3 * TARGET_MEDIAN:.0f} ms median, <= {1e3 * TARGET_MAX:.0f} ms max "
          "(the design itself is most of it: see the design columns)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
