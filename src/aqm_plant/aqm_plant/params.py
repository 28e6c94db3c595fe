"""The plant's parameters (no ROS; the node declares them, ``aqm simulate`` validates them).

Every value is checked one by one by :func:`aqm_common.params.validate`; the rules
that involve several parameters (``sample_period`` a whole number of ``dt`` steps,
step lists of equal length, ``q_init <= buffer`` ...) are checked by
:func:`check_plant_values`, which :class:`aqm_plant.simulator.PlantSimulator`
calls before it builds anything, and again for every run-time change of the
network.  Only ``N``, ``C``, ``Tp`` (and the node's ``paused`` and ``pause_at``)
change at run time.

What the plant allocates is bounded: the delay histories hold at most
:data:`MAX_HISTORY_STEPS` dt steps of the longest round trip, the per-flow model
at most :data:`MAX_FLOWS` flows, and every time and rate has a finite range (so
that integer nanoseconds and the arithmetic stay finite).  A set of values that
would need more is refused with the reason and the allowed range of each value
involved.
"""

from __future__ import annotations

from typing import Any, Mapping

import math

from aqm_common.params import ParameterError, ParamSpec
from aqm_common.timeutil import sec_to_ns

from .flows import MAX_FLOWS, MAX_MARKS_IN_FLIGHT
from .router_queue import MAX_HISTORY_STEPS
from .scenarios import HOLD_DEFAULT, XI_MAX, robust_range

__all__ = ["PLANT_PARAMS", "RUNTIME_PARAMS", "MODELS", "MODEL_VALUES", "SCENARIOS", "check_plant_values", "flow_options",
           "MAX_HISTORY_STEPS", "MAX_FLOWS", "MAX_MARKS_IN_FLIGHT", "N_MAX", "C_MIN", "W_MAX_MAX", "TIME_MAX"]

MODELS = ("fluid", "flows", "packet", "linux")
#: plant values a model needs whatever a config says: the Linux model runs on the wall clock
#: only (the sweeps, whose configs are lockstep, add these to its cells)
MODEL_VALUES: dict[str, dict[str, Any]] = {"linux": {"real_time_factor": 1.0}}
SCENARIOS = ("constant", "steps", "paper_robustness")
#: the parameters that may change while the plant runs (effective from the next dt step)
RUNTIME_PARAMS = ("N", "C", "Tp")

#: largest N [flows] (fluid model; the per-flow model takes at most MAX_FLOWS)
N_MAX = 1e9
#: smallest C [packets/s] (1/C and q/C stay finite; the delay history bounds C further)
C_MIN = 1e-6
#: largest W_max [packets]
W_MAX_MAX = 1e9
#: largest simulated time [s] a parameter may name (duration, pause_at, step times,
#: pulse and redraw periods): integer nanoseconds stay far inside 64 bits
TIME_MAX = 1e9

_POS = dict(min=0.0, min_exclusive=True)
_NONNEG = dict(min=0.0)
_TIME = dict(min=0.0, max=TIME_MAX)


def _ro(name, default, description, unit="", **kw) -> ParamSpec:
    return ParamSpec(name, default, description, unit, read_only=True, **kw)


def _robust(quantity: str, unit: str, mean: float, variance: float, period: float,
            amplitude: float) -> list[ParamSpec]:
    q = quantity
    return [
        _ro(f"robust_{q}_mean", mean, f"paper_robustness: mean of {q}", unit, **_NONNEG),
        _ro(f"robust_{q}_variance", variance,
            f"paper_robustness: variance of the normal noise on {q} (std = sqrt(variance); "
            f"the noise is clipped to +-{XI_MAX:g} std)",
            (f"({unit})^2" if "/" in unit else f"{unit}^2") if unit else "", **_NONNEG),
        _ro(f"robust_{q}_period", period, f"paper_robustness: period of the pulse added to {q}",
            "s", min=0.0, min_exclusive=True, max=TIME_MAX),
        _ro(f"robust_{q}_amplitude", amplitude, f"paper_robustness: amplitude of the pulse added to {q}",
            unit),
    ]


