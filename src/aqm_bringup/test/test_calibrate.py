"""`aqm calibrate`: known coefficients recovered from the fluid plant, refused input, Ctrl-C, the files."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from aqm_bringup.calibrate import analyse, data_from_trace, fit_doubts, measure, plan_experiment, run_experiment
from aqm_bringup.cli import main
from aqm_tuner.calibration import load_calibration

FLUID = ["calibrate", "--model", "fluid", "--periods", "3"]


@pytest.mark.parametrize("g, told", [(0.8, ()), (1.3, ("--set", "aqm_tuner.N=50", "--set", "aqm_tuner.C=300",
                                                         "--set", "aqm_tuner.Tp=0.2"))])
def test_a_fluid_plant_of_known_gain_is_calibrated_within_3_percent(tmp_path, capsys, g, told):
    """The fluid plant with its gain scaled by g (fluid_gain_scale): the fitted gain factor, the
    one from the equilibrium (p0 / p) and the three-parameter fit's are g within 3 %, the extra
    delay 0 (the fluid model is the tuner's linearisation), the TCP pole the fluid model's; the
    network the router measured is the plant's (40, 250, 0.3), also when the tuner was told
    (50, 300, 0.2): the fits are relative to the measured one."""
    out = tmp_path / "cal.json"
    assert main([*FLUID, "--set", f"aqm_plant.fluid_gain_scale={g}", *told, "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(out.read_text())                    # stdout is the file
    cal = load_calibration(out)
    assert cal.gain_factor.value == pytest.approx(g, rel=0.03)
    assert cal.equilibrium["gain_factor"].value == pytest.approx(g, rel=0.01)
    assert cal.pole_fit["gain_factor"].value == pytest.approx(g, rel=0.03)
    assert cal.pole_fit["pole_factor"].value == pytest.approx(1.0, abs=0.05)
    assert abs(cal.fit_delay.value) < 0.01 and cal.extra_delay.value < 0.01
    assert cal.noise_rms.value < 1e-6                              # a deterministic plant
    assert cal.model == "fluid" and cal.plant_parameters == {"fluid_gain_scale": g}
    assert cal.network == pytest.approx((40.0, 250.0, 0.3, 100.0), rel=1e-3) and cal.frequency_response.periods == 3
    assert cal.told == ((50.0, 300.0, 0.2, 100.0) if told else (40.0, 250.0, 0.3, 100.0))
    assert cal.version == 2 and cal.plant_network == (40.0, 250.0, 0.3)
    assert cal.measured["keys"]["flows_seen"] == "published" and cal.measured["keys"]["served"] == "published"
    assert (tmp_path / "cal.png").stat().st_size > 20_000         # the Bode figure beside it


def test_a_known_delay_and_gain_are_recovered(tmp_path):
    """The router applies p 5 samples (50 ms) late: the fit finds that as extra delay."""
    plan = plan_experiment({"N": 40.0, "C": 250.0, "Tp": 0.3, "q0": 100.0, "model": "fluid", "seed": 1,
                            "periods": 3}, ["aqm_plant.fluid_gain_scale=1.2"])
    trace, excitation, t_ex, keys = run_experiment(plan, delay_samples=5)
    data = data_from_trace(trace, excitation, t_ex, discard=plan.discard, periods=plan.periods,
                           equilibrium=(plan.settle, plan.settle + plan.equilibrium))
    measured = measure(trace, plan, keys)
    # the router's measurement of the fluid plant: C and N exact, Tp = R - q/C within 1 ms
    assert measured["C"].value == pytest.approx(250.0, rel=1e-6) and measured["N"].value == pytest.approx(40.0)
    assert measured["Tp"].value == pytest.approx(0.3, abs=1e-3) and measured["Tp"].low <= 0.3 <= measured["Tp"].high
    cal = analyse(data, plan, measured=measured, software={"test": "1"})
    assert cal.gain_factor.value == pytest.approx(1.2, rel=0.03)
    assert cal.fit_delay.value == pytest.approx(0.05, abs=0.005)
    assert cal.fit_delay.low < 0.05 < cal.fit_delay.high
    # a trace with a sample missing would shift the periods: refused
    t = np.array(trace["t"])
    t[100:] += 0.01
    with pytest.raises(ValueError, match="the trace's samples are not 0.01 s apart \\(first at t = 0.99 s\\)"):
        data_from_trace({"t": t, "q": trace["q"], "p": trace["p"]}, excitation, t_ex, discard=1,
                        equilibrium=(plan.settle, plan.settle + plan.equilibrium))


@pytest.mark.parametrize("flags, message", [
    (["--periods", "1"], "periods = 1 is out of range: must be an integer in [2, 10000]"),
    (["--periods", "2.5"], "periods = 2.5 is not an integer"),
    (["--amplitude", "0.9"], "amplitude = 0.9 is out of range: must be in (0, 0.5]"),
    (["--amplitude", "nan"], "amplitude = nan is not finite"),
    (["--N", "-1"], "N = -1.0 is out of range: must be > 0"),
    (["--N", "1000"], "no TCP equilibrium for N = 1000.0"),
    (["--q0", "abc"], "q0 = 'abc' has the wrong type"),
    (["--model", "nope"], "--model = 'nope' is not allowed: must be one of fluid, flows, packet"),
    (["--lines", "40"], "--lines = 40 is out of range: must be <= "),
    (["--period", "10.005"], "--period = 10.005 s is not a whole number of sample_period = 0.01 s"),
    (["--pid-scale", "0"], "pid_scale = 0.0 is out of range: must be in (0, 1]"),
    (["--periods", "10000"], "the experiment would last"),
    (["--model", "flows", "--set", "aqm_plant.fluid_gain_scale=2"],
     "fluid_gain_scale = 2.0 applies to the fluid model only: must be 1 with model = 'flows'"),
    (["--config", "nope.yaml"], "config file 'nope.yaml' not found"),
    (["--set", "aqm_plant.nope=1"], "aqm_plant has no parameter 'nope'"),
    (["--show", "missing.json"], "calibration file 'missing.json' does not exist"),
    (["--from-record", "missing.npz"], "--from-record 'missing.npz' does not exist"),
])
def test_refused_input_exits_2_with_one_line(flags, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--model", "fluid", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err and "Traceback" not in err, err
    assert err.count("\n") == 1
    assert not (tmp_path / "results").exists()                     # nothing written


def test_show_checks_a_file_and_overlays_only_its_network(tmp_path, capsys):
    out = tmp_path / "a.json"
    assert main([*FLUID, "--out", str(out), "--no-plot"]) == 0
    capsys.readouterr()
    assert main(["calibrate", "--show", str(out), "--overlay", str(out), "--plot", str(tmp_path / "b.png")]) == 0
    text = capsys.readouterr().out
    assert "== calibration of the fluid plant: N = 40" in text and "design values: --gain-factor" in text
    assert (tmp_path / "b.png").stat().st_size > 20_000
    assert main([*FLUID, "--N", "50", "--C", "300", "--Tp", "0.2", "--overlay", str(out),
                 "--out", str(tmp_path / "c.json")]) == 2
    assert "one figure per network" in capsys.readouterr().err
    doc = json.loads(out.read_text())
    doc["version"] = 7
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    assert main(["calibrate", "--show", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert "version = 7 is not supported" in err and "Traceback" not in err


CALIBRATIONS = Path(__file__).resolve().parents[3] / "config" / "calibration"


@pytest.mark.parametrize("name, doubts", [("packet_example.json", 0), ("packet_robustness_slow.json", 0),
                                          ("packet_robustness.json", 2)])
def test_a_doubtful_fit_is_named_as_such(name, doubts, capsys):
    """The shipped calibrations: the robustness scenario's mean network with ns-3's timer (R0 = 1.2 s)
    gives a fit of +-62 % that disagrees with its equilibrium by 28 %; Linux's timer and the example
    give fits within 16 % that agree within 2 %. `--show` says so and what the equilibrium alone gives."""
    cal = load_calibration(CALIBRATIONS / name)
    assert len(fit_doubts(cal)) == doubts
    assert main(["calibrate", "--show", str(CALIBRATIONS / name), "--no-plot"]) == 0
    text = capsys.readouterr().out
    assert ("warning: the fit is not a usable plant description" in text) == bool(doubts)
    if doubts:
        assert "differ by 28 %" in text and "--gain-factor 2.009 --extra-delay 0" in text


def test_ctrl_c_exits_130_and_leaves_no_file(tmp_path):
    """Interrupted during the experiment: exit 130, and neither the calibration nor the figure nor a
    temporary file exists (each is written whole, then renamed)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "aqm_bringup.cli", *FLUID[:3], "--periods", "400",
                             "--out", str(tmp_path / "cal.json")], stderr=subprocess.PIPE, text=True,
                            env=env, cwd=tmp_path)
    deadline = time.monotonic() + 120
    for line in proc.stderr:                    # the first progress line: the experiment runs
        if line.lstrip().startswith("t =") or time.monotonic() > deadline:
            break
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130
    assert "interrupted" in rest and "Traceback" not in rest
    assert list(tmp_path.iterdir()) == []
