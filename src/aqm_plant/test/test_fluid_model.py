"""The fluid model against its equilibrium, a finer step and the linearised plant P(s)."""

import math

import numpy as np
import pytest

from aqm_plant.fluid import FluidModel
from aqm_plant.router_queue import R_MIN
from aqm_plant.simulator import PlantSimulator

# the paper's nominal point
N0, C0, TP0, Q0 = 50.0, 300.0, 0.2, 100.0
R0 = Q0 / C0 + TP0
W0 = R0 * C0 / N0
P0 = 2.0 / W0 ** 2
K = N0 * W0 ** 3 / 2.0


def nominal(**kw) -> FluidModel:
    args = dict(N=N0, C=C0, Tp=TP0, buffer=1000.0, dt=1e-3, q_init=Q0, W_init=W0, p_init=P0)
    args.update(kw)
    return FluidModel(**args)


def P(omega):
    """The linearised plant of DESIGN.md, computed independently of the model."""
    s = 1j * np.asarray(omega, dtype=float)
    e = np.exp(-R0 * s)
    return K * e / (W0 * R0 ** 2 * s ** 2 + (W0 + 1.0) * R0 * s + 2.0 + R0 * s * e)


def test_operating_point_values():
    assert R0 == pytest.approx(0.53333, abs=1e-5)
    assert W0 == pytest.approx(3.2)
    assert P0 == pytest.approx(0.1953125)
    assert K == pytest.approx(819.2)


def test_equilibrium_is_held():
    m = nominal()
    for _ in range(60):
        m.run(1000)
        assert m.q == pytest.approx(Q0, abs=1e-9)
        assert m.W == pytest.approx(W0, abs=1e-11)
    assert m.R == pytest.approx(R0, abs=1e-12)
    assert m.p_applied() == pytest.approx(P0, abs=1e-15)
    assert m.arrival_rate() == pytest.approx(C0, rel=1e-11)
    assert m.drops == 0.0


def test_converges_to_equilibrium_from_empty_queue():
    # the open loop with p = p0 is stable (D(s) has its roots in the left half plane)
    m = nominal(q_init=0.0, W_init=1.0)
    m.run(120_000)
    assert m.q == pytest.approx(Q0, abs=1e-3)
    assert m.W == pytest.approx(W0, abs=1e-4)


def trajectory(dt, **kw):
    v = dict(N=40.0, C=250.0, Tp=0.3, dt=dt, p_init=2.0 / (0.7 * 250 / 40) ** 2)
    v.update(kw)
    out = PlantSimulator(v).run(4000)  # 40 s sampled every 10 ms
    return out["q"], out["W"]


def test_halving_dt_smooth_trajectory():
    # Heun is second order: the 1 ms and 0.5 ms runs differ by ~2e-5 packets (measured);
    # the tolerance 1e-3 packets is 50x that and would catch a first-order scheme (~1e-2)
    q1, W1 = trajectory(1e-3)
    q2, W2 = trajectory(5e-4)
    q4, _ = trajectory(2.5e-4)
    assert np.max(np.abs(q1 - q2)) < 1e-3
    assert np.max(np.abs(W1 - W2)) < 1e-5
    # and the error shrinks about 4x per halving (order 2)
    ratio = np.max(np.abs(q1 - q2)) / np.max(np.abs(q2 - q4))
    assert 3.0 < ratio < 5.5


def test_halving_dt_with_tail_drop():
    # with p = 0 the buffer fills and drops: at each clamp the scheme is first order
    # (measured 0.35 packets at 1 ms vs 0.5 ms, halving with dt); tolerance 1 packet
    q1, _ = trajectory(1e-3, p_init=0.0, buffer=200.0)
    q2, _ = trajectory(5e-4, p_init=0.0, buffer=200.0)
    q4, _ = trajectory(2.5e-4, p_init=0.0, buffer=200.0)
    assert q1.max() == 200.0
    assert np.max(np.abs(q1 - q2)) < 1.0
    assert np.max(np.abs(q2 - q4)) < 0.6 * np.max(np.abs(q1 - q2))


