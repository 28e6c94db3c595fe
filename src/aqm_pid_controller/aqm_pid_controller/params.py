"""Parameters of the controller: one table for the node, the in-process simulator and the docs.

Pure Python (no rclpy).  The node declares :data:`SPECS` with
:class:`aqm_common.ros.NodeParameters` and uses :func:`check` as its
cross-parameter veto; :func:`aqm_pid_controller.registry.make_law` validates with
the same table, so a value the node refuses is refused in ``aqm simulate`` with
the same message.

Units: q and the thresholds in packets, times in seconds, p dimensionless in
[0, 1]; ``kp`` [1/packet], ``ki`` [1/(packet s)], ``kd`` [s/packet] act on
e = q - q_ref.  The gains' defaults are the paper's optimum (Kp = 3.845e-3,
Ki = 1.48e-3, Kd = 2.091e-3, for q0 = 100 packets on N = 50, C = 300
packets/s, Tp = 0.2 s).

Every number has a finite range (docs/controller.md, "Bounded arithmetic"): with
q <= q_max <= Q_LIMIT, gains within GAIN_LIMIT, times within TIME_LIMIT and
capacities within [C_MIN, Q_LIMIT], every intermediate result of every law is a
finite double, whatever the samples.
"""

from __future__ import annotations

from typing import Any, Mapping

from aqm_common.params import ParamSpec

__all__ = ["SPECS", "LAWS", "ANTI_WINDUP", "RED_SPACING", "PIE_QDELAY", "check", "GAIN_LIMIT", "Q_LIMIT",
           "TIME_LIMIT", "C_MIN", "I_LIMIT"]

#: the control laws selectable with ``law``
LAWS = ("pid", "pi_hollot", "pie", "red")
#: anti-windup strategies (the first three as in ros2_control's control_toolbox; the *_pi
#: ones judge the saturation of the output without its derivative term: docs/controller.md)
ANTI_WINDUP = ("back_calculation", "conditional_integration", "none", "back_calculation_pi",
               "conditional_integration_pi")
#: how a router that marks packet by packet spaces RED's marks (docs/controller.md)
RED_SPACING = ("count", "wait", "none")
#: PIE's queue-delay estimators (docs/controller.md): the sojourn time the plant measures (what
#: ns-3's PieQueueDisc and Linux's sch_pie use by default), q/C with the configured C, and
#: q over the dequeue rate measured from the plant's served-packet count (RFC 8033 5.2)
PIE_QDELAY = ("sojourn", "capacity", "dequeue_rate")

#: largest |gain| (kp, ki, kd, pi.a, pi.b, pie.alpha, pie.beta); a gain of 1 per packet
#: already saturates p with one packet of error
GAIN_LIMIT = 1e3
#: largest queue [packets] any parameter may name (q_max, q_ref, RED's thresholds, C)
Q_LIMIT = 1e12
#: largest time [s] (time constants, periods, targets; stale_timeout)
TIME_LIMIT = 3600.0
#: smallest capacity C [packets/s] (PIE's q/C stays finite)
C_MIN = 1e-3
#: largest |i_min|, |i_max| [p]
I_LIMIT = 1e9

_GAIN = {"min": -GAIN_LIMIT, "max": GAIN_LIMIT}
_TIME = {"min": 0.0, "max": TIME_LIMIT}

