"""The live loop under the faults issue 18's probe found, asserted on the recording.

- ``test_strays_from_another_node_leave_the_lockstep_run_unchanged``: defect 1 as a
  node test: a second node publishes the probe's stray queue samples (a stamp 10 s in
  the past, one 10 s in the future, one of 2^31 - 1 s) during a lockstep run; the
  trajectory equals ``aqm simulate`` bit for bit, no reset, no lost sample.
- ``test_the_probes_fault_sequence_on_one_lockstep_loop``: the probe's whole live
  fault sequence on one lockstep run, asserted on its recording: strays from a
  foreign node, a run-time retune, a restart of the tuner, 50 concurrent retunes, a
  stall of the plant, a restart of the controller, a restart of the plant.
"""

import math
import os
import signal
import time

import numpy as np
import pytest

from aqm_common.interfaces import QUEUE_TOPIC
from aqm_common.ros import loop_qos, time_msg
from aqm_common.rosclient import BackgroundNode, wait_future
from aqm_common.timeutil import sec_to_ns
from aqm_bringup.closed_loop import simulate
from aqm_bringup.orchestrate import Event, StackRun, restart_event, retune_event
from aqm_bringup.stack_config import find_config, load_stack_config
from aqm_bringup.trace import trace_from_mcap

pytestmark = pytest.mark.ros

CONFIG = find_config("paper_example.yaml")
T = 0.01
#: the probe's strays: (label, stamp [s] from the simulated time now, q)
STRAYS = [("10 s in the past", lambda t: t - 10.0, 0.0),
          ("10 s in the future", lambda t: t + 10.0, 500.0),
          ("2^31 - 1 s", lambda t: float(2**31 - 1), 100.0)]


class Probe:
    """A node of the test's own that publishes on the loop's queue topic."""

    def __init__(self, domain_id: int) -> None:
        from geometry_msgs.msg import PointStamped

        self.bg = BackgroundNode("aqm_probe", domain_id)
        self._type = PointStamped
        self.pub = self.bg.node.create_publisher(PointStamped, QUEUE_TOPIC, loop_qos())
        self.sent: list[tuple[str, float]] = []

    def stray(self, label: str, stamp: float, q: float, subscribers: int = 2,
              timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        while self.pub.get_subscription_count() < subscribers:   # the controller and the recorder
            if time.monotonic() > deadline:
                return "not matched"
            time.sleep(0.01)
        msg = self._type()
        msg.header.stamp = time_msg(sec_to_ns(stamp))
        msg.point.x = q
        self.pub.publish(msg)
        self.sent.append((label, stamp))
        return f"sent {label} (stamp {stamp!r} s)"

    def close(self) -> None:
        self.bg.close()


def stray_events(probe: Probe, times) -> list[Event]:
    """The strays at ``times``, after a pause that lets discovery match the probe with the
    controller and the recorder both ways (a sample sent before the reader side has matched is
    repaired only at the writer's next heartbeat, 3 s: the run could end first, or the stray
    arrive in a later pause of the plant, where it is held instead of foreign)."""
    def make(label, when, q):
        return lambda run: probe.stray(label, when(run._t_sim), q)

    def matched(run) -> str:
        deadline = time.monotonic() + 20.0
        while run.recorder.publisher_count(QUEUE_TOPIC) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)              # the controller's side, which the test cannot see
        return f"{run.recorder.publisher_count(QUEUE_TOPIC)} publishers on {QUEUE_TOPIC}"
    return [Event(times[0] - 1.0, "the probe matched", matched, pause=True)] + [
        Event(at, f"stray: {label}", make(label, when, q)) for at, (label, when, q) in zip(times, STRAYS)]


