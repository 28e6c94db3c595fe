"""The PID law against its definition: the discretisation, anti-windup, limits, bumpless changes."""

import math

import numpy as np
import pytest

from aqm_pid_controller import make_law
from aqm_pid_controller.discretisation import pid_response
from aqm_pid_controller.pid import default_tracking_tc

UNLIMITED = {"anti_windup": "none", "i_min": -1e9, "i_max": 1e9}


def run(law, samples):
    return [law.update(t, q) for t, q in samples]


# ------------------------------------------------------------------ discretisation
@pytest.mark.parametrize("derivative_on", ["measurement", "error"])
@pytest.mark.parametrize("tf", [0.0, 0.05])
@pytest.mark.parametrize("omega", [0.05, 0.7, 6.0, 120.0])
def test_steady_state_gain_matches_pid_response(omega, tf, derivative_on):
    """A long sinusoid at fixed T: the fitted complex gain equals discretisation.pid_response."""
    kp, ki, kd, T = 3.845e-3, 1.48e-3, 2.091e-3, 0.01
    law = make_law(dict(kp=kp, ki=ki, kd=kd, derivative_filter_tc=tf, q_ref=100.0, p_ff=0.5,
                        derivative_on=derivative_on, **UNLIMITED))
    period = 2 * math.pi / omega
    n_fit = max(int(round(10 * period / T)), 400)
    n = n_fit + 400   # the filter's transient (pole Tf/(Tf + T)) decays below 1e-30
    k = np.arange(n)
    # integer-nanosecond stamps, converted as the node converts them
    u = np.array([law.update((10**9 + int(j) * 10_000_000) / 1e9, 100.0 + math.sin(omega * j * T))
                  for j in k]) - 0.5
    kk = k[-n_fit:]
    basis = np.column_stack([np.ones(n_fit), np.sin(omega * kk * T), np.cos(omega * kk * T)])
    coef, *_ = np.linalg.lstsq(basis, u[-n_fit:], rcond=None)
    # input Im(e^{j w k T}) -> output Im(G e^{j w k T}) = Re G sin + Im G cos (+ the integral's offset)
    gain = coef[1] + 1j * coef[2]
    expected = pid_response(omega, kp, ki, kd, T, tf)
    assert abs(gain - expected) <= 1e-9 * abs(expected)
    assert np.max(np.abs(basis @ coef - u[-n_fit:])) < 1e-12  # nothing but that sinusoid


def test_impulse_response_matches_z_domain_recursion():
    """A unit pulse in q at fixed T against C(z) = Kp + Ki T/(1 - z^-1) + Kd (1 - z^-1)/(Tf + T - Tf z^-1)."""
    kp, ki, kd, tf, T = 0.02, 0.005, 0.01, 0.03, 0.01
    law = make_law(dict(kp=kp, ki=ki, kd=kd, derivative_filter_tc=tf, q_ref=50.0, p_ff=0.5,
                        **UNLIMITED))
    law.update(0.0, 50.0)                        # initialise at e = 0
    e = [0.0, 1.0] + [0.0] * 30
    got = [law.update((j + 1) * T, 50.0 + x) - 0.5 for j, x in enumerate(e)]
    # independent: impulse response of each term of C(z), from the start of the pulse
    h_i = [ki * T] * 31                                      # T/(1 - z^-1)
    pole = tf / (tf + T)                                     # (1 - z^-1)/((Tf + T)(1 - pole z^-1))
    h_d = [1 / (tf + T)] + [(pole ** m - pole ** (m - 1)) / (tf + T) for m in range(1, 31)]
    want = [0.0] + [(kp if m == 0 else 0.0) + h_i[m] + kd * h_d[m] for m in range(31)]
    assert got == pytest.approx(want, rel=1e-12, abs=1e-16)


