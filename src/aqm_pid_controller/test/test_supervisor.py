"""The controller's wrapper side, without ROS: fail-safe, statistics, lost samples, take-over, decimation."""

import math

import pytest

from aqm_pid_controller import make_law
from aqm_pid_controller.registry import LAW_CLASSES
from aqm_pid_controller.streams import CONFIRM
from aqm_pid_controller.supervisor import REFRESH, SEQUENCE_UNSUPPORTED, LawSupervisor, WindowStats

ALL_LAWS = sorted(LAW_CLASSES)
#: parameters under which every law moves on the test sequence below
ACTIVE = {"pie.target": 0.1, "pie.max_burst": 0.0, "red.min_th": 20.0, "red.max_th": 150.0,
          "red.w_q": 0.05, "kp": 2e-3, "ki": 1e-3, "kd": 1e-3}


def sequence(n=120, t0=2.0, T=0.01):
    return [(t0 + k * T, 100.0 + 60.0 * math.sin(0.05 * k) + (k % 7)) for k in range(n)]


def supervised(values):
    return LawSupervisor(make_law(values))


def drive(sup, samples, arrival_offset=0.0):
    out = []
    for t, q in samples:
        out.append(sup.answer(t, q))
        sup.answered(t + arrival_offset)
    return out


# ------------------------------------------------------------------ fail-safe
@pytest.mark.parametrize("name", ALL_LAWS)
def test_fail_safe_never_changes_what_the_law_computes(name):
    """check_stale (the node's timer) must not make the node differ from aqm simulate."""
    samples = sequence(100)
    samples = samples[:50] + [(t + 5.0, q) for t, q in samples[50:]]   # a gap in the stamps
    kw = {"law": name, **ACTIVE, "failsafe": "value", "failsafe_p": 0.7}
    law = make_law(kw)
    # the gap reaches the law only once it persists (streams.CONFIRM samples in a row):
    # the first two samples after it are held, answered with the held p (the fail-safe's)
    held = CONFIRM - 1
    ref = [law.update(t, q) for t, q in samples[:50]] + [0.7] * held + [
        law.update(t, q) for t, q in samples[50 + held:]]
    sup = supervised(kw)
    got = []
    for k, (t, q) in enumerate(samples):
        got.append(sup.answer(t, q))
        sup.answered(t)
        if k == 49:
            assert sup.check_stale(t + 1.5) == 0.7 and sup.failsafe and sup.p == 0.7
    assert got == ref and not sup.failsafe
    assert sup.state()["held_samples"] == held
    assert sup.law.state() == law.state()          # the law's state too


@pytest.mark.parametrize("mode", ["hold", "value"])
def test_fail_safe_enters_once_holds_and_recovers(mode):
    sup = supervised({"stale_timeout": 1.0, "failsafe": mode, "failsafe_p": 0.05})
    assert sup.check_stale(100.0) is None                 # nothing to be stale before a sample
    sup.answer(10.0, 150.0)
    sup.answered(500.0)                                   # arrival on the caller's clock
    last = sup.p
    assert sup.check_stale(500.9) is None and not sup.failsafe
    expected = last if mode == "hold" else 0.05
    assert sup.check_stale(501.01) == expected and sup.failsafe
    assert sup.check_stale(502.0) is None                 # entered once
    assert sup.state()["failsafe"] == 1.0 and sup.failsafe_entries == 1
    assert sup.state()["p"] == expected
    assert sup.answer(10.5, math.nan) == expected and sup.failsafe   # invalid: still stale
    sup.answered(502.5)
    assert sup.check_stale(502.6) is None                 # and no sign of life either
    sup.answer(10.01, 150.0)                              # valid sample: recovered
    sup.answered(503.0)
    assert not sup.failsafe and sup.state()["failsafe"] == 0.0
    assert sup.check_stale(503.9) is None and sup.check_stale(504.1) is not None


