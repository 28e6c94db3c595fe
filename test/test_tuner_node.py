"""The aqm_tuner node as a process, with the real controller: push, retune, refusals, re-push,
designs in the worker (parameter reads answered during a design, superseded designs, SIGINT)."""

import re
import time

import pytest

from rosutil import Probe, start_node, wait_until

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from aqm_common.interfaces import diagnostic_values  # noqa: E402
from aqm_common.ros import latched_qos  # noqa: E402
from aqm_tuner.design import design  # noqa: E402
from aqm_tuner.params import TUNER_PARAMS, controller_values, design_kwargs  # noqa: E402
from aqm_tuner.push import design_from_result  # noqa: E402

START = 30.0
PUSHED = ["kp", "ki", "kd", "p_ff", "q_ref", "derivative_filter_tc"]
DEFAULTS = {s.name: s.default for s in TUNER_PARAMS}
#: a valid design input that makes one design take seconds (the frequency grid grows with the delay)
SLOW = {"latency": 6.0}


class Designs:
    """What the tuner designs and pushes, in order: each design warm-starts from the previous
    accepted one (``design(previous=...)``), as the tuner does for both retune paths."""

    def __init__(self):
        self.previous = None

    def expected(self, **changes):
        """What the tuner should push next for its defaults with ``changes``."""
        values = {**DEFAULTS, **changes}
        self.previous = design(**design_kwargs(values), previous=self.previous).to_dict()
        return controller_values(self.previous, values)


class Results:
    """The tuner's latched result messages as the probe received them (with receive times)."""

    def __init__(self, probe):
        self.probe = probe
        probe.subscribe("/aqm_tuner/result", DiagnosticArray, qos=latched_qos())

    def all(self):
        with self.probe.lock:
            items = list(self.probe.messages["/aqm_tuner/result"])
        return [(t, diagnostic_values(m)) for t, m in items]

    def latest(self):
        got = self.all()
        return got[-1][1] if got else None

    def designed(self, generation):
        """Receive time and key/values of the first 'designed' message of ``generation``."""
        return next(((t, v) for t, v in self.all()
                     if v["generation"] == generation and v["state"] == "designed"), None)

    def generation(self):
        latest = self.latest()
        return int(latest["generation"]) if latest else 0


def reads_during_design(probe, results, generation, names=("N", "latency")):
    """Read the tuner's parameters until ``generation``'s design is published; return the reads
    that were answered before it (with the values read)."""
    answered = []
    while results.designed(generation) is None:
        values = probe.get_parameters("/aqm_tuner", list(names))
        answered.append((time.monotonic(), values))
        assert len(answered) < 10_000
    t_designed = results.designed(generation)[0]
    return [v for t, v in answered if t < t_designed]


