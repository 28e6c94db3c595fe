"""The sample guard every law shares: invalid samples, resets, gaps, output limits, parameters."""

import math

import pytest

from aqm_common.params import ParameterError
from aqm_pid_controller import make_law
from aqm_pid_controller.registry import LAW_CLASSES
from aqm_pid_controller.params import SPECS, check

ALL_LAWS = sorted(LAW_CLASSES)
#: parameters under which every law moves on the test sequence below
ACTIVE = {"pie.target": 0.1, "pie.max_burst": 0.0, "red.min_th": 20.0, "red.max_th": 150.0,
          "red.w_q": 0.05, "kp": 2e-3, "ki": 1e-3, "kd": 1e-3}


def sequence(n=120, t0=2.0, T=0.01):
    return [(t0 + k * T, 100.0 + 60.0 * math.sin(0.05 * k) + (k % 7)) for k in range(n)]


def run(law, samples):
    return [law.update(t, q) for t, q in samples]


@pytest.mark.parametrize("name", ALL_LAWS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1.0, -1e-300, 1e9 * (1 + 1e-15),
                                 1.7e308])
def test_invalid_sample_is_ignored_counted_and_answered_with_the_held_p(name, bad):
    samples = sequence()
    ref = run(make_law({"law": name, **ACTIVE}), samples)
    law = make_law({"law": name, **ACTIVE})
    got = []
    for k, (t, q) in enumerate(samples):
        if k in (0, 40, 41, 90):
            # before the first valid sample the held p is the initial one
            held = law.p
            assert law.update(t - 0.005, bad) == held
        got.append(law.update(t, q))
    assert got == ref                                   # never propagated into p
    assert law.invalid_samples == 4 and law.samples == len(samples)
    assert law.state()["invalid_samples"] == 4.0


@pytest.mark.parametrize("name", ALL_LAWS)
def test_non_finite_stamp_is_invalid(name):
    law = make_law({"law": name})
    law.update(1.0, 10.0)
    p = law.p
    assert law.update(math.nan, 10.0) == p and law.invalid_samples == 1 and law.resets == 0


@pytest.mark.parametrize("name", ALL_LAWS)
@pytest.mark.parametrize("back", [0.0, 0.5])   # repeated stamp, backward stamp
def test_repeated_or_backward_stamp_resets_cleanly(name, back):
    first, second = sequence(80), sequence(60, t0=1.0)
    law = make_law({"law": name, **ACTIVE})
    run(law, first)
    t_last = first[-1][0]
    restart = [(t_last - back, first[0][1])] + [(t_last - back + 0.01 * (k + 1), q)
                                                  for k, (_, q) in enumerate(second)]
    got = run(law, restart)
    assert got == run(make_law({"law": name, **ACTIVE}), restart)   # as a fresh law
    assert law.resets == 1


def test_gap_keeps_the_integral_and_integrates_nothing_over_it():
    law = make_law({"stale_timeout": 0.5, "kp": 0.001, "ki": 0.01, "kd": 0.002})
    run(law, [(1.0 + 0.01 * k, 120.0) for k in range(50)])
    u_i = law.u_i
    p = law.update(3.0, 130.0)                       # 2.5 s gap > stale_timeout
    s = law.state()
    assert law.gaps == 1 and s["integral"] == u_i and s["u_d"] == 0.0
    assert p == pytest.approx(0.001 * 30.0 + u_i, rel=1e-14)
    law.update(3.01, 131.0)                          # then normal again, with T = 0.01
    assert law.state()["integral"] == pytest.approx(u_i + 0.01 * 0.01 * 31.0, rel=1e-12)
    assert law.state()["dt"] == pytest.approx(0.01, rel=1e-9)


# ------------------------------------------------------------------ parameters
def test_every_default_passes_the_cross_checks():
    values = {s.name: s.default for s in SPECS}
    assert check(values) is None
    for name in ALL_LAWS:
        assert make_law({"law": name}).name == name