def test_fail_safe_value_follows_a_parameter_change_while_active():
    sup = supervised({"failsafe": "value", "failsafe_p": 0.05})
    sup.answer(1.0, 150.0)
    sup.answered(1.0)
    assert sup.check_stale(10.0) == 0.05
    sup.set_params({"failsafe_p": 0.2})
    assert sup.p == 0.2 and sup.answer(11.0, -3.0) == 0.2
    sup.set_params({"failsafe": "hold"})                  # hold: the law's last answer
    assert sup.p == sup.law.p


def test_refused_set_changes_neither_side():
    from aqm_common.params import ParameterError

    sup = supervised({"stale_timeout": 2.0})
    with pytest.raises(ParameterError):
        sup.set_params({"stale_timeout": 0.5, "p_min": 0.6, "p_max": 0.4})
    assert sup.stale_timeout == 2.0 and sup.law.values["p_min"] == 0.0


# ------------------------------------------------------------------ statistics
def test_interval_and_latency_statistics():
    sup = supervised({})
    t = 1.0
    for dt in [0.01, 0.02, 0.03, 0.02]:
        sup.answer(t, 100.0)
        sup.answered(t, received=0.0, now=0.001)
        t += dt
    sup.answer(t, 100.0)
    sup.answered(t, received=10.0, now=10.25)
    s = sup.state()
    assert s["dt"] == pytest.approx(0.02) and s["dt_mean"] == pytest.approx(0.02)
    assert s["dt_min"] == pytest.approx(0.01) and s["dt_max"] == pytest.approx(0.03)
    sup.latency_stats.summary(refresh=True)
    s = sup.state()
    assert s["latency"] == 0.25 and s["latency_max"] == 0.25
    assert s["latency_median"] == pytest.approx(0.001) and s["latency_p99"] == 0.25


def test_window_stats_order_statistics():
    st = WindowStats(window=100)
    for x in range(1, 151):          # the window keeps 51..150
        st.add(float(x))
    s = st.summary(refresh=True)
    assert (s["min"], s["max"], s["median"], s["mean"]) == (51.0, 150.0, 100.5, 100.5)
    assert s["p99"] == 149.0          # nearest rank: the 99th of 100
    st.add(1000.0)
    assert st.summary()["max"] == 150.0          # cached until REFRESH new values
    for _ in range(REFRESH):
        st.add(0.0)
    assert st.summary()["max"] == 1000.0 and st.last == 0.0


# ------------------------------------------------------------------ lost samples
def test_lost_samples_are_the_gaps_in_the_sequence_numbers():
    sup = supervised({})
    seqs = [5, 6, 7, 10, 11, 20]               # 8, 9 and 12..19 never arrived
    for k, seq in enumerate(seqs):
        sup.answer(1.0 + 0.01 * k, 100.0, seq)
    assert sup.lost_samples == 2 + 8 and sup.state()["lost_samples"] == 10.0
    # a sequence number not above the last: a new publisher (a restarted plant), no loss
    for k, seq in enumerate([1, 2, 4]):
        sup.answer(2.0 + 0.01 * k, 100.0, seq)
    assert sup.lost_samples == 11
    # no sequence numbers (another middleware): nothing counted
    for k, seq in enumerate([None, SEQUENCE_UNSUPPORTED, None]):
        sup.answer(3.0 + 0.01 * k, 100.0, seq)
    assert sup.lost_samples == 11
    sup.answer(3.1, 100.0, 6)                 # continues after the last known number (4)
    assert sup.lost_samples == 12


def test_invalid_samples_count_in_the_sequence_too():
    sup = supervised({})
    sup.answer(1.0, 100.0, 1)
    sup.answer(1.01, math.nan, 2)             # received (invalid), not lost
    sup.answer(1.02, 100.0, 3)
    assert sup.lost_samples == 0 and sup.law.invalid_samples == 1