def test_push_retune_refuse_and_repush(ros_env, tmp_path):
    with Probe(ros_env) as probe:
        tuner = start_node("aqm_tuner", ros_env, tmp_path, params={"wait_for_controller": 1.0})
        try:
            # alone: it designs, publishes (latched, not pushed) and says the controller is missing
            assert wait_until(lambda: "not found after" in tuner.output(), START), tuner.output()
            results = Results(probe)
            assert wait_until(lambda: results.designed(1), START)
            first = results.designed(1)[1]
            assert first["pushed"] == 0.0 and first["push_error"] == ""
            designs = Designs()
            want = designs.expected()
            d = design_from_result(first)
            assert d["gains"]["Kp"] == want["kp"] and d["operating_point"]["p0"] == want["p_ff"]
            assert d["stable"] is True and isinstance(d["r1_range"], list)

            # the controller appears: the design is pushed, all six values
            ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want, START)
            assert wait_until(lambda: results.latest()["pushed"] == 1.0, 10)

            # retune by parameter: answered at once (designing), then designed and pushed
            res = probe.set_parameters("/aqm_tuner", {"N": 40})    # an integer, as `ros2 param set` sends
            assert res[0].successful, res[0].reason
            n = probe.get_parameters("/aqm_tuner", ["N"])["N"]
            assert n == 40.0 and isinstance(n, float)               # it stays a double
            want40 = designs.expected(N=40.0)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want40, 10)
            gen = results.generation()
            assert gen == 2
            # a network near the current one: one certified descent from the current optimum,
            # the cold search's optimum to 9 digits
            warm = design_from_result(results.designed(gen)[1])
            cold = design(**design_kwargs({**DEFAULTS, "N": 40.0}))
            assert warm["search"]["warm_start"] is True and warm["stable"] is True
            assert cold.search.warm_start is False
            assert warm["gains"]["Kp"] == pytest.approx(cold.gains.Kp, rel=1e-9)
            assert warm["psi"] == pytest.approx(cold.psi, rel=1e-9)
            states = [v["state"] for _, v in results.all() if v["generation"] == gen]
            assert states[0] == "designing" and "designed" in states
            assert wait_until(lambda: results.latest()["pushed"] == 1.0, 10)

            # refused retunes: the reason comes back, nothing is designed, the controller keeps its gains
            for bad, text in (({"N": 0.0}, "N = 0.0 is out of range"), ({"C": -1.0}, "C = -1.0"),
                              ({"Tp": float("nan")}, "Tp = nan"),
                              ({"N": 2000.0, "C": 250.0, "Tp": 0.3}, "no TCP equilibrium"),
                              ({"N": 1e308}, "N = 1e+308")):
                res = probe.set_parameters("/aqm_tuner", bad, atomically=True)
                assert not res[0].successful and text in res[0].reason, (bad, res[0].reason)
            assert probe.get_parameters("/aqm_tuner", ["N", "C", "Tp"]) == {"N": 40.0, "C": 300.0, "Tp": 0.2}
            time.sleep(0.5)
            assert results.generation() == gen
            assert probe.get_parameters("/aqm_pid_controller", PUSHED) == want40

            # the retune service: design for the current values, push, one-line summary
            resp = probe.call(Trigger, "/aqm_tuner/retune", Trigger.Request(), timeout=30)
            assert resp.success, resp.message
            want40 = designs.expected(N=40.0)       # warm from the current optimum, certified again
            assert f"Kp={want40['kp']:.6g}" in resp.message and "Psi=" in resp.message
            assert wait_until(lambda: results.latest()["generation"] == gen + 1
                              and results.latest()["pushed"] == 1.0, 10)
            retuned = design_from_result(results.designed(gen + 1)[1])
            assert retuned["search"]["warm_start"] is True and retuned["stable"] is True
            assert probe.get_parameters("/aqm_pid_controller", PUSHED) == want40

            # hand-tuned gains are overwritten while auto_push is on, kept when it is off
            assert probe.set_parameters("/aqm_tuner", {"auto_push": False})[0].successful
            assert probe.set_parameters("/aqm_pid_controller", {"kp": 1e-3})[0].successful
            time.sleep(1.0)
            assert probe.get_parameters("/aqm_pid_controller", ["kp"])["kp"] == 1e-3
            assert probe.set_parameters("/aqm_tuner", {"auto_push": True})[0].successful
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want40, 10)

            # the controller restarts: the tuner pushes the design to the new one
            assert ctl.stop() == 0
            ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want40, START)
            assert "disappeared" in tuner.output()
            assert ctl.stop() == 0
        finally:
            rc = tuner.stop()
    assert rc == 0, tuner.output()
    assert "never retrieved" not in tuner.output() and "Traceback" not in tuner.output()