def test_strays_from_another_node_leave_the_lockstep_run_unchanged(ros_env, tmp_path):
    duration = 60.0       # the stray 10 s ahead (sent at 14 s) falls inside the run
    over = {"aqm_plant": {"duration": duration}}
    probe = Probe(int(ros_env["ROS_DOMAIN_ID"]))
    try:
        run = StackRun(CONFIG, tmp_path, ros_env, overrides=over, duration=duration,
                       events=stray_events(probe, (12.0, 14.0, 16.0)), log=lambda line: None)
        outcome = run.run()
    finally:
        probe.close()
    strays = outcome.events[1:]         # after the pause for discovery
    assert all(e.outcome.startswith("sent") for e in strays), [e.outcome for e in outcome.events]
    trace = trace_from_mcap(outcome.mcap)
    n = int(round(duration / T))
    ref = simulate(load_stack_config(CONFIG, over)).trace
    last = {k[4:]: trace[k][-1] for k in trace.columns if k.startswith("ctl.")}
    problems = []     # every one is listed (before the fix: answered, reset, lost, not equal)
    # the strays are on the wire (recorded), never answered
    if outcome.counts["/queue_length"] != n + 3:
        problems.append(f"{outcome.counts['/queue_length']} queue messages recorded, not {n + 3}")
    if outcome.counts["/mark_probability"] != n:
        problems.append(f"{outcome.counts['/mark_probability'] - n} strays answered")
    # the controller: no reset, no gap, nothing lost (defect 2: ~14,000 per stray)
    for key in ("resets", "gaps", "lost_samples", "held_samples"):
        if last.get(key) != 0.0:
            problems.append(f"{key} = {last.get(key)}")
    if last.get("foreign_samples") != 3.0 or last.get("stream_locks") != 1.0:
        problems.append(f"foreign_samples = {last.get('foreign_samples')}, "
                        f"stream_locks = {last.get('stream_locks')}")
    # bit for bit the in-process loop: the strays changed nothing (no integrator wipe)
    if len(trace) != len(ref) or len(trace) != n:
        problems.append(f"{len(trace)} samples, the in-process loop {len(ref)}")
    else:
        for key in ("q", "p", "W"):
            if not np.array_equal(ref[key], trace[key]):
                k = int(np.flatnonzero(ref[key] != trace[key])[0])
                problems.append(f"{key} differs from aqm simulate from t = {trace['t'][k]:g} s")
    assert not problems, problems
    assert np.all(np.isfinite(trace["ctl.integral"])) and not math.isnan(trace["p"][-1])


def test_the_queue_subscription_gives_each_publishers_gid(ros_env):
    """aqm_common.publisher_gid: rclpy Jazzy's message info has no GID; ours has, per publisher."""
    from geometry_msgs.msg import PointStamped

    from aqm_common.publisher_gid import create_subscription_with_publisher_gid, publisher_gid_supported

    assert publisher_gid_supported() is None
    bg = BackgroundNode("aqm_gid_probe", int(ros_env["ROS_DOMAIN_ID"]))
    try:
        got = []
        sub = create_subscription_with_publisher_gid(bg.node, PointStamped, "gid_test",
                                                     lambda m, i: got.append((m.point.x, i)), loop_qos())
        other = rclpy_node(bg, "aqm_gid_other")
        pubs = [bg.node.create_publisher(PointStamped, "gid_test", loop_qos()),
                other.create_publisher(PointStamped, "gid_test", loop_qos())]
        deadline = time.monotonic() + 10.0
        while sub.get_publisher_count() < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(6):
            msg = PointStamped()
            msg.point.x = float(k)
            pubs[k % 2].publish(msg)
        while len(got) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [x for x, _ in got] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        gids = [i["publisher_gid"] for _, i in got]
        assert gids[0::2] == [gids[0]] * 3 and gids[1::2] == [gids[1]] * 3 and gids[0] != gids[1]
        assert [i["publication_sequence_number"] for _, i in got] == [1, 1, 2, 2, 3, 3]
        endpoints = {bytes(e.endpoint_gid)[:16] for e in bg.node.get_publishers_info_by_topic("/gid_test")}
        assert set(gids) == endpoints
        other.destroy_node()
        bg.node.destroy_subscription(sub)
    finally:
        bg.close()


def rclpy_node(bg: BackgroundNode, name: str):
    import rclpy

    node = rclpy.create_node(name, context=bg.context)
    bg.executor.add_node(node)
    return node



