"""ROS 2 glue shared by the three nodes (imports rclpy).

- :class:`NodeParameters`: declare a node's parameters from a :class:`ParamSpec`
  table (descriptors with description, range and read-only flag), validate every
  change (all or nothing, with the reason naming value and range), and hand the
  validated changes to the node after they are stored.
- QoS profiles of the loop topics and the latched result.
- Stamp conversions and a :class:`DiagnosticPublisher` for numeric telemetry.
- :func:`run_node`: the ``main()`` of every executable (clean SIGINT/SIGTERM
  shutdown; exit status 2 with a one-line reason for refused start-up parameters,
  a missing or malformed ``--params-file`` or ROS arguments rcl refuses), and
  :func:`quiet_on_shutdown` for callbacks that may run while SIGINT shuts down.
- :func:`end_of_run`: what a node calls when its work is done (the plant at its
  ``duration``): in a process of its own the process ends; where nodes are composed
  in one process (:mod:`aqm_bringup.stack`) the composition decides
  (:func:`set_end_of_run`).
"""

from __future__ import annotations

import functools
import os
import re
import sys
import tempfile
import weakref
from typing import Any, Callable, Iterable, Mapping

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.executors import ExternalShutdownException
from rclpy.exceptions import InvalidParameterValueException, ParameterNotDeclaredException
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import cdr
from .executor import make_executor
from .interfaces import LOOP_QOS_DEPTH, diagnostic_values
from .params import ParameterError, ParamSpec, did_you_mean, validate
from .timeutil import ns_to_stamp, stamp_to_ns

__all__ = [
    "NodeParameters", "loop_qos", "latched_qos", "time_msg", "time_ns",
    "DiagnosticPublisher", "run_node", "quiet_on_shutdown", "as_declared_type",
    "explain_refusal", "ros_arguments_problem", "read_point_stamped", "end_of_run",
    "set_end_of_run",
]

