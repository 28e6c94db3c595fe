"""The calibration file: written, read back equal, and every bad field refused with its name and range."""

import copy
import json
import math

import numpy as np
import pytest

from aqm_common.jsonutil import dumps
from aqm_common.params import ParameterError
from aqm_tuner.calibration import (DESIGN_KEYS, VERSION, calibration_from_dict, load_calibration,
                                   make_calibration)
from aqm_tuner.identify import Estimate, FrequencyResponse, QueueNoise, fit_plant, odd_multisine, plant_response
from aqm_tuner.linear_model import operating_point

#: the network the router measured (the fits' reference) and the one the tuner was told
NETWORK = (40.0, 250.0, 0.304, 100.0)
TOLD = (50.0, 300.0, 0.2, 100.0)
MEASURED = {"N": Estimate(40.0, 0.25, 39.5, 40.5), "C": Estimate(250.0, 0.1, 249.8, 250.2),
            "Tp": Estimate(0.304, 0.001, 0.302, 0.306), "window": (40.0, 904.0), "samples": 86400,
            "keys": {"flows_seen": "flows_established"}, "settings": {"time_constant": 3600.0}}


def _calibration(measured=MEASURED):
    op = operating_point(*NETWORK)
    ex = odd_multisine(0.01, 48.0, 2.5 / op.R0, 8, rms=0.015, seed=1)
    G = plant_response(op, ex.omega, hold=0.005, gain_factor=1.4, extra_delay=0.1)
    rng = np.random.default_rng(3)
    std = 0.1 * np.abs(G)
    frf = FrequencyResponse(ex.omega, G + std / math.sqrt(2) * (rng.standard_normal(8) + 1j * rng.standard_normal(8)),
                            std ** 2, 16, np.full(8, 7.0), np.full(8, np.inf))
    return make_calibration(
        network=NETWORK, model="packet", seed=1, frf=frf, fit=fit_plant(frf, op, hold=0.005),
        pole_fit=fit_plant(frf, op, hold=0.005, free=("gain_factor", "pole_factor", "extra_delay")),
        noise=QueueNoise(0.63, 0.62, 0.64, 10.4), excitation=ex, relative_rms=0.2, sample_period=0.01,
        hold=0.005, equilibrium_p=(0.0745, 0.002, 9), equilibrium_q=99.9,
        controller={"kp": 5e-4, "ki": 2.6e-4, "kd": 2.6e-4, "p_ff": op.p0, "q_ref": 100.0,
                    "derivative_filter_tc": 0.05, "rule": "a test"},
        experiment={"settle": 40.0, "equilibrium": 48.0, "duration": 904.0, "discarded_periods": 1,
                    "clamped_samples": 0},
        software={"aqm (git)": "test"}, created="2026-12-22T00:00:00+0000",
        plant_parameters={"packet_tcp": "newreno"}, told=TOLD, measured=measured,
        plant_network=(40.0, 250.0, 0.3))


@pytest.fixture(scope="module")
def doc():
    return json.loads(dumps(_calibration().to_dict()))


def test_written_and_read_back_equal(tmp_path, doc):
    cal = _calibration()
    path = tmp_path / "cal.json"
    path.write_text(dumps(cal.to_dict(), indent=1))
    back = load_calibration(path)
    assert back.source == str(path)
    assert json.loads(dumps(back.to_dict())) == doc
    assert set(back.design_values()) == set(DESIGN_KEYS) == {"gain_factor", "extra_delay", "noise_rms"}
    # the design's noise level is the steps' rms, sqrt 2 times the white-equivalent level
    assert back.design_values() == {"gain_factor": cal.gain_factor.value, "extra_delay": cal.extra_delay.value,
                                    "noise_rms": pytest.approx(0.63 * math.sqrt(2), rel=1e-12)}
    assert doc["noise"]["step_rms"]["value"] == doc["design"]["noise_rms"] == pytest.approx(0.63 * math.sqrt(2))
    # the fit of a plant of gain 1.4 and delay 0.1 s, 10 % noise on each line
    assert back.gain_factor.low < 1.4 < back.gain_factor.high and back.fit_delay.low < 0.1 < back.fit_delay.high
    assert back.equilibrium["gain_factor"].value == pytest.approx(operating_point(*NETWORK).p0 / 0.0745)
    np.testing.assert_array_equal(back.frequency_response.snr_p, np.inf)          # "inf" survives
    assert doc["version"] == VERSION == 2 and doc["design"]["extra_delay"] == max(doc["fit"]["extra_delay"]["value"], 0)
    # the two networks: the fits are relative to the one the router measured
    assert back.network == NETWORK and back.told == TOLD and back.plant_network == (40.0, 250.0, 0.3)
    assert back.measured["N"] == MEASURED["N"] and back.measured["keys"] == MEASURED["keys"]
    assert back.design_network() == NETWORK and back.design_network("told") == TOLD


