"""The closed-loop frequency-response estimate, the excitation and the model fit (aqm_tuner.identify)."""

import math

import numpy as np
import pytest
from scipy import stats

from aqm_tuner.identify import (FrequencyResponse, Multisine, closed_loop_response, f2_quantile, fit_plant,
                                odd_multisine, plant_response, queue_noise, t_quantile)
from aqm_tuner.linear_model import loop_model, operating_point


def test_quantiles_against_scipy():
    for dof in (1, 2, 3, 4, 5, 10, 13, 14, 22, 100, 999, 5000, 14.5):
        for prob in (0.9, 0.95, 0.975, 0.995):
            exact = float(dof).is_integer() and dof <= 1000       # else the Cornish-Fisher expansion
            assert t_quantile(prob, dof) == pytest.approx(stats.t.ppf(prob, dof), rel=1e-9 if exact else 1e-5)
            assert f2_quantile(prob, 2 * dof) == pytest.approx(stats.f.ppf(prob, 2, 2 * dof), rel=1e-12)
    assert t_quantile(0.975, math.inf) == pytest.approx(1.959964, abs=1e-6)


def test_odd_multisine_lines_amplitude_and_crest_factor():
    m = odd_multisine(0.01, 48.0, 2.5 / 0.7, 8, rms=0.015, seed=3)
    w1 = 2 * math.pi / 48.0
    assert m.period_samples == 4800 and len(m.harmonics) == 8
    assert all(k % 2 == 1 for k in m.harmonics) and list(m.harmonics) == sorted(set(m.harmonics))
    assert m.harmonics[0] == 1 and m.harmonics[-1] * w1 <= 2.5 / 0.7
    # the samples are the cosine sum (computed here without the FFT), of the rms asked for
    n = np.arange(m.period_samples)
    direct = sum(a * np.cos(2 * np.pi * k * n / m.period_samples + ph)
                 for k, a, ph in zip(m.harmonics, m.amplitudes, m.phases))
    np.testing.assert_allclose(m.signal(), direct, atol=1e-14)
    assert np.sqrt(np.mean(direct ** 2)) == pytest.approx(0.015, rel=1e-12) == m.rms
    assert m.peak / m.rms < 2.3            # random phases give about 3 for 8 lines
    np.testing.assert_array_equal(m.values(10, start=m.period_samples + 5), m.signal()[5:15])
    assert Multisine.from_dict(m.to_dict()) == m
    with pytest.raises(ValueError, match="lines = 9 is out of range: 3 odd harmonics"):
        odd_multisine(0.01, 10.0, 3.5, 9, rms=0.01)
    with pytest.raises(ValueError, match="not a whole number"):
        odd_multisine(0.01, 10.005, 3.5, 2, rms=0.01)


def test_the_model_is_the_tuners_linearisation_scaled():
    op = operating_point(40, 250, 0.3, 100)
    w = np.geomspace(0.01, 20, 50)
    lm = loop_model(40, 250, 0.3, 100)
    np.testing.assert_allclose(plant_response(op, w, hold=0.005), lm.plant(w) * np.exp(-0.005j * w), rtol=1e-12)
    # the static gain is gain_factor K / 2 whatever the pole; the high-frequency gain scales by both
    for beta in (0.5, 1.0, 2.0):
        assert plant_response(op, [1e-9], gain_factor=1.3, pole_factor=beta)[0] == pytest.approx(1.3 * op.K / 2)
        hi = plant_response(op, [1e4], gain_factor=1.3, pole_factor=beta)[0] / plant_response(op, [1e4])[0]
        assert abs(hi) == pytest.approx(1.3 * beta, rel=1e-3)
    # the extra delay is a pure phase
    r = plant_response(op, w, extra_delay=0.1) / plant_response(op, w)
    np.testing.assert_allclose(r, np.exp(-0.1j * w), rtol=1e-12)


def _loop(b, a, delay, kp, ki, r, periods, noise_std, seed):
    """A discrete linear loop: q = -P p + v with P(z) = b z^-(delay + 1) / (1 - a z^-1) and v an AR(1)
    noise (low-frequency, as the queue's); p = kp q + ki sum q + r (a PI on the queue, plus the excitation)."""
    n = r.size * periods
    w = np.random.default_rng(seed).standard_normal(n) * noise_std
    q, p = np.zeros(n), np.zeros(n)
    y = v = integral = 0.0
    rr = np.tile(r, periods)
    for k in range(n):
        y = a * y + (b * p[k - delay - 1] if k > delay else 0.0)
        v = 0.9 * v + w[k]
        q[k] = -y + v
        integral += ki * q[k]
        p[k] = kp * q[k] + integral + rr[k]
    return q, p


