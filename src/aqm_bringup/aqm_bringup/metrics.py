"""Closed-loop performance metrics of a sampled queue trajectory (pure numpy).

All metrics refer to the set-point ``q0`` [packets] and the samples ``t`` [s],
``q`` [packets] (one per controller sample):

- rise time: from the first sample at 10 % to the first at 90 % of the way from
  the initial queue to ``q0`` [s];
- settling time: the first sample time after which ``|q - q0|`` stays within
  2 % of ``|q0 - q_init|`` (2 % of ``q0`` when they coincide) [s]; NaN if the
  run ends outside the band, or enters it for good only in the last quarter of
  the run (``aqm compare``'s rule: on a noisy plant a loop that happens to sit
  in the band for its last samples has not settled);
- overshoot: the largest excursion beyond ``q0`` in the direction of the step,
  in % of the step;
- ISE: the integral of ``(q - q0)^2`` over the whole run [packets^2 s];
- after the transient (from the settling time, or from half the run if the loop
  never settles, or from ``transient_end`` when given): the steady-state error
  (mean of ``q - q0``), the queue's min/max and its 5/50/95 % percentiles, the
  mean utilisation, marking probability and mark rate.  ``transient_end`` and
  ``window_samples`` say which window that was; :func:`window_rule` says why.

Issue 18, defect 9: the window started at the settling time without the
last-quarter rule, so on the packet plant a run that 'settled' at t = 99.7 s of
100 reported its percentiles over 1-28 samples (p5-p95 99-101.7 where the same
gains give 83-110 over t >= 50 s).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

__all__ = ["loop_metrics", "METRIC_UNITS", "window_rule", "LAST_QUARTER"]

#: a settling time later than this fraction of the run counts as none
LAST_QUARTER = 0.75

METRIC_UNITS = {
    "rise_time": "s", "settling_time": "s", "overshoot": "%", "ise": "packets^2 s",
    "steady_state_error": "packets", "q_min": "packets", "q_max": "packets",
    "q_p5": "packets", "q_p50": "packets", "q_p95": "packets", "utilisation": "1",
    "mean_p": "1", "mark_rate": "marks/s", "drops": "packets", "transient_end": "s",
    "duration": "s", "samples": "1", "window_samples": "1",
}


def _first_crossing(t: np.ndarray, x: np.ndarray, level: float, rising: bool) -> float:
    hit = np.flatnonzero(x >= level) if rising else np.flatnonzero(x <= level)
    return float(t[hit[0]]) if hit.size else math.nan


def loop_metrics(t, q, q0: float, *, q_init: float | None = None, p=None, utilisation=None,
                 mark_rate=None, drops=None, transient_end: float | None = None) -> dict[str, float]:
    """Metrics of one run; optional per-sample arrays add the p/utilisation/mark rows."""
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if t.shape != q.shape or t.ndim != 1 or t.size < 2:
        raise ValueError(f"t and q must be 1-D arrays of the same length >= 2 (got {t.shape}, {q.shape})")
    if not np.all(np.diff(t) > 0):
        raise ValueError("sample times must be strictly increasing")
    q_init = float(q[0] if q_init is None else q_init)
    step = q0 - q_init
    rising = step >= 0
    band = 0.02 * (abs(step) if step != 0 else abs(q0))

    if step != 0:
        rise = _first_crossing(t, q, q_init + 0.9 * step, rising) - _first_crossing(
            t, q, q_init + 0.1 * step, rising)
        excursion = (q.max() - q0) if rising else (q0 - q.min())
        overshoot = max(0.0, 100.0 * excursion / abs(step))
    else:
        rise, overshoot = math.nan, math.nan

    outside = np.flatnonzero(np.abs(q - q0) > band)
    if outside.size == 0:
        settling = float(t[0])
    elif outside[-1] == q.size - 1:
        settling = math.nan
    else:
        settling = float(t[outside[-1] + 1])
    if math.isfinite(settling) and settling > t[0] + LAST_QUARTER * (t[-1] - t[0]):
        settling = math.nan       # in the band only for the run's last quarter: not settled

    dt = np.diff(t)
    ise = float(np.sum((q[:-1] - q0) ** 2 * dt))

    if transient_end is None:
        transient_end = settling if math.isfinite(settling) else float(t[0] + 0.5 * (t[-1] - t[0]))
    after = t >= transient_end
    if after.sum() < 2:
        transient_end = float(t[0] + 0.5 * (t[-1] - t[0]))
        after = t >= transient_end
    qa = q[after]

    out = {
        "rise_time": float(rise), "settling_time": settling, "overshoot": float(overshoot),
        "ise": ise, "steady_state_error": float(np.mean(qa - q0)),
        "q_min": float(qa.min()), "q_max": float(qa.max()),
        "q_p5": float(np.percentile(qa, 5)), "q_p50": float(np.percentile(qa, 50)),
        "q_p95": float(np.percentile(qa, 95)),
        "transient_end": float(transient_end), "duration": float(t[-1] - t[0]), "samples": float(t.size),
        "window_samples": float(np.count_nonzero(after)),
    }
    # (NaN where a series was not recorded: decimated telemetry)
    for name, series in (("utilisation", utilisation), ("mean_p", p), ("mark_rate", mark_rate)):
        if series is not None:
            s = np.asarray(series, dtype=float)[after]
            s = s[np.isfinite(s)]
            out[name] = float(np.mean(s)) if s.size else math.nan
    if drops is not None:
        d = np.asarray(drops, dtype=float)
        d = d[np.isfinite(d)]
        out["drops"] = float(d[-1] - d[0]) if d.size else 0.0
    return out


def window_rule(m: Mapping[str, float], transient: float | None = None) -> str:
    """Which steady-state window the metrics ``m`` used, in words (for the report)."""
    n = int(m["window_samples"])
    if transient is not None:
        why = f"fixed by --transient {transient:g}"
    elif math.isfinite(m["settling_time"]):
        why = "from the 2 % settling time"
    else:
        why = ("from half the run: no 2 % settling before the last quarter of the run")
    return f"t >= {m['transient_end']:.6g} s, {n} samples, {why}"


def metrics_rows(m: Mapping[str, float]) -> list[tuple[str, str, str]]:
    """``(name, value, unit)`` rows for a table, in a fixed order."""
    from aqm_common.text import fmt

    order = ["rise_time", "settling_time", "overshoot", "ise", "steady_state_error", "q_min", "q_max",
             "q_p5", "q_p50", "q_p95", "utilisation", "mean_p", "mark_rate", "drops", "transient_end",
             "window_samples", "duration", "samples"]
    return [(k, str(int(m[k])) if k in ("samples", "window_samples") else fmt(m[k]), METRIC_UNITS[k])
            for k in order if k in m]
