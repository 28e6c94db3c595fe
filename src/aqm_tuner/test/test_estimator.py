"""The online network estimator on synthetic observations with a known truth (issue 17).

Two generators, both written here from the definitions of the observation keys (not
from the estimator):

- ``fluid_stream``: a saturated link of capacity C with a queue oscillating about q0
  (``q0 + A sin(2 pi t / P)``), N flows, marks drawn Poisson with the equilibrium
  probability ``p = 2 N^2 / (R0 C)^2`` of the fluid model (so the window route's truth
  is N), RTT samples Poisson at the ack rate C; a sample taken at t is the RTT of a
  packet that entered the queue at s = t - RTT: ``RTT = q(s)/C + Tp`` (solved for s),
  plus independent Gaussian jitter; N, C, Tp may step.
- ``md1_stream``: Poisson arrivals at rate lambda < C into a FIFO served in 1/C s per
  packet, simulated packet by packet: busy periods and idle gaps, the packets served
  (transmissions started), the exact busy time; each packet's RTT is Tp plus its waiting and service time, sampled
  when its ack arrives (Tp after its service).
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aqm_common.params import ParameterError
from aqm_tuner.estimator import (ESTIMATE_KEYS, ESTIMATOR_PARAMS, HELD, LIVE, OBSERVATION_KEYS, STARTING,
                                 EstimatorSettings, NetworkEstimator, NetworkObservation)

DT = 0.01


def _fields(cls):
    return [f.name for f in fields(cls)]


def _piecewise(value, t):
    """``value`` is a number or a list of (from time [s], value); its value at times t."""
    if not isinstance(value, (list, tuple)):
        return np.full_like(t, float(value))
    out = np.empty_like(t)
    for t0, v in value:
        out[t >= t0] = v
    return out


def fluid_stream(C=250.0, N=40.0, Tp=0.3, q0=100.0, duration=30.0, A=20.0, period=5.0,
                 jitter=0.005, seed=0):
    """Observations of a saturated link (see the module docstring); N, C, Tp may be
    lists of (from time, value).  Returns (observations, truth arrays)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration / DT)) + 1) * DT
    Cs, Ns, Tps = _piecewise(C, t), _piecewise(N, t), _piecewise(Tp, t)
    def queue(x):
        return q0 + A * np.sin(2 * np.pi * x / period)

    q = queue(t)
    dep = Cs * DT
    dep[0] = 0.0
    arr = dep + np.diff(q, prepend=q[0])
    R0 = q0 / Cs + Tps
    p = 2 * Ns ** 2 / (R0 * Cs) ** 2
    marks = rng.poisson(p * arr)
    n_rtt = rng.poisson(Cs * DT).astype(float)
    n_rtt[0] = 0.0
    t_mid = t - 0.5 * DT               # the samples of (t - DT, t]: packets acked about t_mid
    s = t_mid - (queue(t_mid) / Cs + Tps)
    for _ in range(8):                 # s = t_mid - RTT(s): a contraction (|dRTT/ds| = 0.1 here)
        s = t_mid - (queue(s) / Cs + Tps)
    rtt = n_rtt * (queue(s) / Cs + Tps) + rng.normal(0.0, jitter, t.size) * np.sqrt(n_rtt)
    busy = np.full_like(t, DT)
    busy[0] = 0.0
    cum = {k: np.cumsum(v) for k, v in dict(arrivals=arr, served=dep, busy_time=busy,
                                           marks=marks.astype(float), rtt_samples=n_rtt,
                                           rtt_sum=rtt).items()}
    obs = [NetworkObservation(t=float(t[k]), q=float(q[k]), drops=0.0, flows_seen=float(Ns[k]),
                              **{n: float(c[k]) for n, c in cum.items()}) for k in range(t.size)]
    return obs, {"t": t, "C": Cs, "N": Ns, "Tp": Tps, "p": p}


