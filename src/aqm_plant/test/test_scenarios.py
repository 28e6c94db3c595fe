"""Scenarios: exact step times, the paper's robustness statistics, seeding."""

import itertools
import math

import numpy as np
import pytest

from aqm_common.params import ParameterError, resolve
from aqm_plant.params import PLANT_PARAMS, check_plant_values
from aqm_plant.scenarios import (HOLD_DEFAULT, HOLD_PACKET, SLEW_STEP, TP_SLEW_PACKET, churn, profile, pulse,
                                  scenario_events)
from aqm_plant.simulator import PlantSimulator


def values(**kw):
    v = resolve(PLANT_PARAMS, kw)
    check_plant_values(v)
    return v


def test_constant_has_no_events():
    assert list(scenario_events(values())) == []
    prof = profile(values(N=12.0), [0.0, 50.0])
    assert list(prof["N"]) == [12.0, 12.0]


def test_steps_merge_and_order():
    v = values(scenario="steps", step_N_times=[1.0, 3.0], step_N_values=[60.0, 20.0],
               step_C_times=[3.0], step_C_values=[500.0], step_Tp_times=[0.5], step_Tp_values=[0.0])
    ev = list(scenario_events(v))
    assert ev == [(500_000_000, {"Tp": 0.0}), (1_000_000_000, {"N": 60.0}),
                  (3_000_000_000, {"N": 20.0, "C": 500.0})]


def test_step_times_exact_in_the_simulator():
    v = dict(scenario="steps", step_N_times=[0.25, 1.0], step_N_values=[60.0, 20.0],
             step_Tp_times=[0.5], step_Tp_values=[0.1], sample_period=0.001)
    sim = PlantSimulator(v)
    out = sim.run(1200)
    t_ns = np.rint(out["t"] * 1e9).astype(np.int64)
    N, Tp = out["N"], out["Tp"]
    assert np.all(N[t_ns < 250_000_000] == 40.0)
    assert np.all(N[(t_ns >= 250_000_000) & (t_ns < 1_000_000_000)] == 60.0)
    assert np.all(N[t_ns >= 1_000_000_000] == 20.0)
    assert np.all(Tp[t_ns < 500_000_000] == 0.3) and np.all(Tp[t_ns >= 500_000_000] == 0.1)
    # the change acts from that step on: the arrival rate jumps exactly at 0.25 s
    j = int(np.flatnonzero(t_ns == 250_000_000)[0])
    rate = out["arrival_rate"]
    assert rate[j] == pytest.approx(rate[j - 1] * 60 / 40, rel=5e-3)
    assert rate[j - 1] == pytest.approx(rate[j - 2], rel=5e-3)


def test_step_between_dt_steps_acts_at_the_next_step():
    sim = PlantSimulator(dict(scenario="steps", step_C_times=[0.0105], step_C_values=[400.0],
                              sample_period=0.001))
    out = sim.run(15)
    assert out["C"][10] == 250.0 and out["C"][11] == 400.0   # t = 0.010 and 0.011


@pytest.mark.parametrize("bad, text", [
    (dict(step_N_times=[1.0, 2.0], step_N_values=[5.0]), "step_N_times has 2 entries"),
    (dict(step_C_times=[2.0, 1.0], step_C_values=[5.0, 6.0]), "strictly increasing"),
    (dict(step_N_times=[1.0], step_N_values=[0.0]), "step_N_values[0] = 0.0"),
    (dict(step_Tp_times=[-1.0], step_Tp_values=[0.1]), "step_Tp_times[0] = -1.0"),
    (dict(scenario="random"), "scenario = 'random' is not allowed"),
    (dict(scenario="paper_robustness", robust_resample_period=0.0005),
     "robust_resample_period = 0.0005"),
    (dict(robust_N_variance=-1.0), "robust_N_variance = -1.0"),
])
def test_bad_scenario_settings_refused(bad, text):
    with pytest.raises(ParameterError) as exc:
        PlantSimulator(bad)
    assert text in str(exc.value)