def test_designs_run_in_the_worker(ros_env, tmp_path):
    """Parameter reads answered during a design (both retune paths), a superseded design,
    the latched result while designing, SIGINT during a design."""
    with Probe(ros_env) as probe:
        ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
        tuner = start_node("aqm_tuner", ros_env, tmp_path)
        designs = Designs()
        designs.expected()
        try:
            results = Results(probe)
            assert wait_until(lambda: results.latest() and results.latest()["pushed"] == 1.0, START)

            # SetParameters: accepted at once; reads are answered while it designs
            res = probe.set_parameters("/aqm_tuner", SLOW)
            assert res[0].successful, res[0].reason
            gen = 2
            assert wait_until(lambda: results.generation() == gen, 10)
            latest = results.latest()
            assert latest["state"] == "designing" and latest["pushed"] == 0.0
            assert design_from_result(latest) is None
            during = reads_during_design(probe, results, gen)
            assert during and during[0] == {"N": 50.0, "latency": SLOW["latency"]}
            want_slow = designs.expected(**SLOW)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want_slow, 10)

            # ~/retune: the Trigger waits for its design and push; reads are answered meanwhile
            from rclpy.qos import QoSProfile

            # one client for the 50 calls: its response queue must hold them all (rclpy's
            # default keeps 10; 50 separate callers, e.g. `ros2 service call`, have one each)
            client = probe.node.create_client(Trigger, "/aqm_tuner/retune",
                                              qos_profile=QoSProfile(depth=100))
            assert client.wait_for_service(timeout_sec=10)
            future = client.call_async(Trigger.Request())
            assert wait_until(lambda: results.generation() == gen + 1, 10)
            during = reads_during_design(probe, results, gen + 1)
            assert during
            assert wait_until(future.done, START) and future.result().success, future.result()
            want_slow = designs.expected(**SLOW)
            assert f"Kp={want_slow['kp']:.6g}" in future.result().message

            # a newer change supersedes the running design: only the newest values are designed
            assert probe.set_parameters("/aqm_tuner", {"N": 45.0})[0].successful   # slow: latency 6
            assert probe.set_parameters("/aqm_tuner", {"latency": 0.0})[0].successful
            want45 = designs.expected(N=45.0)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want45, START)
            assert wait_until(lambda: results.designed(gen + 3), 10)
            assert results.designed(gen + 2) is None, "the superseded design was published"
            assert wait_until(lambda: "superseded: discarded" in tuner.output(), START)

            # a design that fails anyway is published as failed; the controller keeps its gains.
            # (A weight of 1e308 passes today's cheap check and breaks the design; should the
            # check refuse it, the set is refused with the reason instead.)
            before = results.generation()
            res = probe.set_parameters("/aqm_tuner", {"w2_num": [1e308]})
            if res[0].successful:
                assert wait_until(lambda: results.generation() == before + 1
                                  and results.latest()["state"] == "failed", START)
                failed = results.latest()
                assert failed["design_error"] and design_from_result(failed) is None
                assert failed["pushed"] == 0.0
                assert "the controller keeps its gains" in tuner.output()
                time.sleep(3 * DEFAULTS["watch_period"])
                assert probe.get_parameters("/aqm_pid_controller", PUSHED) == want45
                default_w2 = {"w2_num": list(DEFAULTS["w2_num"])}
                assert probe.set_parameters("/aqm_tuner", default_w2)[0].successful
                assert wait_until(lambda: results.designed(before + 2), START)
            else:
                assert "w2_num" in res[0].reason, res[0].reason

            # SIGINT during a design: the process ends without waiting for it
            last = results.generation() + 1
            assert probe.set_parameters("/aqm_tuner", SLOW)[0].successful
            assert wait_until(lambda: results.generation() == last, 10)
            assert results.latest()["state"] == "designing"
            rc = tuner.stop()
            assert rc == 0, tuner.output()
            assert (f"design of generation {last} (parameter change latency=6.0) is abandoned"
                    in tuner.output())
            assert results.designed(last) is None
            assert probe.get_parameters("/aqm_pid_controller", PUSHED) == want45
            assert "never retrieved" not in tuner.output() and "Traceback" not in tuner.output()
        finally:
            tuner.stop()
            ctl.stop()


@pytest.mark.parametrize("params, text", [
    ({"N": -1.0}, "N = -1.0 is out of range"),
    ({"N": 2000.0, "C": 250.0, "Tp": 0.3}, "no TCP equilibrium"),
    ({"coefficients": "exact"}, "one of 'derived', 'paper'"),
    ({"N": 1e308}, "N = 1e+308"),
    ({"gain_factor": 0.0}, "gain_factor = 0.0 is out of range: must be in [0.1, 10]"),
    ({"noise_rms": 5.0, "sample_period": 0.0}, "noise_rms = 5.0 needs a digital loop"),
    # self-tuning thresholds (issue 17)
    ({"retune.hysteresis": 1.0}, "retune.hysteresis = 1.0 is out of range: must be in [0, 1)"),
    ({"estimate.signal_tc": 0.01}, "estimate.signal_tc = 0.01 s is out of range: must be >= 2 sample periods"),
])
def test_refused_start_up(ros_env, tmp_path, params, text):
    tuner = start_node("aqm_tuner", ros_env, tmp_path, params=params)
    assert tuner.wait(START) == 2
    out = tuner.output()
    # the reason is the last line (the middleware may have written before it)
    last = out.strip().splitlines()[-1]
    assert last.startswith("error: ") and text in last, out
    assert "Traceback" not in out, out


