"""The closed loop in one process: plant model + control law (+ the tuner's design).

This is the reference the ROS loop is checked against and the fast path for
research sweeps.  It performs, sample by sample, exactly what the three nodes do
in lockstep mode:

1. the tuner designs for its nominal network and the controller starts with
   the pushed values (Kp, Ki, Kd, p_ff = p0, q_ref = q0, derivative filter);
2. at each sample time t_k the plant reports q(t_k); the law computes p from
   ``(ns_to_sec(t_k), q)`` (and its marking code); the plant applies both from
   t_k on and integrates to t_{k+1};
3. with the tuner's ``adapt`` on (issue 17), the tuner's self-tuning
   (:class:`aqm_tuner.selftune.SelfTuner`) takes every telemetry sample and, at each
   decision of its schedule, before the first sample at or after its time, may retune
   for the estimated network: the design, warm-started from the newest, goes to the
   law before that sample, as the tuner node holds a lockstep plant at that sample
   until its push is live (``hold_plant``).

Same parameters and random seed, same floating-point operations in the same
order: the ROS lockstep run reproduces this trajectory bit for bit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from aqm_common.params import ParameterError
from aqm_common.timeutil import ns_to_sec

from aqm_tuner.params import controller_values, design_inputs, design_kwargs
from .stack_config import StackConfig
from .trace import Trace, rows_to_columns, sample_row

#: the most samples one run of the loop verbs may have (``aqm simulate`` keeps the
#: whole trace in memory, ``aqm run`` the recording read back)
MAX_LOOP_SAMPLES = 1_000_000


def check_loop_duration(plant: Mapping[str, Any], verb: str = "simulate") -> int:
    """The number of samples of a run of ``plant['duration']``; ParameterError if it is no run.

    A run has at least 2 samples (the metrics need two) and at most
    :data:`MAX_LOOP_SAMPLES`; ``duration`` = 0 (the plant node's "run until
    stopped") is not a run of ``aqm simulate`` or ``aqm run``.
    """
    duration, period = float(plant["duration"]), float(plant["sample_period"])
    lo, hi = 2 * period, MAX_LOOP_SAMPLES * period
    allowed = (f"must be in [{lo:g}, {hi:g}] s for aqm {verb} (2 to {MAX_LOOP_SAMPLES} samples "
               f"of sample_period = {period:g} s)")
    if duration == 0:
        raise ParameterError(f"duration = 0 (the plant's 'run until stopped') is not a run: {allowed}; "
                             "give --duration S")
    if not lo <= duration <= hi:      # NaN too
        raise ParameterError(f"duration = {duration!r} s is out of range: {allowed}")
    return math.ceil(duration / period - 1e-9)


@dataclass
class RetuneOutcome:
    """A retune event of the in-process loop (the fields of :class:`aqm_bringup.orchestrate.Event`)."""

    #: requested simulated time [s]
    at: float
    #: the sample time it was applied at (the first sample at or after ``at``) [s]
    applied_at: float
    label: str
    values: dict[str, float]
    #: "accepted" or "refused: <reason>"
    outcome: str

    def __str__(self) -> str:
        return f"t = {self.applied_at:g} s: {self.label} {self.outcome}"


@dataclass
class LoopResult:
    """An in-process run: the trace, the start-up design and controller values, the retunes."""

    trace: Trace
    #: the design the controller starts with (``DesignResult.to_dict()``), None untuned
    design: dict[str, Any] | None
    #: the controller's parameters at start (after the tuner's push)
    controller: dict[str, Any]
    #: wall-clock time of the run [s]
    seconds: float = 0.0
    events: list[RetuneOutcome] = field(default_factory=list)
    #: the adaptive loop's decisions that retuned or found the told network wrong
    #: (:func:`decision_record`); empty without ``adapt``
    decisions: list[dict] = field(default_factory=list)


#: the trace columns of the online estimate (adaptive runs): ``est.<key>`` for these keys of
#: :meth:`aqm_tuner.estimator.NetworkEstimate.values`
ESTIMATE_COLUMNS = ("N", "N_se", "C", "C_se", "Tp", "Tp_se", "N_window", "N_state", "C_state", "Tp_state")


def decision_record(d) -> dict[str, Any]:
    """A JSON-ready record of a :class:`aqm_tuner.selftune.Decision` (both loop verbs report it)."""
    return {"t": d.t, "retune": d.retune.to_dict() if d.retune is not None else None,
            "guard": d.finding.to_dict() if d.finding is not None else None}


def tuned_controller_values(config: StackConfig, tune: bool = True) -> tuple[dict[str, Any], dict | None]:
    """The controller's parameters after the tuner's push (if ``tune``), and the design.

    A network the tuner cannot design for raises :class:`ParameterError` with the reason.
    """
    values = dict(config.controller)
    if not tune or not config.tuner["auto_push"]:
        return values, None
    from aqm_tuner.design import design

    try:
        result = design(**design_inputs(config.tuner)).to_dict()
    except ParameterError:
        raise
    except (ValueError, ArithmeticError) as exc:
        tu = config.tuner
        raise ParameterError(f"the tuner cannot design for N = {tu['N']!r}, C = {tu['C']!r}, "
                             f"Tp = {tu['Tp']!r}, q0 = {tu['q0']!r}: {exc}") from None
    values.update(controller_values(result, config.tuner))
    return values, result


class _Columns:
    """Trace rows gathered into numeric columns a block at a time (a few hundred bytes
    per sample instead of a dict per sample); a key missing from a row is NaN there."""

    BLOCK = 4096

    def __init__(self) -> None:
        self._rows: list[dict[str, Any]] = []
        self._blocks: list[dict[str, np.ndarray]] = []

    def append(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.BLOCK:
            self._blocks.append(rows_to_columns(self._rows))
            self._rows = []

    def columns(self) -> dict[str, np.ndarray]:
        blocks = self._blocks + ([rows_to_columns(self._rows)] if self._rows else [])
        keys: dict[str, None] = {}
        for b in blocks:
            keys.update(dict.fromkeys(b))
        out = {}
        for k in keys:
            out[k] = np.concatenate([b[k] if k in b else np.full(len(next(iter(b.values()))), np.nan)
                                     for b in blocks])
        return out


def simulate(config: StackConfig, *, tune: bool = True,
             retunes: list[tuple[float, dict[str, float]]] = (),
             progress: Callable[[float, float], None] | None = None) -> LoopResult:
    """Run the loop until the plant's ``duration``; return the trace and the design(s).

    ``retunes``: ``(T [s], {"N": .., "C": .., "Tp": ..})`` — at the first sample at or
    after T the tuner's parameters change, it designs anew and the controller gets
    the new values before that sample, as ``aqm run --retune-at`` does in lockstep
    (where the plant pauses at T for it).  A refused retune changes nothing.

    With the tuner's ``adapt`` true (and ``tune``) the loop is the self-tuning one of the
    module docstring: the trace gets the estimate's columns (:data:`ESTIMATE_COLUMNS`
    as ``est.*``), every retune is a design of the run, and ``decisions`` lists the
    decisions that retuned or in which the guard found the told network wrong.
    """
    from aqm_common.params import validate_all
    from aqm_common.timeutil import sec_to_ns
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator

    from aqm_tuner.design import design
    from aqm_tuner.params import TUNER_PARAMS
    from aqm_tuner.selftune import SelfTuner, told_network

    duration = float(config.plant["duration"])
    check_loop_duration(config.plant)
    start = time.perf_counter()
    ctl_values, result = tuned_controller_values(config, tune)
    law = make_law(ctl_values)
    sim = PlantSimulator(config.plant)
    tuner = dict(config.tuner)
    pending = sorted(((sec_to_ns(at), float(at), dict(v)) for at, v in retunes), key=lambda e: e[0])
    designs = [(0.0, result)] if result is not None else []
    whys = ["start-up"] if result is not None else []
    events: list[RetuneOutcome] = []
    decisions: list[dict] = []
    rows = _Columns()
    next_report = 0.0
    selftune = None
    if result is not None and tuner["adapt"]:
        selftune = SelfTuner(tuner)
        selftune.designed(result, tuner)
    while not sim.finished:
        t_ns = sim.t_ns
        if selftune is not None and selftune.due(t_ns):
            d = selftune.decide(told_network(tuner), tuner["q0"], t_ns)
            if d.retunes:
                request = d.request_values(tuner)
                try:
                    new = design(**design_inputs(request), previous=designs[-1][1]).to_dict()
                except (ValueError, ArithmeticError):
                    selftune.failed()
                else:
                    law.set_params(controller_values(new, request))
                    designs.append((ns_to_sec(t_ns), new))
                    whys.append(d.why())
                    selftune.designed(new, request)
            if d.retunes or d.finding is not None:
                decisions.append(decision_record(d))
        while pending and t_ns >= pending[0][0]:
            _, at, changes = pending.pop(0)
            event = RetuneOutcome(at, ns_to_sec(t_ns),
                                  "retune " + ", ".join(f"{k} = {v:g}" for k, v in changes.items()),
                                  changes, "accepted")
            events.append(event)
            try:
                candidate = {**tuner, **validate_all(TUNER_PARAMS, changes)}
                # warm-started from the newest design, as the tuner node does (bit for bit)
                previous = designs[-1][1] if designs else None
                new = design(**design_inputs(candidate), previous=previous).to_dict()
            except (ValueError, ArithmeticError) as exc:    # ParameterError is a ValueError
                event.outcome = f"refused: {exc}"
                continue
            tuner = candidate
            law.set_params(controller_values(new, tuner))
            designs.append((ns_to_sec(t_ns), new))
            whys.append("parameter change " + ", ".join(f"{k}={v!r}" for k, v in changes.items()))
            if selftune is not None:
                selftune.designed(new, tuner)
        sample = sim.sample()
        p = law.update(ns_to_sec(t_ns), sample["q"], sample.get("head_sojourn"), sample.get("served"))
        sim.set_mark_probability(p, law.marking)
        row = sample_row(t_ns, sample, p, law.state())
        if selftune is not None:
            est = selftune.observe(sample).values()
            for k in ESTIMATE_COLUMNS:
                row["est." + k] = est[k]
        rows.append(row)
        sim.advance()
        if progress is not None and ns_to_sec(t_ns) >= next_report:
            progress(ns_to_sec(t_ns), duration)
            next_report += max(duration / 20.0, 1.0)
    trace = Trace(rows.columns(), designs, whys=whys)
    return LoopResult(trace, result, ctl_values, time.perf_counter() - start, events, decisions)


#: the paper's nominal network (N, C, Tp, q0) and its two published PID points (Kp, Ki, Kd)
PAPER_NOMINAL = (50.0, 300.0, 0.2, 100.0)
#: the paper's published PID points (its section 4): Kp [1/packet], Ki [1/(packet s)], Kd [s/packet]
PAPER_OPTIMUM = (3.845e-3, 1.48e-3, 2.091e-3)        # r1 = 3.15
PAPER_REMARK_POINT = (1.221e-3, 1.024e-3, 2.054e-4)  # r1 = 1
PAPER_POINTS = {
    "paper's optimum (r1 = 3.15)": PAPER_OPTIMUM,
    "paper's remark point (r1 = 1)": PAPER_REMARK_POINT,
}


def paper_comparison(config: StackConfig, design: dict[str, Any]) -> list[dict[str, Any]]:
    """The tuner's design and the paper's published PID points on the same plant, in-process.

    Only for the paper's nominal network (the published gains were designed for it).
    Each row: label, gains, Psi of the tuner's loop model at those gains, stability,
    and the closed-loop metrics of an in-process run on the configured plant.
    """
    from aqm_tuner.design import evaluate
    from .metrics import loop_metrics

    tu = config.tuner
    if (tu["N"], tu["C"], tu["Tp"], tu["q0"]) != PAPER_NOMINAL:
        return []
    K = design["operating_point"]["K"]
    R0 = design["operating_point"]["R0"]
    kw = {k: v for k, v in design_kwargs(tu).items() if k not in ("N", "C", "Tp", "q0")}
    kw["derivative_filter_tc"] = design["loop"]["derivative_filter_tc"]     # the one it chose
    g = design["gains"]
    points = {"tuner's design": (g["Kp"], g["Ki"], g["Kd"]), **PAPER_POINTS}
    # the controller as the tuner sets it up (p_ff, q_ref, filter), with each point's gains
    base = {**config.controller, **controller_values(design, tu)}
    rows = []
    for label, (kp, ki, kd) in points.items():
        ev = evaluate(K * ki, K * kp, K * kd + R0, *PAPER_NOMINAL, **kw)
        values = {**base, "kp": kp, "ki": ki, "kd": kd}
        cfg = StackConfig(config.path, {**config.values, "aqm_pid_controller": values})
        trace = simulate(cfg, tune=False).trace
        m = loop_metrics(trace["t"], trace["q"], tu["q0"])
        rows.append({"controller": label, "Kp": kp, "Ki": ki, "Kd": kd, "psi": ev.psi,
                     "stable": bool(ev.stable), **m})
    return rows