def md1_stream(C=250.0, lam=150.0, Tp=0.2, duration=40.0, seed=0, idle=None):
    """Observations of an M/D/1 queue (module docstring); ``idle`` = (t0, t1): no arrivals then."""
    rng = np.random.default_rng(seed)
    n = int(lam * duration * 1.2) + 100
    arrivals = np.cumsum(rng.exponential(1.0 / lam, n))
    arrivals = arrivals[arrivals < duration]
    if idle is not None:
        arrivals = arrivals[(arrivals < idle[0]) | (arrivals >= idle[1])]
    s = 1.0 / C
    start = np.empty_like(arrivals)
    free = 0.0
    for i, a in enumerate(arrivals):        # FIFO, one server, service s
        start[i] = max(a, free)
        free = start[i] + s
    rtt = Tp + (start - arrivals) + s
    acked = start + s + Tp                      # when each packet's RTT sample is taken
    t = np.arange(int(round(duration / DT)) + 1) * DT
    obs = []
    for tk in t:
        n_arr = np.searchsorted(arrivals, tk, side="right")
        n_dep = np.searchsorted(start, tk, side="right")
        busy = float(np.sum(np.clip(tk - start[:n_dep], 0.0, s)))
        q = float(n_arr - n_dep)                 # waiting, not in service
        n_rtt = np.searchsorted(acked, tk, side="right")
        obs.append(NetworkObservation(t=float(tk), q=q, arrivals=float(n_arr), served=float(n_dep),
                                      busy_time=busy, marks=0.0, drops=0.0,
                                      flows_seen=3.0 if n_arr else 0.0,
                                      rtt_samples=float(n_rtt), rtt_sum=float(np.sum(rtt[:n_rtt]))))
    return obs


def run(obs, settings=None):
    est = NetworkEstimator(settings)
    return [est.update(o) for o in obs]


def test_converges_on_a_saturated_link():
    """20 s of the fluid-like stream (default settings): C and the counted N exact, Tp within
    1 %, the window route within 10 % (its marks are Poisson), every quantity live."""
    obs, _ = fluid_stream(duration=20.0)
    e = run(obs)[-1]
    assert e.live and e.N_window.live and e.R.live and e.p.live
    assert e.C.value == pytest.approx(250.0, rel=1e-9)
    assert e.N.value == pytest.approx(40.0, rel=1e-9) and e.N is e.N_count
    assert e.Tp.value == pytest.approx(0.3, rel=0.01)
    assert e.N_window.value == pytest.approx(40.0, rel=0.1)
    assert e.utilisation == pytest.approx(1.0, rel=1e-9)
    # exact quantities: their standard error is the measurement's resolution
    # (C: a uniform error of one packet over the busy window, 1 s: 1/sqrt(12) packets/s)
    assert e.C.se == pytest.approx(1.0 / math.sqrt(12.0), rel=0.01)
    assert e.N_count.se == 0.5
    assert e.N_count.low == pytest.approx(40.0 - 1.96 * 0.5)


def test_intervals_cover_the_truth_at_the_stated_rate():
    """Over 40 independent seeds the 95 % intervals of the noisy quantities (Tp from jittered
    RTT samples, p and the window route's N from Poisson marks) cover the truth in 85-100 %
    of the runs, and the mean reported standard error is within 0.7-1.4 of the spread of the
    estimates across seeds (it is the error, not a number that happens to cover).  The RTT
    jitter (50 ms per sample) makes the statistical error dominate Tp's floor from C's
    resolution (0.5 ms here, with q/C = 0.4 s)."""
    finals = [run(fluid_stream(duration=12.0, seed=seed, jitter=0.05)[0])[-1] for seed in range(40)]
    p_true = 2 * 40.0 ** 2 / ((100 / 250 + 0.3) * 250.0) ** 2
    for name, truth in (("Tp", 0.3), ("p", p_true), ("N_window", 40.0)):
        est = [getattr(e, name) for e in finals]
        cover = np.mean([x.covers(truth) for x in est])
        ratio = np.mean([x.se for x in est]) / np.std([x.value for x in est], ddof=1)
        assert 0.85 <= cover <= 1.0, (name, cover)
        assert 0.7 <= ratio <= 1.4, (name, ratio)


