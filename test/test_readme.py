"""The README's claims that issue 18 (item 12) found wrong, checked against the code."""

import re
import subprocess
import sys
from pathlib import Path

import yaml

from aqm_common.params import parse_value_text

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
AQM = str(Path(sys.executable).parent / "aqm")


def test_the_bumpless_claim_is_what_the_pid_does():
    """Until issue 17 a gain change stepped p by the change of p_ff, and the README made no
    bumpless claim; now it claims one, with its limit (the integral's), and the law keeps it:
    p_ff and Kp pushed at a constant queue move p by Ki T e only, not by the 0.3 of p_ff."""
    from aqm_pid_controller import make_law

    text = " ".join(README.lower().split())
    assert "bumpless" in text and "within the integral's limits" in text
    law = make_law(dict(kp=3.8e-3, ki=1.5e-3, kd=2.1e-3, q_ref=100.0, p_ff=0.1))
    for k in range(50):
        law.update(1.0 + 0.01 * k, 104.0)
    p_before = law.p
    law.set_params({"p_ff": 0.4, "kp": 1.0e-3})
    assert abs(law.update(1.5, 104.0) - p_before - 1.5e-3 * 0.01 * 4.0) < 1e-12


def test_the_readme_metrics_block_is_what_the_loop_prints():
    """The example output's steady-state window line and rows are the loop's (aqm run and aqm
    simulate compute the same metrics from bit-identical trajectories)."""
    out = subprocess.run([AQM, "simulate", "--no-plot"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    header = next(line for line in out.stdout.splitlines() if line.startswith("== closed loop"))
    assert header in README
    for key in ("settling_time", "window_samples", "samples", "overshoot"):
        row = next(line for line in out.stdout.splitlines() if line.startswith(key + " "))
        assert re.search(re.escape(row.split()[0]) + r"\s+" + re.escape(row.split()[1]), README), row


def test_how_to_write_a_small_double_for_the_ros2_cli():
    """``ros2 param set`` reads values as YAML 1.1 (PyYAML): 1e-9 is a string, 1.0e-9 a double;
    ``aqm --set`` reads as rcl does: both are doubles. The README says to write 1.0e-9."""
    assert yaml.safe_load("1e-9") == "1e-9" and yaml.safe_load("1.0e-9") == 1e-9
    assert parse_value_text("1e-9") == 1e-9
    assert "ros2 param set /aqm_plant N 1.0e-9" in README
    assert "30051" not in README          # an exact count that varies from run to run