@pytest.mark.parametrize("values, reason", [
    ({"p_min": 0.6, "p_max": 0.4}, "p_min = 0.6 must not exceed p_max = 0.4"),
    ({"i_min": 0.2, "i_max": 0.2}, "i_min = 0.2 must be below i_max = 0.2"),
    ({"red.min_th": 20.0, "red.max_th": 10.0}, "red.min_th = 20.0 must be below red.max_th = 10.0"),
    ({"failsafe": "value", "failsafe_p": 0.9, "p_max": 0.5}, "failsafe_p = 0.9 is outside"),
    ({"kd": math.inf}, "kd = inf is not finite"),
    ({"stale_timeout": 0.0}, "stale_timeout = 0.0 is out of range: must be in (0, 3600]"),
    ({"anti_windup": "clamp"}, "anti_windup = 'clamp' is not allowed"),
    ({"median_rate": -0.5}, "median_rate = -0.5 is out of range: must be in [0, 1e+12]"),
    ({"kpp": 1.0}, "unknown parameter 'kpp' (did you mean 'kp'?)"),
])
def test_refused_values_name_the_value_and_the_rule(values, reason):
    with pytest.raises(ParameterError) as exc:
        make_law(values)
    assert reason in str(exc.value)


def test_law_cannot_change_on_a_running_law():
    law = make_law({"law": "pid"})
    with pytest.raises(ParameterError, match="fixed"):
        law.set_params({"law": "red"})
    law.set_params({"law": "pid", "use_sim_time": True})    # no change, ignored name: fine


def test_reset_method_forgets_the_run():
    law = make_law({"kp": 0.001, "ki": 0.01})
    samples = sequence(30)
    ref = run(make_law({"kp": 0.001, "ki": 0.01}), samples)
    run(law, sequence(30, t0=50.0))
    law.reset()
    assert run(law, samples) == ref


# ------------------------------------------------------------------ one huge sample (issue 9.1)
def finite_state(law):
    """Every number of the law's state (and its held p) is finite."""
    bad = {k: v for k, v in law.state().items() if isinstance(v, float) and math.isinf(v)}
    nans = {k for k, v in law.state().items() if isinstance(v, float) and math.isnan(v)
            and k not in ("dt", "t", "q", "error", "u_p", "u_i", "u_d", "qdelay")}
    return not bad and not nans and math.isfinite(law.p)


@pytest.mark.parametrize("name", ALL_LAWS)
@pytest.mark.parametrize("kd", [2e-3, 0.0])
@pytest.mark.parametrize("huge", [1.7e308, 1e300, 1e10])
def test_one_huge_queue_sample_is_refused_and_changes_nothing(name, kd, huge):
    """Issue 9 defect 1: q = 1.7e308 once made p 1.0 for good (NaN with kd = 0), q = 1e300 held
    p at 0 for tens of seconds.  Above q_max a sample is invalid, like NaN."""
    kw = {"law": name, **ACTIVE, "kd": kd}
    samples = sequence(400)
    ref = run(make_law(kw), samples)
    law = make_law(kw)
    got = []
    for k, (t, q) in enumerate(samples):
        if k == 100:
            assert law.update(t - 0.005, huge) == law.p
        got.append(law.update(t, q))
    assert got == ref and law.invalid_samples == 1
    assert all(math.isfinite(p) and 0.0 <= p <= 1.0 for p in got) and finite_state(law)


def closed_loop(law, n, spike_at=None, spike=1e12, T=0.01, lam=400.0, C=300.0):
    """A toy queue q' = lam (1 - p) - C fed back through the law; returns [(q, p)] per sample.

    Every law regulates it (equilibrium p = 1 - C/lam = 0.25): an integrator plant."""
    q = 0.0
    out = []
    for k in range(n):
        p = law.update(2.0 + k * T, spike if k == spike_at else q)
        assert 0.0 <= p <= 1.0 and finite_state(law), law.state()
        q = max(0.0, q + T * (lam * (1.0 - p) - C))
        out.append((q, p))
    return out


@pytest.mark.parametrize("name", ALL_LAWS)
def test_a_sample_at_q_max_is_accepted_and_the_loop_recovers(name):
    """The largest admissible sample: every internal value stays finite at every sample, and
    the closed loop returns to the undisturbed trajectory (an integrating law keeps an offset
    in open loop; the feedback removes it)."""
    kw = {"law": name, **ACTIVE, "q_max": 1e12}
    ref = closed_loop(make_law(kw), 9001)
    law = make_law(kw)
    got = closed_loop(law, 9001, spike_at=3000)
    assert law.invalid_samples == 0
    assert got[3000][1] != ref[3000][1]                # the sample was taken
    # 60 s after the spike the queue is back on the undisturbed trajectory
    assert abs(got[9000][0] - ref[9000][0]) < 1e-3, (got[9000], ref[9000])


