"""The noise-aware design: the noise term against values derived independently, the plant
description's calibration, the derivative filter chosen by the design, the refusals."""

import cmath
import math

import numpy as np
import pytest

from aqm_tuner.design import design, evaluate
from aqm_tuner.linear_model import DOMAIN, loop_model
from aqm_tuner.noise import NoiseTerm, check_noise, saturation_fraction
from aqm_tuner.params import TUNER_PARAMS, check, controller_values, design_inputs

NET = (50, 300, 0.7, 100)                    # the robustness scenario's known network
LOOP = dict(sample_period=0.01, derivative_filter_tc=0.05)
X = (1.02, 4.18, 4.30)                       # a stable point of that loop (r0, r1, r2)


def test_noise_term_at_the_nyquist_frequency_by_hand():
    """At w = pi/T, z = -1: I = T/2, Dd = 2/(T + 2 Tf), both real, so
    C = Kp + Ki T/2 + 2 Kd/(T + 2 Tf), |C S|^2 = C^2 / |1 + L|^2 with
    L = kappa K e^{-j w (R0 + T/2)} C / D(jw), D = 2 - b w^2 + j a w + j R0 w e^{-j R0 w},
    and the noise spectrum's shape 1 / |1 - e^{-T/R0} z^-1|^2 = 1 / (1 + e^{-T/R0})^2."""
    T, Tf, kappa = 0.01, 0.05, 1.3
    m = loop_model(*NET, **LOOP, gain_factor=kappa)
    N, C, Tp, q0 = NET
    R0 = q0 / C + Tp
    W0 = R0 * C / N
    K = N * W0 ** 3 / 2
    a, b = (W0 + 1) * R0, W0 * R0 ** 2
    r0, r1, r2 = X
    kp, ki, kd = r1 / (kappa * K), r0 / (kappa * K), (r2 - R0) / (kappa * K)
    w = math.pi / T
    Cw = kp + ki * T / 2 + 2 * kd / (T + 2 * Tf)
    D = 2 - b * w * w + 1j * a * w + 1j * R0 * w * cmath.exp(-1j * R0 * w)
    L = kappa * K * cmath.exp(-1j * w * (R0 + T / 2)) * Cw / D
    want = Cw ** 2 / abs(1 + L) ** 2 / (1 + math.exp(-T / R0)) ** 2
    nt = NoiseTerm.of(m, 8.2, 1.0)
    assert nt.integrand(X, [w])[0] == pytest.approx(want, rel=1e-12)
    assert nt.omega[-1] == w                 # the band's end is on the grid


def test_noise_term_is_the_h2_norm_of_the_control_sensitivity():
    """nu = weight (noise_rms sigma / p0)^2 with sigma^2 = (T/pi) int_0^{pi/T} |C S|^2 /
    |1 - a e^{-jwT}|^2 dw (a = e^{-T/R0}), the integral by adaptive quadrature (scipy) of the
    integrand above."""
    from scipy.integrate import quad

    m = loop_model(*NET, **LOOP)
    nt = NoiseTerm.of(m, 8.2, 2.0)
    T = 0.01
    val, _ = quad(lambda w: float(nt.integrand(X, [w])[0]), 0.0, math.pi / T, limit=2000,
                  epsabs=0.0, epsrel=1e-10)
    gain = math.sqrt(val * T / math.pi)
    # the band's trapezoidal rule to 1e-4 (measured 2e-5 here)
    assert nt.gain(X) == pytest.approx(gain, rel=1e-4)
    assert nt.value(X) == pytest.approx(2.0 * (8.2 * gain / m.op.p0) ** 2, rel=2e-4)
    # its gradient and Hessian (used by the minimax) against central differences
    v, g, H = nt.derivatives(np.array(X))
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-5
        assert g[i] == pytest.approx((nt.value(np.add(X, d)) - nt.value(np.subtract(X, d))) / 2e-5,
                                     rel=1e-6, abs=1e-6 * np.max(np.abs(g)))
        Hi = (nt.derivatives(np.add(X, d))[1] - nt.derivatives(np.subtract(X, d))[1]) / 2e-5
        assert H[i] == pytest.approx(Hi, rel=1e-4, abs=1e-9 * np.max(np.abs(H)))


def test_saturation_fraction_is_the_gaussian_tail():
    assert saturation_fraction(0.05, 0.05) == pytest.approx(0.15865525393, rel=1e-9)
    assert saturation_fraction(0.05, 0.0) == 0.0


@pytest.fixture(scope="module")
def plain():
    return design(*NET, **LOOP)