def test_hand_computed_sequence_with_varying_intervals():
    """T_k from the stamps (0.1, 0.15, 0.05 s); every number below worked out by hand."""
    law = make_law(dict(kp=0.01, ki=0.002, kd=0.005, derivative_filter_tc=0.1, q_ref=10.0,
                        p_ff=0.2))
    got = run(law, [(1.0, 12.0), (1.1, 14.0), (1.25, 11.0), (1.3, 9.0)])
    # k0: e = 2, no interval: 0.2 + 0.02
    # k1: e = 4, T = 0.1: u_I = 0.0008, d = 2/0.2 = 10, 0.2 + 0.04 + 0.0008 + 0.05
    # k2: e = 1, T = 0.15: u_I = 0.0011, d = (0.1*10 - 3)/0.25 = -8, 0.2 + 0.01 + 0.0011 - 0.04
    # k3: e = -1, T = 0.05: u_I = 0.0010, d = (0.1*-8 - 2)/0.15, 0.2 - 0.01 + 0.001 + 0.005 d
    want = [0.22, 0.2908, 0.1711, 0.2 - 0.01 + 0.001 + 0.005 * (-2.8 / 0.15)]
    assert got == pytest.approx(want, rel=1e-12)
    assert law.state()["dt"] == pytest.approx(0.05, rel=1e-12)


def test_first_sample_has_no_derivative_spike_and_no_integration():
    law = make_law(dict(kp=0.001, ki=0.5, kd=10.0, q_ref=100.0, p_ff=0.3))
    p = law.update(123.0, 180.0)
    s = law.state()
    assert p == pytest.approx(0.3 + 0.001 * 80.0)
    assert s["u_d"] == 0.0 and s["u_i"] == 0.0 and math.isnan(s["dt"])


# ------------------------------------------------------------------ set point, derivative
def _warm(law, n=50, T=0.01, q=lambda k: 100.0 + 10 * math.sin(0.3 * k)):
    for k in range(n):
        law.update(1.0 + k * T, q(k))
    return 1.0 + n * T, q(n)


@pytest.mark.parametrize("mode", ["measurement", "error"])
def test_q_ref_step(mode):
    """Measurement: a q_ref step moves p by -(Kp + Ki T) dq_ref only; error: plus the derivative kick."""
    kw = dict(kp=0.004, ki=0.002, kd=0.003, derivative_filter_tc=0.05, q_ref=100.0, p_ff=0.5,
              derivative_on=mode, **UNLIMITED)
    a, b = make_law(kw), make_law(kw)
    t, q = _warm(a)
    _warm(b)
    b.set_params({"q_ref": 102.0})
    jump = b.update(t, q) - a.update(t, q)
    T, tf = 0.01, 0.05
    want = -(0.004 + 0.002 * T) * 2.0
    if mode == "error":
        want += 0.003 * (-2.0) / (tf + T)
    assert jump == pytest.approx(want, rel=1e-9)


def test_switching_derivative_mode_at_constant_q_ref_gives_no_kick():
    kw = dict(kp=0.004, ki=0.002, kd=0.003, q_ref=100.0, p_ff=0.5, **UNLIMITED)
    a, b = make_law(kw), make_law(kw)
    t, q = _warm(a)
    _warm(b)
    b.set_params({"derivative_on": "error"})
    assert b.update(t, q) == pytest.approx(a.update(t, q), rel=1e-13)


# ------------------------------------------------------------------ anti-windup
def _saturating(strategy, **kw):
    """Ki only (1 /(packet s)), e = +1 for 12 samples then -1, T = 0.1 s, p in [0, 0.5]."""
    law = make_law(dict(kp=0.0, kd=0.0, ki=1.0, q_ref=10.0, p_max=0.5, anti_windup=strategy,
                        **kw))
    qs = [11.0] * 12 + [9.0] * 6
    ps = [law.update(0.1 * k, q) for k, q in enumerate(qs)]
    return law, ps


