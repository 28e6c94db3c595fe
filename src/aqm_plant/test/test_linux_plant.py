"""The Linux plant on this machine: kernel TCP through the TUN data plane, in real time.

Needs root, /dev/net/tun and a C compiler (skipped with the reason otherwise; CI runs as
root and runs them).  One short run (16 s of wall time) carries the checks of the data
plane; the node is killed with SIGKILL and nothing of it may be left.  The lock at p = 1
(issue 20) takes two 40 s runs and runs with ``AQM_LINUX_SLOW=1`` only (CI's budget).
"""

import math
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from aqm_plant.linux import SKIP_REASON, missing

WHY = missing()
pytestmark = pytest.mark.skipif(WHY is not None, reason=SKIP_REASON.format(WHY))

C1, C2, TP1, TP2 = 250.0, 400.0, 0.1, 0.2
PLANT = {"model": "linux", "real_time_factor": 1.0, "N": 20.0, "C": C1, "Tp": TP1, "buffer": 200.0,
         "seed": 3, "duration": 16.0, "scenario": "steps",
         "step_C_times": [8.0], "step_C_values": [C2], "step_Tp_times": [10.0], "step_Tp_values": [TP2],
         "step_N_times": [12.0], "step_N_values": [10.0]}


def p_of(t: float) -> float:
    """The probability the test holds: none for 4 s, then 0.05."""
    return 0.0 if t < 4.0 else 0.05


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def _netns(pid: int) -> str | None:
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:
        return None


