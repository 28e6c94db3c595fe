"""Hollot's PI, PIE (RFC 8033) and RED against sequences worked out by hand from their definitions."""

import pytest

from aqm_common.timeutil import ns_to_sec
from aqm_pid_controller import make_law
from aqm_pid_controller import baselines as red_mod
from aqm_pid_controller.baselines import hollot_coefficients, pie_scale, red_probability


def stamps(n, period_ns, t0_ns=1_000_000_000):
    return [ns_to_sec(t0_ns + k * period_ns) for k in range(n)]


def run(law, ts, qs):
    return [law.update(t, q) for t, q in zip(ts, qs)]


# ------------------------------------------------------------------ Hollot et al.'s PI
def test_tustin_coefficients_reproduce_hollots_published_values():
    """K_PI = 9.64e-6, m = 0.53 (Kp = K_PI/m, Ki = K_PI) at 160 Hz: a = 1.822e-5, b = 1.816e-5."""
    a, b = hollot_coefficients(9.64e-6 / 0.53, 9.64e-6, 1 / 160)
    assert round(a, 8) == 1.822e-5 and round(b, 8) == 1.816e-5
    law = make_law({"law": "pi_hollot", "kp": 9.64e-6 / 0.53, "ki": 9.64e-6,
                    "sample_period": 1 / 160})
    assert (law.a, law.b) == (a, b) and law.state()["coefficients_derived"] == 1.0


def test_pi_hand_sequence_given_coefficients():
    law = make_law({"law": "pi_hollot", "pi.a": 0.002, "pi.b": 0.0015, "q_ref": 100.0,
                    "p_ff": 0.1})
    got = run(law, stamps(3, 10_000_000), [110.0, 120.0, 90.0])
    # p[-1] = p_ff, e[-1] = 0: 0.1 + 0.002*10; 0.002*20 - 0.0015*10 + 0.12; -0.02 - 0.03 + 0.145
    assert got == pytest.approx([0.12, 0.145, 0.095], rel=1e-13)
    assert law.state()["coefficients_derived"] == 0.0


def test_pi_clamps_and_continues_from_the_clamped_value():
    law = make_law({"law": "pi_hollot", "pi.a": 0.002, "pi.b": 0.0015, "q_ref": 100.0,
                    "p_ff": 0.1, "p_max": 0.13})
    got = run(law, stamps(3, 10_000_000), [110.0, 120.0, 90.0])
    assert got == pytest.approx([0.12, 0.13, 0.08], rel=1e-13)   # 0.145 -> 0.13; 0.13 - 0.05


def test_pi_gap_adds_only_the_proportional_part():
    law = make_law({"law": "pi_hollot", "pi.a": 0.002, "pi.b": 0.0015, "q_ref": 100.0,
                    "p_ff": 0.1, "stale_timeout": 1.0})
    run(law, [1.0, 1.01], [110.0, 120.0])                          # p = 0.145
    assert law.update(5.0, 90.0) == pytest.approx(0.145 + 0.00175 * (90.0 - 120.0), rel=1e-13)


def test_pi_q_ref_change_acts_through_the_integral_part_only():
    law = make_law({"law": "pi_hollot", "pi.a": 0.002, "pi.b": 0.0015, "q_ref": 100.0,
                    "p_ff": 0.1})
    run(law, [1.0, 1.01], [110.0, 120.0])                          # p = 0.145
    law.set_params({"q_ref": 110.0})
    # 0.002 (125 - 110) - 0.0015 (120 - 110) + 0.145
    assert law.update(1.02, 125.0) == pytest.approx(0.03 - 0.015 + 0.145, rel=1e-13)


# ------------------------------------------------------------------ PIE (RFC 8033)
#: the hand sequences below use q/C for the delay (the estimators have their own tests)
PIE = {"law": "pie", "C": 100.0, "pie.target": 0.02, "pie.t_update": 0.01, "pie.alpha": 0.125,
       "pie.beta": 1.25, "pie.max_burst": 0.0, "pie.qdelay_estimator": "capacity"}