SPECS = [
    ParamSpec("law", "pid", "control law: the paper's PID or a baseline (Hollot's PI, PIE per "
              "RFC 8033, RED); fixed at start-up", choices=LAWS, read_only=True),
    # --- PID (and the PI's gains) ---------------------------------------------------
    ParamSpec("kp", 3.845e-3, "proportional gain Kp on e = q - q_ref", unit="1/packet", **_GAIN),
    ParamSpec("ki", 1.48e-3, "integral gain Ki on e (Ki < 0 never stabilises)", unit="1/(packet s)",
              min=0.0, max=GAIN_LIMIT),
    ParamSpec("kd", 2.091e-3, "derivative gain Kd on q (or e)", unit="s/packet", **_GAIN),
    ParamSpec("q_ref", 100.0, "queue set point q_ref (the paper's q0; at most q_max)", unit="packets",
              min=0.0, max=Q_LIMIT),
    ParamSpec("p_ff", 0.0, "feed-forward added to the PID output, e.g. the operating point's "
              "p0 = 2/W0^2 (set by the tuner)", min=0.0, max=1.0),
    ParamSpec("derivative_filter_tc", 0.05, "time constant Tf of the derivative's first-order "
              "filter (0: unfiltered backward difference)", unit="s", **_TIME),
    ParamSpec("derivative_on", "measurement", "signal the derivative acts on: 'measurement' "
              "(q; a q_ref change gives no derivative kick) or 'error' (e)",
              choices=("measurement", "error")),
    ParamSpec("p_min", 0.0, "lower output limit of p (every law)", min=0.0, max=1.0),
    ParamSpec("p_max", 1.0, "upper output limit of p (every law)", min=0.0, max=1.0),
    ParamSpec("anti_windup", "back_calculation", "anti-windup strategy of the PID's integral "
              "term; the *_pi strategies judge the saturation of the output without the "
              "derivative term (the noise's way in)", choices=ANTI_WINDUP),
    ParamSpec("tracking_tc", 0.0, "tracking time constant Tt of back_calculation (0: "
              "sqrt(kd/ki) if kd > 0, else kp/ki, as control_toolbox, at most 3600 s)", unit="s",
              **_TIME),
    ParamSpec("median_rate", 0.0, "rate of the PID's median correction: the set point the "
              "PID acts on is q_ref + o, o moving by median_rate per second towards the side the "
              "queue sample is not on (q < q_ref: up), within [-q_ref, q_ref], so that the median "
              "of q (not the mean, which the integral alone holds) settles at q_ref (0: off, the "
              "paper's law)", unit="packets/s", min=0.0, max=Q_LIMIT),
    ParamSpec("i_min", -1.0, "lower limit of the integral term (in units of p, separate from "
              "p_min)", min=-I_LIMIT, max=I_LIMIT),
    ParamSpec("i_max", 1.0, "upper limit of the integral term (in units of p, separate from "
              "p_max)", min=-I_LIMIT, max=I_LIMIT),
    # --- the input (every law) -----------------------------------------------------
    ParamSpec("q_max", 1e9, "largest queue sample accepted: a sample above it is invalid, like "
              "NaN (ignored, counted, answered with the held p)", unit="packets", min=0.0,
              min_exclusive=True, max=Q_LIMIT),
    # --- delay awareness (every law) ------------------------------------------------
    ParamSpec("stale_timeout", 1.0, "no valid queue sample for longer than this switches to the "
              "fail-safe; a longer gap between sample stamps restarts the law's integration",
              unit="s", min=0.0, min_exclusive=True, max=TIME_LIMIT),
    ParamSpec("failsafe", "hold", "fail-safe output while the input is stale: 'hold' the last p "
              "or publish 'value' = failsafe_p", choices=("hold", "value")),
    ParamSpec("failsafe_p", 0.0, "fail-safe p for failsafe = 'value'", min=0.0, max=1.0),
    # --- the node -------------------------------------------------------------------
    ParamSpec("plant_telemetry_topic", "aqm_plant/telemetry", "the plant's telemetry (relative: "
              "resolved in the controller's namespace); a controller that starts while a loop "
              "runs takes over from the p in force there, bumplessly ('': start from zero "
              "state)", read_only=True),
    ParamSpec("takeover_wait", 5.0, "a controller that starts while a loop runs (its first sample "
              "stamped after t = 0) and has not yet heard the plant's telemetry leaves its first "
              "samples unanswered for up to this long, so that the plant keeps its p until the "
              "take-over (discovery matches telemetry and samples in either order, one of them up "
              "to a writer's heartbeat, 3 s, late); then "
              "it starts from the zero state (0: no wait)", unit="s (wall)", min=0.0,
              max=TIME_LIMIT),
    ParamSpec("design_network", [0.0, 0.0, 0.0, 0.0], "the network the gains were designed for, "
              "[N, C, Tp, q0] (flows, packets/s, s, packets): the tuner sets it with the gains, and a "
              "restarted tuner adopts it instead of overwriting a run-time retune (all 0: not "
              "set by a tuner)", min=0.0, max=1e12, min_length=4, max_length=4),
    ParamSpec("state_decimation", 1, "publish ~/state after every n-th answer (1: every "
              "sample, recorded in full)", min=1, max=1_000_000),
    # --- Hollot et al.'s discrete PI ------------------------------------------------
    ParamSpec("sample_period", 0.01, "sample period T from which pi_hollot derives "
              "a = kp + ki T/2, b = kp - ki T/2 (the plant's sample period)", unit="s", min=0.0,
              min_exclusive=True, max=TIME_LIMIT),
    ParamSpec("pi.a", 0.0, "Hollot's PI coefficient a (pi.a = pi.b = 0: derive from kp, ki, "
              "sample_period)", unit="1/packet", **_GAIN),
    ParamSpec("pi.b", 0.0, "Hollot's PI coefficient b (pi.a = pi.b = 0: derive from kp, ki, "
              "sample_period)", unit="1/packet", **_GAIN),
    # --- PIE (RFC 8033) and RED -----------------------------------------------------
    ParamSpec("C", 300.0, "link capacity known to the controller: PIE's queue delay q/C, "
              "RED's packet arrivals per sample", unit="packets/s", min=C_MIN, max=Q_LIMIT),
    ParamSpec("pie.target", 0.015, "PIE's target queue delay QDELAY_REF", unit="s", min=0.0,
              min_exclusive=True, max=TIME_LIMIT),
    ParamSpec("pie.t_update", 0.015, "PIE's update period T_UPDATE", unit="s", min=1e-4,
              max=TIME_LIMIT),
    ParamSpec("pie.alpha", 0.125, "PIE's weight alpha of the delay error (RFC 8033 default; "
              "scaled automatically with drop_prob)", unit="1/s", min=0.0, max=GAIN_LIMIT),
    ParamSpec("pie.beta", 1.25, "PIE's weight beta of the delay trend (RFC 8033 default; "
              "scaled automatically with drop_prob)", unit="1/s", min=0.0, max=GAIN_LIMIT),
    ParamSpec("pie.max_burst", 0.15, "PIE's burst allowance MAX_BURST", unit="s", **_TIME),
    ParamSpec("pie.cap_drop_adjustment", True, "PIE: limit an increase of drop_prob to 0.02 "
              "per update once drop_prob >= 0.1 (RFC 8033 section 5.5)"),
    ParamSpec("pie.qdelay_estimator", "sojourn", "PIE's queue-delay estimate: 'sojourn' (the "
              "plant's sojourn time of the packet leaving its queue, queue_length point.y: what "
              "ns-3's PieQueueDisc and Linux's sch_pie use by default), 'capacity' (q/C with the "
              "configured C) or 'dequeue_rate' (q over the dequeue rate measured from the plant's "
              "served packets, point.z; RFC 8033 section 5.2)", choices=PIE_QDELAY),
    ParamSpec("pie.dq_threshold", 16384.0 / 1500.0, "PIE's dequeue-rate estimator: queue length that "
              "starts a measurement cycle, and packets served that end it (RFC 8033's 16 KB in "
              "1500-byte packets)", unit="packets", min=0.0, min_exclusive=True, max=Q_LIMIT),
    ParamSpec("pie.dq_weight", 0.5, "PIE's dequeue-rate estimator: weight of a new measurement in "
              "the average rate (ns-3's PieQueueDisc 0.5; Linux's sch_pie 1/8)", min=0.0,
              min_exclusive=True, max=1.0),
    ParamSpec("red.w_q", 0.002, "RED's queue weight w_q per packet arrival", min=0.0, max=1.0,
              min_exclusive=True),
    ParamSpec("red.min_th", 5.0, "RED's min_th", unit="packets", min=0.0, max=Q_LIMIT),
    ParamSpec("red.max_th", 15.0, "RED's max_th", unit="packets", min=0.0, min_exclusive=True,
              max=Q_LIMIT),
    ParamSpec("red.max_p", 0.1, "RED's max_p (p_b at avg = max_th)", min=0.0, max=1.0),
    ParamSpec("red.gentle", True, "RED's gentle mode: p_b rises from max_p to 1 over "
              "[max_th, 2 max_th] instead of jumping to 1"),
    ParamSpec("red.spacing", "count", "how a router that marks packet by packet spaces RED's "
              "marks (sent with every answer, mark_probability point.y): 'count' (Floyd and "
              "Jacobson's p_a = p_b/(1 - count p_b)), 'wait' (ns-3's Wait option) or 'none' "
              "(independent marks with p_b)", choices=RED_SPACING),
]


