"""The retune policy and the wrong-network guard as pure classes (issue 17).

The estimates are built by hand (values, standard errors, states), the certificate is a
fake callable that records its calls; one test uses the production certifier on the
issue's case (a design for Tp = 0 on a 0.3 s network).
"""

from __future__ import annotations

import math
from dataclasses import fields

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aqm_common.params import ParameterError, defaults
from aqm_tuner.adapt import (ADAPT_PARAMS, GUARD_PARAMS, RETUNE_PARAMS, GainCertificate, GuardSettings,
                             RetunePolicy, RetuneSettings, WrongNetworkGuard, check_adapt_values,
                             deviations)
from aqm_tuner.estimator import HELD, LIVE, Estimate, Network, NetworkEstimate
from aqm_tuner.params import TUNER_PARAMS
from aqm_tuner.selftune import gain_certifier


def _fields(cls):
    return [f.name for f in fields(cls)]


DESIGN = Network(40.0, 250.0, 0.3)
Q0 = 100.0
R0 = Q0 / DESIGN.C + DESIGN.Tp       # 0.7 s


def q(value, se=0.0, state=LIVE, z=1.96):
    return Estimate(value, se, value - z * se, value + z * se, state, 0.0)


def estimate(t, N=40.0, C=250.0, Tp=0.3, se=(0.5, 0.3, 0.002), state=LIVE):
    n, c, tp = q(N, se[0], state), q(C, se[1]), q(Tp, se[2])
    return NetworkEstimate(t=t, N=n, C=c, Tp=tp, N_count=n, N_window=q(math.nan), R=q(0.7),
                           p=q(0.1), q_mean=100.0, utilisation=1.0, samples=int(t * 100), restarts=0)


class FakeCertifier:
    """Stable unless the network's Tp is above ``unstable_above``; records every call."""

    def __init__(self, unstable_above=math.inf, refuse_above=math.inf):
        self.unstable_above = unstable_above
        self.refuse_above = refuse_above
        self.calls = []

    def __call__(self, net):
        self.calls.append(net)
        if net.N > self.refuse_above:
            return GainCertificate(net, False, math.nan, "no TCP equilibrium")
        stable = net.Tp <= self.unstable_above
        return GainCertificate(net, stable, -0.3 if stable else 0.2)


def test_deviation_of_tp_is_relative_to_the_round_trip():
    d = deviations(Network(44.0, 200.0, 0.37), DESIGN, Q0)
    assert d["N"] == pytest.approx(0.1) and d["C"] == pytest.approx(0.2)
    assert d["Tp"] == pytest.approx(0.07 / R0)
    assert deviations(Network(40.0, 250.0, 0.3), Network(40.0, 250.0, 0.0), Q0)["Tp"] == \
        pytest.approx(0.3 / 0.4)          # a design for Tp = 0 is valid; the deviation finite


def test_band_retune_after_the_dwell_then_hysteresis_holds():
    """N 12 % off (band 10 %, dwell 1 s): 'dwell' for 1 s, then a band retune; while it is
    pending nothing more; once it is live (the design is the new network) a deviation that
    flickers between 6 % and 11 % of the new design does not retune again until it has
    first fallen below (1 - hysteresis) x band = 5 % ... and the flicker then is a retune only
    after the dwell and min_interval."""
    pol = RetunePolicy(RetuneSettings(dwell=1.0, min_interval=5.0))
    d = pol.decide(estimate(10.0, N=44.8), DESIGN, Q0)
    assert not d.retune and d.reason == "dwell" and d.outside == ("N",)
    assert pol.decide(estimate(10.5, N=44.8), DESIGN, Q0).reason == "dwell"
    d = pol.decide(estimate(11.0, N=44.8), DESIGN, Q0)
    assert d.retune and d.reason == "band" and d.network == Network(44.8, 250.0, 0.3)
    assert "left the band" in d.detail and "N 12.0%" in d.detail
    assert pol.decide(estimate(11.5, N=50.0), DESIGN, Q0).reason == "pending"
    pol.finished(ok=True)
    new = Network(44.8, 250.0, 0.3)
    # within the band of the new design
    assert pol.decide(estimate(12.0, N=44.8 * 1.06), new, Q0).reason == "inside"
    # hysteresis: out at 11 %, stays out at 6 % (> 5 %), back in at 4 %
    assert pol.decide(estimate(13.0, N=44.8 * 1.11), new, Q0).reason == "dwell"
    assert pol.decide(estimate(13.5, N=44.8 * 1.06), new, Q0).reason == "dwell"
    assert pol.decide(estimate(14.0, N=44.8 * 1.04), new, Q0).reason == "inside"
    # out again: the dwell restarts, and min_interval (5 s after 11 s) holds it until 16 s
    assert pol.decide(estimate(14.5, N=44.8 * 1.11), new, Q0).reason == "dwell"
    d = pol.decide(estimate(15.6, N=44.8 * 1.11), new, Q0)
    assert d.reason == "interval" and "min_interval 5 s" in d.detail
    d = pol.decide(estimate(16.0, N=44.8 * 1.11), new, Q0)
    assert d.retune and d.reason == "band" and pol.retunes == 2


