"""``aqm simulate`` and ``aqm run`` as a user runs them: exit status, JSON, files, Ctrl-C."""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aqm_bringup.trace import trace_from_mcap
from aqm_common.jsonutil import loads as strict_loads

AQM = str(Path(sys.executable).parent / "aqm")


def aqm(args, env=None, timeout=300):
    return subprocess.run([AQM, *args], env=env, capture_output=True, text=True, timeout=timeout)


def test_simulate_json_and_plot(tmp_path):
    out = aqm(["simulate", "--duration", "30", "--json", "--out", str(tmp_path)])
    assert out.returncode == 0, out.stderr
    doc = strict_loads(out.stdout)
    g = doc["design"]["gains"]
    assert g["Kp"] > 0 and g["Ki"] > 0
    m = doc["metrics"]
    assert m["samples"] == 3000 and abs(m["steady_state_error"]) < 1.0
    assert Path(doc["outputs"]["plot"]).is_file()
    assert [r["controller"] for r in doc["paper_comparison"]] == [
        "tuner's design", "paper's optimum (r1 = 3.15)", "paper's remark point (r1 = 1)"]


def test_simulate_table(tmp_path):
    out = aqm(["simulate", "--duration", "10", "--out", str(tmp_path), "--law", "red",
               "--set", "aqm_pid_controller.red.min_th=50", "--set", "aqm_pid_controller.red.max_th=150"])
    assert out.returncode == 0, out.stderr
    assert "settling_time" in out.stdout and "== tuning" in out.stdout


@pytest.fixture
def bad_files(tmp_path):
    (tmp_path / "binary.yaml").write_bytes(Path(sys.executable).resolve().read_bytes()[:400])
    (tmp_path / "tuner_n.yaml").write_text("aqm_tuner:\n  ros__parameters:\n    N: 1e308\n")
    return tmp_path


@pytest.mark.parametrize("args, text", [
    (["--set", "aqm_plant.N=-1"], "N = -1.0 is out of range"),
    (["--set", "aqm_plant.sample_period=0.0105"], "sample_period = 0.0105"),
    (["--config", "nope.yaml"], "not found"),
    (["--set", "aqm_tuner.coefficient=paper"], "did you mean 'coefficients'"),
    (["--config", "{d}/binary.yaml"], "is a binary file"),
    (["--config", "{d}/tuner_n.yaml"], "N = 1e+308"),
    (["--duration", "0.001"], "duration = 0.001 s is out of range"),
    (["--set", "aqm_tuner.retune.band_N=0"], "retune.band_N = 0.0 is out of range: must be in (0, 10]"),
    (["--adapt", "--retune-at", "5", "--N", "60"], "--retune-at with the tuner's adapt = true"),
])
def test_bad_input_is_refused_before_anything_starts(tmp_path, bad_files, args, text):
    for verb in ("simulate", "run"):
        out_dir = tmp_path / f"out-{verb}"
        out = aqm([verb, "--out", str(out_dir), *(a.format(d=bad_files) for a in args)])
        assert out.returncode == 2, (verb, out.stdout, out.stderr)
        assert out.stderr.count("\n") == 1 and out.stderr.startswith("error: ") and text in out.stderr
        assert out.stdout == "" and not out_dir.exists(), "something started or was written"


def test_run_adapt_is_one_loop(tmp_path):
    """A self-tuning lockstep run holds its plant at the tuner's decisions: one loop only."""
    out_dir = tmp_path / "out"
    out = aqm(["run", "--adapt", "--loops", "2", "--out", str(out_dir)])
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "--loops = 2 with the tuner's adapt = true" in out.stderr and not out_dir.exists()


def test_run_retune_flags_need_a_time(tmp_path):
    out = aqm(["run", "--N", "60", "--out", str(tmp_path)])
    assert out.returncode == 2 and "--retune-at" in out.stderr


@pytest.mark.ros
def test_run_json(ros_env, tmp_path):
    out = aqm(["run", "--duration", "15", "--json", "--out", str(tmp_path), "--retune-at", "5", "--N", "60",
               "--domain-id", ros_env["ROS_DOMAIN_ID"]], env=ros_env)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = strict_loads(out.stdout)
    assert doc["design"]["gains"]["Kp"] > 0
    assert doc["samples_recorded"] == 1500
    # the ROS lockstep loop reproduces the in-process simulation exactly, retune included
    assert doc["max_abs_dq_vs_simulate"] == 0.0
    for key in ("recording", "plot", "summary"):
        assert Path(doc["outputs"][key]).is_file(), key
    assert len(trace_from_mcap(doc["outputs"]["recording"])) == 1500
    assert "[####" in out.stderr  # progress went to stderr with --json
    # every design of the run, each with the time its gains went live (issue 9.11)
    first, second = doc["designs"]
    assert first["live_from"] == 0.0 and second["live_from"] == 5.0
    assert second["design"]["gains"] != first["design"]["gains"]
    assert [e["outcome"] for e in doc["events"]] == ["accepted"] and doc["events"][0]["applied_at"] == 5.0
    # one q_ref rule: the controller's q_ref, as aqm simulate reports it
    sim = aqm(["simulate", "--duration", "15", "--json", "--no-plot", "--retune-at", "5", "--N", "60"])
    ref = strict_loads(sim.stdout)
    assert doc["q_ref"] == ref["q_ref"] == 100.0
    assert doc["metrics"] == ref["metrics"]
    assert [d["design"]["gains"] for d in doc["designs"]] == [d["design"]["gains"] for d in ref["designs"]]
    assert [d["live_from"] for d in ref["designs"]] == [0.0, 5.0]
    summary = strict_loads(Path(doc["outputs"]["summary"]).read_text())
    assert summary["designs"] == doc["designs"] and summary["metrics"] == doc["metrics"]
    # the designs are the same JSON objects as `aqm simulate --json` reports, types and
    # values (only the design's wall time differs), in the output and in summary.json

    def canonical(design):
        return json.dumps({k: v for k, v in design.items() if k != "seconds"}, sort_keys=True)

    for got, want in zip(doc["designs"], ref["designs"], strict=True):
        assert canonical(got["design"]) == canonical(want["design"])
    assert canonical(summary["design"]) == canonical(ref["design"])
    assert isinstance(doc["design"]["stable"], bool) and isinstance(doc["design"]["r1_range"], list)


