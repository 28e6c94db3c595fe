"""The self-tuning bookkeeping (estimator + policy + guard + schedule) as a pure class.

Fed with synthetic telemetry of a saturated link (the observation keys of the contract,
docs/tuning.md section 17.2) whose network changes; the designs are real ones (a few).
"""

from __future__ import annotations

import math

import pytest

from aqm_common.params import defaults
from aqm_common.timeutil import sec_to_ns
from aqm_tuner.design import design
from aqm_tuner.estimator import Network
from aqm_tuner.params import TUNER_PARAMS, design_inputs
from aqm_tuner.selftune import SelfTuner, told_network

T = 0.01
Q0 = 100.0


class Link:
    """Telemetry of a saturated link at a standing queue q0 (every counter cumulative)."""

    def __init__(self, N=40.0, C=250.0, Tp=0.3):
        self.N, self.C, self.Tp = N, C, Tp
        self.k = 0
        self.c = dict(arrivals=0.0, served=0.0, busy_time=0.0, marks=0.0, drops=0.0,
                      rtt_samples=0.0, rtt_sum=0.0)

    def sample(self):
        R = Q0 / self.C + self.Tp
        p = 2.0 * self.N ** 2 / (R * self.C) ** 2
        if self.k:
            served = self.C * T
            self.c["arrivals"] += served
            self.c["served"] += served
            self.c["busy_time"] += T
            self.c["marks"] += p * served
            self.c["rtt_samples"] += served
            self.c["rtt_sum"] += served * R
        out = {"t": self.k * T, "q": Q0, "q_mean": Q0, "utilisation": 1.0, "flows_seen": self.N,
               **self.c, "N": 1e6}          # the simulated N must not enter the estimate
        self.k += 1
        return sec_to_ns(out["t"]), out


def values(**changes):
    return {**defaults(TUNER_PARAMS), "N": 40.0, "C": 250.0, "Tp": 0.3, "q0": Q0, **changes}


def drive(st, link, until, on_decision=None):
    """The in-process loop's order: the decision due before a sample, then the sample."""
    while link.k * T < until - 1e-9:
        t_ns = sec_to_ns(link.k * T)
        if st.due(t_ns):
            d = st.decide(told_network(st.values), Q0, t_ns)
            if on_decision:
                on_decision(d)
        st.observe(link.sample()[1])


def test_the_schedule_decides_before_the_first_sample_of_each_period():
    st = SelfTuner(values(**{"retune.period": 0.5}))
    link = Link()
    times = []
    drive(st, link, 3.0, lambda d: times.append((d.t, link.k)))
    # at 0.5, 1.0, ... s, each before the sample at that time (sample k = 50, 100, ...)
    assert [t for t, _ in times] == pytest.approx([0.5, 1.0, 1.5, 2.0, 2.5])
    assert [k for _, k in times] == [50, 100, 150, 200, 250]


def test_adapt_retunes_for_the_estimated_network_and_the_told_one_stays():
    """N 40 -> 60 at 5 s: with adapt the policy asks for the estimated network after the dwell;
    the request's values carry it, the told N stays 40; once designed it is the live network."""
    told = values(adapt=True)
    st = SelfTuner(told)
    first = design(**design_inputs(told)).to_dict()
    st.designed(first, told)
    link = Link()
    decisions = []
    drive(st, link, 5.0, decisions.append)
    assert not any(d.retunes for d in decisions)              # the estimate agrees
    link.N = 60.0
    drive(st, link, 12.0, decisions.append)
    retunes = [d for d in decisions if d.retunes]
    assert len(retunes) == 1
    d = retunes[0]
    assert 5.0 + 3.0 <= d.t <= 9.0                               # after the 3 s dwell
    assert d.network.N == pytest.approx(60.0, rel=0.02) and d.network.C == pytest.approx(250.0)
    request = d.request_values(told)
    assert request["N"] == d.network.N and told["N"] == 40.0 and "estimated network" in d.why()
    # until the new design is live no other retune; then its network is the live one
    assert st.policy.pending is not None
    st.designed(design(**design_inputs(request), previous=first).to_dict(), request)
    assert st.live == Network(request["N"], request["C"], request["Tp"]) and st.policy.pending is None


def test_the_guard_with_adapt_off_warns_once_the_told_networks_design_is_live():
    """Told Tp = 0 on a 0.3 s network: no finding while the live gains are another network's;
    once the design for Tp = 0 is live a new finding, with its gains NOT certified stable on
    the estimate (the issue's case); repeated, not new; new again after new gains."""
    real = values()
    st = SelfTuner(real)
    st.designed(design(**design_inputs(real)).to_dict(), real)
    link = Link()
    drive(st, link, 3.0)
    told = values(Tp=0.0)
    st.values = told                           # the user sets Tp = 0; its design is not live yet
    d = st.decide(told_network(told), Q0)
    assert d.finding is None and not d.retunes   # adapt off: never a retune
    zero = design(**design_inputs(told)).to_dict()
    st.designed(zero, told)
    d = st.decide(told_network(told), Q0)
    f = d.finding
    assert f is not None and f.new and f.disagree == ("Tp",)
    assert f.certificate.evaluated and not f.certificate.stable and f.certificate.spectral_abscissa > 0.1
    assert "Tp = 0 s" in f.message() and "NOT certified stable" in f.message()
    assert not st.decide(told_network(told), Q0).finding.new
    st.designed(zero, told)
    assert st.decide(told_network(told), Q0).finding.new


def test_a_failed_retune_keeps_the_live_design_and_the_policy_may_ask_again():
    told = values(adapt=True, **{"retune.min_interval": 0.0})
    st = SelfTuner(told)
    st.designed(design(**design_inputs(told)).to_dict(), told)
    link = Link(N=60.0)
    asked = []
    drive(st, link, 8.0, lambda d: asked.append(d) if d.retunes else None)
    assert len(asked) == 1
    st.failed()
    assert st.live == Network(40.0, 250.0, 0.3) and st.policy.pending is None
    drive(st, link, 9.0, lambda d: asked.append(d) if d.retunes else None)
    assert len(asked) == 2


def test_reconfigure_keeps_the_estimate_unless_its_settings_change():
    st = SelfTuner(values())
    link = Link()
    drive(st, link, 2.0)
    before = st.estimator
    st.reconfigure(values(**{"retune.band_N": 0.3, "guard.tolerance": 0.5}))
    assert st.estimator is before and st.policy.settings.band_N == 0.3
    assert st.guard.settings.tolerance == 0.5
    st.reconfigure(values(**{"estimate.flows_tc": 2.0}))
    assert st.estimator is not before and st.estimator.last is None
    st.reconfigure(values(**{"estimate.flows_tc": 2.0, "retune.period": 1.0}))
    assert st.period_ns == sec_to_ns(1.0) and not math.isnan(st.next_time)
