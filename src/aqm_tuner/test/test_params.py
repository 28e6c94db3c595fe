"""The tuner's parameter table and its cheap refusal rule (aqm_tuner.params.check)."""

import math

import pytest

from aqm_common.params import ParameterError, defaults, validate

from aqm_tuner.linear_model import DOMAIN
from aqm_tuner.params import DESIGN_KEYS, TUNER_PARAMS, check, controller_values, design_kwargs

SPECS = {s.name: s for s in TUNER_PARAMS}
VALUES = defaults(TUNER_PARAMS)


def test_defaults_pass_and_every_design_key_is_a_parameter():
    assert check(VALUES) is None
    assert set(DESIGN_KEYS) <= set(SPECS)
    kw = design_kwargs(VALUES)
    assert kw["w1"] == (tuple(VALUES["w1_num"]), tuple(VALUES["w1_den"]))


@pytest.mark.parametrize("changes, text", [
    ({"N": 1e308}, "no TCP equilibrium for N = 1e+308"),
    ({"N": 0.1}, "W0 = R0 C / N = 1600 packets is out of range: must be in [sqrt(2), 100]"),
    ({"C": 1e308}, "W0 = R0 C / N = 4e+305 packets is out of range"),
    ({"q0": 1e308}, "R0 = q0/C + Tp = 3.33333e+305 s is out of range: must be in [0.01, 10] s"),
    ({"Tp": 9.9, "q0": 1e5}, "R0 = q0/C + Tp = 343.233 s is out of range"),
    ({"Tp": 0.0, "q0": 1e-4, "C": 1e3, "N": 1e-5}, "R0 = q0/C + Tp = 1e-07 s is out of range"),
    ({"sample_period": 1e-5}, "sample_period = 1e-05 s is out of range: must be 0"),
    ({"sample_period": 0.6}, "must be <= R0 = 0.533333 s"),
    ({"w1_den": (1.0, 0.0, 4.0)}, "poles on the imaginary axis"),
    ({"w2_num": (1e-6, 1.0)}, "w2 has a zero at |s| = 1e+06 rad/s: out of range"),
])
def test_refused_sets_name_the_value_and_the_range(changes, text):
    why = check({**VALUES, **changes})
    assert why is not None and text in why


def test_the_table_states_the_design_domain():
    """One table: latency's end is the spec's range (a closed range: also the ROS
    descriptor's); the other ends of the domain are cross-parameter or enforced by
    check() with this package's messages, and every description states them."""
    assert SPECS["latency"].max == DOMAIN.latency_max
    with pytest.raises(ParameterError, match="latency = 11.0 is out of range"):
        validate(SPECS["latency"], 11.0)
    assert f"[{DOMAIN.R0_min:g}, {DOMAIN.R0_max:g}] s" in SPECS["Tp"].describe()
    assert f"[-{DOMAIN.weight_coefficient_max:g}" in SPECS["w1_num"].describe()
    assert f"at most {DOMAIN.derivative_filter_max:g} s" in SPECS["derivative_filter_tc"].describe()
    why = check({**VALUES, "w1_num": (1e308, 1e308)})
    assert "coefficient 1e+308 is out of range: must be in [-1e+06, 1e+06]" in why
    why = check({**VALUES, "derivative_filter_tc": 20.0})
    assert "derivative_filter_tc = 20.0 is out of range: must be in [0, 10] s" in why


def test_controller_values_from_a_design_dict():
    d = {"gains": {"Kp": 1e-3, "Ki": 2e-3, "Kd": 3e-4}, "operating_point": {"p0": 0.19}}
    v = controller_values(d, VALUES)
    assert v == {"kp": 1e-3, "ki": 2e-3, "kd": 3e-4, "p_ff": 0.19, "q_ref": VALUES["q0"],
                 "derivative_filter_tc": VALUES["derivative_filter_tc"]}
    assert all(math.isfinite(x) for x in v.values())


def test_a_calibration_file_sets_the_network_and_the_plant_it_measured(tmp_path):
    """calibration_file: the measured network (calibration_network = measured) or the tuner's own N, C,
    Tp (told), the plant's gain, delay and noise described against it; q0 stays the tuner's; a refused
    file is a refused parameter naming the parameter, the field and its range."""
    import json
    from pathlib import Path

    from aqm_tuner.calibration import load_calibration
    from aqm_tuner.params import calibrated_values, design_inputs

    path = Path(__file__).resolve().parents[3] / "config" / "calibration" / "packet_example.json"
    cal = load_calibration(path)
    v = {**VALUES, "calibration_file": str(path)}
    m = calibrated_values(v)
    assert (m["N"], m["C"], m["Tp"]) == cal.network[:3] and m["q0"] == VALUES["q0"]
    assert {k: m[k] for k in ("gain_factor", "extra_delay", "noise_rms")} == cal.design_values()
    t = calibrated_values({**v, "calibration_network": "told"})
    assert (t["N"], t["C"], t["Tp"]) == (VALUES["N"], VALUES["C"], VALUES["Tp"])
    assert t["gain_factor"] == pytest.approx(cal.design_values(cal.told)["gain_factor"], rel=1e-12)
    assert calibrated_values(VALUES) is VALUES                     # no file: the values as they are
    assert design_inputs(v)["plant"].K == pytest.approx(cal.design_values()["gain_factor"] * cal.operating_point.K)
    assert check(v) is None and "calibration_file" in DESIGN_KEYS
    assert "calibration_file = 'none.json': calibration file 'none.json' does not exist" in check(
        {**VALUES, "calibration_file": "none.json"})
    doc = json.loads(path.read_text())
    doc["noise"]["noise_rms"]["value"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    assert "noise.noise_rms.value = -1.0 is out of range: must be in [0, 1e+06]" in check(
        {**VALUES, "calibration_file": str(tmp_path / "bad.json")})
