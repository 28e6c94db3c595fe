"""Run the three nodes as processes, record every topic, apply mid-run events.

This is the engine of ``aqm run`` (no launch files: each node is started
through its entry point with ``--ros-args --params-file <config>``).  The
sequence is what makes a lockstep run reproducible:

1. an in-process rclpy node starts the MCAP recorder (the loop topics are
   subscribed before any node publishes, so nothing is missed);
2. the controller, the tuner and the plant (paused) start at once, so that their
   start-ups (imports, rclpy, discovery) overlap with the tuner's first design; the
   run waits until the tuner's latched result says its design has been pushed to
   the controller;
3. once the recorder is connected to the plant's topics, the plant is released
   (``paused`` = false); in lockstep it waits for the controller, then runs
   sample by sample; when its ``duration`` is reached it exits with status 0;
4. the other nodes are stopped with SIGINT (as Ctrl-C would), the recording is
   closed.

Mid-run events (:class:`Event`) run when the plant's simulated time reaches
their time: :func:`retune_event` sets N, C, Tp on the tuner through its standard
SetParameters service (a retune); :func:`restart_event` kills a node and starts
it again (what a crash and a supervisor restart look like to the others).

In lockstep a retune is applied at an exact simulated time: the plant pauses
itself at the first sample at or after T (its ``pause_at`` parameter), the
retune runs and its new gains reach the controller, and the plant resumes, so
the new gains act from sample T on and the run is reproducible.  (Against the
wall clock the same retune would take about half a second of simulated time,
in lockstep it would take whatever the loop ran meanwhile.)  A restart does not
pause: the point is to see the plant go on without its controller.

A self-tuning run in lockstep (``hold``: the tuner's ``retune.period``) hands the plant's
``pause_at`` to the tuner instead (issue 17): the tuner starts with ``hold_plant`` and the
plant with ``pause_at`` = its first decision time; at each decision the tuner holds the
plant until the decision's retune is live and sets the next ``pause_at``.  The plant is
released only once the tuner subscribes its telemetry, so that the estimate sees every
sample, as the in-process loop's does.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from aqm_common.interfaces import (CONTROLLER_NODE, CONTROLLER_STATE_TOPIC, MARK_TOPIC, PLANT_NODE,
                                   PLANT_TELEMETRY_TOPIC, QUEUE_TOPIC, TUNER_NODE, TUNING_RESULT_TOPIC,
                                   clock_topic, diagnostic_values, resolve_topic)

from .processes import NodeProcess, start_node

#: [s] after the recorder is matched with every loop publisher, before the plant is
#: released: DDS endpoint discovery matches the two sides of a topic independently
#: (the controller's first states were lost once in a fresh-clone test run without it)
WRITER_MATCH_GRACE = 0.3


class RunFailed(RuntimeError):
    """A node failed (the message names it and quotes the end of its log)."""


@dataclass
class Event:
    """At simulated time ``at`` [s], ``action(run)`` is called; it returns the outcome text."""

    at: float
    label: str
    action: Callable[["StackRun"], str]
    values: dict[str, float] = field(default_factory=dict)
    #: lockstep: hold the plant at ``at`` while the action and its push complete
    pause: bool = False
    outcome: str = ""
    applied_at: float = math.nan


def retune_event(at: float, values: Mapping[str, float]) -> Event:
    """Set ``values`` (N, C, Tp, ...) on the tuner at ``at``: it designs anew and pushes."""
    values = {k: float(v) for k, v in values.items()}
    label = "retune " + ", ".join(f"{k} = {v:g}" for k, v in values.items())
    return Event(at, label, lambda run: run.retune(values), values, pause=True)


def restart_event(at: float, node: str = "aqm_pid_controller", down: float = 1.0,
                  **params: Any) -> Event:
    """Kill ``node`` (SIGKILL) at ``at``, leave it down for ``down`` wall seconds, start it again
    (with ``params`` on top of the run's: a restarted plant starts its simulated time at 0 again,
    so give it the ``duration`` it has left to run)."""
    def action(run: "StackRun") -> str:
        run.procs[node].kill()
        time.sleep(down)
        run.start_process(node, **params)
        return f"killed, restarted after {down:g} s (pid {run.procs[node].pid})"
    return Event(at, f"restart {node}", action)


@dataclass
class RunOutcome:
    mcap: Path
    logs: dict[str, Path]
    returncodes: dict[str, int | None]
    events: list[Event]
    wall_seconds: float
    counts: dict[str, int] = field(default_factory=dict)


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line for line in text[-lines:])


class StackRun:
    """One run of the stack; use :meth:`run` (or the steps) from the main thread."""

    def __init__(self, config_path: Path, out_dir: Path, env: Mapping[str, str], *,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None,
                 events: list[Event] | None = None, duration: float, sample_period: float = 0.01,
                 lockstep: bool = True, namespace: str = "",
                 prefixes: Mapping[str, Sequence[str]] | None = None,
                 startup_timeout: float = 60.0, stall_timeout: float = 30.0,
                 log: Callable[[str], None] = print, progress_period: float = 2.0,
                 hold: float | None = None) -> None:
        self.config_path = Path(config_path)
        self.out_dir = Path(out_dir)
        self.env = dict(env)
        self.overrides = {k: dict(v) for k, v in (overrides or {}).items()}
        self.events = sorted(events or [], key=lambda e: e.at)
        self.duration = duration
        self.sample_period = sample_period
        self.lockstep = lockstep
        #: the loop's namespace ("" or "/router1"): every node gets ``-r __ns:=<ns>`` and
        #: ``-r /clock:=clock``, so loops in different namespaces share nothing
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""
        #: per node, a command the node is started under (e.g. ``ip netns exec host2``)
        self.prefixes = {k: list(v) for k, v in (prefixes or {}).items()}
        self.startup_timeout = startup_timeout
        self.stall_timeout = stall_timeout
        self.log = log
        self.progress_period = progress_period
        #: lockstep self-tuning: the tuner holds the plant at its decisions, every ``hold`` s
        self.hold = hold if (hold and lockstep) else None
        if self.hold is not None and any(e.pause for e in self.events):
            raise ValueError("a self-tuning lockstep run (hold) cannot also pause for events: the "
                             "tuner holds the plant")
        self.procs: dict[str, NodeProcess] = {}
        self.mcap = self.out_dir / "run.mcap"
        self._t_sim = 0.0
        self._last_progress_wall = 0.0
        self._tuner_pushed = threading.Event()
        self._generation = (0.0, 0.0)   # the tuner's latest (generation, pushed)
        self._latest_q = math.nan
        self._latest_p = math.nan
        self._started = time.monotonic()

    # ----------------------------------------------------------- ROS side
    def _fq(self, node: str) -> str:
        """The fully qualified name of ``node`` in this run's namespace."""
        return f"{self.namespace}/{node}"

    def _start_ros(self) -> None:
        from aqm_common.ros import latched_qos, loop_qos
        from aqm_common.rosclient import BackgroundNode
        from .recorder import McapRecorder

        # no rclpy signal handlers: Ctrl-C must reach our main thread as KeyboardInterrupt
        self.ros = BackgroundNode("aqm_run", int(self.env["ROS_DOMAIN_ID"]), namespace=self.namespace,
                                  signal_handlers=False, thread_name="aqm-run-spin")
        point, diag = "geometry_msgs/msg/PointStamped", "diagnostic_msgs/msg/DiagnosticArray"
        ns = self.namespace
        self._telemetry_topic = resolve_topic(PLANT_TELEMETRY_TOPIC, PLANT_NODE, ns)
        result_topic = resolve_topic(TUNING_RESULT_TOPIC, TUNER_NODE, ns)
        loop = {
            resolve_topic(QUEUE_TOPIC, PLANT_NODE, ns): (point, loop_qos()),
            resolve_topic(MARK_TOPIC, CONTROLLER_NODE, ns): (point, loop_qos()),
            self._telemetry_topic: (diag, loop_qos()),
            resolve_topic(CONTROLLER_STATE_TOPIC, CONTROLLER_NODE, ns): (diag, loop_qos()),
            # the plant offers its clock reliable, like the loop topics: recorded without loss
            clock_topic(ns): ("rosgraph_msgs/msg/Clock", loop_qos()),
        }
        self._loop_topics = list(loop)
        self._sample_topic, self._answer_topic = self._loop_topics[:2]
        # in a namespace the recording holds that loop's topics only (another loop on the
        # same domain is not this run's)
        self.recorder = McapRecorder(self.ros.context, self.mcap, namespace=ns,
                                     known={**loop, result_topic: (diag, latched_qos())})
        from diagnostic_msgs.msg import DiagnosticArray

        self._diagnostic_type = DiagnosticArray
        self.ros.node.create_subscription(DiagnosticArray, result_topic, self._on_result, latched_qos())

    def _on_result(self, msg) -> None:
        v = diagnostic_values(msg)
        self._generation = (v.get("generation", 0.0), v.get("pushed", 0.0))
        if v.get("pushed") == 1.0:
            self._tuner_pushed.set()

    def _poll_telemetry(self) -> None:
        """The plant's latest telemetry, as the recorder last saw it (simulated time, q, p)."""
        msg = self.recorder.latest(self._telemetry_topic, self._diagnostic_type)
        if msg is None:
            return
        v = diagnostic_values(msg)
        self._t_sim = float(v.get("t", self._t_sim))
        self._latest_q = float(v.get("q", math.nan))
        self._latest_p = float(v.get("p", math.nan))

    def retune(self, values: Mapping[str, float], timeout: float = 15.0) -> str:
        """Set N, C, Tp ... on the tuner; when accepted, wait until the new design is pushed.

        Returns ``accepted`` or ``refused: <reason>`` (or why the push did not land).
        """
        before = self._generation[0]
        outcome = self.set_parameters(TUNER_NODE, {k: float(v) for k, v in values.items()}, timeout)
        if outcome != "accepted":
            return outcome
        deadline = time.monotonic() + timeout
        while not (self._generation[0] > before and self._generation[1] == 1.0):
            if time.monotonic() > deadline:
                return f"accepted, but the new design was not pushed within {timeout:.0f} s"
            time.sleep(0.01)
        return outcome

    def set_parameters(self, node: str, values: Mapping[str, Any], timeout: float = 15.0) -> str:
        """Set parameters on ``node`` atomically; ``accepted`` or ``refused: <reason>``."""
        try:
            res = self.ros.set_parameters(self._fq(node), values, atomically=True, timeout=timeout)[0]
        except TimeoutError:
            return f"{node}'s parameter service did not answer within {timeout:.0f} s"
        return "accepted" if res.successful else f"refused: {res.reason}"

    # ------------------------------------------------------------ processes
    def start_process(self, node: str, **extra: Any) -> None:
        """Start ``node`` through its entry point (named like the node) with the config file."""
        logs = self.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        params = {**self.overrides.get(node, {}), **extra}
        remaps = {"__ns": self.namespace, "/clock": "clock"} if self.namespace else None
        self.procs[node] = start_node(node, self.env, logs, params=params,
                                      params_files=[str(self.config_path)], name=node,
                                      remaps=remaps, prefix=self.prefixes.get(node, ()))
        self.log(f"started {node} (pid {self.procs[node].pid})")

    def _check_alive(self, allow_exit: tuple[str, ...] = ()) -> None:
        for name, proc in self.procs.items():
            rc = proc.proc.poll()
            if rc is not None and not (name in allow_exit and rc == 0):
                raise RunFailed(f"{name} exited with status {rc} before the run ended; "
                                f"end of {proc.log_path}:\n{_tail(proc.log_path)}")

    def _progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (now - self._last_progress_wall < self.progress_period
                          or math.isnan(self._latest_q)):
            return
        self._last_progress_wall = now
        frac = min(1.0, self._t_sim / self.duration) if self.duration > 0 else 0.0
        bar = "#" * int(24 * frac)
        self.log(f"  [{bar:<24}] t = {self._t_sim:7.2f} / {self.duration:g} s   "
                 f"q = {self._latest_q:7.2f} packets   p = {self._latest_p:.4f}   "
                 f"wall {now - self._started:5.1f} s")

    def run(self) -> RunOutcome:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main else None
        try:
            self._start_ros()
            self.start_process(CONTROLLER_NODE)
            self.start_process(TUNER_NODE, **({"hold_plant": True} if self.hold else {}))
            # paused: it publishes nothing until released, so it can start with the others
            self.start_process(PLANT_NODE, paused=True,
                               pause_at=self.hold if self.hold else self._next_pause_at(self.events))
            self.log("waiting for the tuner's first design to reach the controller ...")
            deadline = time.monotonic() + self.startup_timeout
            while not self._tuner_pushed.wait(0.1):
                self._check_alive()
                if time.monotonic() > deadline:
                    raise RunFailed(f"the tuner did not push a design within {self.startup_timeout:.0f} s; "
                                    f"end of its log:\n{_tail(self.procs[TUNER_NODE].log_path)}")
            self.log("design pushed; releasing the plant")
            self._release_plant()
            self._loop()
            return self._finish()
        finally:
            if main:
                signal.signal(signal.SIGTERM, previous)
            self.stop()

    def _release_plant(self) -> None:
        """Unpause the plant once the recorder is matched with every loop publisher.

        DDS discovery between two processes can take seconds on a loaded machine;
        a lockstep loop runs a thousand samples a second, so without this wait the
        recording could miss the start of the run.
        """
        deadline = time.monotonic() + self.startup_timeout
        # a holding tuner must see the telemetry from sample 0 on (its subscription and the
        # recorder's: two subscribers)
        tuner_ready = (lambda: self.ros.node.count_subscribers(self._telemetry_topic) >= 2) if self.hold \
            else (lambda: True)
        while not (all(self.recorder.publisher_count(t) >= 1 for t in self._loop_topics) and tuner_ready()):
            self._check_alive()
            if time.monotonic() > deadline:
                missing = [t for t in self._loop_topics if self.recorder.publisher_count(t) < 1]
                raise RunFailed(f"the recorder did not connect to {', '.join(missing)} within "
                                f"{self.startup_timeout:.0f} s")
            time.sleep(0.02)
        # the recorder sees a publisher (reader-side match) before that publisher's writer
        # has matched the recorder's reader; what it sends until then is not delivered to
        # the recorder (volatile QoS), so the writers get a moment to catch up
        time.sleep(WRITER_MATCH_GRACE)
        outcome = self.set_parameters(PLANT_NODE, {"paused": False})
        if outcome != "accepted":
            raise RunFailed(f"could not start the plant: {outcome}")

    def _next_pause_at(self, pending: list[Event]) -> float:
        """The plant's ``pause_at`` for the next pausing event (0: none)."""
        nxt = next((e for e in pending if e.pause), None)
        return nxt.at if (self.lockstep and nxt is not None) else 0.0

    def _plant_paused(self) -> bool:
        try:
            return bool(self.ros.get_parameters(self._fq(PLANT_NODE), ["paused"], timeout=5.0)["paused"])
        except TimeoutError:
            return False

    def _due(self, ev: Event) -> bool:
        if ev.pause and self.lockstep:
            # the plant pauses itself at the first sample >= ev.at; its last published
            # sample is then the one just before
            return self._t_sim >= ev.at - 1.5 * self.sample_period and self._plant_paused()
        return self._t_sim >= ev.at

    def _apply(self, ev: Event, pending: list[Event]) -> None:
        if ev.pause and self.lockstep:
            ev.applied_at = math.ceil(ev.at / self.sample_period - 1e-9) * self.sample_period
        else:
            ev.applied_at = self._t_sim
        ev.outcome = ev.action(self)
        self.log(f"  event at t = {ev.applied_at:.2f} s: {ev.label} -> {ev.outcome}")
        if ev.pause and self.lockstep:
            resumed = self.set_parameters(PLANT_NODE, {"paused": False,
                                                       "pause_at": self._next_pause_at(pending)})
            if resumed != "accepted":
                raise RunFailed(f"could not resume the plant after {ev.label}: {resumed}")

    def _loop(self) -> None:
        pending = list(self.events)
        last_t, last_change = self._t_sim, time.monotonic()
        # the plant's process is looked up each time: an event may restart it
        while self.procs[PLANT_NODE].proc.poll() is None:
            time.sleep(0.05)
            self._poll_telemetry()
            self._check_alive(allow_exit=(PLANT_NODE,))
            while pending and self._due(pending[0]):
                self._apply(pending.pop(0), pending)
                last_change = time.monotonic()
            if self._t_sim != last_t:
                last_t, last_change = self._t_sim, time.monotonic()
            elif time.monotonic() - last_change > self.stall_timeout:
                raise RunFailed(f"simulated time stuck at {self._t_sim:.2f} s for {self.stall_timeout:.0f} s; "
                                f"end of the plant's log:\n{_tail(plant.log_path)}")
            self._progress()
        self._poll_telemetry()
        self._progress(force=True)
        plant = self.procs[PLANT_NODE]
        rc = plant.proc.returncode
        if rc != 0:
            raise RunFailed(f"{PLANT_NODE} exited with status {rc}; end of its log:\n{_tail(plant.log_path)}")

    def _await_last_answers(self, timeout: float = 10.0, quiet: float = 1.0) -> None:
        """Before the controller is stopped: let the recorder take the answers still on their
        way (under load they reach the plant before the recorder, and a stopped writer's
        unacknowledged messages are lost). Until every recorded sample has an answer, or no
        answer has come for ``quiet`` s (a real-time run may leave samples unanswered), at
        most ``timeout`` s."""
        counts = self.recorder.counts
        deadline = time.monotonic() + timeout
        seen, last_new = counts.get(self._answer_topic, 0), time.monotonic()
        while counts.get(self._answer_topic, 0) < counts.get(self._sample_topic, 0):
            now = time.monotonic()
            if now > deadline or now - last_new > quiet:
                break
            time.sleep(0.02)
            if counts.get(self._answer_topic, 0) != seen:
                seen, last_new = counts.get(self._answer_topic, 0), time.monotonic()

    def _finish(self) -> RunOutcome:
        self._await_last_answers()
        codes = self.stop()
        failed = {n: rc for n, rc in codes.items() if rc not in (0, None)}
        if failed:
            raise RunFailed("nodes did not shut down cleanly: " +
                            ", ".join(f"{n} (status {rc})" for n, rc in failed.items()))
        return RunOutcome(self.mcap, {n: p.log_path for n, p in self.procs.items()}, codes, self.events,
                          time.monotonic() - self._started, dict(self.recorder.counts))

    def stop(self) -> dict[str, int | None]:
        """Stop every process this run started (SIGINT, then SIGKILL) and close the recording."""
        codes = {}
        for name in (PLANT_NODE, TUNER_NODE, CONTROLLER_NODE):
            proc = self.procs.get(name)
            if proc is not None:
                codes[name] = proc.stop(signal.SIGINT, timeout=10.0)
        if getattr(self, "recorder", None) is not None:
            self.recorder.close()   # takes what is still queued first
        if getattr(self, "ros", None) is not None:
            self.ros.close()
        return codes


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