# ------------------------------------------------------------------ the whole sequence
def fifty_retunes(answers: list):
    """An event action: 50 concurrent ~/retune calls on the run's own node; every answer kept."""
    def action(run) -> str:
        from std_srvs.srv import Trigger

        from aqm_tuner.node import service_qos

        # the restarted tuner is up once its adopted design is pushed (a killed tuner's service
        # stays in the graph for the DDS lease, so wait_for_service alone proves nothing)
        deadline = time.monotonic() + 30.0
        while run._generation != (2.0, 1.0) and time.monotonic() < deadline:
            time.sleep(0.05)
        client = run.ros.node.create_client(Trigger, "/aqm_tuner/retune", qos_profile=service_qos())
        if not client.wait_for_service(timeout_sec=30.0):
            return "the retune service did not appear"
        # one call answered first: the new client is matched with the new tuner's server (a
        # request sent before the match is lost; DDS discovery on a loaded machine can lag)
        for _ in range(10):
            first = client.call_async(Trigger.Request())
            if wait_future(first, 3.0):
                break
        else:
            return "the retune service never answered"
        futures = [client.call_async(Trigger.Request()) for _ in range(50)]
        deadline = time.monotonic() + 60.0
        while not all(f.done() for f in futures) and time.monotonic() < deadline:
            time.sleep(0.01)
        answers.extend(f.result() for f in futures if f.done())
        return f"{len(answers)} answered, {sum(a.success for a in answers)} designed"
    return action


def stall(node: str, seconds: float):
    def action(run) -> str:
        pid = run.procs[node].pid
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)
        return f"SIGSTOP {seconds:g} s, SIGCONT"
    return action


def noting_when_done(event: Event, done: dict) -> Event:
    """``event``; ``done["at"]``: the wall clock (epoch s, as the nodes' logs) when it returned."""
    def action(run) -> str:
        outcome = event.action(run)
        done["at"] = time.time()
        return outcome
    return Event(event.at, event.label, action)


def repush_awaited(at: float, repush: dict) -> Event:
    """At ``at`` (the plant paused): wait until the tuner's log says it pushed to the controller
    restarted at ``repush["at"]``; ``repush["wall"]``: how long after that restart [s]."""
    import re

    line = re.compile(r"^\[INFO\] \[(\d+\.\d+)\] \[aqm_tuner\]: pushed generation ")

    def action(run) -> str:
        log = run.procs["aqm_tuner"].log_path
        while time.time() - repush["at"] < 30.0:
            stamps = [float(m.group(1)) for m in map(line.match, log.read_text().splitlines()) if m]
            later = [s for s in stamps if s >= repush["at"]]
            if later:
                repush["wall"] = later[0] - repush["at"]
                return f"re-pushed {repush['wall']:.1f} s after the restart"
            time.sleep(0.05)
        return "not re-pushed within 30 s of the restart"
    return Event(at, "the tuner's re-push", action, pause=True)


def segments(mcap):
    """The recording in log order, split at the plant's restart: per plant run, the telemetry
    and the controller states as lists of key/value dicts (with their stamps)."""
    from aqm_bringup.recorder import read_mcap
    from aqm_common.interfaces import diagnostic_values

    tel, states = [[]], [[]]
    for topic, _, msg in read_mcap(mcap):
        if topic == "/aqm_plant/telemetry":
            v = diagnostic_values(msg)
            if tel[-1] and v["samples"] < tel[-1][-1]["samples"]:
                tel.append([])
            tel[-1].append(v)
        elif topic == "/aqm_pid_controller/state":
            v = diagnostic_values(msg)
            if states[-1] and v["t"] < states[-1][-1]["t"] - 5.0:
                states.append([])
            states[-1].append(v)
    return tel, states


def column(rows, key):
    return np.array([r[key] for r in rows])