def test_fifty_concurrent_retunes_are_answered_at_once_or_busy(ros_env, tmp_path):
    """Issue 18, defect 5: 50 concurrent ~/retune calls, as the probe made them: before, 10
    were answered within 60 s and the rest waited without a word. Now one call designs and
    pushes, every other one is answered at once ``busy: design N in progress``; the tuner
    answers parameter reads meanwhile and the controller gets the one design."""
    with Probe(ros_env) as probe:
        ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
        tuner = start_node("aqm_tuner", ros_env, tmp_path, params=SLOW)
        try:
            results = Results(probe)
            assert wait_until(lambda: (results.latest() or {}).get("pushed") == 1.0, START), tuner.output()
            from rclpy.qos import QoSProfile

            # one client for the 50 calls: its response queue must hold them all (rclpy's
            # default keeps 10; 50 separate callers, e.g. `ros2 service call`, have one each)
            client = probe.node.create_client(Trigger, "/aqm_tuner/retune",
                                              qos_profile=QoSProfile(depth=100))
            assert client.wait_for_service(timeout_sec=START)
            started = time.monotonic()
            futures = [client.call_async(Trigger.Request()) for _ in range(50)]
            assert wait_until(lambda: all(f.done() for f in futures), 60.0), \
                f"{sum(f.done() for f in futures)} of 50 calls answered within 60 s"
            answers = [f.result() for f in futures]
            wall = time.monotonic() - started
            ok = [a for a in answers if a.success]
            busy = [a for a in answers if not a.success]
            assert len(ok) >= 1, [a.message for a in answers]
            matches = [re.fullmatch(r"busy: design (\d+) in progress", a.message) for a in busy]
            assert all(matches), [a.message for a in busy]
            # each busy answer names a generation a successful call designed
            assert {int(m.group(1)) for m in matches} <= set(range(2, 2 + len(ok)))
            # the busy calls were not designed: one generation per successful call, no more
            assert results.generation() == 1 + len(ok)
            assert all("Kp=" in a.message for a in ok)
            assert probe.get_parameters("/aqm_tuner", ["N"]) == {"N": 50.0}
            print(f"50 concurrent retunes: {len(ok)} designed, {len(busy)} busy, all answered "
                  f"in {wall:.2f} s")
        finally:
            assert tuner.stop() == 0, tuner.output()
            assert ctl.stop() == 0


def test_a_restarted_tuner_adopts_the_network_retuned_at_run_time(ros_env, tmp_path):
    """Issue 18, defect 3: a restarted tuner re-designed for its params-file network and pushed
    over the network set at run time. Now the controller carries the network its gains were
    designed for (``design_network``) and a starting tuner adopts it, says so, and the
    controller's gains are never set back to the params file's design."""
    from rcl_interfaces.msg import ParameterEvent

    with Probe(ros_env) as probe:
        probe.subscribe("/parameter_events", ParameterEvent)
        ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
        tuner = start_node("aqm_tuner", ros_env, tmp_path)
        try:
            designs = Designs()
            want50 = designs.expected()
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want50, START)
            assert probe.set_parameters("/aqm_tuner", {"N": 40.0})[0].successful
            want40 = designs.expected(N=40.0)
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want40, 10)
            tuner.proc.kill()                       # a crash; its supervisor restarts it
            tuner.wait(10)
            n_events = len(probe.snapshot("/parameter_events"))
            tuner = start_node("aqm_tuner", ros_env, tmp_path)
            results = Results(probe)
            assert wait_until(lambda: (results.latest() or {}).get("pushed") == 1.0, START), tuner.output()
            # the controller never ran the params file's (N = 50) gains again
            kps = [p.value.double_value for e in probe.snapshot("/parameter_events")[n_events:]
                   if e.node == "/aqm_pid_controller" for p in e.changed_parameters if p.name == "kp"]
            assert want50["kp"] not in kps, "the restarted tuner pushed its params file's design"
            assert "adopting that network" in tuner.output(), tuner.output()
            assert results.generation() == 2
            assert probe.get_parameters("/aqm_tuner", ["N"]) == {"N": 40.0}
            # the restarted tuner designed for N = 40 (from its start-up design or cold, as the
            # race between the two goes: the same optimum to 1e-6)
            got = probe.get_parameters("/aqm_pid_controller", PUSHED)
            for k in ("kp", "ki", "kd"):
                assert got[k] == pytest.approx(want40[k], rel=1e-6)
            assert probe.get_parameters("/aqm_pid_controller", ["design_network"]) == \
                {"design_network": [40.0, 300.0, 0.2, 100.0]}
            assert "N=40.0" in tuner.output()
        finally:
            assert tuner.stop() == 0, tuner.output()
            assert ctl.stop() == 0