def test_a_version_1_file_is_read_with_one_network(tmp_path):
    """A file written before the router measured the network: its one network is told and measured."""
    v1 = _calibration(measured=None)
    d = v1.to_dict()
    assert d["version"] == 1 and "measured" not in d and "told" not in d
    f = tmp_path / "v1.json"
    f.write_text(dumps(d))
    back = load_calibration(f)
    assert back.version == 1 and back.measured is None and back.told == back.network == NETWORK
    assert back.design_network("told") == NETWORK
    # version 1 wrote the white-equivalent noise as its design value; the design takes the steps' rms
    assert d["design"]["noise_rms"] == 0.63 and back.design_values()["noise_rms"] == pytest.approx(0.63 * 2 ** 0.5)


def test_design_values_for_another_network_keep_the_plants_gain_and_delay():
    """Against the told network the same plant has gain gain_factor K_measured / K_told and the loop
    delay R0 + extra delay - R0_told (by hand); for the measured network the fit's values."""
    cal = _calibration()
    own = cal.design_values()
    assert own == {"gain_factor": cal.gain_factor.value, "extra_delay": cal.extra_delay.value,
                   "noise_rms": pytest.approx(0.63 * math.sqrt(2))}
    m, t = operating_point(*NETWORK), operating_point(*TOLD)
    told = cal.design_values(TOLD)
    assert told["gain_factor"] == pytest.approx(cal.gain_factor.value * m.K / t.K, rel=1e-12)
    assert told["extra_delay"] == pytest.approx(m.R0 + cal.fit_delay.value - t.R0, rel=1e-12)
    assert told["noise_rms"] == own["noise_rms"]
    # a network with a longer round trip than the plant's: the delay is clipped at 0
    assert cal.design_values((40.0, 250.0, 2.0, 100.0))["extra_delay"] == 0.0
    with pytest.raises(ValueError, match="no TCP equilibrium"):
        cal.design_values((1000.0, 300.0, 0.2, 100.0))
    with pytest.raises(ValueError, match="calibration network = 'mine' is not allowed"):
        cal.design_network("mine")


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    if value is KeyError:
        del d[keys[-1]]
    elif isinstance(d, list):
        d[int(keys[-1])] = value
    else:
        d[keys[-1]] = value