def check(candidate: Mapping[str, Any], changed: Mapping[str, Any] | None = None) -> str | None:
    """Cross-parameter rules of a complete candidate set; ``None`` or the reason it is refused.

    ``changed`` (the values being set) is accepted for the
    :class:`aqm_common.ros.NodeParameters` veto signature; every rule is
    checked on the whole candidate, so a set that would break a rule is
    refused whichever member of the pair it changes.
    """
    c = candidate
    if c["p_min"] > c["p_max"]:
        return f"p_min = {c['p_min']!r} must not exceed p_max = {c['p_max']!r}"
    if not c["i_min"] < c["i_max"]:
        return (f"i_min = {c['i_min']!r} must be below i_max = {c['i_max']!r} "
                "(equal limits would pin the integral term; set ki = 0 to switch it off)")
    if not c["red.min_th"] < c["red.max_th"]:
        return f"red.min_th = {c['red.min_th']!r} must be below red.max_th = {c['red.max_th']!r}"
    if c["q_ref"] > c["q_max"]:
        return f"q_ref = {c['q_ref']!r} must not exceed q_max = {c['q_max']!r}"
    if c["failsafe"] == "value" and not c["p_min"] <= c["failsafe_p"] <= c["p_max"]:
        return (f"failsafe_p = {c['failsafe_p']!r} is outside the output limits "
                f"[p_min, p_max] = [{c['p_min']!r}, {c['p_max']!r}]")
    return None