def test_a_deviation_inside_the_estimates_interval_is_not_a_band_exit():
    """12 % off, but the estimate's interval covers the design value: no evidence, no retune."""
    pol = RetunePolicy(RetuneSettings(dwell=0.0, min_interval=0.0))
    d = pol.decide(estimate(10.0, N=44.8, se=(3.0, 0.3, 0.002)), DESIGN, Q0)
    assert not d.retune and d.reason == "inside"
    assert pol.decide(estimate(10.5, N=44.8), DESIGN, Q0).retune


def test_each_quantity_has_its_band():
    pol = RetunePolicy(RetuneSettings(band_C=0.3, band_Tp=0.05, dwell=0.0, min_interval=0.0))
    assert pol.decide(estimate(1.0, C=300.0), DESIGN, Q0).reason == "inside"     # 20 % < 30 %
    d = pol.decide(estimate(2.0, Tp=0.3 + 0.04 * R0), DESIGN, Q0)               # 4 % of R0
    assert d.reason == "inside"
    d = pol.decide(estimate(3.0, Tp=0.3 + 0.06 * R0), DESIGN, Q0)
    assert d.retune and d.outside == ("Tp",)


def test_uncertified_gains_retune_at_once():
    """The live gains not certified on the estimate: a retune now, without dwell or interval,
    even inside the band; the certificate is computed again only when the estimate moved by
    recheck (2 %) or the design changed."""
    cert = FakeCertifier(unstable_above=0.35)
    pol = RetunePolicy(RetuneSettings(dwell=10.0, min_interval=100.0), certify=cert)
    assert pol.decide(estimate(1.0), DESIGN, Q0).reason == "inside"
    assert pol.decide(estimate(1.5, N=40.2), DESIGN, Q0).reason == "inside"
    assert len(cert.calls) == 1                           # 0.5 % moved: the cached certificate
    d = pol.decide(estimate(2.0, Tp=0.36), DESIGN, Q0)    # 8.6 % of R0 < band, but unstable
    assert d.retune and d.reason == "uncertified" and not d.certificate.stable
    assert "NOT certified stable there (spectral abscissa +0.2 1/s)" in d.detail
    assert len(cert.calls) == 2
    assert pol.decide(estimate(2.1, Tp=0.36), DESIGN, Q0).reason == "pending"
    new_cert = FakeCertifier(unstable_above=1.0)
    pol.finished(ok=True, certify=new_cert)
    d = pol.decide(estimate(2.5, Tp=0.36), Network(40.0, 250.0, 0.36), Q0)
    assert d.reason == "inside" and d.certificate.stable and len(new_cert.calls) == 1
    assert pol.certificate_checks == 3


def test_a_failed_retune_keeps_the_old_gains_and_may_be_asked_again():
    cert = FakeCertifier(unstable_above=0.35)
    pol = RetunePolicy(RetuneSettings(), certify=cert)
    assert pol.decide(estimate(1.0, Tp=0.4), DESIGN, Q0).retune
    pol.finished(ok=False)
    assert pol.decide(estimate(1.1, Tp=0.4), DESIGN, Q0).reason == "uncertified"


def test_no_retune_on_an_estimate_that_is_not_live_or_not_certifiable():
    cert = FakeCertifier(refuse_above=100.0)
    pol = RetunePolicy(RetuneSettings(dwell=0.0, min_interval=0.0), certify=cert)
    d = pol.decide(estimate(1.0, N=60.0, state=HELD), DESIGN, Q0)
    assert not d.retune and d.reason == "not live" and "N held" in d.detail
    assert cert.calls == []
    d = pol.decide(estimate(2.0, N=400.0), DESIGN, Q0)
    assert not d.retune and d.reason == "not certifiable" and "no TCP equilibrium" in d.detail


