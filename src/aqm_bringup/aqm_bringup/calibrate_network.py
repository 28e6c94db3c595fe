"""The network of a calibration as the router measures it (``aqm calibrate``; issue 16).

A calibration describes the plant against the fluid model of a network; the network
the user tells the tuner may be wrong, and a gain factor and an extra delay cannot
represent a wrong network (docs/tuning.md, section 1).  The router can measure the
network itself while the experiment runs: C from what its link serves while busy, N
from the flows it sees, Tp from passive RTT samples less the queueing delay.  That is
:class:`aqm_tuner.estimator.NetworkEstimator`; this module feeds it what the router
observes during the experiment and returns its estimate.

:class:`RouterView` turns each plant sample into a
:class:`aqm_tuner.estimator.NetworkObservation`: the observation contract's keys where
the plant publishes them (docs/tuning.md, section 17.2), else a stand-in made of what
the model does publish, each named in :attr:`RouterView.keys` (and so in the file):

- ``flows_seen``: the packet model's ``flows_established`` (the connections a router's
  connection tracking counts); the fluid and per-flow models' ``N`` (every flow sends
  all the time there, so a router counts all of them);
- ``rtt_samples``, ``rtt_sum``: the packet model's count of the senders' RTT samples and
  ``R`` (their mean over the period) times the period's new samples; the fluid and
  per-flow models: one sample per packet served, whose RTT is the model's R(s) at the
  time s it entered the queue, s + R(s) = the period's middle (R's history);
- ``arrivals``: served + drops + the queue's growth, where the model has no counter;
- ``busy_time``: not made up: without it the estimator takes the period's busy share
  (``utilisation``, the link's own measure on every model);
- ``marks``: not made up (the window route of N is not used here).

:func:`measure_network` runs the estimator over the observations of the experiment's
unexcited and measured stretch with time constants as long as the estimator allows
(:data:`TIME_CONSTANT`: the estimate is the stretch's average, not the last seconds')
and returns N (counted), C and Tp with their standard errors.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import fields, replace
from typing import Any, Mapping, Sequence

import numpy as np

from aqm_common.params import ParameterError

__all__ = ["RouterView", "OBSERVATION_COLUMNS", "TIME_CONSTANT", "observation_columns", "measure_network"]

NAN = math.nan
#: the estimator's time constant [s] for a calibration: the longest it allows, so that the
#: estimate weighs the whole measured stretch (e^(-1) at an hour back)
TIME_CONSTANT = 3600.0
#: how long R's history is kept to place an RTT sample [s]
_HISTORY = 60.0


def _observation_fields() -> tuple[str, ...]:
    from aqm_tuner.estimator import NetworkObservation

    return tuple(f.name for f in fields(NetworkObservation))


#: the columns of the observations in a trace (``obs_<field>``: one per NetworkObservation field)
OBSERVATION_COLUMNS = tuple(f"obs_{name}" for name in _observation_fields())


class RouterView:
    """What the router observes, one plant sample at a time (the module docstring).

    ``observe(sample)`` returns the :class:`~aqm_tuner.estimator.NetworkObservation` of a
    plant sample (its telemetry dict); :attr:`keys` says, per observation key, what it was
    made of (``published`` or the stand-in), for the keys the observations carry.
    """

    def __init__(self, sample_period: float) -> None:
        self.T = float(sample_period)
        self.keys: dict[str, str] = {}
        self._rtt_samples = 0.0
        self._rtt_sum = 0.0
        self._q_first = None
        self._last_rtt_count = None
        self._last_served = None
        self._hist: deque = deque()      # (t, R) of the fluid and per-flow models

    def _use(self, key: str, how: str) -> None:
        self.keys.setdefault(key, how)

    def observe(self, s: Mapping[str, Any]):
        from aqm_tuner.estimator import NetworkObservation

        obs = NetworkObservation.from_telemetry(s)
        changes: dict[str, float] = {}
        for name in _observation_fields():
            if getattr(obs, name) == getattr(obs, name) and name not in ("t", "q"):
                self._use(name, "published")
        if obs.flows_seen != obs.flows_seen:
            if "flows_established" in s:
                changes["flows_seen"] = float(s["flows_established"])
                self._use("flows_seen", "flows_established (the connections established now)")
            elif "N" in s:
                changes["flows_seen"] = float(s["N"])
                self._use("flows_seen", "N (every flow of this model sends all the time)")
        if obs.rtt_sum != obs.rtt_sum or obs.rtt_samples != obs.rtt_samples:
            changes.update(self._rtt(s))
        if obs.arrivals != obs.arrivals and "served" in s:
            if self._q_first is None:
                self._q_first = float(s["q"])
            changes["arrivals"] = float(s["served"]) + float(s.get("drops", 0.0)) + float(s["q"]) - self._q_first
            self._use("arrivals", "served + drops + the queue's growth")
        return replace(obs, **changes) if changes else obs

    def _rtt(self, s: Mapping[str, Any]) -> dict[str, float]:
        t, R = float(s["t"]), float(s["R"])
        if "rtt_samples" in s:          # the senders' own samples: R is their mean over the period
            n = float(s["rtt_samples"])
            if self._last_rtt_count is not None and n > self._last_rtt_count:
                self._rtt_sum += R * (n - self._last_rtt_count)
            self._last_rtt_count = n
            self._use("rtt_samples", "published")
            self._use("rtt_sum", "R (the mean RTT sample of the period) x its new samples")
            return {"rtt_samples": n, "rtt_sum": self._rtt_sum}
        # one sample per packet served in (t - T, t], each the R(s) of the packet, entered at s
        hist = self._hist
        hist.append((t, R))
        while hist and hist[0][0] < t - _HISTORY:
            hist.popleft()
        served = float(s.get("served", NAN))
        if self._last_served is not None and served == served and served > self._last_served:
            d = served - self._last_served
            ts = np.fromiter((h[0] for h in hist), float, len(hist))
            Rs = np.fromiter((h[1] for h in hist), float, len(hist))
            mid = t - 0.5 * self.T
            x = mid - float(np.interp(mid, ts, Rs))
            for _ in range(8):
                x = mid - float(np.interp(x, ts, Rs))
            self._rtt_samples += d
            self._rtt_sum += d * float(np.interp(x, ts, Rs))
        if served == served:
            self._last_served = served
        self._use("rtt_samples", "served (one sample per packet)")
        self._use("rtt_sum", "R(s) of each packet served, s + R(s) = the period's middle (R's history)")
        return {"rtt_samples": self._rtt_samples, "rtt_sum": self._rtt_sum}


def observation_columns(observations: Sequence) -> dict[str, np.ndarray]:
    """The observations as trace columns (:data:`OBSERVATION_COLUMNS`)."""
    names = _observation_fields()
    return {f"obs_{n}": np.array([getattr(o, n) for o in observations], dtype=float) for n in names}


def measure_network(columns: Mapping[str, np.ndarray], start: int, stop: int, keys: Mapping[str, str]) -> dict:
    """N (counted), C, Tp as the estimator measures them over the samples [start, stop).

    ``columns``: the observation columns of a trace (:data:`OBSERVATION_COLUMNS`).
    Returns ``{"N", "C", "Tp"}`` (:class:`aqm_tuner.identify.Estimate`: value, standard
    error, the estimator's interval), ``window`` [s], ``samples``, ``keys``, ``settings``;
    ParameterError if a quantity is not live at the end (the router could not measure it).
    """
    from aqm_tuner.estimator import EstimatorSettings, NetworkEstimator, NetworkObservation
    from aqm_tuner.identify import Estimate

    tc = TIME_CONSTANT
    settings = EstimatorSettings(capacity_tc=tc, flows_tc=tc, signal_tc=tc, delay_tc=tc, flows="count")
    est = NetworkEstimator(settings)
    names = _observation_fields()
    cols = [np.asarray(columns[f"obs_{n}"], dtype=float) for n in names]
    e = None
    for k in range(start, stop):
        e = est.update(NetworkObservation(*(float(c[k]) for c in cols)))
    if e is None or not e.live:
        what = ", ".join(e.not_live()) if e is not None else "N, C, Tp"
        raise ParameterError(f"the router could not measure {what} during the experiment (no busy link, "
                             "no flows or no RTT samples seen): the plant publishes too little to calibrate")
    t = cols[0]
    out = {q: Estimate(float(getattr(e, q).value), float(getattr(e, q).se), float(getattr(e, q).low),
                       float(getattr(e, q).high)) for q in ("N", "C", "Tp")}
    out.update(window=(float(t[start]), float(t[stop - 1])), samples=int(stop - start), keys=dict(keys),
               settings={"time_constant": tc, "flows": "count", "z": settings.z,
                         "estimator": "aqm_tuner.estimator.NetworkEstimator"})
    return out
