"""Time variation of the network: N(t), C(t) [packets/s], Tp(t) [s] (pure numpy).

A scenario is a piecewise-constant profile, given as a time-ordered stream of
change events ``(t_ns, {"N": .., "C": .., "Tp": ..})`` (integer nanoseconds,
only the quantities that change).  The simulator applies an event at the first
dt step whose time is at or after ``t_ns``, so a change at a whole number of
dt steps takes effect exactly then.

- ``constant``: no events; N, C, Tp are the plant's parameters.
- ``steps``: ``step_X_times`` [s] / ``step_X_values`` for X in N, C, Tp; the
  value before the first step is the plant's parameter X.
- ``paper_robustness`` (the paper's robustness test): each quantity is
  ``mean + sqrt(variance) * xi + pulse(t)`` where ``xi`` is standard normal,
  redrawn every ``robust_resample_period`` seconds (the *hold time* of the random
  values: :data:`HOLD_DEFAULT` = 0.1 s, Simulink's, by default; :data:`HOLD_PACKET`
  = 5 s where flows are TCP connections, see :func:`churn`), and the pulse is
  ``amplitude`` during the first ``robust_duty`` fraction of each ``period``
  (a Simulink Pulse Generator with zero phase delay), then 0.  The paper says
  "variance"; it is taken literally (std = sqrt(variance)), which is also what
  Simulink's Random Number block, with the default sample time 0.1 s, does.
  Values are clipped to N >= 1, C >= 1 packet/s, Tp >= 0 s (never reached with
  the paper's numbers, which stay more than 3 standard deviations away), and
  ``xi`` to [-XI_MAX, XI_MAX] (probability 2e-9 per draw), so that the range of
  each quantity, :func:`robust_range`, is finite and the plant can bound what
  it allocates before it starts.  With ``robust_Tp_slew`` > 0 [s/s] Tp does not
  jump to each new value: it moves towards it at that rate, in steps of
  :data:`SLEW_STEP` (a route whose length changes no faster than that; the
  physical case, :data:`TP_SLEW_PACKET`); 0 (the default) keeps the jumps.

Each quantity has its own random stream (``numpy.random.SeedSequence(seed)``
spawned), drawn in blocks: the profile depends only on the seed and the
settings, not on how far or in which steps it is read.
"""

from __future__ import annotations

import math
from typing import Any, Iterator, Mapping

import numpy as np

from aqm_common.timeutil import sec_to_ns

__all__ = ["QUANTITIES", "LIMITS", "XI_MAX", "HOLD_DEFAULT", "HOLD_PACKET", "TP_SLEW_PACKET", "SLEW_STEP",
           "scenario_events", "profile", "pulse", "robust_streams", "robust_range", "churn"]

QUANTITIES = ("N", "C", "Tp")
#: lower clip of each quantity in the random scenario
LIMITS = {"N": 1.0, "C": 1.0, "Tp": 0.0}
#: the normal noise of the random scenario is clipped to +-XI_MAX standard deviations
XI_MAX = 6.0
_BLOCK = 4096  # normal draws per refill of a stream
#: the robustness scenario's hold time [s] by default (``robust_resample_period``): the sample
#: time of Simulink's Random Number block, which the paper's figures used
HOLD_DEFAULT = 0.1
#: a physical hold time [s] where the flows are TCP connections (the packet and per-flow
#: plants): with R0 = 1.2 s in the scenario, a flow that N(t) starts lives about 8 round trips
#: (median), at least 4 (the shortest tenth), and Tp changes every 4 round trips; the pulses of N
#: and Tp (10 s on, 10 s off) still see two draws each.  At 0.1 s the median flow lives less than
#: a round trip, and about 30 connections start and 30 reset every second (:func:`churn`).
HOLD_PACKET = 5.0
#: the largest rate of change of Tp [s/s] in the physical robustness case (``robust_Tp_slew``): a
#: change of Tp spread over time at 0.1 s per second moves the round trip by at most 10 % of
#: R0 = 1.2 s within one round trip, so the senders' RTT estimators follow it (a jump of 0.2-0.5 s,
#: beyond R0's retransmission timer, makes every flow time out at once); a 0.2 s pulse edge takes 2 s
TP_SLEW_PACKET = 0.1
#: the time step [s] of a slewing Tp: one change event every 10 ms (1 ms of Tp at 0.1 s/s)
SLEW_STEP = 0.01


