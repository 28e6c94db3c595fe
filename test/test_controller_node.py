"""The aqm_pid_controller executable as a process against a scripted queue publisher.

Every answer is checked against the pure law fed the same samples, with ``==``:
the node must compute exactly what ``aqm simulate`` computes.
"""

import contextlib
import math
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
from aqm_common.ros import DiagnosticPublisher, loop_qos, time_msg, time_ns  # noqa: E402
from aqm_common.timeutil import ns_to_sec  # noqa: E402
from aqm_pid_controller import make_law  # noqa: E402
from aqm_pid_controller.streams import CONFIRM  # noqa: E402

NODE = "/aqm_pid_controller"
STATE = NODE + "/state"
START = 30.0          # generous: a loaded 2-core machine starts rclpy slowly
ANSWER = 10.0         # per answer, strict on data, generous on time
T0_NS = 1_000_000_000
PERIOD_NS = 10_000_000

#: keys the controller state must carry for the PID (docs/interfaces.md)
PID_STATE_KEYS = {"t", "q", "q_ref", "error", "p", "u_p", "u_i", "u_d", "p_ff", "kp", "ki", "kd",
                  "saturated", "windup", "dt", "latency", "latency_mean", "latency_median",
                  "latency_p99", "failsafe", "invalid_samples", "resets", "law", "lost_samples",
                  "takeover_p", "marking"}
#: the plant's telemetry, where a starting controller finds the p in force
TELEMETRY = "/aqm_plant/telemetry"


def plant_measurements(t_ns: int, q: float) -> tuple[float, float]:
    """The sojourn time [s] and served packets a plant sends with a sample (``point.y``,
    ``point.z``; PIE's default estimator uses the sojourn): made up, distinct from q/C."""
    return 1.25 * q / 250.0, t_ns * 2.5e-7


class Loop:
    """The plant's side of the loop: publish queue samples, collect the answers."""

    def __init__(self, probe: Probe) -> None:
        self.probe = probe
        self.pub = probe.publisher("queue_length", PointStamped)
        self.marks: list[tuple[int, float]] = []
        self._cv = threading.Condition()
        self._sub = probe.node.create_subscription(PointStamped, "mark_probability",
                                                   self._on_mark, loop_qos())
        probe.subscribe(STATE, DiagnosticArray)

    def _on_mark(self, msg) -> None:
        with self._cv:
            self.marks.append((time_ns(msg.header.stamp), msg.point.x))
            self._cv.notify_all()

    def wait_ready(self, node) -> None:
        ok = wait_until(lambda: (self.pub.get_subscription_count() >= 1
                                 and self._sub.get_publisher_count() >= 1
                                 and self.probe.node.count_publishers(STATE) >= 1), START)
        assert ok, node.output()
        time.sleep(0.5)   # both ends of each match settled

    def wait_marks(self, n: int, timeout: float = ANSWER) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: len(self.marks) >= n, timeout)

    def send(self, t_ns: int, q: float) -> None:
        msg = PointStamped()
        msg.header.stamp = time_msg(t_ns)
        msg.point.x = q
        msg.point.y, msg.point.z = plant_measurements(t_ns, q)
        self.pub.publish(msg)

    def exchange(self, samples, node, pause: float = 0.0) -> None:
        """Lockstep: each sample, then its answer."""
        for t_ns, q in samples:
            n = len(self.marks)
            self.send(t_ns, q)
            assert self.wait_marks(n + 1), f"no answer to the sample at {t_ns} ns\n" + node.output()
            if pause:
                time.sleep(pause)

    def states(self) -> list[dict]:
        return [diagnostic_values(m) for m in self.probe.snapshot(STATE)]


def pure(params, samples, changes=None, take_over=None, held=(), held_p=None):
    """What the law computes from the same samples; ``changes`` = {index: set_params values}.

    ``held``: indices of samples the node holds (a discontinuity of the stamps that has
    not yet persisted for ``streams.CONFIRM`` samples, docs/controller.md): answered with
    the held p (``held_p`` when given: a fail-safe value), not given to the law.
    """
    law = make_law(params)
    if take_over is not None:
        law.take_over(take_over)
    out = []
    for k, (t_ns, q) in enumerate(samples):
        if changes and k in changes:
            law.set_params(changes[k])
        if k in held:
            out.append(law.p if held_p is None else held_p)
            continue
        out.append(law.update(ns_to_sec(t_ns), q, *plant_measurements(t_ns, q)))
    return out, law