def test_the_closed_loop_estimate_is_consistent_where_the_direct_one_is_not():
    """A synthetic loop with a known plant and noise that the controller feeds back into p (the
    excitation's power in p about equal to the noise's at the lowest line): the
    estimate through the excitation holds the true P within its 95 % discs; the ratio of the
    cross and auto spectra of q and p (the open-loop formula) is far off at low frequencies."""
    T = 0.01
    ex = odd_multisine(T, 20.0, 6.0, 6, rms=0.02, seed=1)
    b, a, d = 2.0, 0.99, 30               # P(z) = 2 z^-31 / (1 - 0.99 z^-1): gain 200, pole 1 rad/s, 0.31 s
    kp, ki = 0.001, 0.00005               # crossover ~0.8 rad/s, phase margin ~40 deg
    q, p = _loop(b, a, d, kp, ki, ex.signal(), 201, noise_std=2.0, seed=4)
    n = ex.period_samples
    q, p = q[n:], p[n:]                                   # the first period: the transient
    frf = closed_loop_response(q, p, ex)
    zi = np.exp(-1j * ex.omega * T)
    truth = b * zi ** (d + 1) / (1 - a * zi)
    err = np.abs(frf.response - truth)
    assert frf.periods == 200 and np.all(frf.radius() < 0.3 * np.abs(truth))
    assert np.count_nonzero(err <= frf.radius()) >= 5          # 95 % discs: 5 or 6 of the 6 lines
    assert np.all(err <= 2 * frf.radius())
    # the direct (open-loop) estimate S_qp / S_pp from the same record
    Q = np.fft.rfft(q.reshape(-1, n), axis=1)[:, list(ex.harmonics)]
    Pp = np.fft.rfft(p.reshape(-1, n), axis=1)[:, list(ex.harmonics)]
    direct = -np.mean(Q * np.conj(Pp), axis=0) / np.mean(np.abs(Pp) ** 2, axis=0)
    assert np.abs(direct[0] - truth[0]) > 3 * frf.radius()[0]
    assert np.abs(direct[0] - truth[0]) > 0.4 * abs(truth[0])


def test_the_fit_recovers_known_coefficients_with_honest_intervals():
    op = operating_point(40, 250, 0.3, 100)
    w = np.geomspace(0.13, 3.5, 8)
    true = dict(gain_factor=1.4, pole_factor=0.8, extra_delay=0.06)
    G0 = plant_response(op, w, hold=0.005, **true)
    std = 0.08 * np.abs(G0)
    rng = np.random.default_rng(7)
    hits = {k: 0 for k in true}
    for trial in range(20):
        noise = std / np.sqrt(2) * (rng.standard_normal(8) + 1j * rng.standard_normal(8))
        frf = FrequencyResponse(w, G0 + noise, std ** 2, 16, np.full(8, 10.0), np.full(8, 10.0))
        fit = fit_plant(frf, op, hold=0.005, free=tuple(true))
        for k, v in true.items():
            e = fit.parameters[k]
            hits[k] += e.low <= v <= e.high
        assert fit.dof == 13
    # 95 % intervals: at least 16 of 20 hold the truth (binomial: fails with probability < 2 %)
    assert all(h >= 16 for h in hits.values()), hits
    # noiseless: exact, and the two-parameter model on a pure gain-and-delay plant too
    frf = FrequencyResponse(w, plant_response(op, w, hold=0.005, gain_factor=0.7, extra_delay=0.2),
                            np.zeros(8), 16, np.full(8, np.inf), np.full(8, np.inf))
    fit = fit_plant(frf, op, hold=0.005)
    assert fit.value("gain_factor") == pytest.approx(0.7, rel=1e-8)
    assert fit.value("extra_delay") == pytest.approx(0.2, abs=1e-8)
    assert fit.value("pole_factor") == 1.0 and fit.parameters["pole_factor"].std == 0.0
    with pytest.raises(ValueError, match="give distinct names"):
        fit_plant(frf, op, free=("gain",))


def test_queue_noise_of_white_noise_around_a_periodic_response():
    rng = np.random.default_rng(2)
    n, M = 500, 12
    periodic = 20 * np.sin(2 * np.pi * 3 * np.arange(n) / n)
    q = np.tile(periodic, M) + 100 + rng.standard_normal(n * M) * 1.5
    got = queue_noise(q, n)
    assert got.noise_rms == pytest.approx(1.5, rel=0.03) and got.queue_rms == pytest.approx(1.5, rel=0.03)
    assert got.noise_rms_low < 1.5 < got.noise_rms_high
    # a random walk's steps are what the white-equivalent level measures, its rms the slow part
    walk = np.cumsum(rng.standard_normal(n * M)) * 0.5
    got = queue_noise(walk - np.mean(walk), n)
    assert got.noise_rms == pytest.approx(0.5 / math.sqrt(2), rel=0.05) and got.queue_rms > 3
    with pytest.raises(ValueError, match="whole number"):
        queue_noise(q[:-1], n)