def test_pie_estimates_the_delay_as_its_reference_implementations_do_by_default():
    """ns-3's PieQueueDisc (UseDequeueRateEstimator false) and Linux's sch_pie
    (dq_rate_estimator false) take the sojourn time of the packet they dequeue: the plant's
    ``sojourn`` with the sample, not q/C."""
    law = make_law({"law": "pie"})
    assert law.qdelay_estimator == "sojourn"
    sojourn = make_law({**PIE, "pie.qdelay_estimator": "sojourn"})
    ts = stamps(6, 10_000_000)
    # q = 5 packets (q/C = 0.05 s), but the packet leaving waited 0.08 s: the RFC's update with 0.08
    got = [sojourn.update(t, 5.0, 0.08) for t in ts]
    a = (0.125 * 0.06 + 1.25 * 0.08) / 2048
    b = 0.125 * 0.06 / 128
    assert got[:3] == pytest.approx([0.0, a, a + b], rel=1e-12)
    assert sojourn.state()["qdelay"] == 0.08 and sojourn.state()["sojourn_missing"] == 0.0
    # with the sojourn equal to q/C it is the capacity estimator, bit for bit
    cap, soj = make_law(PIE), make_law({**PIE, "pie.qdelay_estimator": "sojourn"})
    qs = [0.0, 3.0, 7.0, 12.0, 9.0, 4.0, 1.0, 15.0]
    assert [soj.update(t, q, q / 100.0) for t, q in zip(stamps(8, 10_000_000), qs)] == run(
        cap, stamps(8, 10_000_000), qs)


@pytest.mark.parametrize("missing", [None, float("nan"), -0.1, float("inf")])
def test_pie_without_a_sojourn_time_takes_q_over_C_and_counts_it(missing):
    soj, cap = make_law({**PIE, "pie.qdelay_estimator": "sojourn"}), make_law(PIE)
    ts, qs = stamps(5, 10_000_000), [6.0, 8.0, 9.0, 12.0, 5.0]
    assert [soj.update(t, q, missing) for t, q in zip(ts, qs)] == run(cap, ts, qs)
    assert soj.state()["sojourn_missing"] == 5.0


def test_pie_dequeue_rate_estimator():
    """RFC 8033 5.2 as ns-3 runs it, on the sample clock: a cycle starts at q >= dq_threshold
    and ends once dq_threshold packets were served; its rate enters the average with weight
    dq_weight; the delay is q / avg_dq_rate (0 before the first estimate)."""
    law = make_law({**PIE, "pie.qdelay_estimator": "dequeue_rate", "pie.dq_threshold": 10.0,
                    "pie.dq_weight": 0.5})
    ts = stamps(40, 10_000_000)
    served = 0.0
    delays, rates = [], []
    for k, t in enumerate(ts):
        law.update(t, 30.0, None, served)
        delays.append(law.state()["qdelay"])
        rates.append(law.state()["avg_dq_rate"])
        served += 2.0 if k < 5 else 1.0          # 200 packets/s, then 100
    # cycle 1: started at sample 0; 10 packets served by sample 5 (0.05 s): 200 packets/s
    assert delays[:5] == [0.0] * 5 and delays[5] == pytest.approx(30.0 / 200.0, rel=1e-12)
    # cycle 2 restarts at sample 5 (q > threshold): 10 packets by sample 15 at 100 packets/s
    assert delays[6:15] == [delays[5]] * 9
    assert rates[15] == pytest.approx(0.5 * 200.0 + 0.5 * 100.0, rel=1e-12)
    assert delays[15] == pytest.approx(30.0 / 150.0, rel=1e-12)
    assert rates[25] == pytest.approx(0.5 * 150.0 + 0.5 * 100.0, rel=1e-12)
    # a served count that goes backwards (a restarted plant) starts a new cycle there
    law.update(ts[-1] + 0.01, 30.0, None, 0.0)
    law.update(ts[-1] + 0.02, 30.0, None, 5.0)
    assert law._cycle == (pytest.approx(ts[-1] + 0.01), 0.0)
    # without the served count: q/C, counted
    law.update(ts[-1] + 0.03, 30.0)
    assert law.state()["qdelay"] == 0.3 and law.state()["served_missing"] == 1.0


def test_pie_dequeue_rate_needs_a_queue_to_measure():
    """Below dq_threshold no cycle starts: no estimate, delay 0 (ns-3's missing-init case)."""
    law = make_law({**PIE, "pie.qdelay_estimator": "dequeue_rate", "pie.dq_threshold": 10.0})
    for k, t in enumerate(stamps(30, 10_000_000)):
        law.update(t, 9.0, None, 3.0 * k)
    assert law.state()["qdelay"] == 0.0 and law.state()["avg_dq_rate"] == 0.0