def queue_samples(n, t0_ns=T0_NS, k0=0):
    return [(t0_ns + k * PERIOD_NS, 100.0 + 80.0 * math.sin((k0 + k) / 9.0) + (k % 5) * 0.25)
            for k in range(n)]


def run_controller(ros_env, tmp_path, params, **kw):
    return start_node("aqm_pid_controller", ros_env, tmp_path, params=params, **kw)


@contextlib.contextmanager
def controller(ros_env, tmp_path, params):
    """A probe with its Loop and a connected controller process; the process must exit 0."""
    with Probe(ros_env) as probe:
        loop = Loop(probe)
        node = run_controller(ros_env, tmp_path, params)
        try:
            loop.wait_ready(node)
            yield probe, loop, node
        finally:
            status = node.stop()
        assert status == 0, (status, node.log_path.read_text())


#: parameters under which every law moves on queue_samples()
ACTIVE = {"pie.target": 0.2, "pie.t_update": 0.02, "pie.max_burst": 0.04, "red.min_th": 30.0,
          "red.max_th": 150.0, "red.w_q": 0.02, "kp": 2e-3, "ki": 1e-3, "kd": 5e-4,
          "p_ff": 0.05, "derivative_filter_tc": 0.02, "stale_timeout": 60.0}


@pytest.mark.parametrize("law", ["pid", "pi_hollot", "pie", "red"])
def test_answers_equal_the_pure_law(ros_env, tmp_path, law):
    """One answer per sample, with its stamp; p == the pure law's; invalid samples and a reset."""
    params = {"law": law, **ACTIVE}
    samples = queue_samples(90)
    # invalid samples (answered with the held p) and a simulation reset (stamps start again)
    samples[20:20] = [(samples[19][0] + 5_000_000, math.nan)]
    samples[41:41] = [(samples[40][0] + 5_000_000, -3.0)]
    samples[62:62] = [(samples[61][0] + 5_000_000, math.inf)]
    # one huge finite sample (issue 9 defect 1): above q_max, invalid like NaN
    samples[80:80] = [(samples[79][0] + 5_000_000, 1.7e308)]
    restart = len(samples)
    samples += queue_samples(40, k0=7)
    # the reset persists: its first CONFIRM - 1 samples are held (answered with the held p)
    held = set(range(restart, restart + CONFIRM - 1))
    want, law_ref = pure(params, samples, held=held)
    assert len(set(want)) > 20                        # the law really moves
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        loop.exchange(samples, node)
        time.sleep(0.3)
        assert [s for s, _ in loop.marks] == [s for s, _ in samples]   # once each, own stamp
        assert [p for _, p in loop.marks] == want                       # exact
        assert wait_until(lambda: len(loop.states()) >= len(samples), ANSWER)
        last = loop.states()[-1]
        assert last["p"] == want[-1] and last["law"] == law
        assert last["invalid_samples"] == 4.0 and last["resets"] == 1.0
        assert last["held_samples"] == float(len(held)) and last["foreign_samples"] == 0.0
        assert last["samples"] == float(law_ref.samples) == 130.0 - len(held)
        assert last["latency"] > 0.0 and last["dt"] == pytest.approx(0.01, rel=1e-9)
        if law == "pid":
            assert PID_STATE_KEYS <= set(last)
            assert (last["kp"], last["ki"], last["kd"]) == (2e-3, 1e-3, 5e-4)
            assert last["u_p"] == law_ref.u_p and last["u_i"] == law_ref.u_i_used