def test_anti_windup_none_integrates_to_the_integral_limit():
    law, ps = _saturating("none")
    # u_I: 0, .1, ..., 1.0 (= i_max) then held; p = min(u_I, 0.5); then -0.1 per sample
    assert ps[:6] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    assert ps[6:12] == [0.5] * 6
    assert ps[12:] == pytest.approx([0.5, 0.5, 0.5, 0.5, 0.5, 0.4])   # 0.9 ... 0.4: five late
    assert law.state()["windup"] == 0.0


def test_anti_windup_conditional_integration_freezes_at_the_limit():
    law, ps = _saturating("conditional_integration")
    assert ps[:12] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4] + [0.5] * 7)
    # frozen at 0.5, so the first negative error leaves saturation at once
    assert ps[12:] == pytest.approx([0.4, 0.3, 0.2, 0.1, 0.0, 0.0])


def test_anti_windup_back_calculation_tracks_the_limit():
    """Each step by hand: u_I <- u~ + (T/Tt)(p - v) with T/Tt = 0.5."""
    law, ps = _saturating("back_calculation", tracking_tc=0.2)
    assert ps[:12] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4] + [0.5] * 7)
    # stored term from k5: 0.5 (v = p_max, not saturated), then u~ = u + 0.1 and
    # u = u~ - 0.5 (u~ - 0.5): 0.55, 0.575, 0.5875, 0.59375, 0.596875, 0.5984375
    # (-> 0.6 = p_max + Tt Ki e); with e = -1 the output leaves the limit at once
    assert ps[12:] == pytest.approx([0.4984375, 0.3984375, 0.2984375, 0.1984375, 0.0984375, 0.0],
                                    rel=1e-12)
    # k17: u~ = -0.0015625 < p_min: pulled back by half the excess
    s = law.state()
    assert s["integral"] == pytest.approx(-0.00078125, rel=1e-9)
    assert s["windup"] == pytest.approx(0.00078125, rel=1e-9) and s["saturated"] == -1.0


def _noisy_derivative(strategy):
    """The derivative alone saturates p: Kp = 0, Ki = 0.5, Kd = 0.02 s/packet, no filter,
    p_ff = 0.1, T = 0.1 s, Tt = 0.2 s (T/Tt = 0.5), q alternating 10, 8, 10, 8, ... around
    q_ref = 10: e = 0, -2, ...; the increment Ki T e = 0, -0.1, ...; the derivative
    Kd (q_k - q_k-1)/T = -0.4, +0.4, ..."""
    law = make_law(dict(kp=0.0, ki=0.5, kd=0.02, derivative_filter_tc=0.0, q_ref=10.0, p_ff=0.1,
                        tracking_tc=0.2, anti_windup=strategy))
    ps = [law.update(0.1 * k, 8.0 if k % 2 else 10.0) for k in range(6)]
    return law, ps


@pytest.mark.parametrize("strategy, ps, integral", [
    # v = p_ff + u~ + u_D; back-calculation adds 0.5 (p - v) whenever v < 0, i.e. after each
    # derivative swing down: u = -0.1 + 0.2 = 0.1; 0.1 - 0.1 + 0.15 = 0.15; 0.15 - 0.1 + 0.125
    # = 0.175: the integral *rises* while the mean error is -1 (integral action lost)
    ("back_calculation", [0.1, 0.0, 0.6, 0.0, 0.65, 0.0], 0.175),
    # judged on the PI part w = p_ff + u~: k1 w = 0 (inside), u = -0.1; k3 w = -0.1 ->
    # u = -0.2 + 0.05 = -0.15; k4 w = -0.05 -> u = -0.15 + 0.025 = -0.125 (p used -0.15:
    # 0.1 - 0.15 + 0.4 = 0.35); k5 w = -0.125 -> u = -0.225 + 0.0625 = -0.1625
    ("back_calculation_pi", [0.1, 0.0, 0.4, 0.0, 0.35, 0.0], -0.1625),
    # conditional integration freezes every increment, since each comes with v < 0
    ("conditional_integration", [0.1, 0.0, 0.5, 0.0, 0.5, 0.0], 0.0),
    # judged on w: k1 integrates (w = 0), k3 and k5 freeze (w = -0.1 < 0 with inc < 0)
    ("conditional_integration_pi", [0.1, 0.0, 0.4, 0.0, 0.4, 0.0], -0.1),
])
def test_anti_windup_judged_on_the_pi_part_keeps_integral_action(strategy, ps, integral):
    law, got = _noisy_derivative(strategy)
    assert got == pytest.approx(ps, rel=1e-9, abs=1e-12)
    assert law.state()["integral"] == pytest.approx(integral, rel=1e-9, abs=1e-12)