_TYPES = {
    "bool": ParameterType.PARAMETER_BOOL,
    "int": ParameterType.PARAMETER_INTEGER,
    "float": ParameterType.PARAMETER_DOUBLE,
    "str": ParameterType.PARAMETER_STRING,
    "float_array": ParameterType.PARAMETER_DOUBLE_ARRAY,
}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of a spec: description with unit, range, read-only.

    Float parameters use dynamic typing so that any value reaches the node's
    own validation (a string for ``N`` is refused with the spec's message, not
    rclpy's); an integer (``ros2 param set /aqm_tuner N 40``) is made a double
    before that (:class:`NodeParameters`), so a float parameter always stays a
    double.
    """
    d = ParameterDescriptor(
        name=spec.name,
        type=_TYPES[spec.kind],
        description=spec.describe(),
        additional_constraints="must be " + spec.range_text(),
        read_only=spec.read_only,
        dynamic_typing=spec.kind in ("float", "float_array"),
    )
    # closed two-sided ranges go into the descriptor (``ros2 param describe`` shows
    # them and rclpy enforces them); open or one-sided ones are stated in
    # ``additional_constraints`` and enforced by NodeParameters' own check
    closed = (spec.min is not None and spec.max is not None
              and not spec.min_exclusive and not spec.max_exclusive)
    if closed and spec.kind in ("float", "float_array"):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min), to_value=float(spec.max), step=0.0)]
    elif closed and spec.kind == "int":
        d.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=1)]
    return d


def _outside(d: ParameterDescriptor, value: Any) -> bool:
    """Whether rclpy would refuse ``value`` from the descriptor's range (NaN included)."""
    ranges = d.floating_point_range or d.integer_range
    if not ranges:
        return False
    lo, hi = ranges[0].from_value, ranges[0].to_value
    items = value if isinstance(value, (list, tuple)) else [value]
    numbers = [x for x in items if isinstance(x, (int, float)) and not isinstance(x, bool)]
    return any(not lo <= x <= hi for x in numbers)


def as_declared_type(spec: ParamSpec, value: Any) -> Any:
    """``value`` with integers made floats for a float or float-array spec (else unchanged).

    ``ros2 param set /aqm_tuner N 40`` and ``-p N:=40`` send an integer; stored as
    such, ``N`` would become an integer parameter.
    """
    if spec.kind == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if (spec.kind == "float_array" and not isinstance(value, (str, bytes))
            and hasattr(value, "__iter__")):
        items = list(value)
        ints = [isinstance(x, int) and not isinstance(x, bool) for x in items]
        if any(ints) and all(i or isinstance(x, float) for i, x in zip(ints, items)):
            return [float(x) for x in items]
    return value


def name_values(values: Mapping[str, Any]) -> str:
    """``N = 1e+308, C = 300.0``: the values of a refused set, for its message."""
    return ", ".join(f"{k} = {v!r}" for k, v in values.items())


def explain_refusal(reason: str, values: Mapping[str, Any]) -> str:
    """A veto's reason, prefixed with the refused values when it names none of them.

    A reason that already says ``N = 2000.0 ...`` is kept; a bare one (``float
    division by zero``) becomes ``refused N = 1e+308: float division by zero``.
    """
    if not values or any(f"{k} =" in reason or f"{k}=" in reason for k in values):
        return reason
    return f"refused {name_values(values)}: {reason}"


#: parameters rclpy itself declares or reads
_ROS_OWN = ("use_sim_time", "start_type_description_service")


class NodeParameters:
    """A node's validated parameters.

    ``check(candidate, changed)`` may veto a change set that is valid value by
    value but not as a whole (``p_min > p_max``; a network without equilibrium);
    it returns ``None`` or the reason (prefixed with the refused values when it
    names none of them).  ``apply(changed)`` is called after a successful set
    with the coerced new values.  A set of several parameters
    (``set_parameters_atomically``) is validated as a whole and applied with
    one ``apply`` call, so a node sees it as one change.  Both run in the
    parameter service's callback: keep them cheap (a node that must do slow
    work on a change starts it from ``apply`` and answers at once).

    An integer given for a float parameter (start-up value or SetParameters) is
    stored as a double (rclpy's pre-set hook), so its type never changes.
    """

    def __init__(self, node, specs: Iterable[ParamSpec], *,
                 check: Callable[[Mapping[str, Any], Mapping[str, Any]], str | None] | None = None,
                 apply: Callable[[Mapping[str, Any]], None] | None = None) -> None:
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._descriptors = {name: descriptor(s) for name, s in self._specs.items()}
        self._check = check
        self._apply = apply
        self.values: dict[str, Any] = {name: s.default for name, s in self._specs.items()}
        self._pending: dict[str, Any] = {}
        #: values outside a descriptor's range, held back from rclpy for _on_set to refuse
        self._held_back: dict[str, Any] = {}
        self._declaring = True
        # start-up values (command line, parameter files) are checked first, so that
        # a refused one is reported with the same message as at run time
        overrides = getattr(node, "_parameter_overrides", {}) or {}
        given: dict[str, Any] = {}
        for name, spec in self._specs.items():
            if name in overrides:
                given[name] = as_declared_type(spec, overrides[name].value)
                validate(spec, given[name])
        node.add_pre_set_parameters_callback(self._on_pre_set)
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)
        try:
            # the start-up values, as their declared type (the overrides are applied
            # here, not by rclpy, which would store an integer for a float)
            node.declare_parameters("", [(name, given.get(name, s.default), self._descriptors[name])
                                         for name, s in self._specs.items()], ignore_override=True)
        except InvalidParameterValueException as exc:
            raise ParameterError(_reason_of(exc)) from None
        self._declaring = False
        self.ignored = self._warn_unknown(overrides)
        if self._check is not None:
            reason = self._check(dict(self.values), dict(self.values))
            if reason:
                raise ParameterError(explain_refusal(reason, given))

    def _warn_unknown(self, overrides) -> list[str]:
        """Warn about start-up values for parameters this node does not have (a typo in a
        parameter file would otherwise be ignored silently); return their names."""
        unknown = sorted(n for n in overrides if n not in self._specs and n not in _ROS_OWN
                         and not n.startswith("qos_overrides."))
        for name in unknown:
            self._node.get_logger().warning(
                f"ignoring parameter {name!r}: {self._node.get_name()} has no such parameter"
                f"{did_you_mean(name, self._specs)}")
        return unknown

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    def _on_pre_set(self, params: list[Parameter]) -> list[Parameter]:
        """rclpy's pre-set hook: integers for float parameters become doubles; an undeclared
        name is refused here, by name (rclpy's own refusal says "undeclared parameter(s): []":
        its check consumes the generator of names before it formats them)."""
        out = []
        self._held_back = {}
        for p in params:
            spec = self._specs.get(p.name)
            if spec is None and not self._node.has_parameter(p.name):
                raise ParameterNotDeclaredException(
                    f"{p.name!r}: {self._node.get_name()} has no such parameter"
                    f"{did_you_mean(p.name, self._specs)}")
            value = p.value if spec is None else as_declared_type(spec, p.value)
            if spec is not None and _outside(self._descriptors[p.name], value):
                # rclpy would refuse it from the descriptor's range, before any callback, in
                # its own words ("Parameter q_ref out of range Min: ..."); it goes on with the
                # (valid) default in its place and _on_set refuses the real value in ours
                self._held_back[p.name] = value
                out.append(Parameter(p.name, value=spec.default if spec.kind != "float_array"
                                     else list(spec.default)))
                continue
            out.append(p if value is p.value else Parameter(p.name, value=value))
        return out

    def _refuse(self, params, reason: str) -> SetParametersResult:
        # rclpy's dynamic typing wrote the refused value's type into the stored
        # descriptor before this callback ran; put the declared type back
        for p in params:
            d = self._descriptors.get(p.name)
            if d is not None:
                d.type = _TYPES[self._specs[p.name].kind]
        return SetParametersResult(successful=False, reason=reason)

    def _on_set(self, params) -> SetParametersResult:
        candidate = dict(self.values)
        changed: dict[str, Any] = {}
        held, self._held_back = self._held_back, {}
        for p in params:
            spec = self._specs.get(p.name)
            if spec is None:  # e.g. use_sim_time, handled by rclpy
                continue
            try:
                changed[p.name] = validate(spec, held[p.name] if p.name in held else p.value)
            except ParameterError as exc:
                return self._refuse(params, str(exc))
        candidate.update(changed)
        if self._check is not None and not self._declaring and changed:
            try:
                reason = self._check(candidate, changed)
            except Exception as exc:  # a veto must never crash the parameter service
                reason = f"{type(exc).__name__}: {exc}"
            if reason:
                return self._refuse(params, explain_refusal(reason, changed))
        self._pending = changed
        return SetParametersResult(successful=True)

    def _on_post_set(self, params) -> None:
        changed, self._pending = self._pending, {}
        self.values.update(changed)
        if changed and not self._declaring and self._apply is not None:
            self._apply(changed)


