"""Run the three nodes, record every topic, apply mid-run events.

This is the engine of ``aqm run`` (no launch files: each node is started
through its entry point with ``--ros-args --params-file <config>``, or, with
``single_process``, made in this process with the same arguments:
:mod:`aqm_bringup.stack`).  The sequence is what makes a lockstep run
reproducible:

1. the controller, the tuner and the plant (paused: it publishes nothing until
   released) start at once, so that their start-ups (imports, rclpy,
   discovery) overlap with the tuner's first design and with this process's
   own ROS set-up: a :class:`Session`, an rclpy node of its own and the MCAP
   recorder (it subscribes the loop topics before the plant is released, so
   nothing is missed; in a single process the nodes live in its context, one
   DDS participant, spun by one :class:`aqm_common.executor.LoopExecutor`);
2. the run waits until the tuner's latched result says its design has been
   pushed to the controller;
3. once the recorder is connected to the plant's topics, the plant is released
   (``paused`` = false); in lockstep it waits for the controller, then runs
   sample by sample; when its ``duration`` is reached it ends (its process exits
   with status 0);
4. the other nodes are stopped with SIGINT (as Ctrl-C would), the recording is
   closed.

Several loops (:func:`run_loops`, ``aqm run --loops K``) run side by side, each
in its namespace, with one session and one recording of all their topics.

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
import os
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from aqm_common.interfaces import (CONTROLLER_NODE, CONTROLLER_STATE_TOPIC, MARK_TOPIC, PLANT_NODE,
                                   PLANT_TELEMETRY_TOPIC, QUEUE_TOPIC, TUNER_NODE, TUNING_RESULT_TOPIC,
                                   clock_topic, diagnostic_values, resolve_topic)

from .processes import NodeProcess, start_node

#: [s] after the recorder is matched with every loop publisher of another process, before
#: the plant is released: DDS endpoint discovery matches the two sides of a topic
#: independently (the controller's first states were lost once in a fresh-clone test run
#: without it); within one participant (single process) both sides match at once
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


def loop_topics(namespace: str = "") -> dict[str, tuple[str, Any]]:
    """The topics of one loop the recorder subscribes before the plant is released:
    {name: (type, QoS)} (the loop topics, telemetry, state and clock; the tuner's result
    is latched)."""
    from aqm_common.ros import latched_qos, loop_qos

    point, diag = "geometry_msgs/msg/PointStamped", "diagnostic_msgs/msg/DiagnosticArray"
    return {
        resolve_topic(QUEUE_TOPIC, PLANT_NODE, namespace): (point, loop_qos()),
        resolve_topic(MARK_TOPIC, CONTROLLER_NODE, namespace): (point, loop_qos()),
        resolve_topic(PLANT_TELEMETRY_TOPIC, PLANT_NODE, namespace): (diag, loop_qos()),
        resolve_topic(CONTROLLER_STATE_TOPIC, CONTROLLER_NODE, namespace): (diag, loop_qos()),
        # the plant offers its clock reliable, like the loop topics: recorded without loss
        clock_topic(namespace): ("rosgraph_msgs/msg/Clock", loop_qos()),
        resolve_topic(TUNING_RESULT_TOPIC, TUNER_NODE, namespace): (diag, latched_qos()),
    }


class Session:
    """``aqm run``'s own ROS side, shared by the loops of a run: an rclpy node in a context
    of its own (:class:`aqm_common.rosclient.BackgroundNode`: parameter calls, the tuners'
    results) and the MCAP recorder of every loop's topics.

    ``single_process``: the stack's nodes live in this context too (one participant), spun
    by :attr:`executor` (a :class:`~aqm_common.executor.LoopExecutor`) in a thread of its
    own; their log lines go to the log file in ``ROS_LOG_DIR`` instead of this process's
    console (rcl's ``--disable-stdout-logs``).
    """

    def __init__(self, env: Mapping[str, str], mcap: Path, namespaces: Sequence[str], *,
                 single_process: bool = False) -> None:
        from aqm_common.rosclient import BackgroundNode
        from aqm_common.rosenv import DISCOVERY_PROFILE, FASTDDS_PROFILES_ENV
        from .recorder import McapRecorder

        # this process's participant announces itself over the nodes' start-up (Fast DDS reads
        # the variable at its first participant; the node processes get ``env``, without it)
        os.environ.setdefault(FASTDDS_PROFILES_ENV, DISCOVERY_PROFILE)
        ns = namespaces[0] if len(namespaces) == 1 else ""
        self.single_process = single_process
        self.log_dir = Path(env.get("ROS_LOG_DIR", "."))
        # no rclpy signal handlers: Ctrl-C must reach our main thread as KeyboardInterrupt
        self.ros = BackgroundNode("aqm_run", int(env["ROS_DOMAIN_ID"]), namespace=ns,
                                  signal_handlers=False, thread_name="aqm-run-spin",
                                  args=["--ros-args", "--disable-stdout-logs"] if single_process
                                  else None)
        known = {}
        for n in namespaces:
            known.update(loop_topics(n))
        # in a namespace the recording holds that loop's topics only (another loop on the
        # same domain is not this run's)
        self.recorder = McapRecorder(self.ros.context, mcap, namespaces=list(namespaces),
                                     known=known)
        self.executor = None
        self._spin_error: BaseException | None = None
        self._finished: set = set()
        if single_process:
            from aqm_common.executor import make_executor
            from aqm_common.ros import set_end_of_run

            self.executor = make_executor(context=self.ros.context, reentrant=True)
            set_end_of_run(self.ros.context, lambda node: self._finished.add(node))
            self._thread = threading.Thread(target=self._spin, name="aqm-stack", daemon=True)
            self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except BaseException as exc:  # reported by the run (a node's callback failed)
            if self.ros.context.ok():
                self._spin_error = exc

    @property
    def context(self):
        return self.ros.context

    def finished(self, node) -> bool:
        """Single process: ``node`` called :func:`aqm_common.ros.end_of_run`."""
        return node in self._finished

    @property
    def spin_error(self) -> BaseException | None:
        """Single process: what ended the stack's executor (None while it runs)."""
        return self._spin_error

    def node_log(self) -> Path:
        """Single process: the log file rcl writes the nodes' lines to."""
        logs = sorted(self.log_dir.glob("*.log"), key=lambda p: p.stat().st_mtime)
        return logs[-1] if logs else self.log_dir / "(no log)"

    def close(self) -> None:
        """Stop the stack's executor (if any), close the recording, destroy the node."""
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=5.0)
        self.recorder.close()   # takes what is still queued first
        self.ros.close()