def test_anti_windup_pi_strategies_still_stop_windup_at_start_up():
    """An empty queue with a constant sample: no derivative, so the *_pi strategies act as
    their plain counterparts (the integral does not wind down below the lower limit)."""
    # back-calculation: u~ = u - 0.01 (Ki T e), v = -0.1 + u~ (Kp e = -0.1), u <- u~ - g v with
    # g = T/Tt = 0.01/sqrt(0.2): the fixed point u* = 0.1 - 0.01 (1 - g)/g = -0.3372 (v at
    # Tt Ki e below the limit, bounded), reached to (1 - g)^299 = 1e-3 after 300 samples;
    # conditional integration freezes the integral at 0
    g = 0.01 / math.sqrt(0.2)
    for pi, plain, want in (("back_calculation_pi", "back_calculation", 0.1 - 0.01 * (1 - g) / g),
                            ("conditional_integration_pi", "conditional_integration", 0.0)):
        a = make_law(dict(kp=0.001, kd=0.002, ki=0.01, q_ref=100.0, anti_windup=pi))
        b = make_law(dict(kp=0.001, kd=0.002, ki=0.01, q_ref=100.0, anti_windup=plain))
        for k in range(300):
            assert a.update(0.01 * k, 0.0) == b.update(0.01 * k, 0.0) == 0.0
        assert a.state()["integral"] == b.state()["integral"]
        assert a.state()["integral"] == pytest.approx(want, abs=1e-3)


def test_anti_windup_pi_strategies_equal_the_plain_ones_without_derivative():
    for pi, plain in (("back_calculation_pi", "back_calculation"),
                      ("conditional_integration_pi", "conditional_integration")):
        (la, pa), (lb, pb) = _saturating(pi, tracking_tc=0.2), _saturating(plain, tracking_tc=0.2)
        assert pa == pb and la.state() == lb.state()


def test_integral_limits_are_separate_from_the_output_limits():
    law = make_law(dict(kp=0.0, kd=0.0, ki=1.0, q_ref=10.0, i_max=0.25, anti_windup="none"))
    ps = [law.update(0.1 * k, 11.0) for k in range(6)]
    assert ps == pytest.approx([0.0, 0.1, 0.2, 0.25, 0.25, 0.25])    # p_max = 1 not reached
    s = law.state()
    assert s["saturated"] == 0.0 and s["windup"] == pytest.approx(-0.1)


def test_lower_saturation_conditional_integration():
    """Empty queue at start-up (e < 0, p at p_min): the integral must not wind down."""
    law = make_law(dict(kp=0.001, kd=0.0, ki=0.01, q_ref=100.0,
                        anti_windup="conditional_integration"))
    for k in range(100):
        assert law.update(0.01 * k, 0.0) == 0.0
    assert law.state()["integral"] == 0.0
    # and with 'none' it does (i_min = -1 by default): the price of no anti-windup
    none = make_law(dict(kp=0.001, kd=0.0, ki=0.01, q_ref=100.0, anti_windup="none"))
    for k in range(100):
        none.update(0.01 * k, 0.0)
    assert none.state()["integral"] == pytest.approx(-0.01 * 0.01 * 100 * 99, rel=1e-12)


