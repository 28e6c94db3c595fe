"""What the fluid and per-flow plants measure at their queue: the sojourn time of what leaves
now (``head_sojourn``), what the link served (``served``, ``throughput``) and the share of
the sample period it was busy (``utilisation``), checked against the FIFO queue's own
definitions (the packet model's are in test_packet_model.py)."""

import numpy as np
import pytest

from aqm_plant.simulator import PlantSimulator

DT = 1e-3


def wobbly(k: int, q: float) -> float:
    """A law that keeps the queue moving between about 60 and 160 packets without emptying it."""
    return min(1.0, max(0.0, 0.06 + 0.001 * (q - 110.0) + 0.1 * ((k // 1500) % 2)))


def run_per_step(values: dict, steps: int):
    """Sample at every dt step: arrays of t, q, head_sojourn, served, utilisation, C."""
    sim = PlantSimulator({**values, "dt": DT, "sample_period": DT})
    out = sim.run(steps, controller=lambda s: wobbly(round(s["t"] / DT), s["q"]))
    return out


@pytest.mark.parametrize("model", ["fluid", "flows"])
def test_head_sojourn_is_the_fifo_delay(model):
    """FIFO at a constant rate C while busy: what leaves at t entered at s = t - tau, when
    q(s) packets were ahead of it, served in tau = q(s)/C; so tau = q(t - tau) / C, with q
    interpolated between the steps as the model's queue is."""
    out = run_per_step({"model": model, "N": 40.0, "C": 250.0, "Tp": 0.3, "q_init": 120.0,
                        "W_init": 4.0, "p_init": 0.1, "seed": 2}, 8000)
    t, q, tau = out["t"], out["q"], out["head_sojourn"]
    assert q[1:].min() > 20.0                          # busy throughout: the identity holds
    assert np.ptp(q[2000:]) > 20.0                     # and the queue moves (tau lags q/C)
    later = t >= 2.0
    entry_q = np.interp(t[later] - tau[later], t, q)
    assert np.max(np.abs(tau[later] - entry_q / 250.0)) < 1e-9
    assert np.max(np.abs(tau[later] - q[later] / 250.0)) > 0.01   # not simply q/C
    # the q_init packets entered at t = 0: until they have left, tau = t
    first = t < 0.4
    assert np.allclose(tau[first][1:], t[first][1:], atol=1e-12)


def test_head_sojourn_across_a_change_of_capacity():
    """With C stepping from 250 to 400 packets/s at t = 5 s, what leaves at t entered at s with
    the capacity between s and t equal to the queue it found: int_s^t C = q(s)."""
    out = run_per_step({"N": 40.0, "C": 250.0, "Tp": 0.3, "q_init": 150.0, "W_init": 4.0,
                        "p_init": 0.1, "scenario": "steps", "step_C_times": [5.0],
                        "step_C_values": [400.0]}, 7000)
    t, q, tau = out["t"], out["q"], out["head_sojourn"]
    assert q[1:].min() > 10.0
    served_capacity = np.concatenate([[0.0], np.cumsum(out["C"][:-1] * DT)])   # int_0^t C
    later = t >= 1.0
    s = t[later] - tau[later]
    assert np.count_nonzero((s < 5.0) & (t[later] > 5.0)) > 100    # packets that waited across the step
    got = served_capacity[later] - np.interp(s, t, served_capacity)
    assert np.max(np.abs(got - np.interp(s, t, q))) < 1e-9


@pytest.mark.parametrize("model", ["fluid", "flows"])
def test_served_is_what_left_the_queue(model):
    """served(t) = admitted - queued; each period's throughput is its growth over the period."""
    sim = PlantSimulator({"model": model, "q_init": 50.0, "seed": 1})
    out = sim.run(1000, controller=lambda s: 0.1)
    growth = np.diff(out["served"]) / 0.01
    assert np.allclose(growth, out["throughput"][1:], rtol=1e-9, atol=1e-9)
    assert out["served"][0] == 0.0
    assert out["served"][-1] == pytest.approx(out["throughput"][1:].sum() * 0.01, rel=1e-9)


def test_utilisation_is_the_busy_share_when_the_capacity_changes():
    """A queue that never empties keeps the link busy: utilisation exactly 1 in every period,
    also in those in which C changes (inside the period at 10.005 s, at its end at 20 s):
    the busy time is what left over the C in force while it left."""
    sim = PlantSimulator({"q_init": 500.0, "W_init": 20.0, "p_init": 0.0, "scenario": "steps",
                          "step_C_times": [10.005, 20.0], "step_C_values": [400.0, 300.0]})
    out = sim.run(3000)
    assert out["q"][1:].min() > 0.0
    assert np.max(np.abs(out["utilisation"][1:] - 1.0)) < 1e-9
    # throughput is what was transmitted: C of the period, and in the split one the mix
    assert out["throughput"][1000] == pytest.approx(250.0)
    assert out["throughput"][1001] == pytest.approx(0.5 * 250.0 + 0.5 * 400.0)
    assert out["throughput"][2000] == pytest.approx(400.0) and out["throughput"][2001] == pytest.approx(300.0)
