"""Closed-loop metrics against trajectories whose metrics are known in closed form."""

import math

import numpy as np
import pytest

from aqm_bringup.metrics import loop_metrics

T = 0.01  # s


def first_order(tau=2.0, q0=100.0, duration=40.0):
    t = np.arange(0.0, duration, T)
    return t, q0 * (1.0 - np.exp(-t / tau))


def test_first_order_step():
    tau = 2.0
    t, q = first_order(tau)
    m = loop_metrics(t, q, 100.0)
    # 10 % -> 90 %: tau ln 9; 2 % band: tau ln 50 (to within one sample)
    assert m["rise_time"] == pytest.approx(tau * math.log(9.0), abs=T)
    assert m["settling_time"] == pytest.approx(tau * math.log(50.0), abs=T)
    assert m["overshoot"] == 0.0
    # ISE as the left Riemann sum of (q0 e^{-t/tau})^2: a geometric series (tail beyond 40 s ~ e^-40)
    assert m["ise"] == pytest.approx(100.0**2 * T / (1.0 - math.exp(-2.0 * T / tau)), rel=1e-9)
    assert abs(m["steady_state_error"]) < 2.0
    assert m["q_max"] <= 100.0 and m["q_min"] >= 98.0


def test_underdamped_overshoot_and_percentiles():
    zeta, wn = 0.3, 1.0
    t = np.arange(0.0, 60.0, T)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    m = loop_metrics(t, 50.0 * y, 50.0, p=np.full_like(t, 0.2), utilisation=np.ones_like(t))
    expected = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert m["overshoot"] == pytest.approx(expected, rel=1e-3)
    assert m["mean_p"] == pytest.approx(0.2) and m["utilisation"] == pytest.approx(1.0)
    assert m["q_p5"] <= m["q_p50"] <= m["q_p95"]


def test_never_settles():
    t = np.arange(0.0, 10.0, T)
    q = 100.0 + 20.0 * np.sin(t)
    m = loop_metrics(t, q, 100.0, q_init=0.0)
    assert math.isnan(m["settling_time"])
    assert m["transient_end"] == pytest.approx(t[0] + 0.5 * (t[-1] - t[0]))


def test_bad_input():
    with pytest.raises(ValueError, match="same length"):
        loop_metrics([0.0, 1.0], [1.0], 1.0)
    with pytest.raises(ValueError, match="increasing"):
        loop_metrics([0.0, 0.0, 1.0], [1.0, 2.0, 3.0], 1.0)


def test_a_settling_in_the_last_quarter_counts_as_none():
    """Issue 18, defect 9: a noisy loop that sat in the 2 % band for its last samples 'settled'
    at t = 99.7 s of 100, and the percentiles were taken over a handful of samples."""
    t = np.arange(10_000) * 0.01
    rng = np.random.default_rng(3)
    q = 100.0 + 10.0 * rng.standard_normal(t.size)
    q[0] = 0.0
    q[-25:] = 100.5                       # in the band for the last 25 samples only
    m = loop_metrics(t, q, 100.0)
    assert math.isnan(m["settling_time"])
    assert m["transient_end"] == pytest.approx(49.995) and m["window_samples"] == 5000.0
    # the percentiles of the noise, not of the last 25 samples
    assert m["q_p95"] - m["q_p5"] > 25.0
    from aqm_bringup.metrics import window_rule

    assert window_rule(m) == ("t >= 49.995 s, 5000 samples, from half the run: no 2 % settling "
                              "before the last quarter of the run")
    # a settling before the last quarter still opens the window
    q2 = np.where(t < 30.0, 100.0 + 10.0 * np.sin(t), 100.2)
    q2[0] = 0.0
    m2 = loop_metrics(t, q2, 100.0)
    assert 29.0 < m2["settling_time"] <= 30.0 and m2["transient_end"] == m2["settling_time"]
    assert window_rule(m2).endswith("from the 2 % settling time")
    # a fixed window (aqm simulate/run --transient S)
    m3 = loop_metrics(t, q, 100.0, transient_end=80.0)
    assert m3["transient_end"] == 80.0 and m3["window_samples"] == 2000.0
    assert window_rule(m3, 80.0).endswith("fixed by --transient 80")