def test_atomic_gain_change_lands_on_one_sample(ros_env, tmp_path):
    params = dict(ACTIVE)
    new = {"kp": 3.845e-3, "ki": 1.48e-3, "kd": 2.091e-3}
    samples = queue_samples(300)
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        sender = threading.Thread(target=loop.exchange, args=(samples, node, 0.004))
        sender.start()
        assert loop.wait_marks(40)
        res = probe.set_parameters(NODE, new, atomically=True)
        sender.join(120)
        assert res[0].successful, res[0].reason
        assert len(loop.marks) == len(samples)
        got = [p for _, p in loop.marks]
        old, _ = pure(params, samples)
        first_diff = next(k for k, (a, b) in enumerate(zip(got, old)) if a != b)
        # the change landed on one sample k (at or before the first visible difference: a
        # clipped output can hide it) and all three gains took effect there together
        matches = [k for k in range(first_diff, -1, -1)
                   if pure(params, samples, {k: new})[0] == got]
        assert matches and 40 <= matches[0] < len(samples), (first_diff, matches)
        assert probe.get_parameters(NODE, list(new)) == new
        state = loop.states()[-1]
        assert (state["kp"], state["ki"], state["kd"]) == tuple(new.values())


def test_a_push_of_new_gains_is_bumpless_on_the_node(ros_env, tmp_path):
    """Issue 17: a retune's push (kp, ki, kd and the feed-forward p_ff in one atomic set, as
    the tuner sends it; a `ros2 param set` takes the same path) moves p by the step the new
    gains imply, not by the change of p_ff (+0.30 here; the issue measured +0.305)."""
    params = dict(ACTIVE)
    new = {"kp": 3.845e-3, "ki": 1.48e-3, "kd": 2.091e-3, "p_ff": 0.35}
    samples = [(T0_NS + k * PERIOD_NS, 104.0 + 0.5 * math.sin(k / 7.0)) for k in range(80)]
    want, _ = pure(params, samples, {40: new})
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        loop.exchange(samples[:40], node)
        res = probe.set_parameters(NODE, new, atomically=True)
        assert res[0].successful, res[0].reason
        loop.exchange(samples[40:], node)
        got = [p for _, p in loop.marks]
    assert got == want                                     # the pure law, bit for bit
    # the new gains' step from sample 39 to 40: Kp' de + Ki' T e + Kd' dd (d: the filtered rate)
    _, before = pure(params, samples[:40])
    _, after = pure(params, samples[:41], {40: new})
    e0, e1, d0, d1 = before.e, after.e, before.d, after.d
    step = new["kp"] * (e1 - e0) + new["ki"] * 0.01 * e1 + new["kd"] * (d1 - d0)
    assert got[40] - got[39] == pytest.approx(step, rel=1e-9)
    assert abs(got[40] - got[39]) < 0.01 < new["p_ff"] - params["p_ff"]


def test_refused_sets_keep_the_old_gains(ros_env, tmp_path):
    params = dict(ACTIVE)
    samples = queue_samples(60)
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        loop.exchange(samples[:20], node)
        refused = [
            # closed ranges are in the parameter descriptors too, but the refusal is the node's
            # own wording, not rclpy's generic one (issue 18)
            ({"kp": math.nan}, "kp = nan is not finite: must be in [-1000, 1000]"),
            ({"kd": 1e308}, "kd = 1e+308 is out of range: must be in [-1000, 1000]"),
            ({"kp": 0.01, "ki": -1.0}, "ki = -1.0 is out of range: must be in [0, 1000]"),
            ({"q_ref": -5.0}, "q_ref = -5.0 is out of range: must be in [0, 1e+12]"),
            ({"q_ref": 2e9}, "q_ref = 2000000000.0 must not exceed q_max = 1000000000.0"),
            ({"kp": 0.01, "p_min": 0.6, "p_max": 0.4}, "p_min = 0.6 must not exceed p_max = 0.4"),
            ({"derivative_on": "setpoint"}, "derivative_on = 'setpoint' is not allowed"),
        ]
        for values, reason in refused:
            res = probe.set_parameters(NODE, values, atomically=True)
            assert not res[0].successful and reason in res[0].reason, res[0].reason
        res = probe.set_parameters(NODE, {"law": "red"})
        assert not res[0].successful and "read-only" in res[0].reason
        assert probe.get_parameters(NODE, ["kp", "ki", "p_min", "law"]) == \
            {"kp": 2e-3, "ki": 1e-3, "p_min": 0.0, "law": "pid"}
        loop.exchange(samples[20:], node)
        assert [p for _, p in loop.marks] == pure(params, samples)[0]


