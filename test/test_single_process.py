"""``aqm run --single-process`` against the three-process default: the same trajectory bit
for bit, every queue sample and answer recorded, decimated telemetry and state included;
``aqm run --loops K`` records every loop completely."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aqm_bringup.recorder import read_mcap
from aqm_bringup.trace import trace_from_mcap
from aqm_common.jsonutil import loads as strict_loads

AQM = str(Path(sys.executable).parent / "aqm")
DURATION, T = 8.0, 0.01
STEPS = int(DURATION / T)


def run(tmp_path, ros_env, name, *flags):
    out = tmp_path / name
    got = subprocess.run([AQM, "run", "--duration", str(DURATION), "--json", "--no-plot", "--out", str(out),
                          "--retune-at", "4", "--N", "60", "--domain-id", ros_env["ROS_DOMAIN_ID"], *flags],
                         env=ros_env, capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr[-3000:]
    return strict_loads(got.stdout), out / "run.mcap"


def counts(mcap, prefix=""):
    n: dict[str, int] = {}
    for topic, _t, _m in read_mcap(mcap):
        n[topic] = n.get(topic, 0) + 1
    return {k[len(prefix):]: v for k, v in n.items() if k.startswith(prefix)}


def trajectory(mcap, namespace=""):
    """(stamp, q) of every queue sample and (stamp, p) of every answer, in recorded order."""
    q, p = [], []
    for topic, _t, m in read_mcap(mcap):
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec if hasattr(m, "header") else None
        if topic == f"{namespace}/queue_length":
            q.append((stamp, m.point.x))
        elif topic == f"{namespace}/mark_probability":
            p.append((stamp, m.point.x))
    return np.array(q), np.array(p)


@pytest.mark.ros
def test_single_process_is_the_three_process_run_bit_for_bit(ros_env, tmp_path):
    three, three_mcap = run(tmp_path, ros_env, "three")
    single, single_mcap = run(tmp_path, ros_env, "single", "--single-process")
    fast, fast_mcap = run(tmp_path, ros_env, "fast", "--single-process",
                          "--set", "aqm_plant.telemetry_decimation=10",
                          "--set", "aqm_pid_controller.state_decimation=10")
    # each is the in-process loop exactly, the retune at t = 4 s included
    for doc in (three, single, fast):
        assert doc["max_abs_dq_vs_simulate"] == 0.0
        assert [d["live_from"] for d in doc["designs"]] == [0.0, 4.0]
    assert single["metrics"] == three["metrics"]
    q3, p3 = trajectory(three_mcap)
    for mcap in (single_mcap, fast_mcap):
        q, p = trajectory(mcap)
        # every queue sample and every answer, the same stamps and the same bits
        assert q.shape == p.shape == (STEPS, 2)
        assert np.array_equal(q[:, 0], q3[:, 0]) and np.array_equal(p[:, 0], p3[:, 0])
        assert q[:, 1].tobytes() == q3[:, 1].tobytes() and p[:, 1].tobytes() == p3[:, 1].tobytes()
    n3, n1, nf = counts(three_mcap), counts(single_mcap), counts(fast_mcap)
    for topic in ("/queue_length", "/mark_probability", "/aqm_plant/telemetry", "/aqm_pid_controller/state"):
        assert n3[topic] == n1[topic] == STEPS, topic
    # decimated: every 10th telemetry and state message, nothing else lost
    assert nf["/queue_length"] == nf["/mark_probability"] == STEPS
    assert nf["/aqm_plant/telemetry"] == nf["/aqm_pid_controller/state"] == STEPS // 10
    tf, t3 = trace_from_mcap(fast_mcap), trace_from_mcap(three_mcap)
    assert len(tf) == len(t3) == STEPS
    assert tf["q"][::10].tobytes() == t3["q"][::10].tobytes()


@pytest.mark.ros
def test_loops_are_recorded_completely_and_alike(ros_env, tmp_path):
    out = tmp_path / "loops"
    got = subprocess.run([AQM, "run", "--duration", "3", "--no-plot", "--no-compare", "--out", str(out),
                          "--loops", "3", "--domain-id", ros_env["ROS_DOMAIN_ID"]],
                         env=ros_env, capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr[-3000:]
    mcaps = sorted(out.glob("**/run.mcap"))
    assert mcaps
    trajectories = []
    for i in (1, 2, 3):
        ns = f"/router{i}"
        n = {}
        q = p = None
        for mcap in mcaps:
            for k, v in counts(mcap, ns).items():
                n[k] = n.get(k, 0) + v
            qq, pp = trajectory(mcap, ns)
            if len(qq):
                q, p = qq, pp
        assert n["/queue_length"] == n["/mark_probability"] == n["/aqm_plant/telemetry"] == 300, (ns, n)
        trajectories.append((q, p))
    # the same configuration in every loop: the same trajectory, bit for bit
    for q, p in trajectories[1:]:
        assert q.tobytes() == trajectories[0][0].tobytes() and p.tobytes() == trajectories[0][1].tobytes()