def test_guard_names_both_networks_and_the_certificate():
    """Told Tp = 0 on a 0.3 s network: a finding (new once), with the told and the estimated
    network, the intervals and the certificate of the gains on the estimated network; once
    told the right network, no finding; told wrong again, a new finding."""
    cert = FakeCertifier(unstable_above=0.1)
    guard = WrongNetworkGuard(certify=cert)
    told = Network(40.0, 250.0, 0.0)
    f = guard.check(estimate(5.0), told, Q0)
    assert f is not None and f.new and f.disagree == ("Tp",)
    assert f.told == told and f.estimated == Network(40.0, 250.0, 0.3)
    assert f.intervals["Tp"] == pytest.approx((0.3 - 1.96 * 0.002, 0.3 + 1.96 * 0.002))
    msg = f.message()
    assert "(N = 40, C = 250 packets/s, Tp = 0 s)" in msg and "Tp = 0.3 [0.2961, 0.3039] s" in msg
    assert "NOT certified stable there" in msg
    assert f.to_dict()["certificate"]["stable"] is False
    again = guard.check(estimate(5.5), told, Q0)
    assert again is not None and not again.new and len(cert.calls) == 1
    assert guard.check(estimate(6.0), DESIGN, Q0) is None
    assert guard.check(estimate(6.5), told, Q0).new
    # within tolerance (10 %) or inside the interval: no finding; an estimate not live: none
    assert guard.check(estimate(7.0, N=43.0), DESIGN, Q0) is None
    assert guard.check(estimate(7.5, N=50.0, se=(10.0, 0.3, 0.002)), DESIGN, Q0) is None
    assert guard.check(estimate(8.0, state=HELD), told, Q0) is None
    assert GuardSettings(tolerance=0.0) and WrongNetworkGuard(GuardSettings(tolerance=0.0)).check(
        estimate(9.0, N=41.5), DESIGN, Q0).disagree == ("N",)


def test_guard_with_the_production_certifier_on_the_issues_case():
    """The issue's case with the real design and evaluate: the tuner told Tp = 0 designs for
    (40, 250, 0), the network is (40, 250, 0.3): the finding says the gains are not certified
    stable there (spectral abscissa > 0), and the same gains on the told network are."""
    from aqm_tuner.design import design
    from aqm_tuner.params import design_kwargs

    told = {**defaults(TUNER_PARAMS), "N": 40.0, "C": 250.0, "Tp": 0.0, "q0": Q0}
    d = design(**design_kwargs(told))
    certify = gain_certifier(d.gains.to_dict(), told)
    guard = WrongNetworkGuard(certify=certify)
    f = guard.check(estimate(10.0), Network(40.0, 250.0, 0.0), Q0)
    assert f.disagree == ("Tp",) and f.certificate.evaluated
    assert not f.certificate.stable and f.certificate.spectral_abscissa > 0.0
    assert "NOT certified stable there (spectral abscissa +" in f.message()
    on_told = certify(Network(40.0, 250.0, 0.0))
    assert on_told.stable and on_told.spectral_abscissa == pytest.approx(d.spectral_abscissa, rel=1e-9)
    # a network the design refuses (no TCP equilibrium): a certificate with the reason
    bad = certify(Network(5000.0, 250.0, 0.3))
    assert not bad.stable and "no TCP equilibrium" in bad.reason and "cannot be certified" in bad.text()


def test_the_certifier_certifies_on_the_calibrated_plant_the_design_uses():
    """Defect (phase 2): the certifier evaluated the gains on the fluid model whatever the
    calibration.  With gain_factor = 3 (the real plant's gain 3 times the fluid model's) the
    design for the fluid plant is unstable on the calibrated plant (abscissa +0.12 1/s): the
    certifier must say so (it said 'certified stable', abscissa -0.63), as the design's own
    evaluate does on that plant description."""
    from aqm_tuner.design import design, evaluate
    from aqm_tuner.params import design_inputs, plant_description

    fluid = {**defaults(TUNER_PARAMS), "N": 40.0, "C": 250.0, "Tp": 0.3, "q0": Q0}
    d = design(**design_inputs(fluid))
    calibrated = {**fluid, "gain_factor": 3.0}
    cert = gain_certifier(d.gains.to_dict(), calibrated)(DESIGN)
    model = plant_description(calibrated)
    r = model.normalised(d.gains.Kp, d.gains.Ki, d.gains.Kd)
    ev = evaluate(r.r0, r.r1, r.r2, plant=model)
    assert not ev.stable and not cert.stable and cert.evaluated
    assert cert.spectral_abscissa == pytest.approx(ev.spectral_abscissa, rel=1e-9)
    assert cert.spectral_abscissa > 0.1
    # and on the fluid values the same gains are certified, as the design says
    on_fluid = gain_certifier(d.gains.to_dict(), fluid)(DESIGN)
    assert on_fluid.stable and on_fluid.spectral_abscissa == pytest.approx(d.spectral_abscissa, rel=1e-9)