def _reason_of(exc: Exception) -> str:
    # InvalidParameterValueException(parameter, value, reason) formats all three
    args = getattr(exc, "args", ())
    return str(args[-1]) if args else str(exc)


def loop_qos() -> QoSProfile:
    """Reliable, volatile, keep-last: q(t) and p(t) and the per-sample telemetry."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_QOS_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Reliable, transient-local, depth 1: the latest tuning result for late joiners."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def time_msg(ns: int) -> Time:
    """Integer nanoseconds to ``builtin_interfaces/Time``."""
    sec, nanosec = ns_to_stamp(ns)
    return Time(sec=sec, nanosec=nanosec)


def time_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` to integer nanoseconds."""
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def read_point_stamped(data: bytes) -> tuple[int, float, float, float]:
    """``(stamp [ns], x, y, z)`` of a serialised ``geometry_msgs/PointStamped``.

    :func:`aqm_common.cdr.read_point_stamped` for plain CDR (what every ROS 2 Jazzy
    rmw sends), rclpy's ``deserialize_message`` for anything else.
    """
    try:
        sec, nanosec, x, y, z = cdr.read_point_stamped(data)
    except cdr.CdrError:
        from geometry_msgs.msg import PointStamped
        from rclpy.serialization import deserialize_message

        m = deserialize_message(data, PointStamped)
        sec, nanosec, x, y, z = m.header.stamp.sec, m.header.stamp.nanosec, m.point.x, m.point.y, m.point.z
    return stamp_to_ns(sec, nanosec), x, y, z