@pytest.mark.parametrize("mode", ["hold", "value"])
def test_stale_input_fail_safe_and_recovery(ros_env, tmp_path, mode):
    params = {**ACTIVE, "stale_timeout": 0.5, "failsafe": mode, "failsafe_p": 0.4}
    first = queue_samples(30)
    # the samples resume 3 s (of stamps) later: a gap, so nothing is integrated over it
    second = queue_samples(30, t0_ns=first[-1][0] + 3_000_000_000, k0=30)
    # the gap reaches the law once it persisted (streams.CONFIRM samples): the first
    # samples after it are held, answered with the held p (the fail-safe's)
    want, _ = pure(params, first + second, held=set(range(30, 30 + CONFIRM - 1)),
                   held_p=None if mode == "hold" else 0.4)
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        loop.exchange(first, node)
        before = time.time_ns()
        assert loop.wait_marks(31, 5.0), node.output()          # the fail-safe, once
        time.sleep(1.0)
        assert len(loop.marks) == 31
        stamp, p = loop.marks[30]
        assert p == (want[29] if mode == "hold" else 0.4)
        assert before - 2_000_000_000 < stamp < time.time_ns()  # the node's clock
        assert loop.states()[-1]["failsafe"] == 1.0
        loop.exchange(second, node)
        answers = loop.marks[:30] + loop.marks[31:]
        assert [s for s, _ in answers] == [s for s, _ in first + second]
        assert [p for _, p in answers] == want
        time.sleep(0.3)
        last = loop.states()[-1]
        assert last["failsafe"] == 0.0 and last["gaps"] == 1.0
        assert last["failsafe_entries"] == 1.0


def test_sample_zero_is_answered_with_its_own_stamp(ros_env, tmp_path):
    """A plant's run starts at t = 0: sample 0 (zero stamp) is answered stamped 0, as t = 0.

    Until this fix the controller took every zero stamp for a hand-published
    sample and answered with its clock, so the plant could not pair the answer
    to sample 0, and sample 1 (stamp 10 ms, before the clock) was a reset.
    """
    samples = queue_samples(5, t0_ns=0)
    with controller(ros_env, tmp_path, ACTIVE) as (probe, loop, node):
        loop.exchange(samples, node)
        expected, law = pure(ACTIVE, samples)
        assert loop.marks == [(t, p) for (t, _), p in zip(samples, expected)]
        assert law.resets == 0
        assert probe.wait_for(STATE, len(samples), ANSWER)
        assert loop.states()[-1]["resets"] == 0.0


def test_hand_published_zero_stamps_take_the_time_since_the_first(ros_env, tmp_path):
    """Zero stamps after a zero stamp (``ros2 topic pub``): the law's time is the node
    clock's since the first; every answer carries the sample's stamp (0)."""
    with controller(ros_env, tmp_path, ACTIVE) as (probe, loop, node):
        loop.exchange([(0, 120.0)], node, pause=0.2)
        loop.exchange([(0, 121.0)], node)
        assert [s for s, _ in loop.marks] == [0, 0]
        assert probe.wait_for(STATE, 2, ANSWER)
        first, second = loop.states()[:2]
        assert first["t"] == 0.0 and 0.2 <= second["t"] < START
        expected, law = pure(ACTIVE, [(0, 120.0), (round(second["t"] * 1e9), 121.0)])
        assert [p for _, p in loop.marks] == expected
        assert second["resets"] == 0.0


def test_sim_time_stamps_and_stale_detection(ros_env, tmp_path):
    """use_sim_time: repeated zero stamps take /clock; the fail-safe runs on sim time, not wall time."""
    params = {"use_sim_time": True, "stale_timeout": 0.5, "failsafe": "value",
              "failsafe_p": 0.25}
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        clock = probe.publisher("/clock", Clock)
        assert wait_until(lambda: clock.get_subscription_count() >= 1, START)
        for _ in range(10):              # the node's clock reads 100 s
            clock.publish(Clock(clock=time_msg(100 * T0_NS)))
            time.sleep(0.05)
        loop.exchange([(0, 150.0)], node)
        assert loop.marks[0][0] == 0
        clock.publish(Clock(clock=time_msg(100 * T0_NS + 100_000_000)))
        time.sleep(0.2)
        loop.exchange([(0, 151.0)], node)
        assert probe.wait_for(STATE, 2, ANSWER)
        assert loop.states()[1]["t"] == 0.1     # /clock's time since the first zero stamp
        time.sleep(1.5)                  # wall time passes, sim time does not
        assert len(loop.marks) == 2
        for k in range(2, 12):           # sim time passes: 1 s > stale_timeout
            clock.publish(Clock(clock=time_msg(100 * T0_NS + k * 100_000_000)))
            time.sleep(0.05)
        assert loop.wait_marks(3), node.output()
        stamp, p = loop.marks[2]
        assert p == 0.25 and 100 * T0_NS + 600_000_000 < stamp <= 101 * T0_NS + 200_000_000


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown(ros_env, tmp_path, sig):
    with Probe(ros_env) as probe:
        loop = Loop(probe)
        node = run_controller(ros_env, tmp_path, {})
        loop.wait_ready(node)
        loop.exchange([(T0_NS, 100.0)], node)      # it is spinning and answering
        status = node.stop(sig)
        assert status == 0, (status, node.log_path.read_text())