def test_pie_auto_tuning_table():
    assert [pie_scale(x) for x in (0.0, 9.9e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.0999, 0.1, 1.0)] == \
        [2048, 2048, 512, 128, 32, 8, 2, 2, 1, 1]


def test_pie_hand_sequence_through_the_table():
    law = make_law(PIE)
    got = run(law, stamps(6, 10_000_000), [5.0] * 6)             # qdelay = 0.05 s
    a = (0.125 * 0.03 + 1.25 * 0.05) / 2048                       # drop_prob 0: / 2048
    b = 0.125 * 0.03 / 128                                         # in [1e-5, 1e-4): / 128
    d = 0.125 * 0.03 / 32                                          # in [1e-4, 1e-3): / 32
    # first sample: no update, qdelay_old = 0 < target/2: safeguard gives 0
    want = [0.0, a, a + b, a + 2 * b, a + 3 * b, a + 3 * b + d]
    assert got == pytest.approx(want, rel=1e-12)
    assert law.state()["updates"] == 5.0


def test_pie_cap_drop_adjustment():
    capped = make_law(PIE)
    free = make_law({**PIE, "pie.cap_drop_adjustment": False})
    ts = stamps(5, 10_000_000)
    a = (0.125 * 9.98 + 1.25 * 10.0) / 2048                       # qdelay = 10 s
    b = a + 0.125 * 9.98 / 8                                       # a in [1e-3, 1e-2): / 8
    assert b >= 0.1
    assert run(capped, ts, [1000.0] * 5) == pytest.approx([0.0, a, b, b + 0.02, b + 0.04],
                                                          rel=1e-12)
    assert run(free, ts, [1000.0] * 5) == pytest.approx([0.0, a, b, 1.0, 1.0], rel=1e-12)


def test_pie_decay_when_the_queue_is_empty():
    law = make_law({**PIE, "pie.beta": 0.0})
    run(law, stamps(5, 10_000_000), [1000.0] * 5)
    dp = law.state()["drop_prob"]
    assert dp >= 0.1
    ts = stamps(7, 10_000_000)[5:]
    got = run(law, ts, [0.0, 0.0])
    # first empty update: qdelay_old = 10, no decay (and the q <= 2 safeguard publishes 0);
    # second: both delays 0, so (dp - 0.0025 - 0.0025) * 0.98
    assert got == [0.0, 0.0]
    assert law.state()["drop_prob"] == pytest.approx((dp - 0.0025 - 0.0025) * 0.98, rel=1e-12)


def test_pie_burst_allowance():
    """MAX_BURST = 3 T_UPDATE (binary fractions, so the subtraction is exact)."""
    law = make_law({**PIE, "pie.t_update": 0.015625, "pie.max_burst": 0.046875})
    ts = stamps(12, 15_625_000)
    got = run(law, ts[:4], [1000.0] * 4)
    assert got[:3] == [0.0, 0.0, 0.0] and got[3] == law.state()["drop_prob"] > 0.0
    # congestion over: drop_prob falls to 0, both delays below target/2: the allowance is
    # refilled on the enqueue side (RFC 8033 4.4 and Appendix A), after the update
    run(law, ts[4:6], [0.0, 0.0])
    assert law.state()["drop_prob"] == 0.0
    assert law.state()["burst_allowance"] == 0.046875
    # the next burst is again tolerated for MAX_BURST, i.e. three updates
    got = run(law, ts[6:10], [1000.0] * 4)
    assert got[:2] == [0.0, 0.0] and law.state()["burst_allowance"] == 0.0
    assert 0.0 < got[2] < got[3] == law.state()["drop_prob"]