def test_pulse_shape():
    t = np.array([0.0, 9.999, 10.0, 19.999, 20.0, 30.0])
    assert list(pulse(t, 20.0, 10.0)) == [10.0, 10.0, 0.0, 0.0, 10.0, 0.0]
    assert list(pulse(t, 20.0, 10.0, duty=0.25)) == [10.0, 0.0, 0.0, 0.0, 10.0, 0.0]


ROBUST = dict(scenario="paper_robustness", seed=3)


def test_robustness_statistics():
    v = values(**ROBUST)
    # sample each 0.1 s noise interval once over 600 s (6000 draws)
    t = np.arange(6000) * 0.1 + 0.05
    prof = profile(v, t)
    seed_numbers = {"N": (45.0, 30.0, 20.0, 10.0), "C": (250.0, 50.0, 60.0, 60.0),
                    "Tp": (0.8, 0.05, 20.0, 0.2)}
    for q, (mean, var, period, amp) in seed_numbers.items():
        x = prof[q] - pulse(t, period, amp)          # remove the pulse: the noise is left
        n = x.size
        # sample mean within 4 standard errors, variance within 4 of its standard errors
        assert abs(x.mean() - mean) < 4 * math.sqrt(var / n), q
        assert abs(x.var(ddof=1) / var - 1) < 4 * math.sqrt(2 / (n - 1)), q
        # the pulse: mean over the "on" half minus the "off" half is the amplitude
        on = pulse(t, period, 1.0) > 0
        diff = prof[q][on].mean() - prof[q][~on].mean()
        assert abs(diff - amp) < 4 * math.sqrt(2 * var / (n / 2)), q
    # the noise is redrawn every 0.1 s and constant in between
    inside = profile(v, [10.01, 10.05, 10.099, 10.1])
    assert inside["C"][0] == inside["C"][1] == inside["C"][2] != inside["C"][3]


def test_robustness_pulse_edges_exact():
    v = values(**ROBUST, robust_C_variance=0.0, robust_N_variance=0.0, robust_Tp_variance=0.0)
    prof = profile(v, [0.0, 9.999999999, 10.0, 29.999999999, 30.0, 59.999, 60.0])
    # C: period 60 s, 50 % duty: 310 during [0, 30), 250 during [30, 60)
    assert list(prof["C"]) == [310.0, 310.0, 310.0, 310.0, 250.0, 250.0, 310.0]
    # N and Tp: period 20 s: on during [0, 10), off during [10, 20)
    assert list(prof["N"][:3]) == [55.0, 55.0, 45.0]
    assert prof["Tp"][1] == pytest.approx(1.0) and prof["Tp"][2] == 0.8


def test_robustness_clipped():
    v = values(**ROBUST, robust_N_mean=1.0, robust_N_variance=4.0, robust_Tp_mean=0.0)
    prof = profile(v, np.arange(1000) * 0.1)
    assert prof["N"].min() == 1.0 and prof["Tp"].min() == 0.0


def test_robustness_seeded_and_independent_of_reading_pattern():
    v = values(**ROBUST)
    a = list(itertools.islice(scenario_events(v), 20_000))
    b = list(itertools.islice(scenario_events(v), 20_000))
    c = list(itertools.islice(scenario_events(values(scenario="paper_robustness", seed=4)), 100))
    assert a == b and a[:100] != c
    # past the first block of draws (4096 per stream) the stream continues seamlessly
    assert len({e[1]["C"] for e in a}) > 4096
    # the simulator reads the same profile as profile()
    sim = PlantSimulator(dict(ROBUST, sample_period=0.05))
    out = sim.run(400)
    prof = profile(v, out["t"])
    for q in ("N", "C", "Tp"):
        assert np.array_equal(out[q], prof[q])