@pytest.mark.parametrize("params, message", [
    ({"p_max": 1.5}, "p_max = 1.5 is out of range: must be in [0, 1]"),
    ({"p_min": 0.8, "p_max": 0.2}, "p_min = 0.8 must not exceed p_max = 0.2"),
    ({"kp": ".nan"}, "kp = nan is not finite"),
    ({"anti_windup": "clamp"}, "anti_windup = 'clamp' is not allowed"),
    ({"law": "codel"}, "law = 'codel' is not allowed"),
])
def test_invalid_start_up_parameter_exits_2_naming_the_value(ros_env, tmp_path, params, message):
    node = run_controller(ros_env, tmp_path, params)
    assert node.wait(START) == 2, node.output()
    assert message in node.output()


# ------------------------------------------------------------------ take-over (issue 9.10)
class ScriptedPlant(Loop):
    """A plant that publishes its telemetry (``p`` in force, ``samples``) before each sample."""

    def __init__(self, probe: Probe, p_in_force: float, samples_before: int) -> None:
        super().__init__(probe)
        self.telemetry = DiagnosticPublisher(probe.node, TELEMETRY, "aqm_plant")
        self.p = p_in_force
        self.k = samples_before

    def send(self, t_ns: int, q: float) -> None:
        self.k += 1
        if self.marks:
            self.p = self.marks[-1][1]       # the plant applies the latest answer
        self.telemetry.publish(t_ns, {"t": ns_to_sec(t_ns), "q": q, "p": self.p,
                                      "samples": float(self.k)})
        super().send(t_ns, q)


@contextlib.contextmanager
def with_scripted_plant(ros_env, tmp_path, params, p_in_force, samples_before):
    """A scripted plant and a connected controller (also to the telemetry); exit status 0."""
    with Probe(ros_env) as probe:
        plant = ScriptedPlant(probe, p_in_force, samples_before)
        node = run_controller(ros_env, tmp_path, params)
        try:
            plant.wait_ready(node)
            assert wait_until(lambda: plant.telemetry._pub.get_subscription_count() >= 1, START)
            yield plant, node
        finally:
            status = node.stop()
        assert status == 0, node.log_path.read_text()


@pytest.mark.parametrize("law", ["pid", "pi_hollot", "pie", "red"])
def test_restarted_controller_takes_over_from_the_plant_p_in_force(ros_env, tmp_path, law):
    """Issue 9 defect 10: a controller started in a running loop answers first the p the plant
    applies (0.104 there, instead of the 0.196 of a zero state), then goes on as the law that
    took over; the telemetry subscription is gone after that first answer."""
    params = {"law": law, **ACTIVE, "red.max_p": 0.2, "q_ref": 100.0}
    t0 = 1500 * PERIOD_NS
    samples = [(t0 + k * PERIOD_NS, 73.0 + 40.0 * math.sin(k / 7.0) + 60.0 * (k > 10))
               for k in range(80)]
    want, ref = pure(params, samples, take_over=0.104)
    fresh, _ = pure(params, samples)
    assert want[0] == 0.104 != fresh[0] and len(set(want)) > 10
    with with_scripted_plant(ros_env, tmp_path, params, 0.104, 1500) as (plant, node):
        for _ in range(5):                   # the plant was running before: telemetry on
            plant.telemetry.publish(t0 - PERIOD_NS, {"p": 0.104, "samples": 1499.0})
            time.sleep(0.05)
        plant.exchange(samples, node)
        assert [p for _, p in plant.marks] == want            # exact, first one included
        assert wait_until(lambda: len(plant.states()) >= len(samples), ANSWER)
        assert plant.states()[0]["takeover_p"] == 0.104
        assert plant.states()[-1]["takeover_p"] == 0.104
        # the subscription lived only until the first answer
        assert wait_until(lambda: plant.telemetry._pub.get_subscription_count() == 0, ANSWER)
        assert wait_until(lambda: "took over from the plant's p in force, p = 0.104"
                          in node.output(), ANSWER)