def _holders(namespaces: set[str]) -> list[int]:
    """Every live process in one of ``namespaces``."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and _netns(int(entry)) in namespaces and _alive(int(entry)):
            out.append(int(entry))
    return out


@pytest.fixture(scope="module")
def run():
    from aqm_plant.simulator import PlantSimulator

    sim = PlantSimulator(PLANT)
    pids = sim.model.pids()
    spaces = {_netns(p) for p in pids.values()}
    rows = []
    while not sim.finished:
        s = sim.sample()
        rows.append(s)
        sim.set_mark_probability(p_of(s["t"]))
        sim.advance()
    table = sim.model.flow_table()
    sim.model.close()
    cols = {k: np.array([r[k] for r in rows], dtype=float) for k in rows[0]}
    return cols, table, pids, spaces


def _phase(cols, t0, t1):
    t = cols["t"]
    return (t >= t0) & (t < t1)


def test_every_sample_of_the_run_on_its_stamp(run):
    cols, *_ = run
    n = int(round(PLANT["duration"] / 0.01))
    assert len(cols["t"]) == n
    assert np.array_equal(cols["t"], np.round(np.arange(n) * 0.01, 9))
    assert cols["samples_lost"][-1] == 0
    for key in ("tick_lateness", "read_lateness", "service_lateness", "service_lateness_max", "sojourn",
                "utilisation", "W", "R", "q_mean", "head_sojourn", "served"):
        assert np.all(np.isfinite(cols[key])) and np.all(cols[key] >= 0), key


def test_the_link_serves_at_C_while_backlogged(run):
    """Packets served plus the slots a stall lost, per backlogged second: C before and after the
    change; the link busy all of a backlogged period but for the stalls."""
    cols, *_ = run
    q, t = cols["q"], cols["t"]
    for (t0, t1), C in (((4.0, 8.0), C1), ((9.0, 16.0), C2)):
        # more than a sample period's service queued at its start: backlogged throughout
        # (q > 0 at both ends is not: with q = 1 the link idles inside the period)
        busy = (q[:-1] > C * 0.01) & _phase(cols, t0, t1)[:-1]
        assert busy.sum() > 200, "the queue was not backlogged long enough to measure"
        # in full packets (bytes over the MTU): departures count packets of any size, and a
        # window with the closing flows' short packets held 16 departures at C = 400 /s
        served = np.diff(cols["served"])[busy].sum() + np.diff(cols["lost_slots"])[busy].sum()
        assert served / (busy.sum() * 0.01) == pytest.approx(C, rel=0.02)
        # utilisation is the share of time the link served; a stall of the host is not
        # service, and lost_slots counts it
        lost_share = np.diff(cols["lost_slots"])[busy] / (C * 0.01)
        assert np.mean(cols["utilisation"][1:][busy] + lost_share) == pytest.approx(1.0, abs=0.02)


def test_what_pie_reads_head_sojourn_and_served(run):
    """The keys every model publishes for PIE's estimators (queue_length point.y, point.z):
    served counts full packets of the MTU (here every data packet is one), and the queue
    delay of a backlogged FIFO served at C is about q/C."""
    cols, *_ = run
    assert np.all(np.diff(cols["served"]) >= 0)
    assert cols["served"][-1] == pytest.approx(cols["departures"][-1], rel=0.02)
    q, t = cols["q"], cols["t"]
    steady = (q > 20) & _phase(cols, 9.0, 16.0)
    assert steady.sum() > 100
    ratio = cols["head_sojourn"][steady] / (q[steady] / C2)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.15)
    assert np.all(cols["head_sojourn"][q == 0] == 0)


def test_marks_only_with_p_and_only_on_ect_packets(run):
    cols, *_ = run
    before = _phase(cols, 0.0, 4.0)
    assert cols["marks"][before][-1] == 0 and cols["early_drops"][before][-1] == 0
    k0, k1 = np.flatnonzero(cols["t"] >= 4.5)[0], np.flatnonzero(cols["t"] >= 8.0)[0]
    arrivals = cols["arrivals"][k1] - cols["arrivals"][k0]
    signals = (cols["marks"][k1] - cols["marks"][k0]) + (cols["early_drops"][k1] - cols["early_drops"][k0])
    sigma = math.sqrt(0.05 * 0.95 / arrivals)
    assert abs(signals / arrivals - 0.05) < 4 * sigma
    assert cols["marks"][-1] <= cols["ect_arrivals"][-1]
    assert cols["flows_ecn"][int(11.0 / 0.01)] == 20 and cols["receivers_ecn"][int(11.0 / 0.01)] == 20


def test_the_network_follows_N_C_Tp(run):
    cols, table, *_ = run
    at = lambda t: int(round(t / 0.01))  # noqa: E731
    assert cols["C"][at(7.9)] == C1 and cols["C"][at(8.0)] == C2
    assert cols["Tp"][at(9.9)] == TP1 and cols["Tp"][at(10.0)] == TP2
    assert cols["flows_established"][at(11.9)] == 20 and cols["flows_established"][at(13.0)] == 10
    assert cols["N"][at(13.0)] == 10 and len(table) == 10
    # the flows' RTT: the delay line plus the queue (sojourn) plus the service time
    for t0, t1, Tp in ((5.0, 8.0, TP1), (11.0, 12.0, TP2)):
        ph = _phase(cols, t0, t1)
        expected = Tp + np.mean(cols["sojourn"][ph]) + 1.0 / np.mean(cols["C"][ph])
        assert np.mean(cols["R"][ph]) == pytest.approx(expected, rel=0.25)


def test_the_estimators_keys(run):
    """Issue 17's observation keys: the busy time is the data plane's (its growth per period
    the utilisation), flows_seen the established connections, the RTT samples one per packet
    sent, each the senders' mean smoothed RTT (cumulative counters)."""
    cols, *_ = run
    span = np.diff(cols["t"])
    assert np.allclose(np.diff(cols["busy_time"]), cols["utilisation"][1:] * span, rtol=1e-6, atol=1e-9)
    assert np.array_equal(cols["flows_seen"], cols["flows_established"])
    for key in ("rtt_samples", "rtt_sum", "busy_time", "arrivals"):
        assert np.all(np.diff(cols[key]) >= 0), key
    ph = _phase(cols, 5.0, 8.0)
    k = np.flatnonzero(ph)
    rtt = (cols["rtt_sum"][k[-1]] - cols["rtt_sum"][k[0]]) / (cols["rtt_samples"][k[-1]] - cols["rtt_samples"][k[0]])
    assert rtt == pytest.approx(np.mean(cols["R"][ph]), rel=0.1)


def test_nothing_is_left_after_close(run):
    *_, pids, spaces = run
    assert not [p for p in pids.values() if _alive(p)]
    assert not _holders(spaces)