def test_default_tracking_time_constant():
    assert default_tracking_tc(3.845e-3, 1.48e-3, 2.091e-3) == pytest.approx(math.sqrt(2.091 / 1.48))
    assert default_tracking_tc(2e-3, 1e-3, 0.0) == pytest.approx(2.0)
    assert default_tracking_tc(2e-3, 0.0, 1e-3) == 0.0
    law = make_law({})
    assert law.state()["tracking_tc"] == pytest.approx(math.sqrt(2.091e-3 / 1.48e-3))


def test_defaults_keep_the_integral_term_working():
    """With every default, a constant error integrates by exactly Ki T e per sample."""
    law = make_law({})
    ki, T = 1.48e-3, 0.01
    for k in range(20):
        law.update(5.0 + k * T, 110.0)
        s = law.state()
        assert s["integral"] == pytest.approx(ki * T * 10.0 * k, rel=1e-12, abs=1e-18)
        assert s["windup"] == 0.0 and s["saturated"] == 0.0


# ------------------------------------------------------------------ bumpless
def test_gain_change_rebases_the_integral_so_that_p_moves_by_the_implied_step():
    """Issue 17: a change of Kp, Kd and p_ff re-initialises the integral term so that the
    new gains give the last sample's unsaturated output again; the next p is that output
    plus the step the new gains imply (not the jump of p_ff or of Kp e)."""
    kw = dict(kp=3.845e-3, ki=1.48e-3, kd=2.091e-3, derivative_filter_tc=0.05, q_ref=100.0,
              p_ff=0.2)
    law = make_law(kw)
    t, q = _warm(law)
    u_i, d, q_prev, e_prev, p_prev = law.u_i, law.d, law.q, law.e, law.p
    new = dict(kp=1.2e-3, ki=1.0e-3, kd=2.0e-4, p_ff=0.3)
    law.set_params(new)
    u_i_new = u_i + (0.2 - 0.3) + (kw["kp"] - new["kp"]) * e_prev + (kw["kd"] - new["kd"]) * d
    assert law.u_i == pytest.approx(u_i_new, rel=1e-14)
    # the new gains at the last sample's state: the same output that sample gave
    assert 0.3 + new["kp"] * e_prev + law.u_i + new["kd"] * d == pytest.approx(p_prev, rel=1e-13)
    p = law.update(t, q)
    T, tf, e = 0.01, 0.05, q - 100.0
    d_k = (tf * d + (q - q_prev)) / (tf + T)
    implied = 0.3 + new["kp"] * e + (u_i_new + new["ki"] * T * e) + new["kd"] * d_k
    assert p == pytest.approx(implied, rel=1e-14)
    step = new["kp"] * (e - e_prev) + new["ki"] * T * e + new["kd"] * (d_k - d)
    assert p - p_prev == pytest.approx(step, rel=1e-9, abs=1e-15)
    assert abs(p - p_prev) < 0.02 < 0.1                 # the feed-forward moved by 0.1


def test_a_feed_forward_change_alone_leaves_p_continuous():
    """The issue's jumps (-0.070, +0.070, +0.305: the change of p_ff pushed with new gains)
    are gone: at a constant queue p after a p_ff change equals p before plus Ki T e."""
    kw = dict(kp=3.845e-3, ki=1.48e-3, kd=2.091e-3, q_ref=100.0, p_ff=0.1)
    law = make_law(kw)
    t, q = _warm(law, q=lambda k: 104.0)
    p_prev = law.p
    law.set_params({"p_ff": 0.405})
    assert law.update(t, q) == pytest.approx(p_prev + 1.48e-3 * 0.01 * 4.0, rel=1e-9)