def test_a_sample_before_the_plants_telemetry_waits_for_the_take_over(ros_env, tmp_path):
    """Issue 18: discovery can deliver a running plant's samples before its telemetry; the
    controller leaves them unanswered (the plant keeps its p) until the telemetry comes, then
    takes over from the p in force (not from the zero state)."""
    params = {**ACTIVE, "q_ref": 100.0, "takeover_wait": 30.0}
    t0 = 1500 * PERIOD_NS
    samples = [(t0 + k * PERIOD_NS, 80.0 + k) for k in range(20)]
    want, _ = pure(params, samples[3:], take_over=0.104)
    with with_scripted_plant(ros_env, tmp_path, params, 0.104, 1500) as (plant, node):
        for t_ns, q in samples[:3]:          # the samples alone: no answer
            Loop.send(plant, t_ns, q)
            assert not plant.wait_marks(1, timeout=0.6)
        # the controller made its telemetry subscription again (waiting > 1 s); the plant's
        # telemetry goes on (as a running plant's does) until that is matched
        assert wait_until(lambda: "subscribing again" in node.output(), ANSWER)
        for _ in range(40):
            plant.telemetry.publish(samples[2][0], {"p": 0.104, "samples": 1503.0})
            time.sleep(0.05)
        plant.exchange(samples[3:], node)
        assert [p for _, p in plant.marks] == want and want[0] == 0.104
        assert [t for t, _ in plant.marks] == [t for t, _ in samples[3:]]
        assert wait_until(lambda: len(plant.states()) >= len(samples) - 3, ANSWER)
        assert plant.states()[-1]["takeover_held"] == 3.0
        assert plant.states()[-1]["takeover_p"] == 0.104
        assert wait_until(lambda: "joined a running loop (first sample at t = 15.0 s)" in node.output(),
                          ANSWER)
        assert "(3 samples unanswered until its telemetry came)" in node.output()


def test_fresh_loop_starts_from_zero_state(ros_env, tmp_path):
    """The plant's first sample (telemetry samples = 1): nothing to take over, as today."""
    params = dict(ACTIVE)
    samples = queue_samples(40)
    want, _ = pure(params, samples)
    with with_scripted_plant(ros_env, tmp_path, params, 0.0, 0) as (plant, node):
        plant.exchange(samples, node)
        assert [p for _, p in plant.marks] == want
        assert wait_until(lambda: len(plant.states()) >= len(samples), ANSWER)
        assert math.isnan(plant.states()[-1]["takeover_p"])


# ------------------------------------------------------------------ bursts (issue 9)
def test_burst_of_10000_samples_is_survived_and_every_drop_counted(ros_env, tmp_path):
    """10,000 queue messages in 0.5 s: the keep-last queues drop what the controller cannot
    take in time; every sample is either answered or counted as lost (publication sequence
    numbers), the node stays up and answers normally afterwards."""
    n = 10_000
    with controller(ros_env, tmp_path, {"stale_timeout": 60.0}) as (probe, loop, node):
        loop.exchange([(T0_NS, 100.0)], node)      # sequence number 1, answered
        msg = PointStamped()
        start = time.perf_counter()
        for k in range(1, n + 1):
            msg.header.stamp = time_msg(T0_NS + k * 1_000_000)
            msg.point.x = 100.0 + (k % 50)
            loop.pub.publish(msg)
            while time.perf_counter() < start + k * 0.5 / n:
                pass
        sent = time.perf_counter() - start

        def accounted():
            states = loop.states()
            if not states:
                return False
            last = states[-1]
            return last["samples"] + last["invalid_samples"] + last["lost_samples"] == n + 1

        assert wait_until(accounted, 120.0), (sent, loop.states()[-1], node.output())
        last = loop.states()[-1]
        print(f"burst of {n} in {sent:.2f} s: {last['samples']:.0f} answered, "
              f"{last['lost_samples']:.0f} lost")
        assert last["t"] == ns_to_sec(T0_NS + n * 1_000_000)    # the newest is never dropped
        # and the loop goes on: a normal exchange afterwards
        before = len(loop.marks)
        loop.exchange([(T0_NS + (n + 1) * 1_000_000, 120.0)], node)
        assert loop.marks[-1][0] == T0_NS + (n + 1) * 1_000_000 and len(loop.marks) > before