#: the step scenario (config/steps.yaml) compressed: N 40 -> 60 at 6 s, C 250 -> 400 at 14 s,
#: Tp 0.3 -> 0.5 at 22 s, 30 s in all; the tuner is told the first network
SHORT_STEPS = ["--config", "steps.yaml", "--duration", "30", "--set", "aqm_plant.step_N_times=[6.0]",
               "--set", "aqm_plant.step_C_times=[14.0]", "--set", "aqm_plant.step_Tp_times=[22.0]"]


@pytest.mark.ros
def test_run_adapt_retunes_by_itself_and_equals_the_in_process_loop(ros_env, tmp_path):
    """Issue 17: `aqm run --adapt` on the step scenario: the tuner estimates the network from the
    plant's telemetry and retunes by itself once per step; the recording holds the estimates
    (~/network_estimate), every retune's result naming its estimated network, and the gains
    going live; holding the lockstep plant at each decision, the ROS loop equals the
    in-process adaptive loop bit for bit (q, the designs, the estimates)."""
    import numpy as np

    from aqm_bringup.closed_loop import simulate
    from aqm_bringup.stack_config import find_config, load_stack_config

    out = aqm(["run", *SHORT_STEPS, "--adapt", "--json", "--no-plot", "--out", str(tmp_path),
               "--domain-id", ros_env["ROS_DOMAIN_ID"]], env=ros_env)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = strict_loads(out.stdout)
    assert doc["samples_recorded"] == 3000 and doc["max_abs_dq_vs_simulate"] == 0.0
    designs = doc["designs"]
    assert [d["why"].split(" (")[0] for d in designs] == ["start-up"] + ["adaptive retune"] * 3
    truth = [(40.0, 250.0, 0.3), (60.0, 250.0, 0.3), (60.0, 400.0, 0.3), (60.0, 400.0, 0.5)]
    for d, net, step in zip(designs, truth, (0.0, 6.0, 14.0, 22.0)):
        op = d["design"]["operating_point"]
        assert (op["N"], op["C"]) == pytest.approx(net[:2], rel=0.05) and op["Tp"] == pytest.approx(net[2], rel=0.12)
        assert step <= d["live_from"] <= step + 5.0 and d["live_from"] == pytest.approx(d["seen_at"], abs=0.011)
        if step:
            assert f"N = {op['N']:.4g}, C = {op['C']:.4g} packets/s, Tp = {op['Tp']:.4g} s" in d["why"]
    trace = trace_from_mcap(doc["outputs"]["recording"])
    assert trace.counts["/aqm_tuner/network_estimate"] == 300        # every 0.1 s
    config = load_stack_config(find_config("steps.yaml"), {
        "aqm_plant": {"duration": 30.0, "step_N_times": [6.0], "step_C_times": [14.0],
                      "step_Tp_times": [22.0]}, "aqm_tuner": {"adapt": True}})
    ref = simulate(config).trace
    assert np.array_equal(ref["q"], trace["q"]) and np.array_equal(ref["ctl.kp"], trace["ctl.kp"])
    assert [d[1]["gains"] for d in ref.designs] == [d["design"]["gains"] for d in designs]
    have = np.isfinite(trace["est.t"])                                # the rows with an estimate
    assert have.sum() == 300 and np.array_equal(trace["est.t"][have], trace["t"][have])
    for k in ("N", "C", "Tp", "N_se", "Tp_state"):
        assert np.array_equal(trace["est." + k][have], ref["est." + k][have], equal_nan=True), k
    last = np.flatnonzero(have)[-1]
    assert trace["est.N"][last] == pytest.approx(60.0, rel=0.02) and trace["est.Tp"][last] == pytest.approx(0.5, rel=0.02)


@pytest.mark.ros
def test_run_ctrl_c_stops_every_node(ros_env, tmp_path):
    proc = subprocess.Popen([AQM, "run", "--duration", "1000", "--out", str(tmp_path),
                             "--domain-id", ros_env["ROS_DOMAIN_ID"]], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        m = re.search(r"t =\s+([0-9.]+) /", line)
        if m and float(m.group(1)) >= 1.0:     # the loop is running: interrupt it
            break
    assert any("started aqm_plant" in ln for ln in lines), "".join(lines)
    pids = [int(m.group(1)) for ln in lines for m in [re.search(r"\(pid (\d+)\)", ln)] if m]
    assert len(pids) == 3
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(60)
    err = proc.stderr.read()
    assert rc == 130, err
    assert "interrupted" in err
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists() or _zombie(pid), f"node {pid} still running"
    # the recording was closed properly and holds the samples up to the interrupt
    assert len(trace_from_mcap(tmp_path / "run.mcap")) >= 100


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True