@pytest.mark.ros
def test_a_node_killed_with_sigkill_leaves_no_namespace_and_no_process(tmp_path, ros_env):
    from rosutil import start_node, wait_until

    node = start_node("aqm_plant", ros_env, tmp_path, params={
        "model": "linux", "real_time_factor": 1.0, "wait_for_controller": 0.0, "N": 4.0})
    try:
        children = lambda: [int(p) for p in Path(f"/proc/{node.pid}/task/{node.pid}/children")  # noqa: E731
                            .read_text().split()]
        assert wait_until(lambda: len(children()) >= 3, timeout=60.0), node.output()[-2000:]
        time.sleep(1.0)                       # running: flows started, samples published
        kids = children()
        spaces = {_netns(p) for p in kids} - {None}
        assert len(spaces) == 3 and _netns(node.pid) not in spaces
        os.kill(node.pid, signal.SIGKILL)
        assert wait_until(lambda: not [p for p in kids if _alive(p)], timeout=10.0)
        assert wait_until(lambda: not _holders(spaces), timeout=10.0)
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        assert "rs0" not in links and "snd0" not in links and "aqmtun" not in links
    finally:
        node.stop(signal.SIGKILL, timeout=5.0)


@pytest.mark.ros
def test_the_node_refuses_lockstep_with_one_line(tmp_path, ros_env):
    from rosutil import start_node

    node = start_node("aqm_plant", ros_env, tmp_path, params={"model": "linux", "real_time_factor": 0.0})
    assert node.wait(timeout=60) == 2
    text = node.output()
    assert "real_time_factor = 0.0" in text and "must be 1" in text


# ---------------------------------------------------------------------------- the lock at p = 1
SLOW = os.environ.get("AQM_LINUX_SLOW") == "1"
LOCK_CASE = {"model": "linux", "real_time_factor": 1.0, "N": 40.0, "C": 250.0, "Tp": 0.3, "buffer": 800.0,
             "W_init": 10.0, "packet_start_spread": 0.0, "seed": 11, "duration": 40.0}
#: the issue's PI: Kp = Ki = 0.002, q_ref = 100, p_ff = 0.1
LOCK_PI = {"law": "pid", "kp": 0.002, "ki": 0.002, "kd": 0.0, "p_ff": 0.1, "q_ref": 100.0,
           "sample_period": 0.01, "C": 250.0}


def _closed_loop(plant):
    from aqm_pid_controller.registry import make_law
    from aqm_plant.simulator import PlantSimulator

    sim, law = PlantSimulator(plant), make_law(LOCK_PI)
    rows = []
    while not sim.finished:
        s = sim.sample()
        p = law.update(s["t"], s["q"])
        rows.append((s["t"], s["q"], p))
        sim.set_mark_probability(p, law.marking)
        sim.advance()
    table = sim.model.flow_table()
    sim.model.close()
    return np.array(rows), table


@pytest.mark.slow
@pytest.mark.skipif(not SLOW, reason="two 40 s real-time runs: set AQM_LINUX_SLOW=1 (outside CI's budget)")
def test_the_lock_at_p_1_and_the_routers_overload_protection():
    """Every flow starting at once with 10 segments: the PI saturates at p = 1 in the start-up.

    Marking every packet (``linux_ecn_overload`` = 1), the loop stays locked at p = 1 with the
    queue held: flows that left CWR with far more in flight than their ssthresh re-enter it
    at once (every ACK echoes CE) with prior_cwnd = ssthresh, where PRR is packet
    conservation: cwnd stays at what is in flight (docs/plant.md).  With the router's overload
    protection (the default: above p = 0.9 it drops ECN-capable packets too) the same start
    recovers and the PI regulates the queue.
    """
    rows, table = _closed_loop({**LOCK_CASE, "linux_ecn_overload": 1.0})
    t, q, p = rows.T
    late = t >= 20.0
    assert np.all(p[late] >= 1.0) and np.median(q[late]) > 110.0
    stuck = [f for f in table if f["ca_state"] == 2 and f["snd_cwnd"] >= 10 * f["snd_ssthresh"]]
    assert stuck, table
    assert all(f["snd_cwnd"] - f["unacked"] <= 1 and f["total_retrans"] >= 1 for f in stuck)

    rows, table = _closed_loop(LOCK_CASE)
    t, q, p = rows.T
    late = t >= 20.0
    assert np.mean(p[late] >= 1.0) < 0.01 and abs(np.median(q[late]) - 100.0) < 20.0
    assert not [f for f in table if f["snd_cwnd"] >= 10 * max(f["snd_ssthresh"], 2)]