def test_rebasing_respects_the_integral_limits_and_needs_a_sample():
    kw = dict(kp=2e-3, ki=1e-3, kd=0.0, q_ref=100.0, p_ff=0.1, i_min=-0.05, i_max=0.05)
    law = make_law(kw)
    law.set_params({"p_ff": 0.3})            # no sample yet: nothing to keep continuous
    assert law.u_i == 0.0 and law.update(1.0, 100.0) == 0.3
    law.set_params({"p_ff": 0.1})            # would need u_I = +0.2: held at i_max
    assert law.u_i == 0.05
    assert law.update(1.01, 100.0) == pytest.approx(0.15, rel=1e-12)
    law.reset()
    law.set_params({"p_ff": 0.2})            # after a reset: the zero state again
    assert law.u_i == 0.0


def test_a_repeated_set_of_the_same_gains_changes_nothing():
    kw = dict(kp=3.845e-3, ki=1.48e-3, kd=2.091e-3, q_ref=100.0, p_ff=0.2)
    a, b = make_law(kw), make_law(kw)
    t, q = _warm(a)
    _warm(b)
    b.set_params({"kp": 3.845e-3, "ki": 1.48e-3, "kd": 2.091e-3, "p_ff": 0.2, "q_ref": 100.0})
    assert b.u_i == a.u_i and b.update(t, q) == a.update(t, q)


def test_changing_ki_does_not_rescale_the_past():
    kw = dict(kp=3.845e-3, ki=1.48e-3, kd=2.091e-3, q_ref=100.0, p_ff=0.2)
    a, b = make_law(kw), make_law(kw)
    t, q = _warm(a, q=lambda k: 130.0)              # a large accumulated integral term
    _warm(b, q=lambda k: 130.0)
    assert a.u_i > 0.02
    b.set_params({"ki": 10 * 1.48e-3})
    # only the new increment differs: (Ki' - Ki) T e, not (Ki'/Ki - 1) * (the whole past)
    assert b.update(t, q) - a.update(t, q) == pytest.approx(9 * 1.48e-3 * 0.01 * 30.0, rel=1e-9)


def test_refused_set_changes_nothing():
    law = make_law({})
    _warm(law)
    before = law.state()
    with pytest.raises(Exception, match="ki = -1.0"):
        law.set_params({"kp": 0.5, "ki": -1.0})
    with pytest.raises(Exception, match="p_min = 0.9 must not exceed p_max = 0.8"):
        law.set_params({"p_min": 0.9, "p_max": 0.8})
    assert law.values["kp"] == 3.845e-3 and law.kp == 3.845e-3 and law.p_min == 0.0
    after = law.state()
    for key in ("kp", "ki", "kd", "integral", "p"):
        assert after[key] == before[key]


# ------------------------------------------------------------------ take-over
def test_take_over_back_computes_the_integral_term():
    kp, ki, kd, p_ff, q_ref = 2e-3, 1e-3, 5e-4, 0.05, 100.0
    law = make_law(dict(kp=kp, ki=ki, kd=kd, p_ff=p_ff, q_ref=q_ref))
    law.take_over(0.196)
    assert law.update(10.0, 73.0) == 0.196
    u_i = 0.196 - p_ff - kp * (73.0 - q_ref)
    s = law.state()
    assert s["integral"] == pytest.approx(u_i, rel=1e-15) and s["u_d"] == 0.0
    assert s["derivative_rate"] == 0.0 and s["windup"] == 0.0
    # the next sample: the usual step from that state
    tf = 0.05
    d = (76.0 - 73.0) / (tf + 0.01)
    want = p_ff + kp * (76.0 - q_ref) + (u_i + ki * 0.01 * (76.0 - q_ref)) + kd * d
    assert law.update(10.01, 76.0) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("p_star, q, want_integral", [
    (0.0, 20.0, 0.0),        # at p_min, the output is saturated anyway: the zero state stays
    (0.0, 180.0, -0.05 - 2e-3 * 80.0),   # p = 0 although p_ff + u_P > 0: pulled down to 0
    (1.0, 900.0, 0.0),       # at p_max and saturated anyway
    (1.0, 150.0, 1.0 - 0.05 - 2e-3 * 50.0),
])
def test_take_over_at_an_output_limit_changes_the_zero_state_as_little_as_it_can(p_star, q,
                                                                                 want_integral):
    law = make_law(dict(kp=2e-3, ki=1e-3, kd=0.0, p_ff=0.05, q_ref=100.0))
    law.take_over(p_star)
    assert law.update(3.0, q) == p_star
    assert law.state()["integral"] == pytest.approx(want_integral, rel=1e-15, abs=1e-18)


