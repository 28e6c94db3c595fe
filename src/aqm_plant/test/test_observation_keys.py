"""The keys the tuner's online estimator reads (issue 17, docs/tuning.md section 17.2).

Each model publishes, in its telemetry, what a router (or a passive monitor beside it)
observes: ``q_mean``, ``arrivals``, ``served``, ``busy_time``, ``marks``, ``drops``,
``flows_seen`` and the passive RTT samples ``rtt_samples``/``rtt_sum``.  Checked here
against the models' own state and their definitions (the packet model in
``test_packet_model.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from aqm_plant.simulator import OBSERVATION_TELEMETRY, PlantSimulator


def run(values, n, p=0.1):
    sim = PlantSimulator(values)
    rows = []
    for _ in range(n):
        rows.append(sim.sample())
        sim.set_mark_probability(p if not callable(p) else p(rows[-1]))
        sim.advance()
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}, sim


@pytest.mark.parametrize("model", ["fluid", "flows"])
def test_every_model_publishes_the_observation_keys(model):
    out, _ = run({"model": model, "seed": 2}, 5)
    assert set(OBSERVATION_TELEMETRY) <= set(out)
    for key in ("arrivals", "served", "busy_time", "marks", "rtt_samples", "rtt_sum"):
        assert np.all(np.diff(out[key]) >= 0.0), key          # counters


def test_fluid_keys_follow_their_definitions():
    """Fluid, 20 s at p = 0.1 into a standing queue: the busy time is what was served over
    C, the marks p times what was admitted, flows_seen N, q_mean the mean over the dt steps,
    and the RTT samples' mean the round trip R(s) of the packets sent one round trip back."""
    out, _ = run({"model": "fluid", "N": 40.0, "C": 250.0, "Tp": 0.3, "q_init": 100.0}, 2000)
    d = lambda k: np.diff(out[k])
    assert np.allclose(d("busy_time"), d("served") / 250.0, rtol=1e-12)
    assert np.allclose(d("busy_time") / 0.01, out["utilisation"][1:], rtol=1e-9)
    assert np.allclose(d("marks"), 0.1 * (d("arrivals") - d("drops")), rtol=1e-12)
    assert np.all(out["flows_seen"] == 40.0)
    # q_mean of a period lies between the queue at its two ends (q is monotone over 10 ms here)
    lo, hi = np.minimum(out["q"][:-1], out["q"][1:]), np.maximum(out["q"][:-1], out["q"][1:])
    assert np.all((out["q_mean"][1:] >= lo - 0.05) & (out["q_mean"][1:] <= hi + 0.05))
    # the RTT samples of a period: the packets served one round trip back, each with the round
    # trip R(s) = q(s)/C + Tp of its send time (the queue changes slowly here: one send period)
    rtt = d("rtt_sum") / d("rtt_samples")
    mid = out["t"][1:] - 0.005
    for k in (800, 1400, 1998):
        s = mid[k] - rtt[k]
        q_s = np.interp(s, mid, out["q_mean"][1:])
        assert rtt[k] == pytest.approx(q_s / 250.0 + 0.3, rel=1e-3)
    # every packet served is acknowledged once, one round trip later
    lag = int(round(0.72 / 0.01))
    assert out["rtt_samples"][-1] == pytest.approx(out["served"][-1 - lag], rel=0.01)


def test_per_flow_rtt_weights_the_flows_delays_by_their_rates():
    """With a spread of Tp the RTT samples' mean, less the queueing delay, is the rate-weighted
    mean of the flows' Tp_i: the short flows send (and are acknowledged) more."""
    out, sim = run({"model": "flows", "seed": 5, "Tp_spread": 0.4, "q_init": 100.0}, 1500)
    rtt = np.diff(out["rtt_sum"]) / np.diff(out["rtt_samples"])
    assert np.all(np.isfinite(rtt[100:]))         # acknowledgements in every period after the first RTT
    tp = rtt[-200:] - out["q_mean"][-201:-1] / 250.0
    assert 0.25 < float(np.median(tp)) < 0.299         # below the plain mean 0.3
    assert sim.model.propagation_delay() < 0.3


def test_per_flow_flows_seen_is_the_open_flows():
    """N 40 -> 30 at 5 s: flows_seen, the flows open at the router, is 30 from the step on (a
    router's connection tracking sees the 10 resets); a flow waiting for its retransmission timer
    longer than flows_window = 1 s is gone (silent that long)."""
    values = {"model": "flows", "seed": 4, "scenario": "steps", "step_N_times": [5.0],
              "step_N_values": [30.0], "flows_window": 1.0}
    out, _ = run(values, 700)
    t, seen = out["t"], out["flows_seen"]
    assert np.all(seen[t < 5.0] == 40.0) and np.all(seen[t > 5.0] == 30.0)
    values = {"model": "flows", "seed": 4, "N": 20.0, "flows_timeouts": True, "flows_min_rto": 3.0,
              "buffer": 30.0, "flows_window": 1.0}
    out, sim = run(values, 3000, p=0.0)
    m = sim.model
    waiting = int(np.count_nonzero((m.rto_at >= 0) & (m.idle_since <= m.k - 1000)))
    assert out["timeouts"][-1] > 0 and m.flows_open(1.0) == 20.0 - waiting
    assert np.min(out["flows_seen"]) < 20.0 <= np.max(out["flows_seen"])
