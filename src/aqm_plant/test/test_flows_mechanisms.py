"""The per-flow model's TCP behaviours (once per RTT, whole packets, timeouts, RED spacing),
each against a case worked by hand."""

import math

import numpy as np
import pytest

from aqm_common.params import ParameterError
from aqm_plant.flows import FlowModel, rto_probability
from aqm_plant.simulator import PlantSimulator


def one_flow(**kw) -> FlowModel:
    """One flow, no queue (C large), R = Tp = 0.2 s, dt = 1 ms."""
    args = dict(N=1.0, C=1e6, Tp=0.2, buffer=1e6, dt=1e-3, W_init=10.0, rng=np.random.default_rng(5))
    args.update(kw)
    return FlowModel(**args)


# -- (a) one reduction per round trip ------------------------------------------------------
def test_at_most_one_reduction_per_round_trip():
    m = one_flow(once_per_rtt=True)
    R = 0.2                                      # 200 steps
    m._react(0, False, 1000, R, 0.0)
    assert m.W[0] == 5.0
    m._react(0, False, 1100, R, 0.0)             # 100 steps later: inside the round trip
    m._react(0, True, 1199, R, 0.0)              # a loss too (timeouts off: a halving)
    assert m.W[0] == 5.0
    m._react(0, False, 1200, R, 0.0)             # one round trip later: reduces again
    assert m.W[0] == 2.5
    plain = one_flow()
    for k in (1000, 1100):
        plain._react(0, False, k, R, 0.0)
    assert plain.W[0] == 2.5                     # without it: every signal halves


# -- (b) whole-packet windows and the ssthresh floor ---------------------------------------
def test_whole_packets_send_floor_w_and_reduce_to_half_of_it_at_least_two():
    m = one_flow(whole_packets=True, W_init=5.7)
    assert m.arrival_rate() == pytest.approx(5.0 / 0.2)          # floor(5.7) packets per RTT
    m.run(1)                                     # CA: + (dt / R) * floor(W) / W
    assert m.W[0] == pytest.approx(5.7 + 1e-3 / 0.2 * 5.0 / 5.7, rel=1e-12)
    for W, after in ((5.7, 2.5), (3.9, 2.0), (2.2, 2.0), (9.0, 4.5)):
        m.W[0] = W
        m._react(0, False, 10_000, 0.2, 0.0)
        assert m.W[0] == after                   # max(2, floor(W) / 2)
    plain = one_flow(W_init=3.9)
    plain._react(0, False, 0, 0.2, 0.0)
    assert plain.W[0] == pytest.approx(1.95)     # without: W / 2, at least 1
    assert plain.arrival_rate() == pytest.approx(1.95 / 0.2)


# -- (c) a loss versus a mark --------------------------------------------------------------
def test_rto_probability_by_hand():
    # one packet in flight: no duplicate ack can come back (limited transmit adds 2 < 3)
    assert rto_probability(1, 0.0) == 1.0
    # four in flight, nothing else lost: only the last one lost (no packet after it) times out
    assert rto_probability(4, 0.0) == pytest.approx(0.25, abs=1e-15)
    # four in flight, each other packet (and the retransmission) lost with 0.1:
    # 1 - 0.9 * (0 + 0.9^3 + (0.9^4 + 4 0.9^3 0.1) + (0.9^5 + 5 0.9^4 0.1 + 10 0.9^3 0.01)) / 4
    by_hand = 1 - 0.9 * (0 + 0.729 + 0.9477 + 0.99144) / 4
    assert rto_probability(4, 0.1) == pytest.approx(by_hand, rel=1e-12)
    assert rto_probability(20, 0.0) == pytest.approx(1 / 20)
    assert rto_probability(3, 1.0) == 1.0


def test_a_loss_at_a_small_window_times_out_and_restarts_in_slow_start():
    m = one_flow(timeouts=True, W_init=1.0)
    m.ssthresh[0] = 0.0                          # past the start's slow start
    k = m.k
    m._react(0, True, k, 0.2, 0.0)               # W = 1: always a timeout
    # the timer fires max(min_rto, R) = 1 s after the lost packet was sent, R = 0.2 s ago
    assert m.rto_at[0] == k + 800 and m.ssthresh[0] == 1.0   # max(1, W / 2) without whole packets
    m.run(800)                                   # steps k .. k + 799: idle, W held
    assert m.arrival_rate() == 0.0 and m.W[0] == 1.0 and m.timeouts == 0
    m.ssthresh[0] = 2.0                          # (to see the slow start for a while)
    m.run(1)                                     # step k + 800: the timer fires, W = 1, slow start
    assert m.timeouts == 1 and m.rto_at[0] == -1 and m.arrival_rate() == pytest.approx(m.W[0] / 0.2)
    # slow start: W (1 + dt/R) per step, so W reaches 2 after ln 2 / ln 1.005 = 138.98 steps
    assert m.W[0] == pytest.approx(1.005)
    m.run(137)
    assert m.W[0] == pytest.approx(1.005 ** 138) and m.W[0] < 2.0
    m.run(1)
    assert m.W[0] == pytest.approx(1.005 ** 139) and m.W[0] >= 2.0
    m.run(1)                                     # then one packet per RTT
    assert m.W[0] == pytest.approx(1.005 ** 139 + 0.005)