def test_the_guard_warns_when_the_told_network_is_wrong(ros_env, tmp_path):
    """Issue 17: on a running loop whose network is (40, 250, 0.3) (a lockstep fluid plant),
    `ros2 param set /aqm_tuner Tp 0` is accepted and designed; then the tuner's online estimate
    (from the plant's telemetry) disagrees with the told network, and the tuner warns, naming
    both networks and the certificate of the gains designed for Tp = 0 on the estimated one
    (not certified stable there), and its result carries the finding as ``guard``.  Bad
    self-tuning thresholds are refused naming the range; adapt itself is off: no retune."""
    import json

    net = {"N": 40.0, "C": 250.0, "Tp": 0.3}
    with Probe(ros_env) as probe:
        probe.subscribe("/aqm_tuner/network_estimate", DiagnosticArray)
        results = Results(probe)
        ctl = start_node("aqm_pid_controller", ros_env, tmp_path, params={"use_sim_time": True})
        tuner = start_node("aqm_tuner", ros_env, tmp_path, params={**net, "q0": 100.0})
        plant = start_node("aqm_plant", ros_env, tmp_path,
                           params={**net, "real_time_factor": 0.0, "duration": 0.0})
        try:
            def live():
                got = probe.snapshot("/aqm_tuner/network_estimate")
                v = diagnostic_values(got[-1]) if got else {}
                return all(v.get(f"{q}_state") == 1.0 for q in ("N", "C", "Tp"))
            assert wait_until(live, START), tuner.output()
            est = diagnostic_values(probe.snapshot("/aqm_tuner/network_estimate")[-1])
            assert est["N"] == pytest.approx(40.0, rel=0.05) and est["C"] == pytest.approx(250.0, rel=0.01)
            assert est["Tp"] == pytest.approx(0.3, rel=0.02)
            assert "wrong network" not in tuner.output()       # the told network is the real one
            # refused thresholds name the range; nothing changes
            for name, value, text in (("retune.band_N", 0.0, "must be in (0, 10]"),
                                      ("estimate.delay_tc", 0.015, "must be >= 2 sample periods")):
                res = probe.set_parameters("/aqm_tuner", {name: value})[0]
                assert not res.successful and f"{name} = {value!r}" in res.reason and text in res.reason
            assert probe.set_parameters("/aqm_tuner", {"Tp": 0})[0].successful   # as `ros2 param set` sends it
            assert wait_until(lambda: "NOT certified stable" in tuner.output(), START), tuner.output()
            line = next(x for x in tuner.output().splitlines() if "NOT certified stable" in x)
            assert "[WARN]" in line and "(N = 40, C = 250 packets/s, Tp = 0 s)" in line
            assert re.search(r"Tp = 0\.(29\d*|30?\d*|31\d*) \[", line) and "in Tp" in line
            assert re.search(r"spectral abscissa \+0\.\d+ 1/s", line), line
            assert wait_until(lambda: json.loads((results.latest() or {}).get("guard", "null") or "null"), 10)
            guard = json.loads(results.latest()["guard"])
            assert guard["told"]["Tp"] == 0.0 and guard["disagree"] == ["Tp"]
            assert guard["certificate"]["stable"] is False and guard["certificate"]["spectral_abscissa"] > 0
            assert "adaptive retune" not in tuner.output()
        finally:
            assert plant.stop() in (0, -2, 130), plant.output()
            assert tuner.stop() == 0, tuner.output()
            assert ctl.stop() == 0
