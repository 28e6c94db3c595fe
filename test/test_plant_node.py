"""The aqm_plant executable as a process: topics, stamps, lockstep, parameters, shutdown."""

import math
import os
import signal
import threading
import time

import pytest

from rosutil import Probe, start_node, wait_until

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from aqm_common.interfaces import diagnostic_values  # noqa: E402
from aqm_common.ros import time_ns  # noqa: E402
from aqm_plant.simulator import PlantSimulator  # noqa: E402

TELEMETRY = "/aqm_plant/telemetry"
START = 30.0     # generous: a loaded 2-core machine starts rclpy slowly


def law(q: float) -> float:
    """The scripted controller: a clipped proportional law around q = 100."""
    return min(1.0, max(0.0, 0.1 + 0.002 * (q - 100.0)))


class Answerer:
    """Answers every queue sample with ``answer(k, q)`` stamped like the sample."""

    def __init__(self, probe: Probe, answer) -> None:
        self.pub = probe.publisher("mark_probability", PointStamped)
        self.answer = answer
        self.k = 0
        self.lock = threading.Lock()
        self.received = []
        from aqm_common.ros import loop_qos
        probe.node.create_subscription(PointStamped, "queue_length", self._cb, loop_qos())

    def _cb(self, msg):
        with self.lock:
            k = self.k
            self.k += 1
            self.received.append((time_ns(msg.header.stamp), msg.point.x))
        p = self.answer(k, msg.point.x)
        if p is None:
            return
        out = PointStamped()
        out.header.stamp = msg.header.stamp
        out.point.x = float(p)
        self.pub.publish(out)


def last_telemetry(probe):
    msgs = probe.snapshot(TELEMETRY)
    return diagnostic_values(msgs[-1]) if msgs else {}


@pytest.mark.parametrize("rtf", [1.0, 10.0])
def test_real_time_publishes_every_sample_with_exact_stamps(ros_env, tmp_path, rtf):
    with Probe(ros_env) as probe:
        probe.subscribe("queue_length", PointStamped)
        probe.subscribe("/clock", Clock)
        probe.subscribe(TELEMETRY, DiagnosticArray)
        # started paused: released once this probe sees the plant's publishers, so the
        # probe receives every sample from t = 0 on
        node = start_node("aqm_plant", ros_env, tmp_path,
                          params={"duration": 3.0, "real_time_factor": rtf, "p_init": 0.1,
                                  "paused": True, "wait_for_controller": 0.0})
        topics = ("/queue_length", "/clock", TELEMETRY)
        assert wait_until(lambda: all(probe.node.count_publishers(t) for t in topics), START)
        time.sleep(0.2)
        assert probe.set_parameters("/aqm_plant", {"paused": False})[0].successful
        assert node.wait(START + 10.0) == 0, node.output()
        assert "finished at t = 3 s" in node.output()
        msgs = probe.snapshot("queue_length")
        stamps = [time_ns(m.header.stamp) for m in msgs]
        # samples are t = 0 .. duration - sample_period: duration / sample_period of them
        assert stamps == [k * 10_000_000 for k in range(300)], node.output()
        # real time: the samples took (at least) their simulated span / rtf of wall time
        with probe.lock:
            wall = [w for w, _ in probe.messages["queue_length"]]
        span_sim = (stamps[-1] - stamps[0]) * 1e-9
        assert wall[-1] - wall[0] > 0.8 * span_sim / rtf
        clocks = [time_ns(m.clock) for m in probe.snapshot("/clock")]
        assert clocks == stamps
        tel = last_telemetry(probe)
        for key in ("t", "q", "W", "R", "p", "p_applied", "throughput", "utilisation",
                    "arrival_rate", "drops", "N", "C", "Tp", "invalid_p", "lockstep_misses",
                    "head_sojourn", "served"):
            assert key in tel, key
        assert tel["t"] == 2.99 and tel["p"] == 0.1 and tel["q"] == msgs[-1].point.x
        # the queue sample carries the sojourn time and the served packets too (PIE's estimators)
        assert tel["head_sojourn"] == msgs[-1].point.y > 0.0 and tel["served"] == msgs[-1].point.z > 0.0