def read_diagnostic_array(data: bytes) -> tuple[int, dict]:
    """``(stamp [ns], values)`` of a serialised ``diagnostic_msgs/DiagnosticArray``: its
    first status's key/values as :func:`aqm_common.interfaces.diagnostic_values` reads them.

    :func:`aqm_common.cdr.read_diagnostic_array` for plain CDR, rclpy's
    ``deserialize_message`` for anything else.
    """
    try:
        sec, nanosec, values = cdr.read_diagnostic_array(data)
    except cdr.CdrError:
        from rclpy.serialization import deserialize_message

        m = deserialize_message(data, DiagnosticArray)
        sec, nanosec, values = m.header.stamp.sec, m.header.stamp.nanosec, diagnostic_values(m)
    return stamp_to_ns(sec, nanosec), values


class DiagnosticPublisher:
    """Publishes one ``DiagnosticStatus`` of numeric key/values as a ``DiagnosticArray``.

    Values are written with ``repr`` so that they parse back to the same float
    (:func:`aqm_common.interfaces.diagnostic_values`).  The message is written as
    its CDR bytes (:func:`aqm_common.cdr.diagnostic_array`): rclpy's conversion of a
    message object of 25 key/values cost three times the send itself.
    """

    def __init__(self, node, topic: str, status_name: str, qos: QoSProfile | None = None,
                 hardware_id: str = "aqm") -> None:
        self._pub = node.create_publisher(DiagnosticArray, topic, qos or loop_qos())
        self._name = status_name
        self._hardware_id = hardware_id

    @property
    def topic(self) -> str:
        return self._pub.topic_name

    def wait_for_all_acked(self, timeout) -> bool:
        """Block until reliable subscribers acknowledged everything (``timeout``: a Duration)."""
        return self._pub.wait_for_all_acked(timeout)

    def publish(self, stamp_ns: int, values: Mapping[str, Any], message: str = "",
                level: int = 0) -> None:
        sec, nanosec = ns_to_stamp(stamp_ns)
        pairs = [(k, v if isinstance(v, str) else repr(float(v))) for k, v in values.items()]
        self._pub.publish(cdr.diagnostic_array(sec, nanosec, "", level, self._name, message,
                                               self._hardware_id, pairs))


#: context -> what end_of_run does for the nodes in it (default: shut the context down)
_END_OF_RUN: "weakref.WeakKeyDictionary[Any, Callable[[Any], None]]" = weakref.WeakKeyDictionary()


def set_end_of_run(context, action: Callable[[Any], None]) -> None:
    """What :func:`end_of_run` does for the nodes of ``context``: ``action(node)``."""
    _END_OF_RUN[context] = action


def end_of_run(node) -> None:
    """``node`` has done its work (the plant reached its ``duration``).

    A node in a process of its own (:func:`run_node`) shuts its context down: the
    executor stops and the process exits with status 0.  Nodes composed in one process
    share a context, whose composer says what happens (:func:`set_end_of_run`: for
    ``aqm run --single-process`` the run goes on until its recorder has every answer).
    """
    action = _END_OF_RUN.get(node.context)
    if action is None:
        node.context.try_shutdown()
    else:
        action(node)


def quiet_on_shutdown(node, callback: Callable[..., Any]) -> Callable[..., Any]:
    """``callback`` for a timer or a future, ending silently once the node's context is shut down.

    SIGINT shuts the context down while the executor's threads may still be in a
    callback; rclpy's calls then raise ("failed to check service availability"),
    and an exception left in an executor task is printed as "The following
    exception was never retrieved" when the task is collected.
    """
    @functools.wraps(callback)
    def guarded(*args, **kwargs):
        try:
            return callback(*args, **kwargs)
        except Exception:
            if node.context.ok():
                raise
            return None
    return guarded