@pytest.mark.parametrize("cls, kwargs, text", [
    (RetuneSettings, {"band_N": 0.0}, "retune.band_N = 0.0 is out of range: must be in (0, 10]"),
    (RetuneSettings, {"band_C": -0.1}, "retune.band_C = -0.1 is out of range"),
    (RetuneSettings, {"band_Tp": math.inf}, "retune.band_Tp = inf is not finite"),
    (RetuneSettings, {"hysteresis": 1.0}, "retune.hysteresis = 1.0 is out of range: must be in [0, 1)"),
    (RetuneSettings, {"dwell": -1.0}, "retune.dwell = -1.0 is out of range: must be in [0, 3600]"),
    (RetuneSettings, {"min_interval": 1e9}, "retune.min_interval = 1000000000.0 is out of range"),
    (RetuneSettings, {"recheck": 2.0}, "retune.recheck = 2.0 is out of range: must be in [0, 1]"),
    (RetuneSettings, {"period": 0.0}, "retune.period = 0.0 is out of range: must be in [0.01, 60]"),
    (RetuneSettings, {"band_N": "0.1"}, "retune.band_N = '0.1' has the wrong type"),
    (GuardSettings, {"tolerance": -1.0}, "guard.tolerance = -1.0 is out of range: must be in [0, 10]"),
])
def test_bad_thresholds_are_refused_naming_value_and_range(cls, kwargs, text):
    with pytest.raises(ParameterError) as exc:
        cls(**kwargs)
    assert text in str(exc.value)
    prefix = "guard." if cls is GuardSettings else "retune."
    name, value = next(iter(kwargs.items()))
    with pytest.raises(ParameterError) as exc:
        cls.from_values({prefix + name: value})
    assert text in str(exc.value)
    assert text in check_adapt_values({prefix + name: value}, 0.01)


def test_the_specs_fit_the_tuners_table_and_yaml():
    """The tuner registers ADAPT_PARAMS in TUNER_PARAMS (phase 2): no name twice, no scalar
    that is also a group (``adapt`` and ``adapt.x`` cannot both be written in a parameter
    file), the defaults pass the cross-check at the tuner's sample period."""
    names = [s.name for s in ADAPT_PARAMS]
    every = [s.name for s in TUNER_PARAMS]
    assert len(set(every)) == len(every) and set(names) <= set(every)
    groups = {n.split(".", 1)[0] for n in every if "." in n}
    assert not groups & set(every)
    assert check_adapt_values(defaults(ADAPT_PARAMS), 0.01) is None
    assert "network_estimate_period = -1.0 is out of range: must be in [0, 60]" in \
        check_adapt_values({"network_estimate_period": -1.0}, 0.01)
    assert "estimate.delay_tc = 0.05 s is out of range: must be >= 2 sample periods" in \
        check_adapt_values({"estimate.delay_tc": 0.05}, 0.05)
    assert {s.name for s in RETUNE_PARAMS if s.name != "adapt"} == \
        {"retune." + f for f in _fields(RetuneSettings)}
    assert {s.name for s in GUARD_PARAMS} == {"guard." + f for f in _fields(GuardSettings)}


@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(0.001, 2.0), st.floats(20.0, 80.0), st.floats(150.0, 450.0),
                          st.floats(0.0, 1.0), st.booleans(), st.booleans()), min_size=1, max_size=60))
def test_band_retunes_keep_the_interval_and_never_overlap(steps):
    """Random estimates, random retune completions: two band retunes are at least
    min_interval apart, no retune is asked while one is pending, and a band retune always
    follows at least dwell seconds outside the band (counted from the last successful
    retune: after a failed one the estimate has been outside all along)."""
    s = RetuneSettings(dwell=0.5, min_interval=3.0)
    pol = RetunePolicy(s)
    design, t, last_band, pending = DESIGN, 0.0, -math.inf, False
    outside_since = None
    for dt, N, C, Tp, done, ok in steps:
        t += dt
        if pending and done:
            pol.finished(ok=ok)
            pending = False
            if ok:
                design, outside_since = target, None
        d = pol.decide(estimate(t, N=N, C=C, Tp=Tp), design, Q0)
        if pending:
            assert not d.retune and d.reason == "pending"
            continue
        if d.outside:
            outside_since = t if outside_since is None else outside_since
        else:
            outside_since = None
        if d.retune:
            assert d.reason == "band"
            assert t - last_band >= s.min_interval
            assert outside_since is not None and t - outside_since >= s.dwell - 1e-12
            last_band, pending, target = t, True, d.network