@pytest.mark.slow
def test_the_probes_fault_sequence_on_one_lockstep_loop(ros_env, tmp_path):
    """Issue 18's live fault sequence as one integration test on a lockstep loop: every fault
    the probe tried, in one run, and the recording read back."""
    from aqm_tuner.design import design
    from aqm_tuner.params import TUNER_PARAMS, controller_values, design_kwargs

    duration, second = 50.0, 25.0
    # the default lockstep_timeout (1 s): with 0.25 s the restart of the tuner (a new process
    # and its discovery, on 2 cores) once delayed an answer into a miss
    over = {"aqm_plant": {"duration": duration, "lockstep_timeout": 1.0}}
    answers: list = []
    defaults = {s.name: s.default for s in TUNER_PARAMS}
    want50 = controller_values(design(**design_kwargs(defaults)).to_dict(), defaults)
    want40 = controller_values(design(**design_kwargs({**defaults, "N": 40.0})).to_dict(),
                               {**defaults, "N": 40.0})
    repush: dict = {}
    probe = Probe(int(ros_env["ROS_DOMAIN_ID"]))
    events = stray_events(probe, (11.0, 11.5, 12.0)) + [
        retune_event(14.0, {"N": 40.0}),
        restart_event(18.0, "aqm_tuner", down=0.5),
        # pausing: the plant holds simulated time while the calls are answered
        Event(22.0, "50 concurrent retunes", fifty_retunes(answers), pause=True),
        Event(27.0, "stall of the plant", stall("aqm_plant", 2.0)),
        noting_when_done(restart_event(31.0, "aqm_pid_controller", down=0.5), repush),
        # the plant holds until the tuner re-pushed to the restarted controller (discovery can
        # take a heartbeat, 3 s: the loop would run on past the plant's restart meanwhile)
        repush_awaited(36.0, repush),
        restart_event(40.0, "aqm_plant", down=0.5, duration=second),
    ]
    started = time.monotonic()
    try:
        run = StackRun(CONFIG, tmp_path, ros_env, overrides=over, duration=duration, events=events,
                       log=lambda line: None)
        outcome = run.run()
    finally:
        probe.close()
    wall = time.monotonic() - started
    print(f"fault sequence: {wall:.1f} s wall; " + "; ".join(f"{e.label}: {e.outcome}" for e in outcome.events))
    assert [e.outcome for e in outcome.events[1:5]] == ["sent 10 s in the past (stamp " +
                                                        outcome.events[1].outcome.split("(stamp ")[1],
                                                        outcome.events[2].outcome, outcome.events[3].outcome,
                                                       "accepted"]
    assert all(e.outcome.startswith("sent") for e in outcome.events[1:4]), \
        [e.outcome for e in outcome.events[:4]]
    tel, states = segments(outcome.mcap)
    assert len(tel) == 2 and len(states) == 2, (len(tel), len(states))
    first, later = states

    # 1. the strays: counted, ignored, no integrator wipe: until the tuner's restart the run
    #    equals aqm simulate (with the same retune) bit for bit
    config = load_stack_config(CONFIG, over)
    ref = simulate(config, retunes=[(14.0, {"N": 40.0})]).trace
    t1 = column(tel[0], "t")
    upto = t1 < 18.0
    n = int(np.count_nonzero(upto))
    assert np.array_equal(column(tel[0], "q")[:n], ref["q"][:n])
    assert np.array_equal(column(tel[0], "p")[:n], ref["p_plant"][:n] if "p_plant" in ref else ref["p"][:n]) \
        or np.array_equal(column(tel[0], "p")[1:n], ref["p"][:n - 1])
    # (the counters start again with the restarted controller at 31 s.) A stray is foreign while
    # the plant's stream runs; one that still came late (repaired at a heartbeat, 3 s) would
    # land in the retune's pause at 14 s, after a silence of the plant longer than the lock's
    # 1 s: it is then held (answered with the held p, never given to the law) and the plant's
    # next sample takes its stream back at once (test_streams.py). Either way no stray reached
    # the law (bit for bit above).
    pre = column(first, "t") < 31.0
    foreign, held = column(first, "foreign_samples")[pre], column(first, "held_samples")[pre]
    assert foreign.max() + held.max() == 3.0, (foreign.max(), held.max())
    assert column(first, "resets").max() == 0.0
    # 2. no lost samples counted, anywhere (per stream; the strays' sequence numbers never enter)
    assert column(first, "lost_samples").max() == 0.0 and column(later, "lost_samples").max() == 0.0

    # 3. no silent overwrite of gains: from the retune on, the controller ran the N = 40 design
    #    (the restarted tuner adopted it; the 50 retunes designed it again), never the params
    #    file's N = 50 design again
    kp = np.concatenate([column(first, "kp"), column(later, "kp")])
    t_all = np.concatenate([column(first, "t"), column(later, "t") + 1e6])   # later: after
    after_retune = t_all >= 14.0
    # the controller restarted at 31 s runs its own start-up gains until the tuner re-pushes
    # (a watch period, 0.2 s, once discovery has matched the tuner's parameter client with the
    # new controller: docs/stack.md; bounded in wall time, as the event measured it: in lockstep
    # the loop runs 5-15 simulated s per wall s); those samples are the restarted process's first
    tuned = np.abs(kp / want40["kp"] - 1.0) < 1e-6
    own = np.flatnonzero(after_retune & ~tuned)
    if own.size:
        repushed = np.flatnonzero(tuned & (np.arange(kp.size) > own[0]))[0]
        assert np.all((t_all[own] >= 31.0) & (own < repushed)), t_all[own]
        assert np.all(kp[own] == 3.845e-3)         # the controller's own start-up kp
    assert repush.get("wall", math.inf) < 10.0, outcome.events[-2].outcome
    assert np.all(t_all[own] < 36.0)
    assert not np.any(kp[after_retune] == want50["kp"])
    assert "adopting that network" in outcome.logs["aqm_tuner"].read_text()

    # 4. the 50 concurrent retunes: every one answered, one designed at a time, the rest busy
    assert len(answers) == 50
    busy = [a.message for a in answers if not a.success]
    assert all(m.startswith("busy: design ") and m.endswith(" in progress") for m in busy), busy
    assert sum(a.success for a in answers) >= 1

    # 5. the stall of the plant (lockstep): simulated time stood still, nothing stale (the
    #    controller runs on the plant's clock); the plant's own stall is no miss, but answers
    #    its stopped reader dropped come with the writer's next heartbeat, so a few samples
    #    right after it can miss (as after a cut link, docs/stack.md); the other misses are
    #    the controller's restart, and at most two in the tuner's (its kill at 18 s; its new
    #    process starts while the plant holds at 22 s for the 50 retunes): a process SIGKILLed
    #    while it holds a lock of Fast DDS's shared-memory transport stalls every send of the
    #    other participants for 1 s and then about 2 s more, and a stall of the controller
    #    alone is a miss of the plant's (docs/stack.md, "A killed node and the others' sends",
    #    measured with bench/bench_kill.py)
    assert column(first, "failsafe_entries").max() == 0.0
    misses = column(tel[0], "lockstep_misses")
    t_miss = t1[1:][np.diff(misses) > 0]
    at_tuner = (t_miss >= 18.0) & (t_miss < 23.0)
    assert np.count_nonzero(at_tuner) <= 2, t_miss
    assert t_miss.size >= 1 and np.all(at_tuner | ((t_miss >= 27.0) & (t_miss < 28.0)) | (t_miss >= 31.0)), t_miss
    assert np.any(t_miss >= 31.0)

    # 6. the controller's restart: it took over from the plant's p in force
    takeover = column(first, "takeover_p")
    assert np.any(np.isfinite(takeover[column(first, "t") >= 31.0]))

    # 7. the plant's restart: a new stream (locked after the old one fell silent), its own
    #    backward jump persisted, so the law was reset once, at the new run
    assert later[-1]["stream_locks"] == 2.0 and later[-1]["resets"] == 1.0
    assert later[-1]["held_samples"] == 2.0
    assert tel[1][-1]["samples"] == second / T

    # 8. and the loop is still regulated: within 5 % of q0 after the strays, the retune, the
    #    tuner's restart and the 50 retunes (before the stall), and at the end of the restarted
    #    plant's run. (After the controller's restart the re-push of the tuner's gains once
    #    stepped p by the change of p_ff, 0 -> 0.125, and q dipped to 63; since issue 17 a gain
    #    change re-bases the integral and p stays continuous.)
    for rows, t_end in ((tel[0], 27.0), (tel[1], second)):
        t, q = column(rows, "t"), column(rows, "q")
        last = (t >= t_end - 6.0) & (t < t_end)
        assert np.max(np.abs(q[last] - 100.0)) <= 5.0, (t_end, q[last].min(), q[last].max())
    assert all(rc == 0 for rc in outcome.returncodes.values()), outcome.returncodes
