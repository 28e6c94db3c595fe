"""The aqm_tuner node with the noise-aware design (issue 16): the calibration, the noise term and
the derivative filter chosen by the design; the filter it chose is pushed; refusals name the value
and the range (the refused start-ups are in test_tuner_node.py)."""

import json
from pathlib import Path

import pytest

from rosutil import Probe, start_node, wait_until

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from aqm_common.interfaces import diagnostic_values  # noqa: E402
from aqm_common.ros import latched_qos  # noqa: E402
from aqm_tuner.design import design  # noqa: E402
from aqm_tuner.params import TUNER_PARAMS, controller_values, design_inputs  # noqa: E402
from aqm_tuner.push import design_from_result  # noqa: E402

START = 60.0
PUSHED = ["kp", "ki", "kd", "p_ff", "q_ref", "derivative_filter_tc"]
DEFAULTS = {s.name: s.default for s in TUNER_PARAMS}
EXAMPLE_CALIBRATION = Path(__file__).resolve().parents[1] / "config" / "calibration" / "packet_example.json"
PROFILE = {"gain_factor": 1.34, "noise_rms": 8.2, "derivative_filter_min": 0.01,
           "derivative_filter_max": 1.0, "Tp": 0.7}


def test_the_filter_chosen_is_pushed_and_bad_values_are_refused(ros_env, tmp_path):
    values = {**DEFAULTS, **PROFILE}
    lib = design(**design_inputs(values)).to_dict()
    want = controller_values(lib, values)
    assert want["derivative_filter_tc"] != DEFAULTS["derivative_filter_tc"]
    with Probe(ros_env) as probe:
        probe.subscribe("/aqm_tuner/result", DiagnosticArray, qos=latched_qos())
        tuner = start_node("aqm_tuner", ros_env, tmp_path, params=PROFILE)
        ctl = start_node("aqm_pid_controller", ros_env, tmp_path)
        try:
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want,
                              START), tuner.output()
            def designs():
                with probe.lock:
                    msgs = [diagnostic_values(m) for _, m in probe.messages["/aqm_tuner/result"]]
                return [d for d in map(design_from_result, msgs) if d is not None]
            # the result is latched; the probe's reader can match after the push (discovery),
            # and it then gets the latest result only
            assert wait_until(lambda: designs(), START), tuner.output()
            d = designs()[-1]
            assert d["derivative_filter"]["chosen"] == want["derivative_filter_tc"]
            assert d["calibration"]["gain_factor"] == 1.34 and d["fluid"]["stable"]
            assert d["noise_rms"] == 8.2 and d["cost"] > d["psi"]
            for bad, text in (
                    ({"noise_rms": -1.0}, "noise_rms"),                     # the descriptor's range
                    ({"gain_factor": 20.0}, "gain_factor"),
                    ({"extra_delay": 11.0}, "extra_delay"),
                    ({"derivative_filter_min": 0.5, "derivative_filter_max": 0.1},
                     "derivative_filter_range = (0.5, 0.1) is out of range: must be (lo, hi) "
                     "with 0 < lo < hi <= 10 s"),
                    ({"sample_period": 0.0}, "noise_rms = 8.2 needs a digital loop"),
                    ({"decay": 0.1}, "is not supported")):
                res = probe.set_parameters("/aqm_tuner", bad, atomically=True)
                assert not res[0].successful and text in res[0].reason, (bad, res[0].reason)
            assert probe.get_parameters("/aqm_tuner", list(PROFILE)) == PROFILE
            assert probe.get_parameters("/aqm_pid_controller", PUSHED) == want
            # a calibration file: a bad one is refused naming its field; a good one designs for the
            # network the router measured, with the gain, delay and noise it measured (issue 16)
            bad = tmp_path / "bad.json"
            doc = json.loads(EXAMPLE_CALIBRATION.read_text())
            doc["fit"]["gain_factor"]["value"] = 500.0
            bad.write_text(json.dumps(doc))
            res = probe.set_parameters("/aqm_tuner", {"calibration_file": str(bad)}, atomically=True)
            assert not res[0].successful and "fit.gain_factor.value = 500.0 is out of range: must be in " \
                "[0.01, 100]" in res[0].reason and "calibration_file = " in res[0].reason, res[0].reason
            cal = {"calibration_file": str(EXAMPLE_CALIBRATION)}
            lib_cal = design(**design_inputs({**values, **cal})).to_dict()
            want_cal = controller_values(lib_cal, values)
            assert lib_cal["operating_point"]["N"] == pytest.approx(40.0)
            assert probe.set_parameters("/aqm_tuner", cal, atomically=True)[0].successful
            assert wait_until(lambda: probe.get_parameters("/aqm_pid_controller", PUSHED) == want_cal,
                              START), tuner.output()
        finally:
            ctl.stop()
            rc = tuner.stop()
    assert rc == 0, tuner.output()
    assert "Traceback" not in tuner.output()
