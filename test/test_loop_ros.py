"""The full ROS closed loop: three node processes, every topic recorded to MCAP, asserts
on the recording (issue 5's integration tests 1-5; the colcon route is test_colcon_route.py).

Each test runs the stack through :class:`aqm_bringup.orchestrate.StackRun`, the engine
of ``aqm run``, in lockstep sim time on the paper's example (controller tuned on
N=50, C=300, Tp=0.2; real plant N=40, C=250, Tp=0.3; q0=100).
"""

import math
from pathlib import Path

import numpy as np
import pytest

from aqm_common.interfaces import CONTROLLER_NODE
from aqm_common.timeutil import ns_to_sec
from aqm_bringup.closed_loop import simulate
from aqm_bringup.metrics import loop_metrics
from aqm_bringup.orchestrate import StackRun, restart_event, retune_event
from aqm_bringup.stack_config import find_config, load_stack_config
from aqm_bringup.trace import trace_from_mcap

pytestmark = pytest.mark.ros

CONFIG = find_config("paper_example.yaml")
Q0 = 100.0
T = 0.01          # sample period [s]
BAND = 0.05 * Q0  # +-5 % of q0


def run_stack(ros_env, out: Path, duration: float, events=(), overrides=None, single_process=False):
    """Run the stack; return (trace, outcome, config) of the recording.

    ``single_process``: the three nodes in the test's process on one executor (``aqm run
    --single-process``): the same topics, services and trajectory bit for bit
    (test_single_process.py), one process start-up and discovery instead of three, for
    the tests whose subject is not the process topology."""
    over = {"aqm_plant": {"duration": duration, **(overrides or {}).get("aqm_plant", {})}}
    for node, vals in (overrides or {}).items():
        if node != "aqm_plant":
            over[node] = dict(vals)
    config = load_stack_config(CONFIG, over)
    lines = []
    stack = StackRun(CONFIG, out, ros_env, overrides=over, events=list(events),
                     duration=duration, log=lines.append, single_process=single_process)
    outcome = stack.run()
    return trace_from_mcap(outcome.mcap), outcome, config


def gains(trace) -> np.ndarray:
    return np.stack([trace["ctl.kp"], trace["ctl.ki"], trace["ctl.kd"]], axis=1)


def design_gains(design: dict) -> tuple[float, float, float]:
    g = design["gains"]
    return g["Kp"], g["Ki"], g["Kd"]


@pytest.fixture(scope="module")
def default_run(tmp_path_factory, ros_env_factory):
    out = tmp_path_factory.mktemp("default_run")
    return run_stack(ros_env_factory(out / "roslog"), out, duration=40.0)


def test_default_loop_converges_and_every_sample_is_recorded(default_run):
    trace, outcome, config = default_run
    n = int(round(40.0 / T))
    # every sample: count = duration / sample period, exact stamps, no gaps, monotonic
    assert len(trace) == n
    assert np.array_equal(trace["t"], np.array([ns_to_sec(k * 10_000_000) for k in range(n)]))
    assert outcome.counts["/queue_length"] == n and outcome.counts["/mark_probability"] == n
    assert outcome.counts["/aqm_plant/telemetry"] == n and outcome.counts["/aqm_pid_controller/state"] == n
    assert np.all(np.isfinite(trace["p"])), "a sample without its answer"
    assert trace["lockstep_misses"][-1] == 0.0
    # p stays in [0, 1]
    assert trace["p"].min() >= 0.0 and trace["p"].max() <= 1.0
    # converges: after the settling time the queue stays within +-5 % of q0
    m = loop_metrics(trace["t"], trace["q"], Q0)
    assert math.isfinite(m["settling_time"]) and m["settling_time"] < 30.0, m
    after = trace["t"] >= m["settling_time"]
    assert np.max(np.abs(trace["q"][after] - Q0)) <= BAND
    # the controller ran the tuner's design from the first sample on
    assert len(trace.designs) == 1
    assert np.all(gains(trace) == np.array(design_gains(trace.designs[0][1])))
    assert all(rc == 0 for rc in outcome.returncodes.values()), outcome.returncodes


def test_lockstep_ros_run_equals_in_process_simulation(default_run):
    trace, _, config = default_run
    ref = simulate(config).trace
    assert len(ref) == len(trace)
    # bit-identical: same floating-point operations in the same order
    assert np.array_equal(ref["q"], trace["q"]), np.max(np.abs(ref["q"] - trace["q"]))
    assert np.array_equal(ref["p"], trace["p"])
    assert np.array_equal(ref["W"], trace["W"])