@pytest.fixture(scope="module")
def noisy():
    return design(plant=loop_model(*NET, **LOOP, gain_factor=1.34), noise_rms=8.2,
                  derivative_filter_range=(0.01, 1.0))


def test_the_noise_aware_design_trades_psi_for_less_noise_on_p(plain, noisy):
    c = noisy.certificate
    assert noisy.stable and c.noise_rms == 8.2 and c.cost == pytest.approx(c.psi + c.noise_term)
    # fewer marks from the noise than the plain optimum would make on the same plant
    plain_on_calibrated = evaluate(*noisy.plant.normalised(*plain.gains.__dict__.values()).as_array(),
                                   plant=noisy.plant.with_derivative_filter(0.05), noise_rms=8.2)
    assert c.p_noise_rms < 0.5 * plain_on_calibrated.certificate.p_noise_rms
    assert noisy.certificate.psi > plain.psi        # the cost of the noise term, in Psi
    # both certificates in the result: the calibrated model's and the fluid one's
    d = noisy.to_dict()
    assert d["calibration"] == {"gain_factor": 1.34, "extra_delay": 0.0, "K": pytest.approx(
        1.34 * noisy.operating_point.K), "calibrated": True}
    assert d["fluid"]["stable"] and d["fluid"]["margins"]["gain_margin"] > 1
    fluid = evaluate(*loop_model(*NET, **{**LOOP, "derivative_filter_tc": noisy.loop[
        "derivative_filter_tc"]}).normalised(noisy.gains.Kp, noisy.gains.Ki, noisy.gains.Kd)
        .as_array(), *NET, sample_period=0.01,
        derivative_filter_tc=noisy.loop["derivative_filter_tc"])
    assert d["fluid"]["psi"] == pytest.approx(fluid.psi, rel=1e-12)
    assert d["fluid"]["spectral_abscissa"] == pytest.approx(fluid.spectral_abscissa, rel=1e-9)


def test_the_filter_chosen_is_the_best_one_searched_and_is_pushed(noisy):
    fs = noisy.filter_search
    tf = noisy.loop["derivative_filter_tc"]
    assert fs.chosen == tf and noisy.plant.derivative_filter_tc == tf and 0.01 <= tf <= 1.0
    assert noisy.cost == pytest.approx(min(c for _, c in fs.trials), rel=1e-12)
    # a fixed filter on either side of the one chosen costs more
    for other in (tf / 1.5, tf * 1.5):
        fixed = design(plant=noisy.plant.with_derivative_filter(other), noise_rms=8.2)
        assert fixed.cost > noisy.cost
    assert controller_values(noisy.to_dict(), {"q0": 100.0, "derivative_filter_tc": 0.05})[
        "derivative_filter_tc"] == tf


def test_a_retune_searches_the_filter_near_the_previous_one(noisy):
    plant = loop_model(52, 300, 0.7, 100, **LOOP, gain_factor=1.34)
    kw = dict(plant=plant, noise_rms=8.2, derivative_filter_range=(0.01, 1.0))
    cold, warm = design(**kw), design(**kw, previous=noisy.to_dict())
    assert warm.filter_search.warm_start and not cold.filter_search.warm_start
    assert len(warm.filter_search.trials) < len(cold.filter_search.trials)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-3) and warm.stable


def test_a_gain_factor_scales_the_gains_and_nothing_else(plain):
    """r = K' (Ki, Kp), K' Kd + R0 with K' = kappa K: the stable set and Psi in r are the fluid
    plant's, so the optimum in r is the same and the gains are the fluid ones / kappa."""
    cal = design(plant=loop_model(*NET, **LOOP, gain_factor=2.0))
    assert cal.r.as_array() == pytest.approx(plain.r.as_array(), rel=1e-9)
    assert cal.gains.Kp == pytest.approx(plain.gains.Kp / 2, rel=1e-9)
    assert cal.gains.Kd == pytest.approx(plain.gains.Kd / 2, rel=1e-9)
    assert cal.psi == pytest.approx(plain.psi, rel=1e-9)
    assert cal.fluid.psi > cal.psi                  # half the gains on the fluid plant
    # an extra delay is a loop delay: the same design as that much latency
    a = design(plant=loop_model(*NET, **LOOP, extra_delay=0.2))
    b = design(*NET, **LOOP, latency=0.2)
    assert a.r.as_array() == pytest.approx(b.r.as_array(), rel=1e-9) and a.loop["tau"] == b.loop["tau"]
    assert a.fluid is not None and b.fluid is None