def test_a_step_in_the_truth_is_tracked():
    """The issue's step scenario on the synthetic link: N 40 -> 60 at 20 s, C 250 -> 400 at
    40 s, Tp 0.3 -> 0.5 at 60 s.  With the default time constants each estimate is within
    5 % of the new truth 3 s (C, counted N) and 6 s (Tp) after its step, and all of N, C,
    Tp and the window route's N within 10 % 10 s after every step."""
    obs, truth = fluid_stream(C=[(0, 250.0), (40, 400.0)], N=[(0, 40.0), (20, 60.0)],
                              Tp=[(0, 0.3), (60, 0.5)], duration=80.0, jitter=0.005, seed=3)
    est = run(obs)
    at = {round(e.t, 6): e for e in est}

    def err(t, name, truth_name=None):
        k = int(round(t / DT))
        e = at[round(truth["t"][k], 6)]
        return abs(getattr(e, name).value / truth[truth_name or name][k] - 1.0)

    assert err(23.0, "N") < 0.05 and err(43.0, "C") < 0.05 and err(66.0, "Tp") < 0.05
    for t_step in (20.0, 40.0, 60.0):
        t = t_step + 10.0
        for name in ("N", "C", "Tp"):
            assert err(t, name) < 0.10, (t, name)
        assert err(t, "N_window", "N") < 0.10, t
    # and before the step they still held the old truth (no leak of the future)
    assert err(19.99, "N") < 1e-9 and abs(at[19.99].N.value - 40.0) < 1e-9


def test_an_idle_link_holds_the_last_estimate_and_says_so():
    """M/D/1 at 60 % load with no arrivals for 5 s (t in [20, 25)): C is exact from the busy
    time; during the gap C, N and Tp keep their values bit for bit and turn 'held' after
    hold_time; with traffic again they are live."""
    obs = md1_stream(idle=(20.0, 25.0), duration=35.0, seed=1)
    est = run(obs)
    at = {round(e.t, 6): e for e in est}
    before = at[19.99]
    # departures are transmission starts, busy time the service done: a packet in service
    # counts whole before its service time is over (a bias of well under a packet per window)
    assert before.C.live and before.C.value == pytest.approx(250.0, rel=0.005)
    assert before.C.covers(250.0)
    assert before.utilisation == pytest.approx(0.6, rel=0.1)
    gap = at[24.99]
    for name in ("C", "N", "Tp"):
        held = getattr(gap, name)
        assert held.state == HELD and held.age > 4.0
        # the value of the last sample that informed it (Tp: the last ack, Tp after the
        # last service), kept bit for bit through the gap
        last = max((e for e in est if e.t < 25.0 and getattr(e, name).age == 0.0), key=lambda e: e.t)
        assert 20.0 <= last.t < 20.0 + 0.2 + 0.02, name
        assert all(getattr(e, name).value == getattr(last, name).value
                   for e in est if last.t <= e.t < 25.0), name
    # Tp from the RTT samples: Tp + mean wait + service, against q/C + Tp
    assert before.Tp.value == pytest.approx(0.2 + 1 / 250, abs=0.002)
    again = at[27.0]
    assert again.C.live and again.N.live and again.Tp.live


def test_partial_load_the_window_route_only_uses_busy_samples():
    """At 60 % load most 10 ms samples are not saturated: the signal fraction (and the window
    route) takes only samples with the link busy >= 90 % of the period, and C comes from
    busy time (not from departures per second, which would say 150)."""
    est = run(md1_stream(duration=20.0))
    e = est[-1]
    assert e.C.value == pytest.approx(250.0, rel=0.005) and e.C.covers(250.0)
    assert e.p.value == 0.0 or math.isnan(e.p.value)
    assert e.N_window.state == STARTING         # no signal at all: no window-route estimate