def test_pie_safeguards():
    # work-conserving: qdelay_old < target/2 and drop_prob < 0.2 -> no marking
    law = make_law({**PIE, "pie.target": 1.0})
    got = run(law, stamps(3, 10_000_000), [0.0, 40.0, 60.0])
    dp1 = (0.125 * (0.4 - 1.0) + 1.25 * 0.4) / 2048               # qdelay_old = 0.4 < 0.5
    dp2 = dp1 + (0.125 * (0.6 - 1.0) + 1.25 * 0.2) / 32           # qdelay_old = 0.6
    assert got == pytest.approx([0.0, 0.0, dp2], rel=1e-12)
    assert law.state()["drop_prob"] == pytest.approx(dp2, rel=1e-12)
    # ... but not once drop_prob >= 0.2; and never with at most 2 packets queued
    law = make_law({**PIE, "pie.t_update": 0.02})
    ts = stamps(16, 10_000_000)        # an update on every second sample
    run(law, ts[:9], [1000.0] * 9)     # four updates: drop_prob = b + 0.02 + 0.02 (see the cap test)
    dp = law.state()["drop_prob"]
    assert dp >= 0.2
    law.set_params({"pie.target": 100.0})     # qdelay_old = 10 s is now below target/2
    # samples between two due times (1.08 and 1.10), so drop_prob stays dp
    assert law.update(ts[9], 1000.0) == dp
    assert law.update(1.093, 2.0) == 0.0 and law.update(1.096, 2.5) == dp
    assert law.state()["updates"] == 4.0


@pytest.mark.parametrize("period_ns, counts", [
    (5_000_000, [0, 0, 0, 1, 1, 1, 2, 2, 2, 3]),    # T < T_UPDATE: on the first sample at/after each due time
    (40_000_000, [0, 2, 5, 8]),                     # T > T_UPDATE: the due updates are all made
])
def test_pie_update_schedule_on_the_sample_clock(period_ns, counts):
    law = make_law({**PIE, "pie.t_update": 0.015})
    got = []
    for t in stamps(len(counts), period_ns):
        law.update(t, 50.0)
        got.append(law.state()["updates"])
    assert got == counts


# ------------------------------------------------------------------ RED
RED = {"law": "red", "C": 100.0, "red.w_q": 0.5, "red.min_th": 5.0, "red.max_th": 15.0,
       "red.max_p": 0.1}


@pytest.mark.parametrize("gentle, want", [
    (True, [0.0, 0.0, 0.025, 0.1 + 0.9 * 3.75 / 15, 0.1 + 0.9 * 9.375 / 15]),
    (False, [0.0, 0.0, 0.025, 1.0, 1.0]),
])
def test_red_hand_sequence(gentle, want):
    law = make_law({**RED, "red.gentle": gentle})
    # C T = 1 packet per sample, so w = w_q: avg = 0 (first), 5, 7.5, 18.75, 24.375
    got = run(law, stamps(5, 10_000_000), [10.0, 10.0, 10.0, 30.0, 30.0])
    assert got == pytest.approx(want, rel=1e-12)
    assert law.state()["avg"] == pytest.approx(24.375, rel=1e-12)


def test_red_probability_regions():
    assert red_probability(4.9, 5, 15, 0.1, True) == 0.0
    assert red_probability(10.0, 5, 15, 0.1, True) == pytest.approx(0.05)
    assert red_probability(15.0, 5, 15, 0.1, True) == pytest.approx(0.1)
    assert red_probability(22.5, 5, 15, 0.1, True) == pytest.approx(0.55)
    assert red_probability(30.0, 5, 15, 0.1, True) == 1.0
    assert red_probability(15.0, 5, 15, 0.1, False) == 1.0


def test_red_weight_per_sample_is_w_q_per_arriving_packet():
    law = make_law({**RED, "red.w_q": 0.002, "C": 300.0})
    run(law, stamps(2, 20_000_000), [0.0, 100.0])                  # C T = 6 packets
    w = 1.0 - (1.0 - 0.002) ** 6
    assert law.state()["w"] == pytest.approx(w, rel=1e-12)
    assert law.state()["avg"] == pytest.approx(100.0 * w, rel=1e-12)
    # an empty queue: avg (1 - w_q)^m with m = C * idle time, Floyd and Jacobson's idle rule
    avg = law.state()["avg"]
    law.update(ns_to_sec(1_000_000_000 + 520_000_000), 0.0)        # 0.5 s later: m = 150
    assert law.state()["avg"] == pytest.approx(avg * (1.0 - 0.002) ** 150, rel=1e-12)


def test_red_gap_keeps_the_average():
    law = make_law({**RED, "stale_timeout": 1.0})
    run(law, stamps(3, 10_000_000), [10.0, 10.0, 10.0])            # avg = 7.5
    assert law.update(10.0, 100.0) == pytest.approx(0.025, rel=1e-12)
    assert law.state()["avg"] == pytest.approx(7.5, rel=1e-12) and law.gaps == 1