def _steps(quantity: str, unit: str, **value_range) -> list[ParamSpec]:
    q = quantity
    return [
        _ro(f"step_{q}_times", (), f"steps: times at which {q} changes (increasing)", "s", **_TIME),
        _ro(f"step_{q}_values", (), f"steps: the new values of {q}, one per time", unit,
            **(value_range or _NONNEG)),
    ]


PLANT_PARAMS: list[ParamSpec] = [
    # the network (changeable at run time)
    ParamSpec("N", 40.0, "number of TCP flows (real in the fluid model; rounded, at least 1, "
              f"in the per-flow model, which simulates at most {MAX_FLOWS:g})", "flows",
              min=0.0, min_exclusive=True, max=N_MAX),
    ParamSpec("C", 250.0, "link capacity of the router", "packets/s", min=C_MIN),
    ParamSpec("Tp", 0.3, "propagation delay (round trip without queueing)", "s", **_NONNEG),
    # the router and the flows
    _ro("buffer", 1000.0, "router buffer: q is held in [0, buffer], what overflows is dropped",
        "packets", **_POS),
    _ro("W_max", 1000.0, "largest congestion window", "packets", min=1.0, max=W_MAX_MAX),
    _ro("Tp_spread", 0.0, "flows model: flow i has Tp_i = Tp + Tp_spread*(u_i - 1/2), "
        "u_i evenly spread in (0, 1)", "s", **_NONNEG),
    # the per-flow model's TCP behaviours (docs/plant.md, "The per-flow model"; off = the plain AIMD model)
    _ro("flows_once_per_rtt", False, "flows model: at most one window reduction per round trip (marks "
        "and losses), as TCP's CWR and fast-recovery states"),
    _ro("flows_whole_packets", True, "flows model: a flow sends floor(W) packets per round trip and a "
        "reduction leaves max(2, floor(W)/2) (TCP's ssthresh floor of 2 segments)"),
    _ro("flows_timeouts", False, "flows model: a loss (overflow, or an early drop with p above "
        "packet_drop_above) without three duplicate acks ends in a retransmission timeout (the flow "
        "idles, then slow start from W = 1); the flows start in slow start"),
    _ro("flows_min_rto", 1.0, "flows model: smallest retransmission timeout (ns-3's MinRto)", "s",
        min=0.0, min_exclusive=True, max=60.0),
    _ro("flows_red_spacing", True, "flows model: with RED's marking codes the router spaces its marks "
        "by Floyd's count (or wait), as the packet model's queue disc, instead of independent marks"),
    _ro("fluid_gain_scale", 1.0, "fluid model: the flows react to min(fluid_gain_scale * p, 1) where "
        "the router marks with p, so the linearised plant's gain is fluid_gain_scale times the paper "
        "model's at the same q0 and W0 (1 = the paper's model; a plant of known gain, for testing "
        "`aqm calibrate`); must be 1 with the other models", min=0.01, max=100.0),
    _ro("model", "fluid", "plant model: fluid (Misra-Gong-Towsley), flows (N individual flows), "
        "packet (N TCP flows on ns-3; needs `make ns3`) or linux (N kernel TCP flows through a "
        "userspace bottleneck, in real time; needs root, /dev/net/tun and a C compiler)", choices=MODELS),
    # the packet model (ns-3)
    _ro("packet_tcp", "newreno", "packet model: TCP congestion control", choices=("newreno", "cubic")),
    _ro("packet_ecn", True, "packet and linux models: the flows negotiate ECN (the router marks them; without "
        "ECN it drops)"),
    _ro("packet_drop_above", 1.0, "packet, flows and linux models: with p above this the router drops even "
        "ECN-capable packets (1 = always mark)", min=0.0, max=1.0),
    _ro("packet_size", 1500, "packet model: bytes of a full frame on the bottleneck (C counts "
        "these); the TCP payload is packet_size - 54", "bytes", min=100, max=65535),
    _ro("packet_start_spread", 1.0, "packet and linux models: the initial flows start at uniform random times "
        "in [0, packet_start_spread]", "s", min=0.0),
    _ro("flows_window", 2.0, "the telemetry's flows_seen is the number of flows open at the router "
        "now (by 5-tuple, from the first packet to the FIN or RST, or until silent flows_window "
        "seconds: longer than a round trip, in which every flow sends; the linux model reports its "
        "established connections)", "s", min=0.0, min_exclusive=True, max=3600.0),
    _ro("packet_rto", "ns3", "packet model: the senders' retransmission timer: 'ns3' (ns-3's RFC 6298 "
        "timer, RTO = SRTT + max(1 ms, 4 RTTVAR), at least 1 s) or 'linux' (as Linux sets it: RTO = SRTT "
        "+ max(200 ms, 4 RTTVAR), at least 200 ms; docs/plant.md); the other models ignore it",
        choices=("ns3", "linux")),
    # the Linux model (kernel TCP in network namespaces; docs/plant.md, "The Linux model")
    _ro("linux_tcp", "reno", "linux model: the senders' congestion control, set on each socket "
        "(TCP_CONGESTION)", choices=("reno", "cubic", "bbr")),
    _ro("linux_mtu", 1000, "linux model: the MTU of every link, so the size of a full packet on the "
        "bottleneck (C counts packets of this many bytes)", "bytes", min=576, max=1500),
    _ro("linux_rt_priority", 50, "linux model: SCHED_FIFO priority of the data plane where allowed "
        "(0 = normal scheduling)", min=0, max=99),
    _ro("linux_pin", True, "linux model: pin the data plane to the last CPU this process may use"),
    _ro("linux_ecn_overload", 0.9, "linux model: with p above this the router drops ECN-capable packets "
        "too (ECN overload protection, RFC 7567 4.2.1; without it a controller saturated at p = 1 "
        "can lock the loop: docs/plant.md; 1 = never)", min=0.0, max=1.0),
    # time
    _ro("dt", 0.001, "integration step", "s", min=1e-6, max=0.1),
    _ro("sample_period", 0.01, "period of the published samples (a whole number of dt steps)", "s",
        min=0.0, min_exclusive=True, max=10.0),
    _ro("real_time_factor", 1.0, "1 = wall clock, k > 1 = k times faster, 0 = lockstep with the "
        "controller", min=0.0, max=1e6),
    _ro("lockstep_timeout", 1.0, "lockstep: wall time to wait for the answer to a sample before "
        "going on with the last p (a miss)", "s", **_POS),
    _ro("wait_for_controller", 10.0, "wall time to wait at start-up for a controller (a subscriber "
        "of the samples and a publisher of answers) before sample 0, in lockstep and in real time "
        "(0 = do not wait)", "s", **_NONNEG),
    _ro("duration", 0.0, "simulated time after which the plant stops (0 = run until stopped)", "s",
        **_TIME),
    _ro("telemetry_decimation", 1, "publish ~/telemetry with every n-th sample, the first "
        "included (1: every sample, recorded in full; the loop topics are never decimated)",
        min=1, max=1_000_000),
    ParamSpec("paused", False, "hold simulated time: no sample is published and time does not "
              "advance until this is set false (at start-up: sample 0 waits for it; e.g. "
              "`aqm run` starts the plant paused until its recorder is connected)"),
    ParamSpec("pause_at", 0.0, "pause by itself (paused = true) at the first sample at or after "
              "this simulated time, before publishing it, and reset pause_at to 0 (0 = never); "
              "`aqm run` uses it to apply a retune at an exact simulated time", "s", **_TIME),
    # initial state
    _ro("q_init", 0.0, "initial queue length", "packets", **_NONNEG),
    _ro("W_init", 1.0, "initial congestion window of every flow", "packets", min=1.0),
    _ro("p_init", 0.0, "mark probability in force until the controller sends one (also the "
        "history before t = 0)", min=0.0, max=1.0),
    _ro("seed", 0, "seed of the per-flow model and of the random scenario", min=0, max=2**63 - 1),
    # scenarios
    _ro("scenario", "constant", "time variation of N, C, Tp", choices=SCENARIOS),
    *_steps("N", "flows", min=0.0, max=N_MAX), *_steps("C", "packets/s", min=C_MIN), *_steps("Tp", "s"),
    *_robust("N", "flows", 45.0, 30.0, 20.0, 10.0),
    *_robust("C", "packets/s", 250.0, 50.0, 60.0, 60.0),
    *_robust("Tp", "s", 0.8, 0.05, 20.0, 0.2),
    _ro("robust_duty", 0.5, "paper_robustness: fraction of each pulse period during which the "
        "pulse is on (Simulink's default 50 %)", min=0.0, max=1.0),
    _ro("robust_resample_period", HOLD_DEFAULT, "paper_robustness: the hold time of the random values: "
        "the noise is redrawn every this many seconds (Simulink Random Number block default 0.1 s; 5 s "
        "keeps TCP connections alive for many round trips, docs/plant.md); a whole number of dt steps", "s",
        min=0.0, min_exclusive=True, max=TIME_MAX),
    _ro("robust_Tp_slew", 0.0, "paper_robustness: Tp moves towards each new value at most this fast "
        "instead of jumping (0: jumps; 0.1 in the physical case, docs/plant.md)", "s/s", min=0.0, max=1e3),
]