def test_the_busy_share_stands_in_for_the_busy_time_counter():
    """A plant that publishes utilisation (the busy share of each period) but no busy_time
    counter: the same C; a busy share above 1 is not a measurement (C gets nothing)."""
    obs, _ = fluid_stream(duration=5.0)
    share = [NetworkObservation(**{**o.__dict__, "busy_time": math.nan, "utilisation": 1.0}) for o in obs]
    a, b = run(obs)[-1], run(share)[-1]
    assert b.C.value == pytest.approx(a.C.value, rel=1e-12) and b.C.se == pytest.approx(a.C.se, rel=1e-9)
    assert b.utilisation == pytest.approx(1.0)
    bad = [NetworkObservation(**{**o.__dict__, "busy_time": math.nan, "utilisation": 1.5}) for o in obs]
    assert run(bad)[-1].C.state == STARTING


def test_a_restart_is_a_new_baseline_not_a_jump():
    """Time and counters going back (a restarted plant): counted, the estimates kept."""
    obs, _ = fluid_stream(duration=10.0)
    est = NetworkEstimator()
    for o in obs:
        last = est.update(o)
    again, _ = fluid_stream(duration=2.0, seed=5)
    first = est.update(again[0])
    assert est.restarts == 1 and first.restarts == 1
    assert first.C.value == last.C.value and first.Tp.value == last.Tp.value
    for o in again[1:]:
        e = est.update(o)
    assert e.C.value == pytest.approx(250.0, rel=1e-9) and e.Tp.value == pytest.approx(0.3, rel=0.02)
    # a repeated sample is ignored
    assert est.update(again[-1]) is e and est.samples == len(obs) + len(again)


def test_observation_from_telemetry_takes_only_the_contract_keys():
    """The simulated N, C, Tp (and any other key) never enter: two telemetry streams that differ
    only in them give the same estimates bit for bit."""
    obs, _ = fluid_stream(duration=3.0)
    a, b = NetworkEstimator(), NetworkEstimator()
    for k, o in enumerate(obs):
        tel = {key.name: getattr(o, key.name) for key in OBSERVATION_KEYS}
        ea = a.update(NetworkObservation.from_telemetry({**tel, "N": 40.0, "C": 250.0, "Tp": 0.3}))
        eb = b.update(NetworkObservation.from_telemetry({**tel, "N": 1e9 * k, "C": -1.0, "Tp": "x",
                                                         "W": math.nan}))
    va, vb = ea.values(), eb.values()
    assert va.keys() == vb.keys() and ea.C.live
    assert all(va[k] == vb[k] or (math.isnan(va[k]) and math.isnan(vb[k])) for k in va)
    o = NetworkObservation.from_telemetry({"t": 1.0, "q": "bad", "marks": True})
    assert math.isnan(o.q) and math.isnan(o.marks) and o.t == 1.0


def test_values_are_the_documented_keys():
    obs, _ = fluid_stream(duration=2.0)
    v = run(obs)[-1].values()
    assert tuple(v) == ESTIMATE_KEYS
    assert all(isinstance(x, float) for x in v.values())
    assert v["N_state"] == 1.0 and v["C"] == pytest.approx(250.0)


@pytest.mark.parametrize("kwargs, text", [
    ({"capacity_tc": 0.0}, "estimate.capacity_tc = 0.0 is out of range: must be in [0.01, 3600]"),
    ({"delay_tc": -1.0}, "estimate.delay_tc = -1.0 is out of range"),
    ({"signal_tc": math.nan}, "estimate.signal_tc = nan is not finite"),
    ({"flows_tc": 1e4}, "estimate.flows_tc = 10000.0 is out of range"),
    ({"hold_time": 0.0}, "estimate.hold_time = 0.0 is out of range: must be in (0, 3600]"),
    ({"flows": "guess"}, "estimate.flows = 'guess' is not allowed: must be one of 'count', 'window'"),
    ({"z": 0.0}, "estimate.z = 0.0 is out of range: must be in [0.1, 10]"),
    ({"z": "2"}, "estimate.z = '2' has the wrong type"),
])
def test_bad_settings_are_refused_naming_value_and_range(kwargs, text):
    with pytest.raises(ParameterError) as exc:
        EstimatorSettings(**kwargs)
    assert text in str(exc.value)
    name = "estimate." + next(iter(kwargs))
    with pytest.raises(ParameterError) as exc:
        EstimatorSettings.from_values({name: next(iter(kwargs.values()))})
    assert text in str(exc.value)