def test_take_over_cut_by_the_integral_limits():
    law = make_law(dict(kp=2e-3, ki=1e-3, kd=0.0, p_ff=0.0, q_ref=100.0, i_max=0.05))
    law.take_over(0.5)
    # u_I would be 0.5 - 0.04 = 0.46; the limit cuts it to 0.05: p = 0.04 + 0.05
    assert law.update(3.0, 120.0) == pytest.approx(0.09, rel=1e-14)
    assert law.state()["integral"] == 0.05


# ------------------------------------------------------------------ median correction
def test_median_correction_hand_computed_sequence():
    """median_rate moves the set point by rate * T_k towards the side q is not on; every number by hand."""
    law = make_law(dict(kp=0.01, ki=0.0, kd=0.0, q_ref=10.0, p_ff=0.5, median_rate=2.0, **UNLIMITED))
    got = run(law, [(0.0, 8.0), (0.1, 8.0), (0.25, 12.0), (0.3, 10.0), (0.4, 12.0)])
    # k0: no interval: o = 0, e = -2          -> 0.48
    # k1: T = 0.1, q < q_ref: o = 0.2, e = -2.2 -> 0.478
    # k2: T = 0.15, q > q_ref: o = -0.1, e = 2.1 -> 0.521
    # k3: q = q_ref: o stays -0.1, e = 0.1      -> 0.501
    # k4: T = 0.1, q > q_ref: o = -0.3, e = 2.3 -> 0.523
    assert got == pytest.approx([0.48, 0.478, 0.521, 0.501, 0.523], rel=1e-12)
    assert law.state()["median_offset"] == pytest.approx(-0.3, rel=1e-12)
    assert law.state()["error"] == pytest.approx(2.3, rel=1e-12)


def test_median_correction_is_bounded_by_q_ref():
    law = make_law(dict(kp=0.0, ki=0.0, kd=0.0, q_ref=1.0, median_rate=10.0))
    run(law, [(0.1 * k, 0.0) for k in range(10)])
    assert law.state()["median_offset"] == 1.0          # 0, 1, 2, ... capped at q_ref
    run(law, [(1.0 + 0.1 * k, 1e6) for k in range(10)])
    assert law.state()["median_offset"] == -1.0


def _skewed_loop(median_rate, n=40000, seed=3):
    """A static plant q = max(0, 150 - 1000 p + n), n exponential (mean 0, right-skewed), closed by a PI."""
    rng = np.random.default_rng(seed)
    noise = rng.exponential(20.0, n) - 20.0
    law = make_law(dict(kp=0.0, ki=0.02, kd=0.0, q_ref=100.0, median_rate=median_rate,
                        anti_windup="none"))
    p, qs = 0.0, []
    for k in range(n):
        q = max(0.0, 150.0 - 1000.0 * p + noise[k])
        qs.append(q)
        p = law.update(0.01 * k, q)
    return np.asarray(qs[n // 2:])


def test_median_correction_puts_the_median_at_q_ref_where_the_integral_alone_holds_the_mean():
    """Right-skewed noise: the integral alone drives the mean error to zero, so the median sits
    below q_ref (about 20 ln 2 - 20 = -6.1 packets for this noise); with the correction the
    median settles at q_ref."""
    plain, corrected = _skewed_loop(0.0), _skewed_loop(2.0)
    assert abs(np.mean(plain) - 100.0) < 0.5
    assert np.median(plain) < 96.0
    assert abs(np.median(corrected) - 100.0) < 1.0