# ------------------------------------------------------------------ all or nothing (issue 9)
#: representative atomic sets: (values, accepted)
SETS = [
    ({"kp": 0.004, "ki": 0.002, "kd": 0.001, "q_ref": 2e9}, False),         # q_ref > q_max
    ({"kp": 0.004, "p_min": 0.3, "p_max": 0.2}, False),                     # cross-check
    ({"kd": 0.001, "pie.alpha": -1.0}, False),                              # range
    ({"ki": 0.002, "derivative_on": "setpoint"}, False),                    # choice
    ({"kp": 0.004, "kd": 0.001, "q_max": 500.0, "state_decimation": 1}, True),
    ({"stale_timeout": 30.0, "failsafe": "value", "failsafe_p": 0.3, "ki": 5e-4}, True),
]
ALL_NAMES = ["kp", "ki", "kd", "q_ref", "p_min", "p_max", "pie.alpha", "derivative_on", "q_max",
             "state_decimation", "stale_timeout", "failsafe", "failsafe_p"]


def test_parameter_sets_apply_entirely_or_change_nothing(ros_env, tmp_path):
    params = dict(ACTIVE)
    chunks = [queue_samples(10, t0_ns=T0_NS + 20 * k * PERIOD_NS, k0=10 * k)
              for k in range(len(SETS) + 1)]
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        law = make_law(params)            # the pure law, given the same sets between the chunks
        got, want = [], []
        for chunk, (values, accepted) in zip(chunks, SETS + [({}, True)]):
            loop.exchange(chunk, node)
            want += [law.update(ns_to_sec(t), q, *plant_measurements(t, q)) for t, q in chunk]
            if not values:
                break
            before = probe.get_parameters(NODE, ALL_NAMES)
            res = probe.set_parameters(NODE, values, atomically=True)
            after = probe.get_parameters(NODE, ALL_NAMES)
            assert res[0].successful == accepted, (values, res[0].reason)
            if accepted:
                law.set_params(values)
                assert after == {**before, **values}
            else:
                assert res[0].reason and after == before
        got = [p for _, p in loop.marks]
        assert got == want
        time.sleep(0.3)
        last = loop.states()[-1]
        assert (last["kp"], last["ki"], last["kd"]) == (0.004, 5e-4, 0.001)


def test_a_controller_started_into_a_sim_time_loop_is_not_stale_at_its_first_clock(ros_env, tmp_path):
    """Found with issue 18's fault sequence: a controller restarted into a running sim-time loop
    answered its first sample before its first /clock (its clock read 0); the first /clock
    (t = 31 s) then looked like 31 s without a sample and the fail-safe started (for a few ms,
    until the next sample; with ``failsafe: value`` it published the fail-safe p)."""
    params = {"use_sim_time": True, "stale_timeout": 1.0, "failsafe": "value", "failsafe_p": 0.25}
    with controller(ros_env, tmp_path, params) as (probe, loop, node):
        clock = probe.publisher("/clock", Clock)
        assert wait_until(lambda: clock.get_subscription_count() >= 1, START)
        loop.exchange([(31 * T0_NS, 150.0)], node)        # before any /clock
        for k in range(5):                                 # then the loop's clock: 31 s on
            clock.publish(Clock(clock=time_msg(31 * T0_NS + k * 10_000_000)))
            time.sleep(0.1)
        time.sleep(0.5)
        assert len(loop.marks) == 1, loop.marks            # no fail-safe answer
        assert all(s["failsafe_entries"] == 0.0 for s in loop.states())