class InProcessNode:
    """A node of a single-process run, with :class:`NodeProcess`'s interface."""

    def __init__(self, name: str, node, session: Session) -> None:
        self.name = name
        self.node = node
        self.session = session
        self.returncode: int | None = None
        session.executor.add_node(node)

    @property
    def proc(self) -> "InProcessNode":
        return self

    @property
    def pid(self) -> int:
        return os.getpid()

    @property
    def log_path(self) -> Path:
        return self.session.node_log()

    def poll(self) -> int | None:
        """None while it runs; 0 once it ended its run (the plant); 1 if the stack's
        executor failed."""
        if self.returncode is not None:
            return self.returncode
        if self.session.spin_error is not None:
            return 1
        return 0 if self.session.finished(self.node) else None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Take the node off the executor and destroy it (what SIGINT does to its process)."""
        if self.returncode is None:
            code = self.poll()
            self.returncode = 1 if code == 1 else 0
            executor = self.session.executor
            if executor is not None:
                executor.remove_node(self.node)
            close = getattr(self.node, "close", None)
            if close is not None:
                close()
            self.node.destroy_node()
        return self.returncode

    def kill(self) -> None:
        raise RunFailed(f"{self.name} runs in this process (--single-process): it cannot be "
                        "killed and restarted on its own")


class StackRun:
    """One loop of the stack; use :meth:`run` (or :func:`run_loops`) from the main thread.

    ``single_process``: the three nodes in this process, on one executor, instead of
    three processes.  ``session``: the :class:`Session` of a run of several loops (by
    default the run makes its own, for its namespace only).
    """

    def __init__(self, config_path: Path, out_dir: Path, env: Mapping[str, str], *,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None,
                 events: list[Event] | None = None, duration: float, sample_period: float = 0.01,
                 lockstep: bool = True, namespace: str = "",
                 prefixes: Mapping[str, Sequence[str]] | None = None,
                 startup_timeout: float = 60.0, stall_timeout: float = 30.0,
                 log: Callable[[str], None] = print, progress_period: float = 2.0,
                 hold: float | None = None, single_process: bool = False,
                 session: "Session | None" = None) -> None:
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
        if single_process and self.prefixes:
            raise ValueError("prefixes (a node under a command) need a process per node, "
                             "not single_process")
        self.single_process = single_process
        self.startup_timeout = startup_timeout
        self.stall_timeout = stall_timeout
        self.log = log
        self.progress_period = progress_period
        #: lockstep self-tuning: the tuner holds the plant at its decisions, every ``hold`` s
        self.hold = hold if (hold and lockstep) else None
        if self.hold is not None and any(e.pause for e in self.events):
            raise ValueError("a self-tuning lockstep run (hold) cannot also pause for events: the "
                             "tuner holds the plant")
        self.procs: dict[str, NodeProcess | InProcessNode] = {}
        self.session = session
        self._own_session = session is None
        self.mcap = self.out_dir / "run.mcap" if session is None else session.recorder.path
        self._t_sim = 0.0
        #: the simulated time [s] of the plant's latest telemetry (None: none yet)
        self._t_telemetry: float | None = None
        self._stamp_window = (self._telemetry_decimation() + 1) * sample_period
        self._last_progress_wall = 0.0
        self._tuner_pushed = threading.Event()
        self._generation = (0.0, 0.0)   # the tuner's latest (generation, pushed)
        self._latest_q = math.nan
        self._latest_p = math.nan
        self._started = time.monotonic()
        self._pending: list[Event] = []
        self._last_change = (0.0, 0.0)
        self._subscription = None

    # ----------------------------------------------------------- ROS side
    def _fq(self, node: str) -> str:
        """The fully qualified name of ``node`` in this run's namespace."""
        return f"{self.namespace}/{node}"

    @property
    def ros(self):
        return self.session.ros

    @property
    def recorder(self):
        return self.session.recorder

    def _start_ros(self) -> None:
        from aqm_common.ros import latched_qos
        from diagnostic_msgs.msg import DiagnosticArray

        if self.session is None:
            self.session = Session(self.env, self.mcap, [self.namespace],
                                   single_process=self.single_process)
        ns = self.namespace
        topics = list(loop_topics(ns))
        self._loop_topics = topics[:5]
        self._sample_topic, self._answer_topic, self._telemetry_topic = topics[:3]
        self._diagnostic_type = DiagnosticArray
        self._subscription = self.ros.node.create_subscription(
            DiagnosticArray, resolve_topic(TUNING_RESULT_TOPIC, TUNER_NODE, ns), self._on_result,
            latched_qos())

    def _on_result(self, msg) -> None:
        v = diagnostic_values(msg)
        self._generation = (v.get("generation", 0.0), v.get("pushed", 0.0))
        if v.get("pushed") == 1.0:
            self._tuner_pushed.set()

    def _telemetry_decimation(self) -> int:
        """The plant's ``telemetry_decimation`` in this run's config (1 for a config the
        nodes will refuse: they say what is wrong with it, by name)."""
        from aqm_common.params import ParameterError

        from .stack_config import load_stack_config

        try:
            return int(load_stack_config(self.config_path, self.overrides).plant
                       .get("telemetry_decimation", 1))
        except ParameterError:
            return 1

    def _poll_telemetry(self) -> None:
        """The plant's latest telemetry, as the recorder last saw it (q, p), and the simulated
        time of its latest queue sample (every sample, also when the telemetry is decimated:
        a lockstep event waits for the sample just before its time).

        Only the plant publishes the telemetry; anyone can publish on the queue topic, so a
        queue stamp counts only within ``telemetry_decimation`` samples after the telemetry's
        time: a stray stamped 10 s ahead (issue 18's probe) made every later event fire at once.
        The time goes back only with the telemetry's, i.e. when the plant was restarted.
        """
        from aqm_common.ros import read_point_stamped

        msg = self.recorder.latest(self._telemetry_topic, self._diagnostic_type)
        if msg is not None:
            v = diagnostic_values(msg)
            t = float(v.get("t", math.nan))
            if math.isfinite(t):
                if self._t_telemetry is not None and t < self._t_telemetry:
                    self._t_sim = t       # a restarted plant: its simulated time starts again
                self._t_telemetry = t
                self._t_sim = max(self._t_sim, t)
            self._latest_q = float(v.get("q", math.nan))
            self._latest_p = float(v.get("p", math.nan))
        data = self.recorder.latest_bytes(self._sample_topic)
        if data is not None and self._t_telemetry is not None:
            t = read_point_stamped(data)[0] * 1e-9
            if self._t_telemetry <= t <= self._t_telemetry + self._stamp_window:
                self._t_sim = max(self._t_sim, t)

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
    def _node_arguments(self, node: str, extra: Mapping[str, Any]):
        params = {**self.overrides.get(node, {}), **extra}
        remaps = {"__ns": self.namespace, "/clock": "clock"} if self.namespace else None
        return params, remaps

    def start_process(self, node: str, **extra: Any) -> None:
        """Start ``node`` through its entry point (named like the node) with the config file
        (single process: make it in this process with the same arguments)."""
        params, remaps = self._node_arguments(node, extra)
        if self.single_process:
            from .stack import make_node

            made = make_node(node, self.session.context, params=params,
                             params_files=[str(self.config_path)], remaps=remaps)
            self.procs[node] = InProcessNode(node, made, self.session)
            self.log(f"made {node} in this process")
            return
        logs = self.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        self.procs[node] = start_node(node, self.env, logs, params=params,
                                      params_files=[str(self.config_path)], name=node,
                                      remaps=remaps, prefix=self.prefixes.get(node, ()))
        self.log(f"started {node} (pid {self.procs[node].pid})")

    def _check_alive(self, allow_exit: tuple[str, ...] = ()) -> None:
        for name, proc in self.procs.items():
            rc = proc.proc.poll()
            if rc is not None and not (name in allow_exit and rc == 0):
                if self.single_process:
                    raise RunFailed(f"{name} failed in this process ({self.session.spin_error!r}); "
                                    f"end of {proc.log_path}:\n{_tail(proc.log_path)}")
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
        self.log(f"  [{bar:<24}] {self.namespace + ' ' if self.namespace else ''}t = "
                 f"{self._t_sim:7.2f} / {self.duration:g} s   "
                 f"q = {self._latest_q:7.2f} packets   p = {self._latest_p:.4f}   "
                 f"wall {now - self._started:5.1f} s")

    # ------------------------------------------------------------- the run, step by step
    def start(self) -> None:
        """Start the nodes and this process's ROS side (see the module docstring, 1)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.single_process:
            # the nodes live in the session's context: it comes first
            self._start_ros()
        # the plant paused: it publishes nothing until released, so it can start with the others;
        # a holding tuner (lockstep self-tuning) sets the plant's pause_at from its first decision on
        args = {PLANT_NODE: {"paused": True,
                             "pause_at": self.hold if self.hold else self._next_pause_at(self.events)},
                TUNER_NODE: {"hold_plant": True} if self.hold else {}}
        for node in (CONTROLLER_NODE, TUNER_NODE, PLANT_NODE):
            self.start_process(node, **args.get(node, {}))
        if not self.single_process:
            self._start_ros()

    def wait_for_design(self) -> None:
        """Until the tuner's latched result says its first design was pushed."""
        self.log("waiting for the tuner's first design to reach the controller ...")
        deadline = time.monotonic() + self.startup_timeout
        while not self._tuner_pushed.wait(0.05):
            self._check_alive()
            if time.monotonic() > deadline:
                raise RunFailed(f"the tuner did not push a design within {self.startup_timeout:.0f} s; "
                                f"end of its log:\n{_tail(self.procs[TUNER_NODE].log_path)}")
        self.log("design pushed; releasing the plant")

    def release(self) -> None:
        """Unpause the plant once the recorder is matched with every loop publisher.

        DDS discovery between two processes can take seconds on a loaded machine;
        a lockstep loop runs a thousand samples a second, so without this wait the
        recording could miss the start of the run.
        """
        self.await_recorder()
        if not self.single_process:
            # the recorder sees a publisher (reader-side match) before that publisher's writer
            # has matched the recorder's reader; what it sends until then is not delivered to
            # the recorder (volatile QoS), so the writers get a moment to catch up
            time.sleep(WRITER_MATCH_GRACE)
        self.unpause()

    def await_recorder(self) -> None:
        """Wait until the recorder is matched with every loop publisher (and a holding tuner
        with the telemetry); RunFailed after ``startup_timeout``."""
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
            time.sleep(0.01)

    def unpause(self) -> None:
        """Let the plant go (its first sample follows at once in lockstep)."""
        # part of the start-up: with `--loops 10` (30 node processes starting on 2 cores) a
        # plant's parameter service took longer than 15 s to answer
        outcome = self.set_parameters(PLANT_NODE, {"paused": False}, timeout=self.startup_timeout)
        if outcome != "accepted":
            raise RunFailed(f"could not start the plant: {outcome}")
        self._pending = list(self.events)
        self._last_change = (self._t_sim, time.monotonic())

    def step(self) -> bool:
        """One look at the running loop (events, liveness, progress); False once the plant ended."""
        plant = self.procs[PLANT_NODE]   # looked up each time: an event may restart it
        if plant.proc.poll() is not None:
            self._poll_telemetry()
            self._progress(force=True)
            rc = self.procs[PLANT_NODE].proc.poll()
            if rc != 0:
                raise RunFailed(f"{PLANT_NODE} exited with status {rc}; end of its log:\n"
                                f"{_tail(plant.log_path)}")
            return False
        self._poll_telemetry()
        self._check_alive(allow_exit=(PLANT_NODE,))
        pending = self._pending
        while pending and self._due(pending[0]):
            self._apply(pending.pop(0), pending)
            self._last_change = (self._t_sim, time.monotonic())
        last_t, last_change = self._last_change
        if self._t_sim != last_t:
            self._last_change = (self._t_sim, time.monotonic())
        elif time.monotonic() - last_change > self.stall_timeout:
            raise RunFailed(f"simulated time stuck at {self._t_sim:.2f} s for {self.stall_timeout:.0f} s; "
                            f"end of the plant's log:\n{_tail(plant.log_path)}")
        self._progress()
        return True

    def run(self) -> RunOutcome:
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main else None
        try:
            self.start()
            self.wait_for_design()
            self.release()
            while self.step():
                time.sleep(0.05)
            return self.finish()
        finally:
            if main:
                signal.signal(signal.SIGTERM, previous)
            self.stop()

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

    def finish(self) -> RunOutcome:
        """After the plant ended: the last answers recorded, every node stopped, the outcome."""
        self._await_last_answers()
        codes = self.stop_nodes()
        failed = {n: rc for n, rc in codes.items() if rc not in (0, None)}
        if failed:
            raise RunFailed("nodes did not shut down cleanly: " +
                            ", ".join(f"{n} (status {rc})" for n, rc in failed.items()))
        if self._own_session:
            self.close_session()
        prefix = self.namespace + "/" if self.namespace else "/"
        counts = {t: c for t, c in self.recorder.counts.items()
                  if self._own_session or t.startswith(prefix)}
        return RunOutcome(self.mcap, {n: p.log_path for n, p in self.procs.items()}, codes, self.events,
                          time.monotonic() - self._started, counts)

    def stop_nodes(self) -> dict[str, int | None]:
        """Stop every node of this loop (SIGINT, then SIGKILL; in a single process: off the
        executor and destroyed)."""
        codes = {}
        for name in (PLANT_NODE, TUNER_NODE, CONTROLLER_NODE):
            proc = self.procs.get(name)
            if proc is not None:
                codes[name] = proc.stop(signal.SIGINT, timeout=10.0)
        return codes

    def close_session(self) -> None:
        if self.session is not None and self._own_session:
            self.session.close()

    def stop(self) -> dict[str, int | None]:
        """Stop every node this run started and close the recording (its own session)."""
        codes = self.stop_nodes()
        self.close_session()
        return codes