# ------------------------------------------------------------------ take-over
def test_take_over_uses_the_latest_offer_before_the_first_valid_sample():
    sup = supervised({"kp": 2e-3, "ki": 1e-3, "kd": 0.0})
    assert sup.takeover_open
    sup.offer_takeover({"p": 0.3, "samples": 500.0})
    sup.offer_takeover({"p": 0.25, "samples": 501.0})
    assert sup.answer(5.0, math.nan) == 0.0    # invalid: still waiting
    assert sup.takeover_open
    assert sup.answer(5.01, 120.0) == 0.25 and not sup.takeover_open
    assert sup.state()["takeover_p"] == 0.25
    sup.offer_takeover({"p": 0.9, "samples": 502.0})           # too late: ignored
    # and the law goes on from there exactly as a bare law that took over
    law = make_law({"kp": 2e-3, "ki": 1e-3, "kd": 0.0})
    law.take_over(0.25)
    want = [law.update(5.01 + 0.01 * k, 120.0 + k) for k in range(20)]
    got = [0.25] + [sup.answer(5.01 + 0.01 * k, 120.0 + k) for k in range(1, 20)]
    assert got == want and len(set(want)) > 10


@pytest.mark.parametrize("telemetry", [
    {"p": 0.3, "samples": 1.0},        # the plant's first sample: a fresh loop
    {"p": math.nan, "samples": 40.0},
    {"p": 1.5, "samples": 40.0},
    {"p": "0.3", "samples": 40.0},
    {"samples": 40.0},
])
def test_fresh_start_when_there_is_nothing_to_take_over(telemetry):
    samples = sequence(50)
    ref = [make_law(ACTIVE).update(t, q) for t, q in samples[:1]]
    sup = supervised(ACTIVE)
    sup.offer_takeover(telemetry)
    assert [sup.answer(*samples[0])] == ref
    assert math.isnan(sup.state()["takeover_p"])


def test_take_over_only_at_the_very_first_sample():
    """A reset (backward stamps) later starts from the zero state, as aqm simulate does."""
    sup = supervised(ACTIVE)
    sup.offer_takeover({"p": 0.4, "samples": 9.0})
    last = drive(sup, sequence(30))[-1]
    restart = sequence(30, t0=1.0)
    law = make_law(ACTIVE)
    # the backward jump persists for CONFIRM samples, the first ones are held
    held = CONFIRM - 1
    assert drive(sup, restart) == [last] * held + [law.update(t, q) for t, q in restart[held:]]
    assert sup.law.resets == 1


def test_a_controller_joining_a_running_loop_waits_for_the_p_in_force():
    """The first samples (stamped after t = 0) come before the plant's telemetry: they are left
    unanswered (the plant keeps its p) until the telemetry gives the p in force."""
    sup = supervised({"kp": 2e-3, "ki": 1e-3, "kd": 0.0, "takeover_wait": 2.0})
    # wall clock [s] of each arrival: the first at 100.0, the plant's next samples 1 s apart
    assert sup.answer(31.07, 120.0, now=100.0, telemetry_expected=True) is None
    assert sup.awaiting_takeover and sup.takeover_open and sup.law.samples == 0
    assert sup.answer(31.08, 121.0, now=101.0, telemetry_expected=True) is None
    sup.offer_takeover({"p": 0.1045, "samples": 3110.0})
    assert sup.answer(31.09, 122.0, now=101.9, telemetry_expected=True) == 0.1045
    assert not sup.awaiting_takeover and not sup.takeover_open and not sup.takeover_waited_in_vain
    state = sup.state()
    assert state["takeover_p"] == 0.1045 and state["takeover_held"] == 2.0
    law = make_law({"kp": 2e-3, "ki": 1e-3, "kd": 0.0})
    law.take_over(0.1045)
    want = [law.update(31.09 + 0.01 * k, 122.0 + k) for k in range(10)]
    assert [0.1045] + [sup.answer(31.09 + 0.01 * k, 122.0 + k, now=102.0 + k, telemetry_expected=True)
                       for k in range(1, 10)] == want