def flow_options(values: Mapping[str, Any]) -> dict[str, Any]:
    """The :class:`aqm_plant.flows.FlowModel` keyword arguments of the ``flows_*`` parameters
    (and the router's ``packet_drop_above``)."""
    return dict(once_per_rtt=values["flows_once_per_rtt"], whole_packets=values["flows_whole_packets"],
                timeouts=values["flows_timeouts"], min_rto=values["flows_min_rto"],
                red_spacing=values["flows_red_spacing"], drop_above=values["packet_drop_above"])


def _whole_steps(name: str, seconds: float, dt_ns: int, dt: float) -> int:
    ns = sec_to_ns(seconds)
    if ns % dt_ns:
        raise ParameterError(f"{name} = {seconds!r} s is not a whole number of dt = {dt!r} s steps")
    return ns // dt_ns


def check_plant_values(values: Mapping[str, Any],
                       changed: Mapping[str, Any] | None = None) -> dict[str, int]:
    """Cross-parameter rules; raise :class:`ParameterError` naming the values.

    ``values`` is a complete set of validated values.  ``changed`` (optional)
    names the values a run-time change sets: a refusal then names that value and
    its allowed range with the others as they are.

    Returns the derived integers ``dt_ns``, ``sample_steps`` (dt steps per sample)
    and ``resample_steps`` (dt steps per redraw of the robustness noise; 0 when
    the scenario is not ``paper_robustness``).
    """
    dt = values["dt"]
    dt_ns = sec_to_ns(dt)
    if dt_ns <= 0 or abs(dt_ns - dt * 1e9) > 1e-6 * dt * 1e9:
        raise ParameterError(f"dt = {dt!r} s is not a whole number of nanoseconds")
    sample_steps = _whole_steps("sample_period", values["sample_period"], dt_ns, dt)
    if sample_steps < 1:
        raise ParameterError(f"sample_period = {values['sample_period']!r} s is shorter than dt = {dt!r} s")
    resample_steps = 0
    if values["scenario"] == "paper_robustness":
        resample_steps = _whole_steps("robust_resample_period", values["robust_resample_period"],
                                      dt_ns, dt)
        if resample_steps < 1:
            raise ParameterError(f"robust_resample_period = {values['robust_resample_period']!r} s "
                                 f"is shorter than dt = {dt!r} s")
    if values["q_init"] > values["buffer"]:
        raise ParameterError(f"q_init = {values['q_init']!r} packets exceeds buffer = "
                             f"{values['buffer']!r} packets")
    if values["W_init"] > values["W_max"]:
        raise ParameterError(f"W_init = {values['W_init']!r} packets exceeds W_max = "
                             f"{values['W_max']!r} packets")
    for q in RUNTIME_PARAMS:
        times, vals = values[f"step_{q}_times"], values[f"step_{q}_values"]
        if len(times) != len(vals):
            raise ParameterError(f"step_{q}_times has {len(times)} entries but step_{q}_values has "
                                 f"{len(vals)}: one value per time")
        for i in range(1, len(times)):
            if times[i] <= times[i - 1]:
                raise ParameterError(f"step_{q}_times = {list(times)!r} must be strictly increasing")
        if q in ("N", "C"):
            for i, v in enumerate(vals):
                if v <= 0.0:
                    raise ParameterError(f"step_{q}_values[{i}] = {v!r} is out of range: must be > 0")
    if values["fluid_gain_scale"] != 1.0 and values["model"] != "fluid":
        raise ParameterError(f"fluid_gain_scale = {values['fluid_gain_scale']!r} applies to the fluid "
                             f"model only: must be 1 with model = {values['model']!r}")
    _check_flow_count(values, changed)
    _check_history(values, changed)
    if values["model"] == "packet":
        from .packet import check_packet_values
        check_packet_values(values)
    elif values["model"] == "linux":
        from .linux import check_linux_values
        check_linux_values(values)
    return {"dt_ns": dt_ns, "sample_steps": sample_steps, "resample_steps": resample_steps}