def pulse(t, period: float, amplitude: float, duty: float = 0.5):
    """``amplitude`` while ``t mod period < duty * period``, else 0 (t [s], array or scalar)."""
    t = np.asarray(t, dtype=float)
    return np.where(np.mod(t, period) < duty * period, amplitude, 0.0)


def robust_streams(seed: int) -> dict[str, np.random.Generator]:
    """The independent random streams of the robustness scenario, one per quantity."""
    children = np.random.SeedSequence(int(seed)).spawn(len(QUANTITIES) + 1)
    # child 0 is left for the per-flow model (see simulator)
    return {q: np.random.default_rng(children[i + 1]) for i, q in enumerate(QUANTITIES)}


def robust_range(values: Mapping[str, Any], quantity: str) -> tuple[float, float]:
    """The lowest and highest value ``quantity`` (N, C, Tp) takes in ``paper_robustness``.

    ``mean -+ XI_MAX sqrt(variance)``, with the pulse's amplitude added on its
    side, and clipped below as the scenario clips (:data:`LIMITS`).
    """
    q = quantity
    mean, amp = values[f"robust_{q}_mean"], values[f"robust_{q}_amplitude"]
    std = math.sqrt(values[f"robust_{q}_variance"])
    lo = max(mean - XI_MAX * std + min(amp, 0.0), LIMITS[q])
    hi = max(mean + XI_MAX * std + max(amp, 0.0), LIMITS[q])
    return lo, hi


def _step_events(values: Mapping[str, Any]) -> Iterator[tuple[int, dict[str, float]]]:
    events: dict[int, dict[str, float]] = {}
    for q in QUANTITIES:
        for t, v in zip(values[f"step_{q}_times"], values[f"step_{q}_values"]):
            events.setdefault(sec_to_ns(t), {})[q] = float(v)
    for t_ns in sorted(events):
        yield t_ns, events[t_ns]


class _Normals:
    """An endless standard normal sequence from one generator, drawn in blocks."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._buf = np.empty(0)
        self._i = 0

    def next(self) -> float:
        if self._i >= self._buf.size:
            self._buf = self._rng.standard_normal(_BLOCK)
            self._i = 0
        x = self._buf[self._i]
        self._i += 1
        return float(x)


def _robust_events(values: Mapping[str, Any], seed: int) -> Iterator[tuple[int, dict[str, float]]]:
    streams = {q: _Normals(g) for q, g in robust_streams(seed).items()}
    resample_ns = sec_to_ns(values["robust_resample_period"])
    duty = values["robust_duty"]
    spec = {}
    for q in QUANTITIES:
        period_ns = sec_to_ns(values[f"robust_{q}_period"])
        spec[q] = (values[f"robust_{q}_mean"], math.sqrt(values[f"robust_{q}_variance"]),
                   period_ns, int(round(duty * period_ns)), values[f"robust_{q}_amplitude"])
    noise = {q: 0.0 for q in QUANTITIES}
    # the events are t = 0, every multiple of the redraw period, and each quantity's pulse
    # edges (k period and k period + on); the next one is the earliest of these after t
    t = 0
    while True:
        if t % resample_ns == 0:
            for q in QUANTITIES:
                noise[q] = min(max(streams[q].next(), -XI_MAX), XI_MAX)
        out = {}
        nxt = t - t % resample_ns + resample_ns
        for q in QUANTITIES:
            mean, std, period_ns, on_ns, amp = spec[q]
            phase = t % period_ns
            if phase < on_ns:
                out[q] = max(mean + std * noise[q] + amp, LIMITS[q])
                edge = t - phase + on_ns
            else:
                out[q] = max(mean + std * noise[q] + 0.0, LIMITS[q])
                edge = t - phase + period_ns
            if edge < nxt:
                nxt = edge
        yield t, out
        t = nxt


def _slewed(events: Iterator[tuple[int, dict[str, float]]], Tp0: float, rate: float
            ) -> Iterator[tuple[int, dict[str, float]]]:
    """``events`` with Tp moving towards each new value at ``rate`` [s/s] instead of jumping: a Tp
    event every :data:`SLEW_STEP` while it moves (on the grid of that step from its start), the
    other quantities' events as they are, in time order."""
    step_ns = sec_to_ns(SLEW_STEP)
    per_step = rate * SLEW_STEP
    current, target = float(Tp0), float(Tp0)
    nxt = next(events, None)
    t = 0
    while nxt is not None:
        t_ev, ev = nxt
        # the slew's steps before the next event
        while current != target and t + step_ns < t_ev:
            t += step_ns
            current = (min(current + per_step, target) if target > current
                       else max(current - per_step, target))
            yield t, {"Tp": current}
        t = t_ev
        out = {k: v for k, v in ev.items() if k != "Tp"}
        if "Tp" in ev:
            target = float(ev["Tp"])
            if t_ev == 0:
                current = target           # the scenario's first value holds from t = 0
            elif current != target:
                current = (min(current + per_step, target) if target > current
                           else max(current - per_step, target))
            out["Tp"] = current
        yield t_ev, out
        nxt = next(events, None)


