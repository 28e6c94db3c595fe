"""``aqm design | region | evaluate | plot`` run as the installed entry point."""

import json
import os
import subprocess
import sys

import pytest

from aqm_tuner.design import design, evaluate


def aqm(*args, timeout=120):
    cmd = [sys.executable, "-m", "aqm_bringup.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "MPLBACKEND": "Agg"})


def test_design_json_has_the_contract_and_matches_the_library():
    p = aqm("design", "--N", "50", "--C", "300", "--Tp", "0.2", "--q0", "100", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    for key in ("operating_point", "r", "gains", "psi", "spectral_abscissa", "r1_range", "seconds"):
        assert key in d
    lib = design(50, 300, 0.2, 100)
    assert d["r"] == pytest.approx(lib.r.to_dict(), rel=1e-9)
    assert d["psi"] == pytest.approx(lib.psi, rel=1e-12)
    assert d["stable"] and d["spectral_abscissa"] < 0


def test_design_table_and_paper_convention():
    p = aqm("design", "--coefficients", "paper")
    assert p.returncode == 0, p.stderr
    assert "paper coefficients" in p.stdout and "STABLE" in p.stdout and "Kp =" in p.stdout


def test_design_does_not_import_matplotlib_or_scipy():
    code = ("import sys; from aqm_bringup.cli import main; main(['design', '--json']); "
            "print('MODULES', 'matplotlib' in sys.modules, 'scipy' in sys.modules, file=sys.stderr)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "MODULES False False" in p.stderr


# (arguments, a text the refusal on stderr must contain)
REFUSED = [
    (["design", "--N", "-3"], "N = -3.0 is out of range: must be > 0"),
    (["design", "--Tp", "abc"], "Tp = 'abc' is not a number: must be >= 0"),
    (["design", "--sample-period", "-0.01"], "sample_period = -0.01 is out of range"),
    (["design", "--sample-period", "2"], "sample_period = 2.0 s is out of range: must be <= R0"),
    (["design", "--N", "1000"], "no TCP equilibrium"),
    (["design", "--w1-num", "1,0,0"], "w1 must be proper"),
    (["design", "--w2-den", "1,0,4"], "poles on the imaginary axis"),
    (["design", "--w2-num", "x"], "must be numbers separated by commas"),
    (["design", "--coefficients", "foo"], "invalid choice: 'foo'"),
    (["evaluate", "--r0", "1", "--r1", "2"], "--r2"),
    (["region", "--N", "40:60"], "N = '40:60' is not a number"),
    (["design", "--decay", "0.5", "--decay-network", "40,250"], "must be three numbers N,C,Tp"),
    (["design", "--decay", "0.5", "--decay-network", "0,250,0.3"], "N = 0.0 is out of range"),
    (["design", "--decay-network", "40,250,0.3"], "--decay-network needs --decay SIGMA > 0"),
]
# issue 9, defect 4: each of these was a traceback
WERE_TRACEBACKS = [
    (["design", "--N", "1e308"], "no TCP equilibrium for N = 1e+308"),
    (["design", "--C", "1e308"], "W0 = R0 C / N = 4e+305 packets is out of range: must be in "
                                 "[sqrt(2), 100] packets"),
    (["design", "--w1-num", "1e308,1e308"], "w1 numerator = [1e+308, 1e+308]: coefficient 1e+308 "
                                            "is out of range: must be in [-1e+06, 1e+06]"),
    (["design", "--w2-num", "1e200,1"], "coefficient 1e+200 is out of range"),
    (["design", "--w1-den", "1e-6,1"], "w1 has a pole at |s| = 1e+06 rad/s: out of range: its "
                                       "corner frequencies must be in [0.0001, 10000] rad/s"),
    (["evaluate", "--r0", "1e300", "--r1", "1e300", "--r2", "1e300"],
     "r0 = 1e+300 is out of range: must be in [-17625, 17625]"),
    (["evaluate", "--r0", "1", "--r1", "2", "--r2", "nan"], "r2 = nan is not finite"),
    (["region", "--r1", "1e300"], "r1 = 1e+300 is out of range: must be in [-9400, 9400]"),
    (["region", "--r1", "3.15", "--plot", "/nonexistent/x.png"],
     "--plot /nonexistent/x.png: cannot write: the directory /nonexistent does not exist"),
    (["plot", "--out", "/proc/x"], "--out /proc/x: cannot create the directory"),
    (["plot", "--points", "1"], "--points 1 is out of range: must be in [2, 400]"),
]
# issue 9, defect 3: inputs a design would choke on name the design domain
OUTSIDE_THE_DESIGN_DOMAIN = [
    (["design", "--Tp", "1000"], "R0 = q0/C + Tp = 1000.33 s is out of range: must be in "
                                 "[0.01, 10] s, the design domain"),
    (["design", "--q0", "1e4"], "R0 = q0/C + Tp = 33.5333 s is out of range: must be in "
                                "[0.01, 10] s, the design domain"),
    (["design", "--q0", "1e308"], "R0 = q0/C + Tp = 3.33333e+305 s is out of range"),
    (["design", "--N", "0.1"], "W0 = R0 C / N = 1600 packets is out of range"),
    (["design", "--sample-period", "1e-6"], "sample_period = 1e-06 s is out of range: must be 0 "
                                            "(continuous PID) or in [0.0001, R0 = 0.533333] s"),
    (["design", "--latency", "11"], "latency = 11.0 is out of range: must be in [0, 10]"),
]
# the plant's calibration, the noise term, the filter range, the profile (issue 16)
NOISE_AWARE = [
    (["design", "--gain-factor", "0"], "gain_factor = 0.0 is out of range: must be in [0.1, 10]"),
    (["design", "--gain-factor", "x"], "gain_factor = 'x' is not a number"),
    (["evaluate", "--r0", "1", "--r1", "2", "--r2", "1", "--gain-factor", "11"],
     "gain_factor = 11.0 is out of range"),
    (["region", "--extra-delay", "-1"], "extra_delay = -1.0 is out of range: must be in [0, 10]"),
    (["design", "--extra-delay", "10", "--N", "1", "--C", "300", "--Tp", "0", "--q0", "3"],
     "the loop delay tau = sample_period/2 + latency + extra_delay = 10 s must be <= 20 R0"),
    (["design", "--noise-rms", "-1"], "noise_rms = -1.0 is out of range: must be in [0, 1000]"),
    (["design", "--noise-rms", "1e9"], "noise_rms = 1000000000.0 is out of range"),
    (["design", "--noise-rms", "nan"], "noise_rms = nan is not finite: must be in [0, 1000]"),
    (["design", "--noise-rms", "8"], "noise_rms = 8.0 needs a digital loop"),
    (["design", "--noise-weight", "-2"], "noise_weight = -2.0 is out of range: must be in [0, 1000]"),
    (["design", "--derivative-filter-range", "0.5:0.1"],
     "derivative-filter-range = '0.5:0.1' is out of range: must be LOW:HIGH with 0 < LOW < HIGH <= 10 s"),
    (["design", "--derivative-filter-range", "0.1"], "must be LOW:HIGH [s]"),
    (["design", "--derivative-filter-range", "0:1"], "0 < LOW < HIGH"),
    (["design", "--derivative-filter-range", "0.1:20"], "derivative_filter_max = 20.0 is out of range"),
    (["design", "--sample-period", "0.01", "--derivative-filter-range", "0.01:1", "--decay", "0.5"],
     "with a decay rate is not supported"),
    (["design", "--profile", "fluid"], "invalid choice: 'fluid'"),
    (["design", "--profile", "packet", "--sample-period", "0"], "needs a digital loop"),
    (["design", "--N", "45:55", "--noise-rms", "8", "--sample-period", "0.01"],
     "--noise-rms is not supported there"),
]
# a box of networks: every vertex is checked
BOX_VERTICES = [
    (["design", "--N", "0.01:60"], "W0 = R0 C / N = 16000 packets is out of range"),
    (["design", "--Tp", "0.1:20"], "R0 = q0/C + Tp = 20.3333 s is out of range"),
    (["plot", "--N", "1e308"], "no TCP equilibrium for N = 1e+308"),
]


@pytest.mark.parametrize("args, text", REFUSED + WERE_TRACEBACKS + OUTSIDE_THE_DESIGN_DOMAIN
                         + NOISE_AWARE + BOX_VERTICES)
def test_bad_flags_are_refused_with_value_and_range(args, text):
    p = aqm(*args)
    assert p.returncode == 2, p.stderr
    assert text in p.stderr
    assert "Traceback" not in p.stderr
    assert p.stdout == ""


def test_region_outside_the_stabilising_range_says_so():
    p = aqm("region", "--r1", "50", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert not d["stable"] and d["cells"] == []
    assert d["reason"].startswith("r1 = 50 is outside the stabilising r1 range (-2, 6.652")


def test_evaluate_json():
    p = aqm("evaluate", "--r0", "1.2189", "--r1", "3.15", "--r2", "2.246", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    lib = evaluate(1.2189, 3.15, 2.246, 50, 300, 0.2, 100)
    assert d["psi"] == pytest.approx(lib.psi, rel=1e-12) and d["stable"] is True
    p = aqm("evaluate", "--r0", "0.1", "--r1", "3.15", "--r2", "-1.3", "--json")
    assert json.loads(p.stdout)["stable"] is False


def test_region_json_and_plot(tmp_path):
    png = tmp_path / "region.png"
    p = aqm("region", "--r1", "3.15", "--json", "--plot", str(png))
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["kind"] == "lines" and len(d["cells"]) == 1 and len(d["cells"][0]) == 3
    assert all(len(v) == 2 for v in d["cells"][0])
    assert len(d["crossing_frequencies"]) == 2
    assert {"optimum", "centre", "boundary_point"} <= set(d)
    assert png.stat().st_size > 10_000
    p = aqm("region", "--r1", "2.1", "--sample-period", "0.01", "--derivative-filter-tc", "0.03",
            "--json")
    d = json.loads(p.stdout)
    assert d["kind"] == "curves" and d["stable"]
    assert all(isinstance(w, list) and len(w) == 2 for w in d["crossing_frequencies"])


def test_robust_design_from_ranges():
    p = aqm("design", "--N", "45:55", "--Tp", "0.18:0.22", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert len(d["plants"]) == 4 and all(pl["stable"] for pl in d["plants"])


def test_plot_writes_the_figures(tmp_path):
    p = aqm("plot", "--out", str(tmp_path), "--points", "9", timeout=300)
    assert p.returncode == 0, p.stderr
    for name in ("g_omega.png", "g_omega_zoom.png", "psi_vs_r1.png", "region.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_decay_design_region_and_evaluate(tmp_path):
    """issue 12.1: `aqm design --decay`, `aqm region --decay`, max_decay in the JSON."""
    p = aqm("design", "--decay", "1.0", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["decay"] == 1.0 and d["decay_met"] is True and d["decay_roots"] == 0
    assert d["spectral_abscissa"] <= -1.0 and d["stable"]
    assert d["max_decay"] == pytest.approx(1.6041713509642, rel=1e-9)
    assert d["max_decay_method"] == "quadruple root" and set(d["max_decay_r"]) == {"r0", "r1", "r2"}
    plain = json.loads(aqm("design", "--json").stdout)
    assert plain["max_decay"] == d["max_decay"] and plain["decay"] == 0.0
    assert d["psi"] > plain["psi"]
    p = aqm("design", "--decay", "2")
    assert p.returncode == 1 and "must be < max_decay = 1.60417 1/s" in p.stderr
    p = aqm("design", "--decay", "-1")
    assert p.returncode == 2 and "decay = -1.0 is out of range" in p.stderr
    p = aqm("design", "--N", "45:55", "--decay", "0.5")
    assert p.returncode == 2 and "with a box of networks is not supported" in p.stderr
    png = tmp_path / "decay.png"
    p = aqm("region", "--r1", "2.15", "--decay", "0.6", "--json", "--plot", str(png))
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["stable"] and r["decay"]["sigma"] == 0.6 and len(r["decay"]["cells"]) == 1
    assert png.stat().st_size > 10_000
    p = aqm("evaluate", "--r0", "1.2189", "--r1", "3.15", "--r2", "2.246", "--decay", "0.3",
            "--json")
    e = json.loads(p.stdout)
    assert e["decay_met"] is True and e["spectral_abscissa"] < -0.3


def test_decay_on_a_further_network_is_certified_there():
    """--decay-network: the same gains place every root left of -sigma on the real plant too."""
    p = aqm("design", "--decay", "0.6", "--decay-network", "40,250,0.3", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["decay_met"] and d["spectral_abscissa"] <= -0.6
    (net,) = d["decay_networks"]
    assert (net["N"], net["C"], net["Tp"]) == (40.0, 250.0, 0.3)
    assert net["decay_roots"] == 0 and net["unstable_roots"] == 0
    assert -0.61 < net["spectral_abscissa"] <= -0.6       # the constraint is active there
    # and independently of the design's own bookkeeping: the real plant's loop at these gains
    from aqm_tuner.linear_model import operating_point
    g, op = d["gains"], operating_point(40, 250, 0.3, 100)
    ev = evaluate(op.K * g["Ki"], op.K * g["Kp"], op.K * g["Kd"] + op.R0, 40, 250, 0.3, 100)
    assert ev.stable and ev.spectral_abscissa == pytest.approx(net["spectral_abscissa"], abs=1e-6)


def test_packet_profile_json_has_both_certificates_and_the_filter_chosen():
    p = aqm("design", "--profile", "packet", "--gain-factor", "1.4", "--noise-rms", "0.89",
            "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["profile"]["name"] == "packet"
    assert d["profile"]["controller"]["anti_windup"] in ("conditional_integration_pi",
                                                        "back_calculation_pi")
    assert d["calibration"]["gain_factor"] == 1.4 and d["calibration"]["calibrated"]
    assert d["noise_rms"] == 0.89 and d["cost"] == pytest.approx(d["psi"] + d["noise_term"])
    assert d["fluid"]["stable"] and d["stable"] and d["loop"]["sample_period"] == 0.01
    rng = d["derivative_filter"]["range"]
    assert rng[0] <= d["loop"]["derivative_filter_tc"] == d["derivative_filter"]["chosen"] <= rng[1]
    # the same through the library
    from aqm_tuner.linear_model import loop_model
    lib = design(plant=loop_model(50, 300, 0.2, 100, sample_period=0.01, gain_factor=1.4),
                 noise_rms=0.89, noise_weight=d["noise_weight"], derivative_filter_range=tuple(rng))
    assert d["gains"] == pytest.approx(lib.gains.to_dict(), rel=1e-9)
    t = aqm("design", "--profile", "packet", "--gain-factor", "1.4", "--noise-rms", "0.89")
    assert t.returncode == 0 and "fluid model" in t.stdout and "derivative filter" in t.stdout
    assert "calibration" in t.stdout and "anti_windup" in t.stdout


# a calibration of the paper's example on the packet plant: told (50, 300, 0.2), measured (40, 250, 0.304)
EXAMPLE_CALIBRATION = os.path.join(os.path.dirname(__file__), "..", "..", "..", "config", "calibration",
                                   "packet_example.json")


def test_design_from_a_calibration_file_designs_for_the_network_the_router_measured():
    """Layers: the defaults, the profile, the calibration (its measured network, its gain factor, extra
    delay and noise), the flags; --calibration-network told designs for the told network with the same
    plant described against it; a flag wins over the file; the library agrees to 1e-9."""
    from aqm_tuner.calibration import load_calibration
    from aqm_tuner.params import TUNER_PARAMS, calibrated_values, design_inputs
    from aqm_tuner.profiles import profile

    cal = load_calibration(EXAMPLE_CALIBRATION)
    assert cal.told == (50.0, 300.0, 0.2, 100.0) and cal.network[:3] == pytest.approx((40, 250, 0.304), rel=2e-3)
    p = aqm("design", "--profile", "packet", "--calibration", EXAMPLE_CALIBRATION, "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    op = d["operating_point"]
    assert (op["N"], op["C"], op["Tp"], op["q0"]) == pytest.approx(cal.network, rel=1e-12)
    want = cal.design_values()
    assert d["calibration"]["gain_factor"] == pytest.approx(want["gain_factor"], rel=1e-12)
    assert d["noise_rms"] == pytest.approx(want["noise_rms"], rel=1e-12)
    assert d["calibration_file"]["network"] == "measured" and d["calibration_file"]["told"] == list(cal.told)
    values = calibrated_values({**{s.name: s.default for s in TUNER_PARAMS}, **profile("packet").tuner,
                                "calibration_file": EXAMPLE_CALIBRATION})
    lib = design(**design_inputs(values))
    assert d["gains"] == pytest.approx(lib.gains.to_dict(), rel=1e-9)
    # the told network, the plant described against it
    t = json.loads(aqm("design", "--profile", "packet", "--calibration", EXAMPLE_CALIBRATION,
                       "--calibration-network", "told", "--json").stdout)
    assert (t["operating_point"]["N"], t["operating_point"]["Tp"]) == (50.0, 0.2)
    assert t["calibration"]["gain_factor"] == pytest.approx(cal.design_values(cal.told)["gain_factor"], rel=1e-12)
    # flags win: the network (the plant described against it) and the gain factor
    f = json.loads(aqm("design", "--profile", "packet", "--calibration", EXAMPLE_CALIBRATION, "--N", "45",
                       "--gain-factor", "2", "--json").stdout)
    assert f["operating_point"]["N"] == 45.0 and f["operating_point"]["C"] == pytest.approx(cal.network[1])
    assert f["calibration"]["gain_factor"] == 2.0
    assert f["noise_rms"] == pytest.approx(want["noise_rms"])
    text = aqm("design", "--profile", "packet", "--calibration", EXAMPLE_CALIBRATION).stdout
    assert "from " + EXAMPLE_CALIBRATION in text and "the network the router measured" in text


@pytest.mark.parametrize("args, text", [
    (["design", "--calibration", "missing.json"], "calibration file 'missing.json' does not exist"),
    (["design", "--calibration", EXAMPLE_CALIBRATION, "--N", "45:55"], "--calibration with a box of networks"),
    (["design", "--calibration", EXAMPLE_CALIBRATION, "--calibration-network", "mine"], "invalid choice: 'mine'"),
])
def test_a_refused_calibration_exits_2_with_one_line(args, text):
    p = aqm(*args)
    assert p.returncode == 2 and text in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_a_calibration_file_with_a_bad_field_is_refused_by_name(tmp_path):
    doc = json.loads(open(EXAMPLE_CALIBRATION).read())
    doc["measured"]["Tp"]["value"] = -0.3
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    p = aqm("design", "--calibration", str(bad))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert f"calibration file {str(bad)!r}: measured.Tp.value = -0.3 is out of range: must be >= 0" in p.stderr