@pytest.mark.parametrize("path, value, message", [
    ("format", "aqm-calib", "format = 'aqm-calib' is not allowed: must be 'aqm-calibration'"),
    ("version", 3, "version = 3 is not supported: this version of the project reads versions 1, 2"),
    ("version", "1", "version = '1' has the wrong type: must be an integer"),
    ("design", KeyError, "design is missing"),
    ("fit.gain_factor.value", None, "fit.gain_factor.value = null (NaN) is not finite: must be in [0.01, 100]"),
    ("fit.gain_factor.value", "inf", "fit.gain_factor.value = inf is not finite: must be in [0.01, 100]"),
    ("fit.gain_factor.value", -1.4, "fit.gain_factor.value = -1.4 is out of range: must be in [0.01, 100]"),
    ("fit.gain_factor.value", 1e3, "fit.gain_factor.value = 1000.0 is out of range: must be in [0.01, 100]"),
    ("fit.gain_factor.value", "1.4", "fit.gain_factor.value = '1.4' has the wrong type: must be a number"),
    ("fit.gain_factor.std", -0.1, "fit.gain_factor.std = -0.1 is out of range: must be in [0, 1e+12]"),
    ("fit.gain_factor.low", 2.0, "fit.gain_factor: the interval [2.0, "),
    ("design.extra_delay", -0.05, "design.extra_delay = -0.05 is out of range: must be in [0, 10]"),
    ("design.noise_rms", -1.0, "design.noise_rms = -1.0 is out of range: must be in [0, 1e+06]"),
    ("design.noise_rms", 0.63, "design.noise_rms = 0.63 must equal noise.step_rms.value"),
    ("noise.step_rms.high", 0.95, "noise.step_rms.high = 0.95 must be sqrt(2) noise.noise_rms.high"),
    ("design.gain_factor", 1.0, "design.gain_factor = 1.0 must equal fit.gain_factor.value"),
    ("noise.noise_rms.value", math.nan, "noise.noise_rms.value = null (NaN) is not finite"),
    ("network.N", 0.0, "network.N = 0.0 is out of range: must be > 0"),
    ("network.N", 1000.0, "network: no TCP equilibrium for N = 1000.0"),
    ("fluid.K", 1.0, "fluid.K = 1.0 does not match the network's fluid model"),
    ("plant.model", "Packet!", "plant.model = 'Packet!' is not allowed"),
    ("plant.seed", -1, "plant.seed = -1 is out of range: must be an integer in [0, 9223372036854775807]"),
    ("experiment.sample_period", 0.0, "experiment.sample_period = 0.0 is out of range: must be in [0.0001, 10]"),
    ("excitation.sample_period", 0.02, "excitation.sample_period = 0.02 s must equal experiment.sample_period"),
    ("excitation.harmonics", [1, 3, 3, 5, 7, 9, 11, 13], "excitation.harmonics = [1, 3, 3, 5"),
    ("excitation.harmonics.0", 1.5, "must be distinct integers"),
    ("excitation.amplitudes", [0.01] * 7, "excitation.amplitudes has 7 entries: must have 8"),
    ("excitation.amplitudes.0", 0.0, "excitation.amplitudes[0] = 0.0 is out of range: must be a list"),
    ("excitation.relative_rms", 0.0, "excitation.relative_rms = 0.0 is out of range: must be in (0, 1]"),
    ("frequency_response.omega.0", 0.2, "frequency_response.omega must be the excitation's lines"),
    ("frequency_response.real.2", None, "frequency_response.real[2] = null (NaN) is not finite"),
    ("frequency_response.std.2", -1.0, "frequency_response.std[2] = -1.0 is out of range"),
    ("frequency_response.periods", 1, "frequency_response.periods = 1 is out of range: must be an integer in [2,"),
    ("experiment.periods", 15, "experiment.periods = 15 must equal frequency_response.periods = 16"),
    ("fit.dof", 13, "fit.dof = 13 must be 14 (two per line, less the parameters fitted)"),
    ("fit.scale", 0.5, "fit.scale = 0.5 is out of range: must be >= 1"),
    ("fit_pole.pole_factor.value", 0.0, "fit_pole.pole_factor.value = 0.0 is out of range: must be in [0.01, 100]"),
    ("equilibrium.p_mean", 1.5, "equilibrium.p_mean = 1.5 is out of range: must be in (0, 1]"),
    ("software.python", 3.11, "software.python = 3.11 has the wrong type: must be a string"),
    ("told", KeyError, "told is missing"),
    ("told.N", -1.0, "told.N = -1.0 is out of range: must be > 0"),
    ("told.q0", 150.0, "network.q0 = 100.0 must equal told.q0 = 150.0"),
    ("measured.N.value", 40.4, "network.N = 40.0 must equal measured.N.value = 40.4"),
    ("measured.C.value", 0.0, "measured.C.value = 0.0 is out of range: must be > 0"),
    ("measured.Tp.low", 0.31, "measured.Tp: the interval [0.31, "),
    ("measured.window", [904.0, 40.0], "measured.window = [904.0, 40.0] must be [start, end]"),
    ("measured.samples", 0, "measured.samples = 0 is out of range"),
    ("measured.keys.flows_seen", 1, "measured.keys.flows_seen = 1 has the wrong type: must be a string"),
    ("plant.network.Tp", -0.3, "plant.network.Tp = -0.3 is out of range: must be >= 0"),
])
def test_every_bad_field_is_refused_by_name_with_its_range(tmp_path, doc, path, value, message):
    bad = copy.deepcopy(doc)
    _set(bad, path, value)
    f = tmp_path / "bad.json"
    f.write_text(dumps(bad))
    with pytest.raises(ParameterError) as err:
        load_calibration(f)
    text = str(err.value)
    assert text.startswith(f"calibration file {str(f)!r}: ") and message in text, text
    assert "\n" not in text


def test_files_that_are_no_calibration(tmp_path, doc):
    with pytest.raises(ParameterError, match="does not exist"):
        load_calibration(tmp_path / "none.json")
    with pytest.raises(ParameterError, match="is a directory"):
        load_calibration(tmp_path)
    (tmp_path / "text.json").write_text("gain_factor: 1.4\n")
    with pytest.raises(ParameterError, match="is not JSON"):
        load_calibration(tmp_path / "text.json")
    # Python's json would read NaN; a calibration file is strict JSON (the project's convention)
    (tmp_path / "nan.json").write_text(dumps(doc).replace('"queue_rms": 10.4', '"queue_rms": NaN'))
    with pytest.raises(ParameterError, match="is not JSON: invalid JSON: NaN"):
        load_calibration(tmp_path / "nan.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ParameterError, match="the document is list, not a JSON object"):
        load_calibration(tmp_path / "list.json")
    with pytest.raises(ParameterError, match="<dict>: format is missing"):
        calibration_from_dict({})