# -- bounds on what the model allocates -----------------------------------------------------
_UNITS = {"N": "flows", "C": "packets/s", "Tp": "s"}


def _extremes(values: Mapping[str, Any], q: str, side: str) -> list[tuple[str, float]]:
    """The values quantity ``q`` (N, C, Tp) can take during the run, each with its name.

    ``side`` is ``"low"`` or ``"high"``: which end of the random scenario's range.
    """
    out = [(q, float(values[q]))]
    scenario = values["scenario"]
    if scenario == "steps":
        out += [(f"step_{q}_values[{i}]", float(x)) for i, x in enumerate(values[f"step_{q}_values"])]
    elif scenario == "paper_robustness":
        lo, hi = robust_range(values, q)
        if side == "low":
            out.append((f"robust_{q}_mean - {XI_MAX:g} sqrt(robust_{q}_variance) + "
                        f"min(robust_{q}_amplitude, 0) (the lowest {q} of paper_robustness)", lo))
        else:
            out.append((f"robust_{q}_mean + {XI_MAX:g} sqrt(robust_{q}_variance) + "
                        f"max(robust_{q}_amplitude, 0) (the highest {q} of paper_robustness)", hi))
    return out


def _check_flow_count(values: Mapping[str, Any], changed: Mapping[str, Any] | None) -> None:
    """N: at most N_MAX anywhere (the spec bounds the parameter itself), at most MAX_FLOWS
    flows in the per-flow model."""
    flows = values["model"] == "flows"
    for name, n in _extremes(values, "N", "high"):
        if flows and not n < MAX_FLOWS + 0.5:      # FlowModel.flow_count(n) > MAX_FLOWS
            raise ParameterError(
                f"{name} = {n!r} flows is out of range for the per-flow model (model = 'flows'): "
                f"must be <= {MAX_FLOWS:g} (each flow is simulated; the fluid model takes N up to "
                f"{N_MAX:g})")
        if not n <= N_MAX:
            raise ParameterError(f"{name} = {n!r} flows is out of range: must be <= {N_MAX:g}")
        W_max = values["W_max"]
        if flows and not n * W_max <= MAX_MARKS_IN_FLIGHT:
            raise ParameterError(
                f"{name} = {n!r} flows with W_max = {W_max:g} packets is too many for the per-flow "
                f"model: N * W_max must be <= {MAX_MARKS_IN_FLIGHT:g} (the marks in flight it may "
                f"have to keep), so N <= {math.floor(MAX_MARKS_IN_FLIGHT / W_max):g} with this "
                f"W_max, or W_max <= {_sig(MAX_MARKS_IN_FLIGHT / n, up=False):g} packets with this N")