def test_the_wait_for_the_p_in_force_ends_after_takeover_wait():
    sup = supervised({"kp": 2e-3, "ki": 1e-3, "kd": 0.0, "takeover_wait": 2.0})
    fresh = make_law({"kp": 2e-3, "ki": 1e-3, "kd": 0.0})
    got = [sup.answer(31.0 + 0.01 * k, 120.0, now=100.0 + 0.75 * k, telemetry_expected=True)
           for k in range(4)]                          # arrivals 0, 0.75, 1.5, 2.25 s after the first
    assert got[:3] == [None] * 3 and got[3] == fresh.update(31.03, 120.0)
    assert sup.takeover_waited_in_vain and sup.state()["takeover_held"] == 3.0
    assert math.isnan(sup.state()["takeover_p"])


@pytest.mark.parametrize("t0, expected, wait", [(0.0, True, 2.0),    # a fresh loop's sample 0
                                                (31.0, False, 2.0),  # no plant telemetry at all
                                                (31.0, True, 0.0)])  # waiting switched off
def test_no_wait_for_a_fresh_loop_without_telemetry_or_with_takeover_wait_0(t0, expected, wait):
    sup = supervised({**ACTIVE, "takeover_wait": wait})
    fresh = make_law(ACTIVE)
    assert sup.answer(t0, 120.0, now=5.0, telemetry_expected=expected) == fresh.update(t0, 120.0)
    assert sup.state()["takeover_held"] == 0.0 and not sup.takeover_open


def test_telemetry_that_offers_nothing_ends_the_wait_too():
    """A fresh loop's telemetry (samples = 1) or one without a usable p: heard, nothing to take
    over, so the first sample is answered from the zero state at once."""
    sup = supervised({**ACTIVE, "takeover_wait": 2.0})
    sup.offer_takeover({"p": 0.0, "samples": 1.0})
    fresh = make_law(ACTIVE)
    assert sup.answer(31.0, 120.0, now=5.0, telemetry_expected=True) == fresh.update(31.0, 120.0)
    assert sup.takeover_held == 0 and not sup.takeover_waited_in_vain


def test_takeover_wait_is_refused_outside_its_range():
    from aqm_common.params import ParameterError
    from aqm_pid_controller.params import SPECS

    spec = {s.name: s for s in SPECS}["takeover_wait"]
    assert (spec.default, spec.min, spec.max) == (5.0, 0.0, 3600.0)
    with pytest.raises(ParameterError, match=r"takeover_wait = -1.0 is out of range: must be in \[0, 3600\]"):
        supervised({"takeover_wait": -1.0})


# ------------------------------------------------------------------ decimation
@pytest.mark.parametrize("n, due", [(1, [True] * 7), (3, [True, False, False, True, False, False, True])])
def test_state_decimation(n, due):
    sup = supervised({"state_decimation": n})
    got = []
    for k in range(7):
        sup.answer(1.0 + 0.01 * k, 100.0)
        sup.answered(1.0)
        got.append(sup.state_due())
    assert got == due
    sup.set_params({"state_decimation": 2})
    sup.answer(2.0, 100.0)
    sup.answered(2.0)
    assert sup.state_due() == (7 % 2 == 0)


def test_an_arrival_before_the_clock_started_is_no_time_base_for_the_stale_check():
    """Found with issue 18's fault sequence: a controller restarted into a sim-time loop answers
    its first sample before its first /clock (the clock reads 0); that arrival made the first
    /clock (t = 31 s) look like 31 s of silence, and the fail-safe started for a few ms."""
    sup = supervised({"stale_timeout": 1.0})
    sup.answer(31.0, 100.0)
    sup.answered(None)                      # the node clock had not started
    assert sup.check_stale(31.005) is None and not sup.failsafe
    sup.answer(31.01, 100.0)
    sup.answered(31.01)
    assert sup.check_stale(31.5) is None and sup.check_stale(32.2) is not None