def run_loops(runs: Sequence[StackRun]) -> list[RunOutcome]:
    """Run several loops (each its :class:`StackRun`, one shared :class:`Session`) side by
    side from this thread: every loop's nodes start at once, the plants are released
    together once every design is pushed and every loop is recorded, the run ends when
    every plant has ended."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main else None
    session = runs[0].session if runs else None
    try:
        for run in runs:
            run.start()
        for run in runs:
            run.wait_for_design()
        # every loop matched first, then every plant let go at once, each from a thread of its
        # own: released one after the other, the later ones started behind loops already
        # running, and a loop of 2,000 samples alone could end before the tenth had started
        # (no stretch in which all of `--loops 10` ran)
        for run in runs:
            run.await_recorder()
            # the plant's parameter client made here, not by the threads below at once (they
            # share one node and its dict of clients)
            run.ros.parameter_client(run._fq(PLANT_NODE))
        if not all(run.single_process for run in runs):
            time.sleep(WRITER_MATCH_GRACE)
        failed: list[BaseException] = []

        def unpause(run: StackRun) -> None:
            try:
                run.unpause()
            except BaseException as exc:  # noqa: BLE001 - raised below, in this thread
                failed.append(exc)
        threads = [threading.Thread(target=unpause, args=(run,), name=f"unpause{run.namespace}")
                   for run in runs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if failed:
            raise failed[0]
        running = list(runs)
        while running:
            running = [run for run in running if run.step()]
            time.sleep(0.05)
        outcomes = [run.finish() for run in runs]
        session.recorder.close()
        return [replace(o, counts={t: c for t, c in session.recorder.counts.items()
                                   if t.startswith(run.namespace + "/")})
                for o, run in zip(outcomes, runs)]
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
        for run in runs:
            run.stop_nodes()
        if session is not None:
            session.close()


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
