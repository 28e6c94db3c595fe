"""The README's claims that issue 18 (item 12) found wrong, checked against the code."""

import re
import subprocess
import sys
from pathlib import Path

import yaml

from aqm_common.params import parse_value_text

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
AQM = str(Path(sys.executable).parent / "aqm")


def test_no_bumpless_claim_for_gain_changes():
    """Gain changes step p by what the new gains imply and by Δp_ff until issue 17."""
    assert "bumpless" not in README.lower().replace("not bumpless", "")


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