@pytest.mark.parametrize("values, reason", [
    ({"kp": 1e308}, "kp = 1e+308 is out of range: must be in [-1000, 1000]"),
    ({"ki": 1e308}, "ki = 1e+308 is out of range: must be in [0, 1000]"),
    ({"kd": -1e308}, "kd = -1e+308 is out of range"),
    ({"pi.a": 1e308}, "pi.a = 1e+308 is out of range"),
    ({"pie.alpha": 1e308}, "pie.alpha = 1e+308 is out of range"),
    ({"derivative_filter_tc": 1e308}, "derivative_filter_tc = 1e+308 is out of range"),
    ({"C": 1e-300}, "C = 1e-300 is out of range: must be in [0.001, 1e+12]"),
    ({"q_max": 1e13}, "q_max = 10000000000000.0 is out of range: must be in (0, 1e+12]"),
    ({"q_ref": 2e9}, "q_ref = 2000000000.0 must not exceed q_max = 1000000000.0"),
    ({"i_max": 1e308}, "i_max = 1e+308 is out of range"),
    ({"sample_period": 1e308}, "sample_period = 1e+308 is out of range"),
])
def test_huge_parameters_are_refused_with_their_range(values, reason):
    with pytest.raises(ParameterError) as exc:
        make_law(values)
    assert reason in str(exc.value)


@pytest.mark.parametrize("name", ALL_LAWS)
def test_extreme_admissible_parameters_keep_the_state_finite(name):
    """Every parameter at the edge of its range, with the worst samples the guard accepts."""
    kw = {"law": name, "kp": 1e3, "ki": 1e3, "kd": -1e3, "derivative_filter_tc": 0.0,
          "q_max": 1e12, "q_ref": 1e12, "i_min": -1e9, "i_max": 1e9, "tracking_tc": 3600.0,
          "anti_windup": "none", "stale_timeout": 3600.0, "pi.a": 1e3, "pi.b": -1e3,
          "C": 1e-3, "pie.alpha": 1e3, "pie.beta": 1e3, "pie.t_update": 1e-4,
          "pie.target": 3600.0, "red.w_q": 1.0, "red.max_th": 1e12, "red.min_th": 0.0}
    law = make_law(kw)
    t = 1.0
    for q, dt in [(0.0, 1e-9), (1e12, 1e-9), (0.0, 3600.0), (1e12, 5e-324), (0.0, 1e-300),
                  (1e12, 3599.0), (5e11, 1e-9), (0.0, 1.0)]:
        t += dt
        p = law.update(t, q)
        assert 0.0 <= p <= 1.0 and finite_state(law), (q, dt, law.state())


# ------------------------------------------------------------------ take-over (issue 9.10)
@pytest.mark.parametrize("name", ALL_LAWS)
@pytest.mark.parametrize("p_star", [0.104, 0.196, 0.5, 0.93])
def test_take_over_answers_the_p_in_force(name, p_star):
    """The first sample of a law that takes over answers exactly the plant's p."""
    kw = {"law": name, **ACTIVE, "red.max_p": 0.2}
    law = make_law(kw)
    law.take_over(p_star)
    assert law.update(7.0, 140.0) == p_star
    assert finite_state(law)
    # and the law goes on moving from there
    nxt = [law.update(7.0 + 0.01 * k, 140.0 + 40.0 * math.sin(k / 3.0)) for k in range(1, 30)]
    assert len(set(nxt)) > 3 and all(0.0 <= p <= 1.0 for p in nxt)


@pytest.mark.parametrize("name", ALL_LAWS)
def test_take_over_only_before_the_first_sample(name):
    law = make_law({"law": name, **ACTIVE})
    ref = make_law({"law": name, **ACTIVE})
    law.update(1.0, 50.0)
    ref.update(1.0, 50.0)
    law.take_over(0.7)                      # running already: ignored
    assert law.update(1.01, 60.0) == ref.update(1.01, 60.0)
    with pytest.raises(ValueError, match="must be a number in"):
        make_law({"law": name}).take_over(math.nan)


@pytest.mark.parametrize("name", ALL_LAWS)
def test_take_over_from_zero_at_an_empty_queue_is_a_fresh_start(name):
    """What a loop starting from an empty queue with p = 0 gives: no change to the zero state."""
    samples = sequence(50, t0=3.0)
    samples[0] = (samples[0][0], 0.0)
    law = make_law({"law": name, **ACTIVE})
    law.take_over(0.0)
    assert run(law, samples) == run(make_law({"law": name, **ACTIVE}), samples)