# ------------------------------------------------------------------ take-over
def test_pi_take_over_continues_the_velocity_form_from_the_p_in_force():
    law = make_law({"law": "pi_hollot", "pi.a": 0.002, "pi.b": 0.0015, "q_ref": 100.0})
    law.take_over(0.3)
    assert law.update(1.0, 110.0) == 0.3
    # p[k] = a e[k] - b e[k-1] + p[k-1] with e[k-1] = 10 (the take-over sample's own error)
    assert law.update(1.01, 120.0) == pytest.approx(0.002 * 20 - 0.0015 * 10 + 0.3, rel=1e-13)


def test_pie_take_over_sets_drop_prob_and_ends_the_burst_allowance():
    law = make_law({**PIE, "pie.max_burst": 0.15})
    law.take_over(0.3)
    assert law.update(1.0, 5.0) == 0.3                    # qdelay = 0.05 s >= target/2
    s = law.state()
    assert (s["drop_prob"], s["burst_allowance"], s["qdelay_old"]) == (0.3, 0.0, 0.05)
    # the first update: no trend (qdelay_old is this delay), 0.125 (0.05 - 0.02), not scaled
    assert law.update(1.01, 5.0) == pytest.approx(0.3 + min(0.02, 0.125 * 0.03), rel=1e-12)
    # at most two packets queued the RFC's safeguard publishes 0, with drop_prob taken over
    law = make_law(PIE)
    law.take_over(0.3)
    assert law.update(1.0, 2.0) == 0.0 and law.state()["drop_prob"] == 0.3


@pytest.mark.parametrize("gentle, p_star, avg", [
    (True, 0.05, 5.0 + 0.5 * 10.0),            # linear region: min_th + p/max_p (max_th - min_th)
    (True, 0.55, 15.0 + 15.0 * 0.45 / 0.9),    # gentle region
    (True, 1.0, 30.0),
    (False, 0.05, 10.0),
])
def test_red_take_over_inverts_the_marking_curve(gentle, p_star, avg):
    law = make_law({**RED, "red.gentle": gentle})
    law.take_over(p_star)
    assert law.update(1.0, 12.0) == p_star
    assert law.state()["avg"] == pytest.approx(avg, rel=1e-12)


def test_red_take_over_in_the_jump_of_plain_red_takes_the_nearer_end():
    low = make_law({**RED, "red.gentle": False})
    low.take_over(0.3)                 # nearer to max_p = 0.1 than to 1
    assert low.update(1.0, 12.0) == pytest.approx(0.1, rel=1e-12)
    high = make_law({**RED, "red.gentle": False})
    high.take_over(0.8)
    assert high.update(1.0, 12.0) == 1.0 and high.state()["avg"] == 15.0


# ------------------------------------------------------------------ RED marking code
@pytest.mark.parametrize("spacing, gentle, avg, code", [
    ("count", True, 4.0, red_mod.RED_BELOW),
    ("count", True, 5.0, red_mod.RED_COUNT),
    ("count", True, 29.0, red_mod.RED_COUNT),      # gentle region: still spaced
    ("count", True, 30.0, red_mod.RED_FORCED),
    ("count", False, 15.0, red_mod.RED_FORCED),
    ("wait", True, 10.0, red_mod.RED_WAIT),
    ("none", True, 10.0, 0.0),
    ("none", True, 40.0, 0.0),
])
def test_red_marking_code(spacing, gentle, avg, code):
    assert red_mod.red_marking(avg, 5.0, 15.0, gentle, spacing) == code


def test_red_publishes_its_marking_code_with_every_answer():
    law = make_law({**RED, "red.spacing": "wait"})
    codes = []
    for t, q in zip(stamps(6, 10_000_000), [0.0, 10.0, 10.0, 40.0, 40.0, 40.0]):
        law.update(t, q)
        codes.append(law.state()["marking"])
    # avg = 0, 5, 7.5, 23.75, 31.875, 35.9: below, count region (wait), ..., forced
    assert codes == [red_mod.RED_BELOW, red_mod.RED_WAIT, red_mod.RED_WAIT, red_mod.RED_WAIT,
                     red_mod.RED_FORCED, red_mod.RED_FORCED]
    assert make_law({"law": "pid"}).state()["marking"] == 0.0
