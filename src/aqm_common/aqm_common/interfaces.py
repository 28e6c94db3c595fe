"""The topic and service contract of the stack, in one place.

Names are relative (or node-private, ``~/``), so ``--ros-args -r __ns:=/router1``
moves a whole loop into a namespace.  Types are standard ROS 2 interfaces only.
See ``docs/interfaces.md`` for the rationale (stamped loop messages).
"""

from aqm_common.cdr import diagnostic_number

#: q(t) in packets, one message per sample period; ``header.stamp`` = sample time.
#: geometry_msgs/msg/PointStamped, value in ``point.x`` (y = z = 0).
QUEUE_TOPIC = "queue_length"
#: p(t) in [0, 1]; ``header.stamp`` = stamp of the queue sample it answers.
#: geometry_msgs/msg/PointStamped, value in ``point.x``.
MARK_TOPIC = "mark_probability"
#: plant telemetry, diagnostic_msgs/msg/DiagnosticArray, one status with numeric KeyValues
PLANT_TELEMETRY_TOPIC = "~/telemetry"
#: controller state, diagnostic_msgs/msg/DiagnosticArray, one status with numeric KeyValues
CONTROLLER_STATE_TOPIC = "~/state"
#: tuning result, diagnostic_msgs/msg/DiagnosticArray, transient-local (latched)
TUNING_RESULT_TOPIC = "~/result"
#: the tuner's online estimate of N, C, Tp (issue 17), diagnostic_msgs/msg/DiagnosticArray,
#: one status with numeric KeyValues (aqm_tuner.estimator.ESTIMATE_KEYS)
NETWORK_ESTIMATE_TOPIC = "~/network_estimate"
#: std_srvs/srv/Trigger on the tuner: retune with the current parameters
RETUNE_SERVICE = "~/retune"

#: default node names (= executable names)
PLANT_NODE = "aqm_plant"
CONTROLLER_NODE = "aqm_pid_controller"
TUNER_NODE = "aqm_tuner"

#: depth of the reliable KEEP_LAST queues on the loop topics; large enough that a
#: recorder that falls behind for a moment loses nothing: a sample a slow reader missed is
#: sent again from the writer's history after the next heartbeat (seconds later), by when a
#: lockstep loop has published thousands more (1000 lost samples at the end of runs)
LOOP_QOS_DEPTH = 10000


def resolve_topic(name: str, node: str, namespace: str = "/") -> str:
    """The absolute name of a relative (``queue_length``) or private (``~/telemetry``) topic
    of ``node`` in ``namespace``, as ROS resolves it."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    if name.startswith("~/"):
        return f"{ns}/{node}/{name[2:]}"
    return name if name.startswith("/") else f"{ns}/{name}"


#: the simulated clock; a loop in a namespace remaps it into that namespace
#: (``-r /clock:=clock``), so two sim-time loops on one domain do not share a clock
CLOCK_TOPIC = "/clock"


def clock_topic(namespace: str = "") -> str:
    """The clock topic of a loop in ``namespace``: ``/clock``, or ``/<ns>/clock``."""
    ns = namespace.strip("/")
    return f"/{ns}/clock" if ns else CLOCK_TOPIC


def diagnostic_values(msg) -> dict:
    """The key/values of the first status of a ``DiagnosticArray``, numbers as floats.

    Works on a deserialised message object (rclpy or mcap_ros2), so it needs no
    ROS import.  Values that are not numbers stay strings.
    """
    if not msg.status:
        return {}
    return {kv.key: diagnostic_number(kv.value) for kv in msg.status[0].values}