def test_a_loss_at_a_large_window_is_mostly_a_fast_recovery():
    n = 4000
    m = FlowModel(N=n, C=1e9, Tp=0.2, buffer=1e9, dt=1e-3, W_init=20.0, timeouts=True,
                  rng=np.random.default_rng(2))
    m.ssthresh[:] = 0.0
    for i in range(n):
        m._react(i, True, 0, 0.2, 0.0)
    timed_out = int(np.count_nonzero(m.rto_at >= 0))
    # P(timeout) = 1/20 at W = 20 (only the last packet of the window): 200 +- 3 sd (14)
    assert abs(timed_out - n / 20) < 3 * math.sqrt(n * 0.05 * 0.95)
    assert m.fast_recoveries == n - timed_out
    assert np.all(m.W[m.rto_at < 0] == 10.0)    # fast recovery: halved


def test_retransmission_lost_again_doubles_the_timer():
    m = one_flow(timeouts=True, W_init=1.0)
    m._react(0, True, 0, 0.2, 0.0)
    m._fire_timers(800, np.array([0.2]), p_drop=1.0)     # the retransmission is dropped too
    assert m.timeouts == 1 and m.rto_at[0] == 800 + 2000 and m.W[0] == 1.0   # 2 x max(1 s, R)


def test_early_drops_leave_the_queue_and_are_losses():
    # p = 0.3 above drop_above = 0.1: every signal is a drop; each removes one whole packet
    m = FlowModel(N=20, C=100.0, Tp=0.1, buffer=1e4, dt=1e-3, q_init=50.0, W_init=8.0, p_init=0.3,
                  drop_above=0.1, rng=np.random.default_rng(4))
    m.run(2000)
    assert m.early_drops > 50 and m.marks == 0
    # conservation: what arrived, less what was dropped, was served or is queued (debt aside)
    served = 100.0 * 2.0
    assert m.q == pytest.approx(50.0 + m.arrived - m.drops - served + m._drop_debt, abs=1e-6)
    assert m.drops == m.early_drops   # no overflow with this buffer


# -- (d) RED's spacing of the marks --------------------------------------------------------
@pytest.mark.parametrize("code, rate", [(2.0, 2 * 0.05), (3.0, 2 * 0.05 / 3), (0.0, 0.05), (1.0, 0.0),
                                        (4.0, 1.0)])
def test_red_spacing_marks_per_packet(code, rate):
    # Floyd's count: p_a = p / (1 - count p) gives intervals uniform on [1, 1/p - 1] packets,
    # mean 1/(2p): 2p marks per packet; wait: uniform on (1/p, 2/p], 2p/3; code 0: p (Poisson);
    # below min_th: none; forced: every packet.  A standing queue (q > 1) throughout.
    m = FlowModel(N=20, C=1000.0, Tp=0.05, buffer=5000.0, dt=1e-3, q_init=400.0, W_init=5.0, p_init=0.05,
                  W_max=5.0, red_spacing=True, rng=np.random.default_rng(9))
    m.W[:] = 5.0
    m.marking = code
    m.run(300 if code == 4.0 else 3000)          # marks generated, delivered ~0.45 s later
    arrived = m.arrived
    assert m.q > 1.0                             # the queue stood throughout (it only fell)
    m.p, m.marking = 0.0, 0.0
    m.run(1000)                                  # the marks in flight arrive; no new ones
    got = m.marks / arrived
    if rate == 0.0:
        assert m.marks == 0
    else:
        # count spacing is more regular than Poisson: within 5 % for the ~400+ marks here
        assert got == pytest.approx(rate, rel=0.05 if rate < 1 else 0.02)


def test_red_spacing_needs_a_queue():
    m = FlowModel(N=5, C=1e6, Tp=0.1, buffer=1e3, dt=1e-3, W_init=5.0, p_init=0.2, red_spacing=True,
                  rng=np.random.default_rng(1))
    m.marking = 2.0
    m.run(2000)                                  # q = 0 (C far above the rate): RED never marks
    assert m.marks == 0 and m.q == 0.0


# -- the plant parameters ------------------------------------------------------------------
def test_switches_are_plant_parameters():
    base = dict(model="flows", duration=1.0)
    sim = PlantSimulator({**base, "flows_once_per_rtt": True, "flows_timeouts": True, "flows_min_rto": 0.5,
                          "packet_drop_above": 0.2, "flows_whole_packets": False, "flows_red_spacing": False})
    m = sim.model
    assert (m.once_per_rtt, m.timeouts_on, m.min_rto, m.drop_above, m.whole_packets, m.red_spacing) == (
        True, True, 0.5, 0.2, False, False)
    d = PlantSimulator(base).model
    assert d.whole_packets and d.red_spacing and not d.once_per_rtt and not d.timeouts_on
    with pytest.raises(ParameterError, match="flows_min_rto"):
        PlantSimulator({**base, "flows_min_rto": 0.0})
    with pytest.raises(ParameterError, match="flows_timeouts"):
        PlantSimulator({**base, "flows_timeouts": "maybe"})


def test_plain_model_is_unchanged_by_the_switch_code():
    """All switches off: the original vectorised loop, bit for bit the same as before."""
    kw = dict(N=30, C=300.0, Tp=0.2, buffer=500.0, dt=1e-3, W_init=3.0, p_init=0.05)
    a = FlowModel(**kw, rng=np.random.default_rng(3))
    b = FlowModel(**kw, rng=np.random.default_rng(3), min_rto=2.0)    # no switch: still plain
    a.run(3000)
    b.run(3000)
    assert a._plain and b._plain and a.q == b.q and np.array_equal(a.W, b.W)
    assert set(a.telemetry()) == {"marks"}