def test_time_constants_must_span_two_samples():
    s = EstimatorSettings(capacity_tc=0.015)
    assert s.check_sample_period(0.005) is None
    why = s.check_sample_period(0.01)
    assert "estimate.capacity_tc = 0.015 s is out of range: must be >= 2 sample periods = 0.02 s" in why
    assert "hold_time" in EstimatorSettings(hold_time=0.05).check_sample_period(0.1)
    assert {p.name for p in ESTIMATOR_PARAMS} == {"estimate." + f for f in _fields(EstimatorSettings)}


_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, -1.0, 1.0, 1e300, -1e300, math.nan, math.inf]))


def test_degenerate_streams_give_no_division_by_zero():
    """Zero RTTs, zero departures while busy, a queue with zero capacity: NaN or finite."""
    est = NetworkEstimator()
    for k in range(50):
        e = est.update(NetworkObservation(t=0.01 * k, q=5.0, arrivals=3.0 * k, served=0.0,
                                          busy_time=0.01 * k, marks=1.0 * k, drops=0.0,
                                          flows_seen=2.0, rtt_samples=2.0 * k, rtt_sum=0.0))
    assert e.C.value == 0.0 and math.isnan(e.N_window.value) and e.Tp.state == STARTING
    assert e.R.value == 0.0 and e.p.value == pytest.approx(1 / 3)
    # a vanishing busy time (found by the property test below): the floor would be infinite
    est = NetworkEstimator()
    for k in range(3):
        e = est.update(NetworkObservation(t=float(k), served=0.0, busy_time=2.2e-313 * k))
    assert e.C.value == 0.0 and math.isnan(e.C.se)


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(0.0, 1e3), st.lists(_value, min_size=11, max_size=11)),
                min_size=1, max_size=40))
def test_any_observation_stream_gives_finite_or_nan_estimates(rows):
    """Whatever the observations (NaN, infinities, negative, huge, time going back), update
    never raises and every estimate is NaN or finite, its se NaN or finite and >= 0, and
    low <= value <= high."""
    est = NetworkEstimator()
    for t, vals in rows:
        e = est.update(NetworkObservation(t, *vals))
        for name in ("N", "C", "Tp", "N_count", "N_window", "R", "p"):
            x = getattr(e, name)
            assert x.state in (LIVE, HELD, STARTING)
            assert math.isnan(x.value) or math.isfinite(x.value), (name, x)
            assert math.isnan(x.se) or (math.isfinite(x.se) and x.se >= 0.0), (name, x)
            if math.isfinite(x.value) and math.isfinite(x.se):
                assert x.low <= x.value <= x.high
        assert math.isnan(e.utilisation) or math.isfinite(e.utilisation)


def test_the_contract_is_documented():
    """docs/tuning.md section 17 states every observation key and every ~/network_estimate
    key family."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[3] / "docs" / "tuning.md").read_text()
    section = doc[doc.index("## 17. Online estimation"):]
    table = section[section.index("### 17.2"):section.index("### 17.3")]
    for key in OBSERVATION_KEYS:
        assert f"`{key.name}`" in table, key.name
    for suffix in ("_se", "_low", "_high", "_state", "_age"):
        assert f"`<q>{suffix}`" in section
    for key in ("q_mean", "utilisation", "samples", "restarts"):
        assert f"`{key}`" in section
    assert len(ESTIMATE_KEYS) == 1 + 7 * 6 + 4 and len(set(ESTIMATE_KEYS)) == len(ESTIMATE_KEYS)