def test_real_time_waits_for_the_controller_and_every_sample_is_answered(ros_env, tmp_path):
    # issue 9.9: in real time the plant published from the start, before the controller was
    # matched, and the first samples were never answered.  Now it waits for the controller
    # (as lockstep does) before sample 0.  The answerer is this test's probe, started
    # first; the plant is released at once (not paused).
    n, period = 30, 0.05
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        ans = Answerer(probe, lambda k, q: 0.001 * (k + 1))      # a distinct answer per sample
        node = start_node("aqm_plant", ros_env, tmp_path,
                          params={"real_time_factor": 1.0, "duration": n * period,
                                  "sample_period": period, "wait_for_controller": START})
        assert node.wait(START + 30.0) == 0, node.output()
        out = node.output()
        assert "waiting up to" in out and "controller found" in out, out
        # every published sample reached the controller, from sample 0 on
        got = list(ans.received)
        assert [t for t, _ in got] == [k * 50_000_000 for k in range(n)], out
        assert f"{n} samples" in out
        assert wait_until(lambda: len(probe.snapshot(TELEMETRY)) == n, 10.0)
        by_k = {round(diagnostic_values(m)["t"] / period): diagnostic_values(m)["p"]
                for m in probe.snapshot(TELEMETRY)}
    # and the answers reached the plant: the answer to sample 0 (what the issue lost) is in
    # force at sample 1; later ones each had a 50 ms sample interval to arrive, which a loaded
    # machine does not always give, so they are checked for order, not for time: the p in
    # force only ever moves to a newer answer, and most answers arrive within their interval
    assert by_k[0] == 0.0 and by_k[1] == 0.001
    answers = {round(0.001 * (k + 1), 12): k for k in range(n)}
    held = [answers[round(by_k[k], 12)] for k in range(1, n)]
    assert held == sorted(held) and all(h < k for h, k in zip(held, range(1, n))), by_k
    in_time = sum(h == k - 1 for h, k in zip(held, range(1, n)))
    assert in_time >= 0.5 * (n - 1), by_k


def test_lockstep_every_sample_answered_and_reproducible(ros_env, tmp_path):
    params = {"real_time_factor": 0.0, "duration": 2.0, "lockstep_timeout": 5.0,
              "wait_for_controller": START, "q_init": 50.0}
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        ans = Answerer(probe, lambda k, q: law(q))
        node = start_node("aqm_plant", ros_env, tmp_path, params=params)
        assert node.wait(START + 60.0) == 0, node.output()
        out = node.output()
        assert "waiting up to" in out and "controller found" in out
        got = list(ans.received)
        assert [t for t, _ in got] == [k * 10_000_000 for k in range(200)]
        assert wait_until(lambda: last_telemetry(probe).get("t") == 1.99, 10.0)
        tel = last_telemetry(probe)
        assert tel["lockstep_misses"] == 0.0 and tel["late_answers"] == 0.0
        assert "lockstep misses = 0" in out
    # the same loop in-process gives the same trajectory (bit-identical)
    sim = PlantSimulator({k: v for k, v in params.items()})
    for k in range(200):
        q = sim.sample()["q"]
        assert abs(q - got[k][1]) <= 1e-9, k
        sim.set_mark_probability(law(q))
        sim.advance()


def slow_law(k, q):
    """``law``, answering after 2 ms: the run lasts long enough to pause it by hand."""
    time.sleep(0.002)
    return law(q)


def test_lockstep_pause_holds_simulated_time(ros_env, tmp_path):
    n = 1000
    params = {"real_time_factor": 0.0, "duration": n * 0.01, "lockstep_timeout": 5.0,
              "wait_for_controller": START}
    with Probe(ros_env) as probe:
        ans = Answerer(probe, slow_law)
        node = start_node("aqm_plant", ros_env, tmp_path, params={**params, "paused": True})
        # paused at start-up: the controller is found, but sample 0 waits
        assert wait_until(lambda: "sample 0 waits" in node.output(), START), node.output()
        time.sleep(0.5)
        assert ans.received == []
        # released with pause_at: it pauses by itself before publishing the sample at 0.5 s
        assert probe.set_parameters("/aqm_plant", {"paused": False, "pause_at": 0.5},
                                    atomically=True)[0].successful
        assert wait_until(lambda: probe.get_parameters("/aqm_plant", ["paused"])["paused"], START)
        time.sleep(0.3)
        assert [t for t, _ in ans.received][-1] == 490_000_000
        assert probe.get_parameters("/aqm_plant", ["pause_at"])["pause_at"] == 0.0
        # paused by hand mid-run: simulated time stands still
        assert probe.set_parameters("/aqm_plant", {"paused": False})[0].successful
        assert wait_until(lambda: len(ans.received) >= 70, START)
        assert probe.set_parameters("/aqm_plant", {"paused": True})[0].successful
        time.sleep(0.3)
        held = len(ans.received)
        time.sleep(0.5)
        assert len(ans.received) == held < n
        assert probe.set_parameters("/aqm_plant", {"paused": False})[0].successful
        assert node.wait(START) == 0, node.output()
    got = list(ans.received)
    assert [t for t, _ in got] == [k * 10_000_000 for k in range(n)]
    # pausing changes nothing in the trajectory
    sim = PlantSimulator(params)
    for k in range(n):
        q = sim.sample()["q"]
        assert q == got[k][1], k
        sim.set_mark_probability(law(q))
        sim.advance()


