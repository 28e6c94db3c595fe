"""The packet plant on ns-3: p reaches the queue disc, q and the telemetry agree, determinism.

ns-3 is optional: without it these tests skip (``make ns3`` installs it); in CI
(``CI=true``) the first of them installs it.  ns-3 runs one simulation per process,
so every model here is built after the previous one has been ended (which building
a new one does); determinism across such rebuilds is itself tested.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aqm_common.params import ParameterError
from aqm_plant import packet_ns3
from aqm_plant.packet import HEADER_BYTES, PacketModel, mss_of
from aqm_plant.simulator import PlantSimulator

SEED_PLANT = {"model": "packet", "N": 40.0, "C": 250.0, "Tp": 0.3}


@pytest.fixture(scope="module")
def ns3():
    if not packet_ns3.install_in_ci():
        pytest.skip(packet_ns3.SKIP_REASON)
    packet_ns3.load()


def deltas(out: dict, key: str) -> np.ndarray:
    """What a cumulative counter gained during each sample period (k -> k+1)."""
    return np.diff(out[key])


# -- the external p reaches the queue disc ------------------------------------------------------
def test_p_set_each_sample_is_the_p_applied_during_that_sample(ns3):
    """p alternates 0.12 / 0 from one sample to the next: every packet that arrives in a
    p = 0 period passes unmarked, and in the others the signalled fraction is p."""
    sim = PlantSimulator({**SEED_PLANT, "seed": 3})
    out = sim.run(6000, controller=lambda s: 0.12 if round(s["t"] / 0.01) % 2 == 0 else 0.0)
    # the value read back from the queue disc is the one set, bit for bit (one sample later)
    assert np.array_equal(out["p"][1:], np.where(np.arange(5999) % 2 == 0, 0.12, 0.0))
    signals = deltas(out, "marks") + deltas(out, "early_drops")
    tested = deltas(out, "arrivals") - deltas(out, "overflow_drops")   # found room in the buffer
    on = np.arange(5999) % 2 == 0
    assert signals[~on].sum() == 0 and tested[~on].sum() > 5000
    n, k = tested[on].sum(), signals[on].sum()
    sigma = math.sqrt(0.12 * 0.88 / n)
    assert n > 5000 and abs(k / n - 0.12) < 4 * sigma, (k, n)
    # with ECN, what is signalled is marked: only retransmissions and SYNs (not ECN-capable) drop
    assert deltas(out, "marks")[on].sum() > 0.95 * k


@pytest.mark.parametrize("ecn, drop_above, p, marked", [
    (False, 1.0, 0.05, False),   # no ECN: every signal is a drop
    (True, 0.04, 0.05, False),   # p above drop_above: drop even ECN-capable packets
    (True, 0.06, 0.05, True),    # below it: mark
])
def test_ecn_and_drop_above(ns3, ecn, drop_above, p, marked):
    sim = PlantSimulator({**SEED_PLANT, "packet_ecn": ecn, "packet_drop_above": drop_above,
                          "p_init": p, "duration": 20.0})
    out = sim.run(2000)
    s = sim.sample()
    tested = s["arrivals"] - s["overflow_drops"]
    signalled = s["marks"] + s["early_drops"]
    assert abs(signalled / tested - p) < 4 * math.sqrt(p * (1 - p) / tested)
    if marked:
        assert s["marks"] > 0.9 * signalled
    else:
        assert s["marks"] == 0 and s["early_drops"] == signalled
    assert s["drops"] == s["early_drops"] + s["overflow_drops"]
    assert out["p"][-1] == p


# -- q and the telemetry are consistent ------------------------------------------------------------
@pytest.fixture(scope="module")
def standing_queue(ns3):
    """60 s at a fixed p that keeps a standing queue (about 110 packets) after the start."""
    sim = PlantSimulator({**SEED_PLANT, "p_init": 0.05, "seed": 1})
    out = sim.run(6000)
    return {k: v[2000:] for k, v in out.items()}   # t >= 20 s


def test_littles_law(standing_queue):
    out = standing_queue
    assert out["q"].min() > 0   # the queue never empties: a standing queue
    T = out["t"][-1] - out["t"][0]
    departures = deltas(out, "departures")
    # the exact time average of q, the mean of the samples, and lambda * W (Little's law)
    time_average = out["q_mean"][1:].mean()
    lam_w = (departures * out["sojourn"][1:]).sum() / T
    assert abs(time_average / lam_w - 1) < 0.01
    assert abs(out["q"].mean() / lam_w - 1) < 0.03
    # ... and from TCP's side: RTT = Tp + one frame time + the queueing delay (+ the fast links)
    C, Tp = 250.0, 0.3
    assert abs(out["R"].mean() - (Tp + 1 / C + out["sojourn"].mean())) < 0.02


def test_utilisation_is_one_with_a_standing_queue(standing_queue):
    out = standing_queue
    assert abs(out["utilisation"].mean() - 1.0) < 0.005
    # a packet is one frame: C frames/s leave, each (but SYNs and pure ACKs) full-sized
    assert abs(out["throughput"].mean() - 250.0) < 1.5
    assert np.allclose(out["arrival_rate"].mean(), out["throughput"].mean(), rtol=0.02)


def test_windows_agree_with_the_queue(standing_queue):
    """N W_inflight packets are in flight: in the queue or on the wire (Tp + 1/C worth)."""
    out = standing_queue
    in_flight = 40 * out["W_inflight"].mean()
    on_the_wire = out["throughput"].mean() * (0.3 + 1 / 250.0)
    assert abs(in_flight / (out["q"].mean() + on_the_wire) - 1) < 0.05
    assert out["W"].mean() >= out["W_inflight"].mean()   # recovery can leave more in flight than cwnd
    assert np.all(out["flows_established"] == 40)


@pytest.mark.parametrize("size", [1500, 600])
def test_a_packet_is_one_full_frame(ns3, size):
    """Every data segment carries one MSS = packet_size - 54 bytes: its frame is packet_size
    bytes (only the handshakes' SYNs and ACKs are shorter), and C counts such frames."""
    assert HEADER_BYTES == 54 and mss_of(size) == size - 54
    sim = PlantSimulator({**SEED_PLANT, "N": 10.0, "p_init": 0.02, "packet_size": size,
                          "duration": 10.0})
    out = sim.run(1000)
    frames, full, size_sum = sim.model.frames()
    assert frames == sim.sample()["departures"]
    assert frames - full <= 2 * 10      # one SYN and one handshake ACK per flow
    assert size_sum - full * size < (frames - full) * size
    busy = (out["t"] > 3.0) & (out["q"] > 0)
    assert abs(out["throughput"][busy].mean() - 250.0) < 3.0


# -- determinism ---------------------------------------------------------------------------------------
def _law(s):
    return min(1.0, max(0.0, 0.05 + 0.001 * (s["q"] - 100.0)))


def test_same_seed_same_trajectory_bit_for_bit(ns3):
    runs = []
    for seed in (7, 7, 8):
        sim = PlantSimulator({**SEED_PLANT, "seed": seed})
        runs.append(sim.run(1500, controller=_law))
    a, b, c = runs
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(a["q"], c["q"])


def test_one_simulation_per_process(ns3):
    first = PacketModel(N=5, C=250, Tp=0.1, buffer=100, dt=0.001, sample_period=0.01)
    first.run(100)
    second = PacketModel(N=5, C=250, Tp=0.1, buffer=100, dt=0.001, sample_period=0.01)
    with pytest.raises(RuntimeError, match="one simulation per process"):
        first.run(10)
    second.run(10)
    second.close()
    with pytest.raises(RuntimeError, match="has ended"):
        second.p = 0.1


# -- run-time changes of N, C, Tp ------------------------------------------------------------------
def test_network_changes_at_run_time(ns3):
    sim = PlantSimulator({**SEED_PLANT, "p_init": 0.05, "scenario": "steps",
                          "step_N_times": [20.0, 35.0], "step_N_values": [60.0, 30.0],
                          "step_C_times": [25.0], "step_C_values": [400.0],
                          "step_Tp_times": [30.0], "step_Tp_values": [0.1]})
    out = sim.run(4500)
    t = out["t"]

    def at(t0, t1):
        return (t >= t0) & (t < t1)
    assert np.all(out["N"][at(20.0, 35.0)] == 60) and np.all(out["N"][t >= 35.0] == 30)
    # new flows connect within a round trip or two (a SYN the router drops is sent again
    # after ns-3's 3 s connection timeout); stopped ones are gone at once
    assert np.all(out["flows_established"][at(21.0, 35.0)] >= 59)
    assert np.all(out["flows_established"][at(27.0, 35.0)] == 60)
    assert np.all(out["flows_established"][t >= 35.0] == 30)
    assert np.all(out["C"][t >= 25.0] == 400.0)
    busy = at(26.0, 30.0) & (out["q"] > 0)
    assert abs(out["throughput"][busy].mean() - 400.0) < 10.0
    # the propagation delay fell by 0.2 s: TCP's RTT samples follow
    for t0, t1, Tp, C in ((26.0, 30.0, 0.3, 400.0), (31.0, 35.0, 0.1, 400.0)):
        w = at(t0, t1)
        assert abs(out["R"][w].mean() - (Tp + 1 / C + out["sojourn"][w].mean())) < 0.03, (t0, Tp)


def test_paper_robustness_scenario_runs(ns3):
    sim = PlantSimulator({**SEED_PLANT, "scenario": "paper_robustness", "p_init": 0.05})
    out = sim.run(1000, controller=_law)
    assert len(np.unique(out["N"])) > 5 and len(np.unique(out["Tp"])) > 5
    assert np.all(np.isfinite(out["q"])) and out["departures"][-1] > 1000


# -- refused values and a missing install -----------------------------------------------------
@pytest.mark.parametrize("values, text", [
    ({"q_init": 5.0}, "q_init = 5.0 packets: the packet model starts with an empty queue"),
    ({"Tp_spread": 0.1}, "Tp_spread = 0.1 s: the packet model sends every flow over one path"),
    ({"buffer": 1.0}, "buffer = 1.0 packets: the packet model needs at least 2"),
    ({"packet_size": 50}, "packet_size = 50"),
    ({"packet_tcp": "reno"}, "packet_tcp"),
    ({"packet_drop_above": 1.5}, "packet_drop_above = 1.5"),
])
def test_refused_values_name_the_value(values, text):
    """Refused before ns-3 is loaded (so also where it is not installed)."""
    with pytest.raises(ParameterError, match=text.replace("(", r"\(").replace(")", r"\)")):
        PlantSimulator({**SEED_PLANT, **values})


def test_missing_install_names_the_command(monkeypatch):
    monkeypatch.setattr(packet_ns3, "installed_version", lambda: None)
    with pytest.raises(packet_ns3.Ns3NotInstalled) as err:
        packet_ns3.ensure()
    text = str(err.value)
    assert "make ns3" in text and "-m aqm_plant.packet_ns3 install" in text
    assert "is not installed" in text
    monkeypatch.setattr(packet_ns3, "installed_version", lambda: "3.40")
    with pytest.raises(packet_ns3.Ns3NotInstalled, match="is version 3.40, not 3.44"):
        packet_ns3.ensure()


def test_a_failed_install_says_what_pip_said(monkeypatch, tmp_path):
    missing = tmp_path / "no-such-ns3.whl"
    monkeypatch.setattr(packet_ns3, "REQUIREMENTS", (str(missing),))
    lines = []
    with pytest.raises(packet_ns3.Ns3NotInstalled) as err:
        packet_ns3.install(log=lines.append)
    assert "pip exit status" in str(err.value) and "no-such-ns3.whl" in str(err.value)
    assert "make ns3" in str(err.value)
    assert lines and lines[0].startswith("installing ns-3 3.44")


def test_cubic_is_selectable(ns3):
    """Cubic backs off to 0.7 of its window where NewReno halves: at the same p its mean window
    (and so the queue) is larger."""
    means = {}
    for tcp in ("newreno", "cubic"):
        sim = PlantSimulator({**SEED_PLANT, "p_init": 0.05, "packet_tcp": tcp, "duration": 30.0})
        out = sim.run(3000)
        after = out["t"] >= 10.0
        means[tcp] = (out["W"][after].mean(), out["q"][after].mean())
    assert means["cubic"][0] > 1.2 * means["newreno"][0]
    assert means["cubic"][1] > means["newreno"][1]


# -- what the link served, and the sojourn time of what leaves (issue 18) ------------------------
def test_utilisation_is_the_busy_share_with_churned_flows(ns3):
    """Flows that join and leave every 0.5 s put SYNs, their ACKs and RSTs on the bottleneck:
    short frames.  Counted as packets they made the 'utilisation' exceed 1 (frames/s over C);
    it is the share of each sample period the link was busy transmitting, which is at most 1,
    and its mean is the bytes the link sent over what it could have sent."""
    times = [float(t) for t in np.arange(2.0, 10.0, 0.5)]
    sim = PlantSimulator({**SEED_PLANT, "seed": 2, "p_init": 0.02, "scenario": "steps",
                          "step_N_times": times, "step_N_values": [10.0 if i % 2 else 60.0 for i in range(len(times))]})
    out = sim.run(1000)
    last = sim.sample()                                     # the period [9.99, 10] s too
    frames, full, sent = sim.model.frames()
    assert full < 0.9 * frames                              # many short frames
    frame_rate = np.diff(out["departures"]) / 0.01 / 250.0
    assert frame_rate[200:].mean() > 1.05                   # what frames per second over C said
    assert out["utilisation"].max() <= 1.0 and out["utilisation"].min() >= 0.0
    # the bytes on the wire over what the link could carry, independently of the busy time
    # (frames() counts a frame when it starts: the one on the wire at 10 s is in it whole)
    seconds = sent * 8.0 / (250.0 * 8 * 1500)
    busy = (out["utilisation"][1:].sum() + last["utilisation"]) * 0.01
    assert busy == pytest.approx(seconds, abs=1.0 / 250.0) and busy <= seconds
    # throughput: the same bytes, in full packets per second (a SYN counts for its size)
    assert last["served"] == pytest.approx((out["throughput"][1:].sum() + last["throughput"]) * 0.01,
                                           rel=1e-9)
    assert last["served"] == pytest.approx(sent / 1500.0, abs=1.0)


def test_head_sojourn_is_what_ns3s_pie_measures(ns3):
    """With ns-3's own PieQueueDisc on the bottleneck, the delay it computes with (the
    sojourn time of the packet it dequeued last, 0 when that emptied it) and the plant's
    head_sojourn (arrival to transmission start of the packet that left last): the plant's
    includes the one frame time the packet then waits in the device queue, 1/C."""
    from aqm_bringup.native import native_disc
    from aqm_common.params import resolve
    from aqm_pid_controller.params import SPECS
    from aqm_plant.params import PLANT_PARAMS

    plant = resolve(PLANT_PARAMS, {**SEED_PLANT, "seed": 1, "packet_drop_above": 0.1})
    ctl = resolve(SPECS, {"law": "pie", "C": 250.0, "pie.target": 0.4})
    sim = PlantSimulator(plant, native=native_disc(ctl, plant))
    ours, theirs, q = [], [], []
    for _ in range(2000):
        s = sim.sample()
        ours.append(s["head_sojourn"])
        theirs.append(sim.model.native_queue_delay())
        q.append(s["q"])
        sim.advance()
    ours, theirs, q = (np.array(x[500:]) for x in (ours, theirs, q))
    busy = q > 2
    assert busy.mean() > 0.8 and ours[busy].mean() > 0.1        # a queue of a few hundred ms
    diff = ours[busy] - theirs[busy]
    assert np.median(diff) == pytest.approx(1 / 250.0, abs=1e-6)
    assert np.mean(np.abs(diff - 1 / 250.0) < 5e-4) > 0.6


def test_the_estimators_keys(ns3):
    """Issue 17's observation keys on ns-3: the busy time is the link's (its growth per period
    the utilisation), the RTT samples' mean the senders' R, flows_seen the flows open at the
    router (all 40 once they have started; the 10 reset at 6 s close with their RST: 30 once the
    RSTs have reached the router; their stragglers, in flight at the RST, do not open them again)."""
    values = {**SEED_PLANT, "seed": 2, "scenario": "steps", "step_N_times": [6.0],
              "step_N_values": [30.0]}
    out = PlantSimulator(values).run(1000, controller=lambda s: 0.08 if s["q"] < 100.0 else 0.15)
    assert np.allclose(deltas(out, "busy_time") / 0.01, out["utilisation"][1:], rtol=1e-9, atol=1e-12)
    samples = deltas(out, "rtt_samples")
    rtt = np.divide(deltas(out, "rtt_sum"), samples, out=np.full(samples.size, np.nan), where=samples > 0)
    ok = samples > 0
    assert np.allclose(rtt[ok], out["R"][1:][ok], rtol=1e-9)
    t, seen = out["t"], out["flows_seen"]
    # (one flow's first SYN was dropped: silent for ns-3's 3 s SYN timeout, longer than the window,
    # it is open again from its second SYN on)
    assert np.all(seen[(t > 3.5) & (t <= 6.0)] >= 39.0) and seen[np.flatnonzero(t >= 6.0)[0]] == 40.0
    assert np.all(seen[t >= 6.1] == 30.0)
    assert np.all(np.diff(out["arrivals"]) >= 0) and "q_mean" in out and "marks" in out