def scenario_events(values: Mapping[str, Any]) -> Iterator[tuple[int, dict[str, float]]]:
    """The change events of the scenario named by ``values["scenario"]``.

    ``values`` are the plant's resolved parameters (see :mod:`aqm_plant.params`).
    The ``paper_robustness`` stream is endless; the others are finite.
    """
    name = values["scenario"]
    if name == "constant":
        return iter(())
    if name == "steps":
        return _step_events(values)
    if name == "paper_robustness":
        events = _robust_events(values, values["seed"])
        rate = float(values.get("robust_Tp_slew", 0.0))
        return _slewed(events, values["Tp"], rate) if rate > 0 else events
    raise ValueError(f"scenario = {name!r} is not allowed: must be one of "
                     "'constant', 'steps', 'paper_robustness'")


def profile(values: Mapping[str, Any], times) -> dict[str, np.ndarray]:
    """N, C, Tp of the scenario at the given times [s] (sorted, >= 0), as arrays.

    For plots and tests; the plant reads the same events.
    """
    t_ns = np.array([sec_to_ns(float(t)) for t in np.atleast_1d(times)], dtype=np.int64)
    if t_ns.size and np.any(np.diff(t_ns) < 0):
        raise ValueError("profile: times must be sorted")
    current = {q: float(values[q]) for q in QUANTITIES}
    out = {q: np.empty(t_ns.size) for q in QUANTITIES}
    events = scenario_events(values)
    nxt = next(events, None)
    for j, t in enumerate(t_ns):
        while nxt is not None and nxt[0] <= t:
            current.update(nxt[1])
            nxt = next(events, None)
        for q in QUANTITIES:
            out[q][j] = current[q]
    return out



def churn(values: Mapping[str, Any], duration: float, step: float = 0.01) -> dict[str, float]:
    """How fast the scenario changes the network, counted as the packet and per-flow plants run it.

    Over [0, ``duration``) s sampled every ``step`` s, with N rounded to whole flows
    (at least 1): ``flow_starts`` and ``flow_stops`` per second (connections started
    and reset), ``median_flow_life`` [s] of the flows started during the run (those
    still running at the end left out), ``N_changes`` and ``Tp_changes`` per second
    (changes of the rounded N and of Tp's value to reach: each draw and pulse edge), and
    ``Tp_rate_max`` [s/s], the fastest change of Tp between two samples (a jump shows as its
    size over ``step``; a slewing Tp, ``robust_Tp_slew``, as that rate).
    """
    t = np.arange(0.0, float(duration), float(step))
    pr = profile(values, t)
    targets = profile({**values, "robust_Tp_slew": 0.0}, t)["Tp"]
    n = np.maximum(np.round(pr["N"]), 1.0).astype(int)
    dn = np.diff(n)
    lives = []
    for i in range(1, int(n.max()) + 1):        # flow i runs while round(N) >= i
        on = n >= i
        starts = np.flatnonzero(~on[:-1] & on[1:]) + 1
        stops = np.flatnonzero(on[:-1] & ~on[1:]) + 1
        for s in starts:
            later = stops[stops > s]
            if later.size:
                lives.append((later[0] - s) * step)
    return {"flow_starts": float(dn[dn > 0].sum() / duration),
            "flow_stops": float(-dn[dn < 0].sum() / duration),
            "median_flow_life": float(np.median(lives)) if lives else math.nan,
            "N_changes": float(np.count_nonzero(dn) / duration),
            "Tp_changes": float(np.count_nonzero(np.diff(targets)) / duration),
            "Tp_rate_max": float(np.max(np.abs(np.diff(pr["Tp"]))) / step) if t.size > 1 else 0.0}