def measured_response(omega, eps=1e-3 * P0, dt=1e-3, gain_scale=1.0):
    """dq/dp at omega from a run with p = p0 + eps sin(omega t) set at every dt step (p0 / gain_scale
    and eps / gain_scale with a gain scale: the same operating point)."""
    m = nominal(dt=dt, gain_scale=gain_scale, p_init=P0 / gain_scale)
    eps = eps / gain_scale
    period = 2 * math.pi / omega
    settle = max(40.0, 2 * period)                  # transients decay well within 40 s
    n_settle = int(round(settle / dt))
    n_meas = int(round(max(2, math.ceil(20 / period)) * period / dt))
    t = np.empty(n_meas)
    q = np.empty(n_meas)
    for k in range(n_settle + n_meas):
        if k >= n_settle:
            t[k - n_settle] = k * dt
            q[k - n_settle] = m.q
        m.p = P0 / gain_scale + eps * math.sin(omega * k * dt)
        m.run(1)
    # q - q0 = a sin + b cos + c = Im((a + j b) e^{j w t}) + c
    A = np.column_stack([np.sin(omega * t), np.cos(omega * t), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(A, q - Q0, rcond=None)
    return (a + 1j * b) / eps


@pytest.mark.parametrize("omega", [0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 5.0])
def test_frequency_response_matches_linearised_plant(omega):
    # delta q = -P(s) delta p; measured agreement ~1e-6, the contract is 1 %
    G = measured_response(omega)
    H = -P(omega)
    assert abs(G / H - 1.0) < 0.01
    # tighter still: a half-step lag in p or a first-order delay interpolation would show
    assert abs(G / H - 1.0) < 1e-4


@pytest.mark.parametrize("g", [0.8, 1.3])
def test_the_gain_scale_scales_the_linearised_gain_exactly(g):
    """fluid_gain_scale g: the flows react to g p, so the equilibrium of q0, W0 is held by p0 / g and
    the linearised plant is g P(s) (docs/plant.md): a plant of known gain for `aqm calibrate`."""
    m = nominal(gain_scale=g, p_init=P0 / g)
    m.p = P0 / g
    m.run(60_000)
    assert abs(m.q - Q0) < 1e-9 and abs(m.W - W0) < 1e-11
    for omega in (0.2, 2.0):
        assert abs(measured_response(omega, gain_scale=g) / (-g * P(omega)) - 1.0) < 1e-4
    sim = PlantSimulator({"N": N0, "C": C0, "Tp": TP0, "fluid_gain_scale": g, "p_init": 0.1})
    s = sim.sample()
    assert s["p"] == 0.1 and s["p_applied"] == pytest.approx(min(g * 0.1, 1.0))   # p: the router's
    m = nominal(gain_scale=5.0)
    m.p = 0.5
    assert m.p_seen() == 1.0 and m.p_effective() == 1.0                            # at most 1


def test_the_gain_scale_is_the_fluid_models_only():
    from aqm_common.params import ParameterError

    with pytest.raises(ParameterError, match="fluid_gain_scale = 1.3 applies to the fluid model only: "
                                             "must be 1 with model = 'flows'"):
        PlantSimulator({"model": "flows", "fluid_gain_scale": 1.3})
    with pytest.raises(ParameterError, match=r"fluid_gain_scale = 0.0 is out of range: must be in \[0.01, 100\]"):
        PlantSimulator({"fluid_gain_scale": 0.0})
    with pytest.raises(ValueError, match="gain_scale = -1.0 is out of range"):
        nominal(gain_scale=-1.0)


def test_queue_clamps_and_drops():
    # no marking: the windows grow until the buffer is full; the excess is dropped
    m = FluidModel(N=40.0, C=250.0, Tp=0.3, buffer=200.0, dt=1e-3, p_init=0.0)
    qmax = 0.0
    for _ in range(600):
        m.run(100)
        assert 0.0 <= m.q <= 200.0
        assert 1.0 <= m.W <= 1000.0
        qmax = max(qmax, m.q)
    assert qmax == 200.0 and m.drops > 0.0
    # conservation: what was served (arrived - dropped - queued) is at most C t
    assert 0.0 < m.arrived - m.drops - m.q <= 250.0 * 60.0 + 1e-6
    # drops are a congestion signal: windows shrink again, the queue leaves the buffer limit
    qs = []
    for _ in range(300):
        m.run(100)
        qs.append(m.q)
    assert min(qs) < 200.0


def test_empty_queue_stays_empty_and_serves_what_arrives():
    m = FluidModel(N=5.0, C=1000.0, Tp=0.1, buffer=100.0, dt=1e-3, p_init=0.5, W_init=1.0)
    m.run(5000)
    assert m.q == 0.0
    assert m.departure_rate() == pytest.approx(m.arrival_rate())
    assert m.W >= 1.0


def test_round_trip_time_bounded_below():
    m = FluidModel(N=1.0, C=100.0, Tp=0.0, buffer=100.0, dt=1e-4, p_init=1.0)
    assert m.R == R_MIN
    m.run(1000)
    assert math.isfinite(m.W) and m.W >= 1.0 and m.R >= R_MIN


def test_window_capped():
    m = FluidModel(N=1.0, C=1e6, Tp=0.05, buffer=100.0, dt=1e-3, p_init=0.0, W_max=20.0)
    m.run(20000)
    assert m.W == 20.0


def test_history_before_zero_is_initial_state():
    # p jumps at t = 0+, but for t < R the flows still see p_init
    m = nominal()
    m.p = 0.5
    m.run(400)  # 0.4 s < R0
    assert m.p_applied() == pytest.approx(P0)
    m.run(400)
    assert m.p_applied() == pytest.approx(0.5)


def test_network_change_takes_effect_next_step_and_history_grows():
    m = nominal()
    m.run(1000)
    m.set_network(C=600.0)
    q = m.q
    m.run(1)
    # R = q/C + Tp shrinks with C (more arrivals) and the service doubles, at once
    expected = (N0 * W0 / (q / 600.0 + TP0) - 600.0) * 1e-3
    assert m.q - q == pytest.approx(expected, rel=1e-2)
    L = m._L
    m.set_network(Tp=30.0)            # R up to buffer/C + Tp > the ring: it grows
    assert m._L > L
    m.run(10)
    assert math.isfinite(m.q)