def test_churn_counts_the_connections_a_scenario_starts_and_resets():
    """N 40 -> 45 at 10 s -> 42 at 20 s over 30 s: 5 starts, 3 resets, the three flows stopped lived
    10 s (the two still running are not counted), two changes of N, one of Tp."""
    v = resolve(PLANT_PARAMS, {"scenario": "steps", "N": 40.0, "step_N_times": [10.0, 20.0],
                               "step_N_values": [45.0, 42.0], "step_Tp_times": [15.0], "step_Tp_values": [0.5]})
    got = churn(v, 30.0)
    assert got == {"flow_starts": pytest.approx(5 / 30), "flow_stops": pytest.approx(3 / 30),
                   "median_flow_life": pytest.approx(10.0), "N_changes": pytest.approx(2 / 30),
                   "Tp_changes": pytest.approx(1 / 30),
                   "Tp_rate_max": pytest.approx((0.5 - v["Tp"]) / 0.01)}


def test_the_hold_time_of_the_robustness_scenario():
    """robust_resample_period is the hold time: the noise changes only at its multiples (and the
    pulses at their edges); at HOLD_PACKET the flows started live many round trips (R0 = 1.2 s),
    at the default they do not (the numbers in docs/results.md and docs/plant.md)."""
    assert (HOLD_DEFAULT, HOLD_PACKET) == (0.1, 5.0)
    assert dict((s.name, s.default) for s in PLANT_PARAMS)["robust_resample_period"] == HOLD_DEFAULT
    base = resolve(PLANT_PARAMS, {"scenario": "paper_robustness", "seed": 1})
    slow = {**base, "robust_resample_period": HOLD_PACKET}
    for t_ns, _ in itertools.islice(scenario_events(slow), 60):   # pulse edges: N, Tp every 10 s, C 30 s
        t = t_ns / 1e9
        assert t % HOLD_PACKET == 0 or t % 10 == 0 or t % 30 == 0, t
    fast, slow_c = churn(base, 200.0), churn(slow, 200.0)
    assert fast["flow_starts"] > 25 and fast["median_flow_life"] < 1.2
    assert slow_c["flow_starts"] < 1.0 and slow_c["median_flow_life"] >= 8 * 1.2 * 0.99
    assert slow_c["Tp_changes"] == pytest.approx(1 / HOLD_PACKET, rel=0.05)


def test_a_slewing_tp_moves_at_most_at_its_rate_and_reaches_every_value():
    """robust_Tp_slew: Tp moves towards each draw (and pulse edge) at that rate in SLEW_STEP steps,
    reaches the value a jump would have reached when the hold leaves it time to, and never leaves
    the range the jumps span; N and C are the jumping scenario's, event for event."""
    base = resolve(PLANT_PARAMS, {"scenario": "paper_robustness", "seed": 3,
                                  "robust_resample_period": HOLD_PACKET})
    slew = {**base, "robust_Tp_slew": TP_SLEW_PACKET}
    t = np.arange(0.0, 120.0, SLEW_STEP)
    jump, moved = profile(base, t), profile(slew, t)
    steps = np.abs(np.diff(moved["Tp"]))
    assert steps.max() == pytest.approx(TP_SLEW_PACKET * SLEW_STEP, rel=1e-9)   # the rate, never more
    assert moved["Tp"].min() >= jump["Tp"].min() - 1e-12 and moved["Tp"].max() <= jump["Tp"].max() + 1e-12
    assert moved["Tp"][0] == jump["Tp"][0]                                        # no slew from t = 0
    # where the value to reach has held for longer than the slew needs, it is reached
    gap = np.abs(moved["Tp"] - jump["Tp"])
    settled, last_change = [], 0
    for k in range(1, t.size):
        if jump["Tp"][k] != jump["Tp"][k - 1]:
            last_change = k
        need = abs(jump["Tp"][k] - moved["Tp"][last_change]) / TP_SLEW_PACKET
        if (k - last_change) * SLEW_STEP > need + 2 * SLEW_STEP:
            settled.append(gap[k])
    assert settled and max(settled) < 1e-12
    np.testing.assert_array_equal(moved["N"], jump["N"])
    np.testing.assert_array_equal(moved["C"], jump["C"])
    c = churn(slew, 200.0)
    assert c["Tp_rate_max"] == pytest.approx(TP_SLEW_PACKET) and churn(base, 200.0)["Tp_rate_max"] > 10
    assert c["Tp_changes"] == churn(base, 200.0)["Tp_changes"]            # the values to reach are the same