def test_lockstep_missing_answers_counted_and_plant_goes_on(ros_env, tmp_path):
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        # answers only the even samples; odd ones time out; sample 4 gets a wrong stamp
        pub = None

        def answer(k, q):
            if k == 4:
                out = PointStamped()
                out.header.stamp.sec = 999
                out.point.x = 0.3
                pub.publish(out)
                return None
            return 0.2 if k % 2 == 0 else None

        ans = Answerer(probe, answer)
        pub = ans.pub
        node = start_node("aqm_plant", ros_env, tmp_path,
                          params={"real_time_factor": 0.0, "duration": 0.1, "lockstep_timeout": 0.2,
                                  "wait_for_controller": START})
        assert node.wait(START + 30.0) == 0, node.output()
        assert [t for t, _ in ans.received] == [k * 10_000_000 for k in range(10)]
        assert wait_until(lambda: last_telemetry(probe).get("t") == 0.09, 10.0)
        tel = last_telemetry(probe)
        # samples 1, 3, 4 (wrong stamp), 5, 7 were not answered before the last sample's
        # telemetry; the last sample (9) is not answered either: the summary counts 6
        assert tel["lockstep_misses"] == 5.0
        assert "lockstep misses = 6" in node.output()
        assert tel["late_answers"] == 1.0
        assert tel["p"] == 0.2


def test_lockstep_without_controller_goes_on(ros_env, tmp_path):
    node = start_node("aqm_plant", ros_env, tmp_path,
                      params={"real_time_factor": 0.0, "duration": 0.05, "lockstep_timeout": 0.05,
                              "wait_for_controller": 0.5})
    assert node.wait(START + 10.0) == 0, node.output()
    out = node.output()
    assert "no controller after" in out and "lockstep misses = 5" in out


def test_bad_p_clamped_ignored_counted_and_warned(ros_env, tmp_path):
    bad = {1: 1.5, 2: -0.5, 3: math.nan, 4: math.inf}
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        Answerer(probe, lambda k, q: bad.get(k, 0.05))
        node = start_node("aqm_plant", ros_env, tmp_path,
                          params={"real_time_factor": 0.0, "duration": 0.1, "lockstep_timeout": 5.0,
                                  "wait_for_controller": START})
        assert node.wait(START + 30.0) == 0, node.output()
        assert wait_until(lambda: last_telemetry(probe).get("t") == 0.09, 10.0)
        by_t = {round(diagnostic_values(m)["t"], 6): diagnostic_values(m)
                for m in probe.snapshot(TELEMETRY)}
    # the answer to sample k is in force at sample k + 1
    assert by_t[0.02]["p"] == 1.0 and by_t[0.03]["p"] == 0.0
    assert by_t[0.04]["p"] == 0.0 and by_t[0.05]["p"] == 0.0     # nan, inf ignored
    tel = by_t[0.09]
    assert (tel["p_clamped"], tel["p_ignored"], tel["invalid_p"]) == (2.0, 2.0, 4.0)
    assert tel["lockstep_misses"] == 0.0
    out = node.output()
    assert "mark_probability 1.5 clamped to [0, 1]" in out
    assert out.count("since the last warning") == 1                # rate-limited


def test_runtime_parameters(ros_env, tmp_path):
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        node = start_node("aqm_plant", ros_env, tmp_path, params={"real_time_factor": 1.0, "wait_for_controller": 0.0})
        try:
            assert probe.wait_for(TELEMETRY, 5, START), node.output()
            res = probe.set_parameters("/aqm_plant", {"N": 80})
            assert res[0].successful, res[0].reason
            assert wait_until(lambda: last_telemetry(probe).get("N") == 80.0, 10.0)
            t_set = last_telemetry(probe)["t"]
            res = probe.set_parameters("/aqm_plant", {"C": -5.0})
            assert not res[0].successful and "C = -5.0 is out of range" in res[0].reason
            res = probe.set_parameters("/aqm_plant", {"Tp": math.nan})
            assert not res[0].successful and "Tp = nan" in res[0].reason
            res = probe.set_parameters("/aqm_plant", {"model": "flows"})
            assert not res[0].successful
            # issue 9.2: a tiny C (or a huge Tp) would need a huge delay history: refused
            # with the allowed range, and the plant goes on as it was
            res = probe.set_parameters("/aqm_plant", {"C": 1e-9})
            assert not res[0].successful
            assert "C = 1e-09 is out of range: must be >= 1e-06" in res[0].reason, res[0].reason
            res = probe.set_parameters("/aqm_plant", {"C": 0.01})
            assert not res[0].successful
            assert ("C = 0.01 packets/s is out of range: must be >= 1.0004 packets/s"
                    in res[0].reason), res[0].reason
            res = probe.set_parameters("/aqm_plant", {"Tp": 1e9})
            assert not res[0].successful and "must be <= 996 s" in res[0].reason
            res = probe.set_parameters("/aqm_plant", {"N": 60.0, "C": 0.01}, atomically=True)
            assert not res[0].successful and "C = 0.01" in res[0].reason
            assert probe.get_parameters("/aqm_plant", ["N", "C", "Tp", "model"]) == {
                "N": 80.0, "C": 250.0, "Tp": 0.3, "model": "fluid"}
            assert wait_until(lambda: last_telemetry(probe).get("t", 0) > t_set + 0.2, 10.0)
            tel = last_telemetry(probe)
            assert (tel["N"], tel["C"], tel["Tp"]) == (80.0, 250.0, 0.3)
        finally:
            status = node.stop(signal.SIGINT)
        log = node.log_path.read_text()      # (stop() closed the log file)
        assert status == 0, log
        assert "N = 80 from t =" in log


