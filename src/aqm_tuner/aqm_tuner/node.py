"""The ``aqm_tuner`` node: designs PID gains and keeps the controller at the design.

ROS wiring only: the mathematics is :func:`aqm_tuner.design.design`, the push
protocol (generations, superseded designs, confirmation, re-push on drift or
restart) is :class:`aqm_tuner.push.PushBookkeeping`.

- Every request for a design is decided cheaply where it arrives and answered
  at once; the design runs in a worker thread of its own:

  - start-up: the nominal values (refused values or a network without a TCP
    equilibrium end the process with status 2 and the reason);
  - a SetParameters call on any design parameter (``ros2 param set /aqm_tuner
    N 40``): :func:`aqm_tuner.params.check` refuses exactly the invalid values
    and the networks without an equilibrium, with the reason, and nothing
    changes; an accepted set is answered at once and designed in the worker;
  - ``~/retune`` (std_srvs/Trigger): designs for the current values, pushes
    (even with ``auto_push`` off), waits for the controller's confirmation and
    answers with a one-line summary; one call at a time: a call while another
    is in progress answers at once ``success=False``, ``busy: design N in
    progress`` (the service runs in a reentrant group, so it can).

- Every design after the first warm-starts from the newest design made
  (:func:`aqm_tuner.design.design` ``previous``): for a network near the
  current one (N changes by a few flows) the search is one certified local
  descent from the current optimum instead of the search over the whole
  region; the r1 range and the certificate are computed again.  The design
  itself falls back to the full search when the networks are not near or the
  old gains do not stabilise the new network.  This holds for both retune
  paths (``~/retune`` and a SetParameters call).
- A newer request supersedes a running design (its result is discarded).  A
  design that fails anyway is logged and published; the controller keeps its gains.
- Each design is pushed (Kp, Ki, Kd, the feed-forward p0, q_ref = q0 and the
  derivative filter constant the design was made for: the one it chose when
  ``derivative_filter_min``/``_max`` give it a range) with one ``set_parameters_atomically`` call through
  rclpy's :class:`~rclpy.parameter_client.AsyncParameterClient`.
- A watch timer (wall clock, ``watch_period``) finds the controller, compares its
  parameters with the design and re-pushes when they differ (a restarted
  controller comes back with its start-up gains).
- ``~/result`` (diagnostic_msgs/DiagnosticArray, latched) says the newest
  generation, its state (designing/designed/failed), its design as one JSON
  value, whether the controller confirmed it, why it was asked for and for which
  network, and the wrong-network guard's finding (:func:`aqm_tuner.push.result_values`).

- Self-tuning (issue 17, :class:`aqm_tuner.selftune.SelfTuner`): the plant's
  ``<plant_node>/telemetry`` feeds the online estimate (its own callback group; one
  estimator update per sample), published on ``~/network_estimate`` every
  ``network_estimate_period`` of telemetry time (WARN while N, C or Tp is not live).
  Every ``retune.period`` a worker thread of its own runs the wrong-network guard (it
  logs a warning naming both networks and the gains' certificate on the estimated one)
  and, with ``adapt`` on, the retune policy; a retune is a normal design request
  (same certificate, push and result) for the estimated network, the parameters N, C,
  Tp keep what the user told.  With ``hold_plant`` (lockstep) the plant is held at each
  decision's sample (its ``pause_at``) until that decision's push is live.

SIGINT never waits for a design: the worker is a daemon thread whose result is
discarded once the node closes.
"""

from __future__ import annotations

import os

# one BLAS thread unless the user says otherwise, before numpy is imported (`ros2 run`
# starts this module first): a second thread makes a design several times slower and
# spins against the loop's processes (docs/performance.md, as `aqm` sets it)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import contextlib
import queue
import threading
import time
from typing import Any, Mapping

import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

from aqm_common.executor import make_executor
from aqm_common.interfaces import (NETWORK_ESTIMATE_TOPIC, PLANT_TELEMETRY_TOPIC, RETUNE_SERVICE,
                                   TUNER_NODE, TUNING_RESULT_TOPIC)
