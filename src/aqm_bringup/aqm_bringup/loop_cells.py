"""The closed-loop cell of the sweeps (``aqm compare``, ``aqm validate``) and its metrics.

:func:`loop_cell` is a cell for :func:`aqm_bringup.runner.run_cells`: the three
nodes' values -> the closed loop in-process (:func:`plant_loop`, the trajectory
of ``aqm simulate`` bit for bit) -> :func:`run_metrics` and a decimated
trajectory.  Pure numpy (no rclpy).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = ["RUN_METRIC_UNITS", "run_metrics", "segment_metrics", "plant_loop", "adaptive_loop", "loop_cell"]


#: units of :func:`run_metrics` beyond :data:`aqm_bringup.metrics.METRIC_UNITS`
RUN_METRIC_UNITS = {"qdelay_p50": "s", "qdelay_p95": "s", "signal_rate": "signals/packet",
                    "signals": "signals", "timeouts": "events", "ise_after": "packets^2 s"}


def run_metrics(trace, q_ref: float, *, transient_end: float | None = None) -> dict[str, float]:
    """:func:`aqm_bringup.metrics.loop_metrics` plus the queueing delay, the signal rate, timeouts.

    ``settling_time`` is NaN also when the queue enters the 2 % band for good only
    in the last quarter of the run (a noisy queue that happens to end inside the
    band has not settled).  After the transient (t >= ``transient_end``; from the 2 % settling time, or
    half the run when the loop never settles, when it is None; half the run if
    fewer than two samples are left):

    - ``qdelay_p50``, ``qdelay_p95`` [s]: percentiles of the queueing delay q/C(t)
      (C the capacity in force);
    - ``signal_rate`` [signals per arriving packet]: congestion signals (marks +
      drops) per packet arriving at the queue.  Marks are the plant's ``marks``
      counter where it has one (per-flow, packet-level), else the fluid flow of
      marks sum_k p_k A_k dt_k (p_k in force over the sample, A_k the arrival
      rate); arrivals sum_k A_k dt_k;
    - ``signals``: the count of those signals;
    - ``ise_after`` [packets^2 s]: the ISE of loop_metrics over the intervals that start at or
      after the transient's end (the start-up overshoot, slow start on the packet plant, left out);

    and over the whole run ``timeouts`` (retransmission timeouts, where the plant
    reports them: NaN otherwise) and ``drops`` (as loop_metrics).
    """
    from .metrics import loop_metrics

    t = np.asarray(trace["t"], dtype=float)
    q = np.asarray(trace["q"], dtype=float)
    if transient_end is not None and np.count_nonzero(t >= transient_end) < 2:
        transient_end = float(t[0] + 0.5 * (t[-1] - t[0]))
    col = (lambda k: np.asarray(trace[k], dtype=float) if k in trace else None)
    m = loop_metrics(t, q, q_ref, p=col("p"), utilisation=col("utilisation"), drops=col("drops"),
                     transient_end=transient_end)
    settled = m["settling_time"]
    if math.isfinite(settled) and t[-1] - settled < 0.25 * (t[-1] - t[0]):
        m["settling_time"] = math.nan          # in the band only for the run's last quarter
    after = t >= m["transient_end"]
    if np.count_nonzero(after) < 2:
        after = t >= t[0] + 0.5 * (t[-1] - t[0])
    idx = np.flatnonzero(after)
    w = idx[idx < t.size - 1]                          # intervals [t_k, t_k+1) after the transient
    m["ise_after"] = float(np.sum((q[w] - q_ref) ** 2 * np.diff(t)[w]))
    C = col("C")
    if C is not None:
        d = q[idx] / C[idx]
        m["qdelay_p50"] = float(np.percentile(d, 50))
        m["qdelay_p95"] = float(np.percentile(d, 95))
    A, p = col("arrival_rate"), col("p")
    if A is not None and p is not None and idx.size >= 2:
        w = idx[:-1]                                   # intervals [t_k, t_k+1) inside the window
        dt = np.diff(t)[w]
        arrivals = float(np.sum(A[w] * dt))
        marks_c, drops_c = col("marks"), col("drops")
        marks = (float(marks_c[idx[-1]] - marks_c[idx[0]]) if marks_c is not None
                 else float(np.sum(p[w] * A[w] * dt)))
        drops = float(drops_c[idx[-1]] - drops_c[idx[0]]) if drops_c is not None else 0.0
        m["signals"] = marks + drops
        m["signal_rate"] = (marks + drops) / arrivals if arrivals > 0 else math.nan
    timeouts = col("timeouts")
    m["timeouts"] = float(timeouts[-1] - timeouts[0]) if timeouts is not None else math.nan
    return m


#: the estimates of the adaptive loop compared with the truth per segment (trace ``est.<q>``)
_ESTIMATED = (("N", 0), ("C", 1), ("Tp", 2), ("N_window", 0))


def segment_metrics(trace, plant: Mapping[str, Any], offset: float | None = None) -> dict[str, float]:
    """Per constant stretch of a step scenario, from ``offset`` s after its start to its end
    (issue 17: "after 10 s in each segment"): the queue's ``seg<i>_q_p5``, ``_q_p50``,
    ``_q_p95`` [packets]; with the adaptive loop's estimates in the trace also, per estimated
    quantity X (N, C, Tp and the window route's N_window), ``seg<i>_est_X`` (its median) and
    ``seg<i>_est_X_err`` (the largest relative error against the segment's truth, as a
    fraction).  Empty for a scenario without segments (the random one) or with one."""
    from .compare_defs import SEGMENT_OFFSET, segments

    segs = segments(plant)
    if len(segs) < 2:
        return {}
    offset = SEGMENT_OFFSET if offset is None else offset
    t = np.asarray(trace["t"], dtype=float)
    q = np.asarray(trace["q"], dtype=float)
    out: dict[str, float] = {}
    for i, (t0, t1, truth) in enumerate(segs):
        m = (t >= t0 + offset) & (t < t1)
        if not m.any():
            continue
        for pct in (5, 50, 95):
            out[f"seg{i}_q_p{pct}"] = float(np.percentile(q[m], pct))
        for name, j in _ESTIMATED:
            if "est." + name not in trace:
                continue
            x = np.asarray(trace["est." + name], dtype=float)[m]
            x = x[np.isfinite(x)]
            if x.size:
                out[f"seg{i}_est_{name}"] = float(np.median(x))
                out[f"seg{i}_est_{name}_err"] = float(np.max(np.abs(x / truth[j] - 1.0)))
    return out


def _decimate(trace, columns: Iterable[str], points: int) -> dict[str, list[float]]:
    """Every k-th sample of the columns (at most ``points`` of them), to 6 significant digits."""
    n = len(trace["t"])
    step = max(1, math.ceil(n / max(points, 1)))
    out = {}
    for key in columns:
        if key not in trace:
            continue
        x = np.asarray(trace[key], dtype=float)[::step]
        out[key] = [float(f"{v:.6g}") if math.isfinite(v) else None for v in x]
    return out


def _varies(x: np.ndarray) -> bool:
    x = x[np.isfinite(x)]
    return x.size > 1 and float(np.ptp(x)) > 0.0


def plant_loop(plant: Mapping[str, Any], controller: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The closed loop without the controller-state columns: the plant's telemetry and ``p``.

    The loop of :func:`aqm_bringup.closed_loop.simulate` (``tune=False``) through
    :meth:`aqm_plant.simulator.PlantSimulator.run`: ``p = law.update(t_k, q_k, head_sojourn_k, served_k)``
    (with the law's marking code) answers sample k and is in force from t_k on; the same trajectory bit for
    bit (tested), at about half the cost (no per-sample state rows).  Columns:
    the telemetry keys (the plant's ``p`` as ``p_plant``) and ``p``, the answers.
    """
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator

    duration = float(plant["duration"])
    if duration <= 0:
        raise ValueError("aqm_plant.duration = 0 (run forever) cannot be swept: give a duration > 0 s")
    law = make_law(controller)
    sim = PlantSimulator(plant)
    answers: list[float] = []

    def answer(sample) -> tuple[float, float]:
        p = law.update(sample["t"], sample["q"], sample.get("head_sojourn"), sample.get("served"))
        answers.append(p)
        return p, law.marking

    cols = sim.run(-(-sim.duration_ns // sim.sample_period_ns), answer)
    cols["p_plant"] = cols.pop("p")
    cols["p"] = np.array(answers, dtype=float)
    return cols


def adaptive_loop(config) -> tuple[dict[str, np.ndarray], int]:
    """The self-tuning loop of a stack config in-process (:func:`aqm_bringup.closed_loop.simulate`
    with the tuner's ``adapt`` on: the start-up design, the estimate from the telemetry, the
    retunes, the trajectory ``aqm run --adapt`` reproduces bit for bit): its columns (the
    telemetry, ``p`` the answers, ``ctl.*``, ``est.*``) and the number of retunes."""
    from .closed_loop import simulate
    from .stack_config import StackConfig

    values = {**config.values, "aqm_tuner": {**config.tuner, "adapt": True}}
    res = simulate(StackConfig(config.path, values))
    return res.trace.columns, len(res.trace.designs) - 1


def loop_cell(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The closed loop of one stack, in-process: metrics and a decimated trajectory.

    ``spec``: ``values`` ({node: {parameter: value}}, validated as a stack
    config would be; the controller runs its values as given, no tuner push;
    the loop is :func:`plant_loop`),
    ``q_ref`` [packets] (the metrics' set point), optional ``transient_end`` [s]
    and ``trace_points`` (default 1000); ``adapt`` true: the self-tuning loop
    (:func:`adaptive_loop`: the tuner's design and its retunes, not the controller's values).
    Returns ``{"metrics": run_metrics(...) and, on a step scenario, segment_metrics(...)
    (plus ``retunes`` of the adaptive loop), "trace": {"t", "q", "p", and "N", "C", "Tp"
    when they vary, the estimates "est.N", "est.C", "est.Tp" of the adaptive loop}}``.
    """
    from .stack_config import load_stack_config

    config = load_stack_config(None, spec["values"])
    retunes = None
    if spec.get("adapt"):
        trace, retunes = adaptive_loop(config)
    else:
        trace = plant_loop(config.plant, config.controller)
    metrics = run_metrics(trace, float(spec["q_ref"]), transient_end=spec.get("transient_end"))
    metrics.update(segment_metrics(trace, config.plant))
    if retunes is not None:
        metrics["retunes"] = float(retunes)
    cols = ["t", "q", "p"] + [k for k in ("N", "C", "Tp") if k in trace and _varies(trace[k])] + \
        [k for k in ("est.N", "est.C", "est.Tp") if k in trace]
    return {"metrics": metrics, "trace": _decimate(trace, cols, int(spec.get("trace_points", 1000)))}