def test_the_plain_design_has_no_fluid_or_filter_section_and_the_same_numbers(plain):
    d = plain.to_dict()
    assert d["fluid"] is None and d["derivative_filter"] is None and not d["calibration"]["calibrated"]
    assert d["noise_rms"] == 0.0 and d["noise_term"] == 0.0 and d["cost"] == d["psi"]
    assert d["noise_gain"] > 0                      # reported for every digital loop
    assert d["plant"] == loop_model(*NET, **LOOP).description()


@pytest.mark.parametrize("kw, match", [
    ({"noise_rms": -1.0}, r"noise_rms = -1.0 is out of range: must be in \[0, 1000\]"),
    ({"noise_rms": 2000.0}, r"noise_rms = 2000.0 is out of range: must be in \[0, 1000\]"),
    ({"noise_rms": math.nan}, r"noise_rms = nan is out of range"),
    ({"noise_rms": "x"}, r"noise_rms = 'x' is not a number"),
    ({"noise_weight": -0.5}, r"noise_weight = -0.5 is out of range: must be in \[0, 1000\]"),
    ({"derivative_filter_range": (0.5, 0.1)}, r"derivative_filter_range = \(0.5, 0.1\) is out of range"),
    ({"derivative_filter_range": (0.0, 20.0)}, r"must be \(lo, hi\) with 0 < lo < hi <= 10 s"),
    ({"derivative_filter_range": (0.1, 0.5), "decay": 0.2}, "with a decay rate is not supported"),
])
def test_bad_design_inputs_are_refused_naming_value_and_range(kw, match):
    with pytest.raises(ValueError, match=match):
        design(*NET, **LOOP, **kw)


def test_noise_needs_a_digital_loop():
    with pytest.raises(ValueError, match="noise_rms = 1.0 needs a digital loop"):
        design(*NET, noise_rms=1.0)
    with pytest.raises(ValueError, match="noise_rms = 1.0 needs a digital loop"):
        check_noise(loop_model(*NET), 1.0, 1.0)


@pytest.mark.parametrize("kw, match", [
    ({"gain_factor": 0.05}, r"gain_factor = 0.05 is out of range: must be in \[0.1, 10\]"),
    ({"gain_factor": 11.0}, r"gain_factor = 11.0 is out of range"),
    ({"extra_delay": -0.1}, r"extra_delay = -0.1 is out of range: must be in \[0, 10\] s"),
    ({"extra_delay": 30.0}, r"extra_delay = 30.0 is out of range"),
    ({"extra_delay": 9.0, "latency": 9.0}, "latency \\+ extra_delay = 18.005 s must be <= 20 R0"),
])
def test_bad_calibrations_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        loop_model(1, 300, 0.0, 3, sample_period=0.01, **kw) if "latency" in kw \
            else loop_model(*NET, **LOOP, **kw)


def test_the_plant_description_round_trips_and_knows_its_fluid_model():
    m = loop_model(*NET, **LOOP, gain_factor=1.4, extra_delay=0.1)
    assert loop_model(**m.description()) == m and m.calibrated
    f = m.fluid()
    assert not f.calibrated and f.tau == pytest.approx(m.tau - 0.1) and f.K == m.op.K
    assert m.K == pytest.approx(1.4 * m.op.K)
    g = m.gains(X)
    assert m.normalised(g.Kp, g.Ki, g.Kd).as_array() == pytest.approx(X, rel=1e-12)
    assert DOMAIN.gain_factor_min == 0.1 and DOMAIN.gain_factor_max == 10.0


def test_tuner_parameters_of_the_noise_aware_design():
    values = {s.name: s.default for s in TUNER_PARAMS}
    kw = design_inputs(values)
    assert kw["noise_rms"] == 0.0 and kw["derivative_filter_range"] is None
    assert not kw["plant"].calibrated
    good = {**values, "gain_factor": 1.3, "noise_rms": 8.2, "derivative_filter_min": 0.01,
            "derivative_filter_max": 1.0}
    assert check(good) is None
    kw = design_inputs(good)
    assert kw["plant"].gain_factor == 1.3 and kw["derivative_filter_range"] == (0.01, 1.0)
    for bad, match in (({"derivative_filter_min": 0.5, "derivative_filter_max": 0.1},
                        "derivative_filter_range = \\(0.5, 0.1\\) is out of range"),
                       ({"noise_rms": 8.2, "sample_period": 0.0}, "needs a digital loop"),
                       ({"derivative_filter_min": 0.01, "derivative_filter_max": 1.0,
                         "decay": 0.1}, "is not supported"),
                       ({"extra_delay": 9.0, "latency": 9.0, "N": 1.0, "C": 300.0, "Tp": 0.0,
                         "q0": 3.0}, "must be <= 20 R0")):
        assert match and __import__("re").search(match, check({**values, **bad}))