from aqm_common.jsonutil import dumps
from aqm_common.ros import (DiagnosticPublisher, NodeParameters, latched_qos, loop_qos,
                            quiet_on_shutdown, read_diagnostic_array, run_node)
from aqm_common.timeutil import ns_to_sec

from . import params as tuner_params
from .adapt import ADAPT_PARAMS, check_adapt_values
from .params import DESIGN_KEYS, TUNER_PARAMS, controller_values, design_inputs
from .push import (DESIGNED, FAILED, NETWORK_KEYS, DesignJob, Push, PushBookkeeping, adopted_network,
                   busy_message, design_network, result_values)
from .report import design_summary, design_table
from .selftune import SelfTuner, told_network

#: the self-tuning parameters (a change reconfigures the estimate, the policy, the guard)
ADAPT_KEYS = frozenset(s.name for s in ADAPT_PARAMS)

#: requests the retune service's queue holds (rclpy's default service QoS: 10)
RETUNE_QUEUE_DEPTH = 1000


def service_qos() -> QoSProfile:
    """The retune service's QoS: rclpy's service default (reliable, volatile) with a deep queue."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RETUNE_QUEUE_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


#: diagnostic levels of the result message
_OK, _WARN, _ERROR = 0, 1, 2


class TunerNode(Node):
    def __init__(self, **kwargs) -> None:
        # kwargs: rclpy's Node options (context, cli_args, ...), for a composed stack
        super().__init__(TUNER_NODE, **kwargs)
        self._closing = False
        self._running = False                   # past the start-up checks
        self._publish_lock = threading.Lock()   # one result message at a time, always the newest state
        self._controller_seen = False
        self._missing_logged = False
        self._reading_network = False   # the controller's design_network is being read
        self._reading_since = 0.0
        self._adopting = False          # the parameter change adopts the controller's network
        self._started = time.monotonic()
        self.book = PushBookkeeping(startup_check=True)
        #: the newest design accepted (``DesignResult.to_dict()``; superseded and failed
        #: designs are not): the next design's warm start
        self._previous: dict | None = None
        #: the wrong-network guard's newest finding (``GuardFinding.to_dict()``; None: agree)
        self._guard: dict | None = None

        # reentrant: a call while another waits for its design is answered at once (busy)
        self._service_group = ReentrantCallbackGroup()
        self._io_group = ReentrantCallbackGroup()
        self.params = NodeParameters(self, TUNER_PARAMS, check=self._check, apply=self._apply)
        self.book.auto_push = self.params["auto_push"]
        self._running = True

        self._controller = AsyncParameterClient(self, self._controller_name(),
                                                callback_group=self._io_group)
        self._result_pub = DiagnosticPublisher(self, TUNING_RESULT_TOPIC, self.get_fully_qualified_name(),
                                               qos=latched_qos())
        self._start_self_tuning()
        # the default service QoS keeps the last 10 requests: a burst of 50 concurrent calls lost
        # 40 of them before any callback ran (issue 18, defect 5); a deep queue keeps every
        # call, and each is answered (busy at once while another call's design runs)
        self.create_service(Trigger, RETUNE_SERVICE, self._on_retune, callback_group=self._service_group,
                            qos_profile=service_qos())
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._watch = self.create_timer(self.params["watch_period"], quiet_on_shutdown(self, self._on_watch),
                                        callback_group=self._io_group, clock=wall)

        self._request(self.params.values, "start-up")
        self._worker = threading.Thread(target=self._design_loop, name="aqm_tuner-design", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"pushing to {self._controller_name()} (auto_push={self.params['auto_push']}); retune with "
            f"`ros2 param set {self.get_fully_qualified_name()} N <flows>` or "
            f"`ros2 service call {self.get_fully_qualified_name()}/retune std_srvs/srv/Trigger`")

    def _controller_name(self) -> str:
        return self._node_name(self.params["controller_node"])

    def _node_name(self, name: str) -> str:
        """A node's fully qualified name (relative names resolve in the tuner's namespace)."""
        if name.startswith("/"):
            return name
        ns = self.get_namespace().rstrip("/")
        return f"{ns}/{name}"

    # -------------------------------------------------------- self-tuning
    def _start_self_tuning(self) -> None:
        """The online estimate from the plant's telemetry, ``~/network_estimate``, and the
        worker that runs the guard and the retune policy (the module docstring)."""
        v = self.params.values
        self._st_lock = threading.Lock()        # the SelfTuner (estimate, schedule, policy, guard)
        self.selftune = SelfTuner(v)
        self._plant = self._node_name(v["plant_node"])
        self._estimate_pub = DiagnosticPublisher(self, NETWORK_ESTIMATE_TOPIC, self.get_fully_qualified_name())
        self._next_estimate_ns = 0
        self._last_stamp: int | None = None
        self._sample_ns = 0                     # the telemetry's period, from its stamps
        self._missed_logged = False
        self._decisions: queue.Queue = queue.Queue(maxsize=1)
        self._plant_client = (AsyncParameterClient(self, self._plant, callback_group=self._io_group)
                              if v["hold_plant"] else None)
        topic = f"{self._plant}/{PLANT_TELEMETRY_TOPIC[2:]}"
        # raw: the key/values read from the CDR bytes (aqm_common.cdr), not a message object
        # of 40 KeyValues built at every sample (docs/performance.md)
        self._telemetry_sub = self.create_subscription(
            DiagnosticArray, topic, quiet_on_shutdown(self, self._on_telemetry), loop_qos(),
            callback_group=MutuallyExclusiveCallbackGroup(), raw=True)
        self._adapt_worker = threading.Thread(target=self._adapt_loop, name="aqm_tuner-adapt", daemon=True)
        self._adapt_worker.start()

    def _on_telemetry(self, data: bytes) -> None:
        """One plant sample (its serialised DiagnosticArray): the estimate,
        ``~/network_estimate`` when due, a decision when due."""
        stamp, values = read_diagnostic_array(data)
        if self._last_stamp is None and values.get("samples", 1.0) > 1.0 and not self._missed_logged:
            self._missed_logged = True
            self.get_logger().warning(
                f"the first telemetry sample received is the plant's sample {values['samples']:.0f} "
                f"(t = {ns_to_sec(stamp):g} s): the estimate starts there")
        with self._st_lock:
            est = self.selftune.observe(values)
            if self._last_stamp is not None and stamp > self._last_stamp:
                self._sample_ns = stamp - self._last_stamp
            self._last_stamp = stamp
            # the decision due before the next sample (the plant holds that one, with hold_plant)
            due = self._sample_ns > 0 and self.selftune.due(stamp + self._sample_ns)
        if stamp >= self._next_estimate_ns:
            period = self.params["network_estimate_period"]
            self._next_estimate_ns = stamp + int(round(period * 1e9))
            not_live = est.not_live()
            self._estimate_pub.publish(stamp, est.values(), est.summary(), _WARN if not_live else _OK)
        if due:
            try:
                self._decisions.get_nowait()          # only the newest decision is made
            except queue.Empty:
                pass
            self._decisions.put_nowait(stamp + self._sample_ns)

    def _adapt_loop(self) -> None:
        """The guard and the retune policy, one decision at a time (a certificate costs tens of ms)."""
        while True:
            t_ns = self._decisions.get()
            if t_ns is None or self._closing:
                return
            try:
                self._decide(t_ns)
            except Exception as exc:  # noqa: BLE001 - the worker must survive any failure
                if self._closing or not self.context.ok():
                    return
                self.get_logger().error(f"self-tuning decision at t = {ns_to_sec(t_ns):g} s failed: "
                                        f"{type(exc).__name__}: {exc}")
                self._release_plant()

    def _decide(self, t_ns: int) -> None:
        values = dict(self.params.values)
        with self._st_lock:
            d = self.selftune.decide(told_network(values), values["q0"], t_ns)
        if d.finding is not None:
            if d.finding.new:
                self.get_logger().warning(f"wrong network? {d.finding.message()}")
            self._guard = d.finding.to_dict()
            self._publish()
        elif self._guard is not None and d.estimate is not None and d.estimate.live:
            self.get_logger().info(f"the estimated network agrees again with the told one "
                                   f"({d.estimate.network})")
            self._guard = None
            self._publish()
        if d.retunes:
            self.get_logger().info(d.why())
            job = self._request(d.request_values(values), d.why())
            outcome = self.book.wait_settled(job.generation, self.params["push_timeout"])
            if not outcome.success:
                with self._st_lock:
                    self.selftune.failed()
                self.get_logger().error(f"adaptive retune (generation {job.generation}) did not go "
                                        f"live: {outcome.reason}; the controller keeps its gains")
        self._release_plant()

    def _release_plant(self) -> None:
        """With ``hold_plant``: let the plant go on, and hold it again at the next decision."""
        if self._plant_client is None or self._closing:
            return
        with self._st_lock:
            at = self.selftune.next_time
        self._plant_client.set_parameters(
            [Parameter("paused", value=False), Parameter("pause_at", value=float(at))],
            callback=quiet_on_shutdown(self, self._on_released))

    def _on_released(self, future) -> None:
        try:
            results = future.result().results
        except Exception as exc:  # the plant went away mid-call
            self.get_logger().error(f"could not release the plant {self._plant}: {exc}")
            return
        bad = [r.reason for r in results if not r.successful]
        if bad:
            self.get_logger().error(f"could not release the plant {self._plant}: {'; '.join(bad)}")

    # ------------------------------------------------------------ requests
    def _check(self, candidate: Mapping[str, Any], changed: Mapping[str, Any]) -> str | None:
        """Parameter veto, cheap: invalid loops and networks without equilibrium (no design),
        self-tuning values that do not fit together or the telemetry's period."""
        if not any(k in DESIGN_KEYS for k in changed):
            if any(k in ADAPT_KEYS for k in changed):
                reason = check_adapt_values(candidate, float(candidate["sample_period"]))
                if reason and self._running and not self._closing:
                    self.get_logger().warning(f"refused: {reason}")
                return reason
            return None
        reason = tuner_params.check(candidate, changed)
        if reason and self._running and not self._closing:
            what = ", ".join(f"{k} = {candidate[k]!r}" for k in DESIGN_KEYS if k in changed)
            self.get_logger().warning(f"retune refused ({what}): {reason}")
        return reason

    def _apply(self, changed: Mapping[str, Any]) -> None:
        if self._running and any(k in ADAPT_KEYS for k in changed):
            with self._st_lock:
                self.selftune.reconfigure(self.params.values)
            if "adapt" in changed:
                self.get_logger().info("self-tuning " + ("on: retunes from the network estimate"
                                                         if changed["adapt"] else "off"))
        if "auto_push" in changed:
            self.book.auto_push = changed["auto_push"]
        if "watch_period" in changed:
            self._watch.timer_period_ns = int(changed["watch_period"] * 1e9)
            self._watch.reset()
        if any(k in DESIGN_KEYS for k in changed):
            what = "adopted from the controller" if self._adopting else "parameter change"
            self._request(self.params.values, what + " " + ", ".join(
                f"{k}={v!r}" for k, v in changed.items()))

    def _request(self, values: Mapping[str, Any], why: str, force_push: bool = False) -> DesignJob:
        running = self.book.running
        job = self.book.request(values, why, force_push)
        self._accepted(job, running)
        return job

    def _accepted(self, job: DesignJob, running: DesignJob | None) -> None:
        if running is not None:
            self.get_logger().info(f"generation {job.generation} ({job.why}) supersedes the running "
                                   f"design of generation {running.generation}")
        self._publish()

    # -------------------------------------------------------------- worker
    def _design_loop(self) -> None:
        """The design worker: the newest request, one at a time, until the node closes."""
        from .design import design

        while True:
            job = self.book.take_job()
            if job is None:
                return
            try:
                result = design(**design_inputs(job.values), previous=self._previous).to_dict()
                target = {**controller_values(result, job.values),
                          "design_network": design_network(job.values)}
            except Exception as exc:  # noqa: BLE001 - any failure is reported, none kills the worker
                reason = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
                if self._closing:
                    return
                if self.book.design_failed(job, reason):
                    self.get_logger().error(
                        f"design of generation {job.generation} ({job.why}) failed: {reason}; "
                        "the controller keeps its gains")
                    self._publish()
                continue
            if self._closing:
                return
            if not self.book.designed(job, result, target):
                self.get_logger().info(f"design of generation {job.generation} ({job.why}) "
                                       "superseded: discarded")
                continue
            self._previous = result
            with self._st_lock:
                self.selftune.designed(result, job.values)
            try:
                self._try_push()
                self._publish()
                self.get_logger().info(f"design ({job.why}):\n{design_table(result)}")
            except Exception:
                if self._closing or not self.context.ok():
                    return
                raise

    # ---------------------------------------------------------------- push
    def _try_push(self) -> bool:
        """Send the push the bookkeeping wants now, if the controller is there."""
        push = self.book.start_push(self._controller.services_are_ready())
        if push is None:
            return False
        self._controller.set_parameters_atomically(
            [Parameter(k, value=v) for k, v in push.target.items()],
            callback=quiet_on_shutdown(self, lambda f: self._on_pushed(f, push)))
        return True

    def _on_pushed(self, future, push: Push) -> None:
        ok, reason = False, "no answer"
        try:
            res = future.result()
            ok, reason = bool(res.result.successful), res.result.reason
        except Exception as exc:  # the controller went away mid-call
            reason = f"{type(exc).__name__}: {exc}"
        again = self.book.push_done(push, ok, reason)
        gains = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v!r}"
                          for k, v in push.target.items())
        if ok:
            self.get_logger().info(f"pushed generation {push.generation} to "
                                   f"{self._controller_name()}: {gains}")
        else:
            self.get_logger().error(f"push to {self._controller_name()} failed ({reason}); "
                                    "the controller keeps its gains")
        self._publish()
        if again:
            self._try_push()

    def _on_watch(self) -> None:
        """Find the controller; push what is wanted; re-push when its parameters differ."""
        if not self._controller.services_are_ready():
            if self._controller_seen:
                self.get_logger().warning(f"controller {self._controller_name()} disappeared; "
                                          "waiting for it to come back")
                self._controller_seen = False
            elif (not self._missing_logged
                  and time.monotonic() - self._started > self.params["wait_for_controller"]):
                self.get_logger().error(
                    f"controller {self._controller_name()} not found after "
                    f"{self.params['wait_for_controller']:.0f} s; still waiting")
                self._missing_logged = True
            return
        if not self._controller_seen:
            self._controller_seen = True
            self.get_logger().info(f"controller {self._controller_name()} is available")
        if self.book.startup_check_pending:
            # one read at a time; a read without an answer (the controller went away) is
            # given up after push_timeout and made again
            if (not self._reading_network
                    or time.monotonic() - self._reading_since > self.params["push_timeout"]):
                self._reading_network = True
                self._reading_since = time.monotonic()
                self._controller.get_parameters(
                    ["design_network"], callback=quiet_on_shutdown(self, self._on_design_network))
            return
        expired = self.book.expire_push(self.params["push_timeout"])
        if expired is not None:
            self.get_logger().error(f"push of generation {expired.generation} to "
                                    f"{self._controller_name()} got no answer; pushing again")
            self._publish()
        if self._try_push():
            return
        token = self.book.read_token()
        if token is not None:
            self._controller.get_parameters(
                token[1], callback=quiet_on_shutdown(self, lambda f: self._on_controller_params(f, token)))

    def _on_design_network(self, future) -> None:
        """Before the first push: adopt the network the controller's gains were designed for
        when it is not the tuner's own (a retune at run time, before this tuner started)."""
        self._reading_network = False
        try:
            value = parameter_value_to_python(future.result().values[0])
        except Exception:  # the controller went away mid-call: the next watch reads again
            return
        own = self.params.values
        adopt = adopted_network(value, own)
        if adopt is None:
            self.book.startup_checked(adopt=False)
            self._try_push()
            return
        theirs = ", ".join(f"{k}={v!r}" for k, v in adopt.items())
        mine = ", ".join(f"{k}={own[k]!r}" for k in NETWORK_KEYS)
        self.get_logger().warning(
            f"the controller's gains were designed for {theirs} (a retune at run time), not for "
            f"this tuner's start-up values {mine}: adopting that network instead of overwriting "
            f"its gains (set N, C, Tp, q0 to override)")
        self.book.startup_checked(adopt=True)
        self._adopting = True
        try:
            result = self.set_parameters_atomically([Parameter(k, value=v) for k, v in adopt.items()])
        finally:
            self._adopting = False
        if not result.successful:
            reason = result.reason
            self.get_logger().error(f"cannot adopt the controller's network ({reason}): pushing "
                                    f"the design for {mine}")
            self.book.cancel_adoption()
            self._try_push()

    def _on_controller_params(self, future, token) -> None:
        try:
            values = dict(zip(token[1], (parameter_value_to_python(v) for v in future.result().values)))
        except Exception:  # the controller went away mid-call
            return
        differ = self.book.observed(token, values)
        if differ:
            self.get_logger().info(
                "controller parameters differ from the design (" +
                ", ".join(f"{k}={v!r}" for k, v in differ.items()) + "): pushing")
            self._try_push()

    # -------------------------------------------------------------- result
    def _publish(self) -> None:
        """Publish the bookkeeping's status (taken under the lock: the last message is the newest)."""
        if self._closing:
            return
        with self._publish_lock:
            status = self.book.status()
            if status.state == DESIGNED:
                level = _OK if not status.push_error else _WARN
                text = design_summary(status.design)
                if status.push_error:
                    text += f"; push failed: {status.push_error}"
            elif status.state == FAILED:
                level, text = _ERROR, f"design failed: {status.design_error}; the controller keeps its gains"
            else:
                level, text = _OK, f"designing generation {status.generation} ({status.why})"
            values = {**result_values(status), "guard": dumps(self._guard)}
            self._result_pub.publish(self.get_clock().now().nanoseconds, values, text, level)

    # ------------------------------------------------------------- service
    def _on_retune(self, request, response):
        running = self.book.running
        job, generation = self.book.begin_retune(self.params.values)
        if job is None:
            response.success, response.message = False, busy_message(generation)
            return response
        self._accepted(job, running)
        try:
            outcome = self.book.wait_settled(job.generation, self.params["push_timeout"])
        finally:
            self.book.end_retune(job.generation)
        summary = design_summary(outcome.design) if outcome.design is not None else ""
        response.success = outcome.success
        if outcome.success:
            response.message = summary
        else:
            response.message = f"{summary}; NOT pushed: {outcome.reason}" if summary else \
                f"retune failed: {outcome.reason}"
        return response

    def close(self) -> None:
        """Before the node is destroyed: stop the worker and answer waiting retune calls.

        A design that is running is abandoned (the worker is a daemon thread).
        """
        self._closing = True
        while True:                                 # stop the self-tuning worker
            try:
                self._decisions.put_nowait(None)
                break
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._decisions.get_nowait()
        running = self.book.running
        if running is not None:
            # not the node's logger: its /rosout publisher is gone with the context
            rclpy.logging.get_logger(f"{self.get_logger().name}.shutdown").info(f"stopping: the running design of generation {running.generation} "
                                   f"({running.why}) is abandoned")
        self.book.close()


def main(args=None) -> int:
    # LoopExecutor, its reentrant callbacks (~/retune waits for its push) in a pool of 4
    # (rclpy's MultiThreadedExecutor(4) with AQM_EXECUTOR=rclpy)
    return run_node(TunerNode, args, executor_factory=lambda: make_executor(reentrant=True))


if __name__ == "__main__":
    raise SystemExit(main())