def test_retune_mid_run_changes_all_gains_on_one_sample_and_reconverges(ros_env, tmp_path):
    # the real network changes at t = 15 s; the operator retunes for it at the same time
    plant = {"scenario": "steps", "step_N_times": [15.0], "step_N_values": [60.0]}
    retune = {"N": 60.0, "C": 250.0, "Tp": 0.3}
    trace, outcome, config = run_stack(ros_env, tmp_path, 45.0, events=[retune_event(15.0, retune)],
                                       overrides={"aqm_plant": plant}, single_process=True)
    assert outcome.events[0].outcome == "accepted"
    assert len(trace.designs) == 2
    first, second = (design_gains(d) for _, d in trace.designs)
    g = gains(trace)
    changed = np.flatnonzero(np.any(g[1:] != g[:-1], axis=1)) + 1
    assert changed.size == 1, "the gains changed more than once"
    k = changed[0]
    # all three gains changed on the same sample, to exactly the tuner's new design
    assert np.all(g[:k] == np.array(first)) and np.all(g[k:] == np.array(second))
    assert np.all(g[k - 1] != g[k])
    # in lockstep the plant paused at t = 15 s for the retune: the new gains act from
    # exactly that sample on
    assert trace["t"][k] == 15.0
    assert outcome.events[0].applied_at == 15.0
    # and the loop re-converges on the changed plant
    last = trace["t"] >= 35.0
    assert np.max(np.abs(trace["q"][last] - Q0)) <= BAND
    assert trace["N"][-1] == 60.0
    # a retune at an exact simulated time makes the run reproducible: aqm simulate with
    # the same retune gives the same trajectory, bit for bit
    ref = simulate(config, retunes=[(15.0, retune)]).trace
    assert np.array_equal(ref["q"], trace["q"]) and np.array_equal(ref["p"], trace["p"])


def test_bad_retunes_are_refused_and_the_loop_is_undisturbed(ros_env, tmp_path):
    bad = [{"N": 0.0}, {"C": -1.0}, {"Tp": math.nan}, {"N": 2000.0, "C": 250.0, "Tp": 0.3}]
    events = [retune_event(12.0 + i, v) for i, v in enumerate(bad)]
    trace, outcome, _ = run_stack(ros_env, tmp_path, 35.0, events=events, single_process=True)
    reasons = [e.outcome for e in outcome.events]
    assert all(r.startswith("refused: ") for r in reasons), reasons
    assert "N = 0.0" in reasons[0] and "> 0" in reasons[0]
    assert "C = -1.0" in reasons[1]
    assert "Tp = nan" in reasons[2]
    assert "p0" in reasons[3] and "> 1" in reasons[3]
    # the controller kept its gains, no new design was published, the loop is undisturbed
    assert len(trace.designs) == 1
    assert np.all(gains(trace) == np.array(design_gains(trace.designs[0][1])))
    after = trace["t"] >= 20.0
    assert np.max(np.abs(trace["q"][after] - Q0)) <= BAND


def test_controller_killed_and_restarted_mid_run(ros_env, tmp_path):
    # the default lockstep_timeout (1 s): with 0.25 s an answer that a loaded machine delayed
    # that long around the kill counted as a miss, and the first miss was then an answered one
    overrides = {"aqm_plant": {"lockstep_timeout": 1.0}}
    trace, outcome, _ = run_stack(ros_env, tmp_path, 45.0,
                                  events=[restart_event(15.0, CONTROLLER_NODE, down=1.0)],
                                  overrides=overrides)
    assert "restarted" in outcome.events[0].outcome
    # the plant went on with the last p while the controller was away
    misses = trace["lockstep_misses"]
    assert misses[-1] >= 2.0
    missed = np.flatnonzero(np.diff(misses) > 0)      # samples not answered in time
    first = missed[0]
    assert trace["t"][first] >= 15.0
    assert math.isnan(trace["p"][first])              # the dead controller never answered it
    # the plant kept the p it had (p_plant[k] is the p in force up to t_k)
    assert trace["p_plant"][first + 1] == trace["p_plant"][first]
    assert len(trace) == int(round(45.0 / T))        # and went on: no sample lost
    # the tuner re-pushed its design to the new controller, and the loop recovered
    design = np.array(design_gains(trace.designs[-1][1]))
    g = gains(trace)
    assert np.all(g[-1] == design)
    restored = np.flatnonzero(np.all(g == design, axis=1) & (trace["t"] > trace["t"][missed[-1]]))
    assert restored.size > 0
    last = trace["t"] >= 38.0
    assert np.max(np.abs(trace["q"][last] - Q0)) <= BAND
    assert all(rc == 0 for rc in outcome.returncodes.values()), outcome.returncodes