def _sig(x: float, up: bool) -> float:
    """``x`` rounded to 5 significant digits, up or down (a printed bound that is allowed)."""
    if x <= 0.0 or not math.isfinite(x):
        return x
    f = 10.0 ** (math.floor(math.log10(x)) - 4)
    y = (math.ceil(x / f) if up else math.floor(x / f)) * f
    return float(f"{y:.5g}")


def _check_history(values: Mapping[str, Any], changed: Mapping[str, Any] | None) -> None:
    """The longest round trip must fit in the delay history: at most MAX_HISTORY_STEPS dt steps.

    The longest round trip is ``buffer / C + Tp`` with a full buffer (plus
    ``Tp_spread / 2`` in the per-flow model, whose flows have Tp_i up to that),
    with the lowest C and the highest Tp that the scenario can bring.
    """
    dt, buffer = values["dt"], values["buffer"]
    c_name, c_low = min(_extremes(values, "C", "low"), key=lambda e: e[1])
    tp_name, tp_high = max(_extremes(values, "Tp", "high"), key=lambda e: e[1])
    flows = values["model"] == "flows"
    extra = values["Tp_spread"] / 2.0 if flows else 0.0
    longest = buffer / c_low + tp_high + extra
    if longest / dt <= MAX_HISTORY_STEPS:   # the models' own test (router_queue)
        return
    limit = MAX_HISTORY_STEPS * dt
    term = "buffer/C + Tp" + (" + Tp_spread/2" if flows else "")
    why = (f"the longest round trip, {term} with a full buffer, must fit in the {limit:g} s of "
           f"delay history the plant keeps: {MAX_HISTORY_STEPS:g} steps of dt = {dt:g} s")
    spread = f", Tp_spread = {values['Tp_spread']:g} s" if flows else ""
    room = limit - tp_high - extra            # what buffer/C may use
    c_min = _sig(buffer / room, up=True) if room > 0.0 else math.inf
    tp_max = _sig(limit - buffer / c_low - extra, up=False)
    if changed and "C" in changed and c_name == "C":
        rng = (f"must be >= {c_min:g} packets/s" if room > 0.0 else "no C is large enough")
        raise ParameterError(f"C = {c_low!r} packets/s is out of range: {rng} with buffer = "
                             f"{buffer:g} packets, Tp = {tp_high:g} s{spread} ({why})")
    if changed and "Tp" in changed and tp_name == "Tp":
        rng = f"must be <= {tp_max:g} s" if tp_max >= 0.0 else "no Tp is small enough"
        raise ParameterError(f"Tp = {tp_high!r} s is out of range: {rng} with buffer = "
                             f"{buffer:g} packets, C = {c_low:g} packets/s{spread} ({why})")
    options = []
    if room > 0.0:
        options += [f"{c_name} >= {c_min:g} packets/s",
                    f"buffer <= {_sig(c_low * room, up=False):g} packets"]
    if tp_max > 0.0:
        options.append(f"{tp_name} <= {tp_max:g} s")
    if flows and values["Tp_spread"] > 0.0 and limit - buffer / c_low - tp_high > 0.0:
        options.append(f"Tp_spread <= {_sig(2 * (limit - buffer / c_low - tp_high), up=False):g} s")
    dt_min = _sig(longest / MAX_HISTORY_STEPS, up=True)
    if dt_min <= 0.1:
        options.append(f"dt >= {dt_min:g} s")
    fix = ("; allowed, with the other values as they are: " + ", or ".join(options)) if options else ""
    raise ParameterError(
        f"buffer = {buffer:g} packets, {c_name} = {c_low:g} packets/s and {tp_name} = {tp_high:g} "
        f"s{spread} give a longest round trip of {longest:.6g} s, too long ({why}){fix}")