def ros_arguments_problem(args: list[str]) -> str | None:
    """Why the ``--params-file`` arguments of a command line cannot work, or None.

    rcl would refuse a missing, unreadable, binary or malformed parameter file in
    ``rclpy.init`` with a C-level message; this says it in one line first.
    """
    import yaml

    inside = False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg == "--params-file":
            if i + 1 >= len(args):
                return "--params-file needs a file name"
            path = args[i + 1]
            try:
                with open(path, "rb") as fh:
                    data = fh.read()
            except OSError as exc:
                return f"--params-file {path}: {exc.strerror or exc}"
            try:
                text = data.decode("utf-8")
                if "\x00" in text:
                    raise UnicodeDecodeError("utf-8", data, 0, 1, "NUL byte")
            except UnicodeDecodeError:
                return f"--params-file {path}: not a text file (a YAML parameter file is expected)"
            try:
                doc = yaml.safe_load(text)
            except yaml.YAMLError as exc:
                mark = getattr(exc, "problem_mark", None)
                where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
                problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
                return f"--params-file {path}: not valid YAML{where}: {problem}"
            if not isinstance(doc, dict):
                return (f"--params-file {path}: must map node names to their ros__parameters "
                        f"(found {type(doc).__name__})")
    return None


def _init_error(exc: Exception) -> str:
    """rcl's refusal of the command line, in one line without C source locations."""
    text = " ".join(str(exc).split())
    text = re.sub(r",? at /\S+:\d+", "", text)
    return text.removeprefix("failed to initialize rcl: ")


def _quiet_init(args: list[str] | None) -> None:
    """``rclpy.init(args)``; what rcl writes to stderr is kept back if it refuses the arguments.

    rcl logs its own "[ERROR] [rcl]: Failed to parse global arguments" before it
    raises; the caller says it in one line instead.  On success anything rcl wrote
    is passed on.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        ok = False
        try:
            rclpy.init(args=args)
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                text = held.read()
                if text:
                    sys.stderr.buffer.write(text)
                    sys.stderr.flush()


def run_node(node_factory: Callable[[], Any], args: list[str] | None = None,
             executor_factory: Callable[[], Any] = make_executor) -> int:
    """Create the node, spin until SIGINT/SIGTERM or shutdown, clean up; return an exit status.

    ``node_factory`` makes one node, or a list of nodes to spin on one executor (a
    composed stack, :mod:`aqm_bringup.stack`).  Refused start-up input ends the process
    with status 2 and one line on stderr (``error: ...``), the node never half-started:
    a start-up parameter the node refuses, a missing or malformed ``--params-file``, ROS
    arguments rcl refuses.  The executor is :class:`aqm_common.executor.LoopExecutor`
    unless the node asks for another (:func:`aqm_common.executor.make_executor`: rclpy's
    ``SingleThreadedExecutor`` with ``AQM_EXECUTOR=rclpy``).  After the executor stops, each node's
    ``close()`` (if any) runs before it is destroyed.
    """
    argv = list(sys.argv if args is None else args)
    problem = ros_arguments_problem(argv)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr, flush=True)
        return 2
    try:
        _quiet_init(args)
    except Exception as exc:  # RCLError: rcl refused the arguments
        print(f"error: {_init_error(exc)}", file=sys.stderr, flush=True)
        return 2
    nodes: list = []
    status = 0
    try:
        made = node_factory()
        nodes = list(made) if isinstance(made, (list, tuple)) else [made]
        executor = executor_factory()
        for node in nodes:
            executor.add_node(node)
        try:
            executor.spin()
        finally:
            executor.shutdown()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        status = 2
    except Exception:
        # SIGINT/SIGTERM shut the context down while a callback was still publishing
        # (or the executor was waiting): its "context is invalid" error is part of the
        # shutdown, not a failure
        if rclpy.ok():
            raise
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return status