@pytest.mark.parametrize("params, text", [
    ({"N": 0.0}, "N = 0.0 is out of range: must be in (0, 1e+09]"),
    ({"Tp": -1.0}, "Tp = -1.0 is out of range"),
    ({"model": "packets"}, "model = 'packets' is not allowed"),
    ({"scenario": "chaos"}, "scenario = 'chaos' is not allowed"),
    ({"sample_period": 0.0105}, "sample_period = 0.0105 s is not a whole number of dt"),
    # issue 9.2: these sized the delay histories without a bound (MemoryError)
    ({"C": 0.01}, "C = 0.01 packets/s and Tp = 0.3 s give a longest round trip of 100000 s"),
    ({"buffer": 1e8}, "allowed, with the other values as they are: C >= 100040 packets/s, or "
                      "buffer <= 249920 packets"),
    ({"model": "flows", "N": 2e6}, "N = 2000000.0 flows is out of range for the per-flow model"),
])
def test_invalid_startup_parameter_exit_2(ros_env, tmp_path, params, text):
    node = start_node("aqm_plant", ros_env, tmp_path, params=params)
    assert node.wait(START) == 2
    assert text in node.output()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_on_signal(ros_env, tmp_path, sig):
    with Probe(ros_env) as probe:
        probe.subscribe("queue_length", PointStamped)
        node = start_node("aqm_plant", ros_env, tmp_path, params={"real_time_factor": 1.0, "wait_for_controller": 0.0})
        assert probe.wait_for("queue_length", 3, START), node.output()
        status = node.stop(sig)
    log = node.log_path.read_text()
    assert status == 0, log
    assert "Traceback" not in log


def test_real_time_plant_resynchronises_after_a_stall(ros_env, tmp_path):
    """Issue 18, defect 4: SIGSTOP / SIGCONT of a real-time plant. Before the fix it caught up
    the lost time at 1.2-1.8x wall speed (100 samples per tick); now it resynchronises to the
    wall clock at once, counts the wall time it did not catch up and logs it once."""
    stop = 3.0
    with Probe(ros_env) as probe:
        probe.subscribe(TELEMETRY, DiagnosticArray)
        node = start_node("aqm_plant", ros_env, tmp_path,
                          params={"real_time_factor": 1.0, "wait_for_controller": 0.0, "p_init": 0.1})
        assert wait_until(lambda: len(probe.snapshot(TELEMETRY)) >= 50, START), node.output()
        os.kill(node.pid, signal.SIGSTOP)
        time.sleep(stop)
        os.kill(node.pid, signal.SIGCONT)
        resumed = time.monotonic()
        n0 = len(probe.snapshot(TELEMETRY))
        assert wait_until(lambda: len(probe.snapshot(TELEMETRY)) > n0, 10.0), node.output()
        t_resumed = diagnostic_values(probe.snapshot(TELEMETRY)[n0])["t"]
        time.sleep(1.5)
        msgs = [diagnostic_values(m) for m in probe.snapshot(TELEMETRY)]
        window = time.monotonic() - resumed
        assert node.stop() == 0
    last = msgs[-1]
    # no catch-up: simulated time advanced no faster than the wall clock after the resume
    # (catching up the 3 s would have put it ~3 s ahead of the wall time within a second)
    assert last["t"] - t_resumed <= window + 0.2, (last["t"], t_resumed, window)
    assert last["stalls"] == 1.0
    # the wall time not caught up: about the stop (the plant was a few ms behind already)
    assert stop - 0.5 < last["skipped_time"] < stop + 1.0, last
    # stamps continuous: one sample period apart throughout
    ts = [m["t"] for m in msgs]
    assert all(abs(b - a - 0.01) < 1e-9 for a, b in zip(ts, ts[1:]))
    out = node.output()
    assert out.count("stalled:") == 1 and "resynchronised to the wall clock" in out, out
