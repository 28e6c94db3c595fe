"""`aqm compare`: a short comparison as a user runs it, resume, refused input, the controllers' rules."""

import json
import math

import numpy as np
import pytest

from aqm_bringup import compare
from aqm_bringup.cli import main
from aqm_bringup.compare import CompareResult, Row, Stat, boundary_gains, network_box, plant_models
from aqm_bringup.compare_report import claims
from aqm_bringup.stack_config import find_config, load_stack_config


def test_short_comparison_two_laws_one_plant(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--cases", "example", "--laws", "optimum,red", "--plants", "fluid", "--seeds", "1",
            "--duration", "5", "--out", str(out), "--workers", "1", "--json", "--doc",
            str(tmp_path / "docs" / "results.md"), "--figures", str(tmp_path / "docs" / "figures")]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    assert [(r["entry"], r["plant"]) for r in got["rows"]] == [("optimum", "fluid"), ("red", "fluid")]
    opt = got["rows"][0]["metrics"]
    for key, _, _ in compare.COLUMNS:
        assert key in opt
    # 5 s from an empty queue: risen (the windows' growth takes about 1.2 s), overshooting, no timeouts
    assert 0.5 < opt["rise_time"]["mean"] < 3.0 and opt["overshoot"]["mean"] > 0
    assert opt["timeouts"]["mean"] is None and opt["utilisation"]["mean"] > 0.9
    assert {k: got["cells"][k] for k in ("design", "loop", "cached", "failed")} == \
        {"design": 2, "loop": 2, "cached": 0, "failed": 0}
    assert got["cells"]["compute_seconds"] > 0
    # the controllers are what their rules give: the tuner's design, RED set for q0 = 100, p0 = 2/3.2^2
    red = got["designs"]["example"]["red"]["values"]
    assert (red["law"], red["red.min_th"], red["red.max_th"]) == ("red", 50.0, 150.0)
    assert red["red.max_p"] == pytest.approx(4 / 3.2 ** 2)
    assert got["designs"]["example"]["optimum"]["values"]["law"] == "pid"
    assert (tmp_path / "docs" / "figures" / "results_step.png").stat().st_size > 10_000
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert "aqm compare --cases example --laws optimum,red --plants fluid --seeds 1 --duration 5" in doc
    assert "| certified optimum (derived) | fluid |" in doc and "](figures/results_step.png)" in doc
    assert any(c["verdict"] == "not run" and "packet" in c["claim"] for c in got["claims"])
    # resume: every cell is read back, nothing recomputed, the same numbers
    assert main(argv[:-4] + ["--no-plot"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["cells"]["cached"] == 4 and again["rows"] == got["rows"]
    assert again["cells"]["compute_seconds"] == got["cells"]["compute_seconds"]


@pytest.mark.parametrize("flags, message", [
    (["--laws", "optimun"], "did you mean 'optimum'"),
    (["--cases", "paper"], "unknown 'paper'"),
    (["--plants", "fluid,nope"], "unknown 'nope'"),
    (["--seeds", "0"], "--seeds"),
    (["--seeds", "a,b"], "--seeds"),
    (["--duration", "-1"], "--duration = -1.0 is out of range"),
    (["--transient", "nan"], "--transient"),
    (["--workers", "0"], "--workers = 0"),
    (["--decay", "1e308"], "decay = 1e+308 is out of range: must be in [0, 1000]"),
])
def test_refused_input_exits_2(flags, message, capsys, tmp_path):
    assert main(["compare", "--out", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err and "Traceback" not in err


def test_what_this_install_cannot_run_is_refused_with_the_reason(capsys, tmp_path):
    models, entries = plant_models(), compare.available_entries()
    assert models["fluid"] is None and models["flows"] is None
    for flag, name, why in (("--plants", "packet", models.get("packet")), ("--laws", "decay", entries["decay"])):
        if why is None:
            continue                            # installed here: nothing to refuse
        assert main(["compare", "--out", str(tmp_path), flag, name]) == 2
        assert f"{name!r} cannot" in capsys.readouterr().err


def test_feature_detection(monkeypatch):
    import aqm_plant.params

    assert compare.available_entries()["decay"] is None      # the tuner designs for a decay rate
    monkeypatch.setattr(aqm_plant.params, "MODELS", ("fluid", "flows", "packet"))
    monkeypatch.setattr(compare.importlib.util, "find_spec", lambda name: None)
    why = plant_models()["packet"]
    assert why is None or "ns-3" in why


def test_the_boundary_point_is_on_the_stability_boundary():
    from aqm_tuner.design import evaluate

    loop = dict(sample_period=0.01, derivative_filter_tc=0.05)
    kp, ki, kd, r0 = boundary_gains(**loop)
    assert kp == pytest.approx(3.15 / 819.2) and kd == pytest.approx((2.246 - 0.533333) / 819.2, rel=1e-4)
    # the rightmost roots (spectral method, independent of the Nyquist test) cross Re s = 0 there
    inside = evaluate(r0 * (1 - 1e-3), 3.15, 2.246, 50, 300, 0.2, 100, **loop).spectral_abscissa
    outside = evaluate(r0 * (1 + 1e-3), 3.15, 2.246, 50, 300, 0.2, 100, **loop).spectral_abscissa
    assert -0.01 < inside < 0 < outside < 0.01


def test_network_boxes():
    ex = load_stack_config(find_config("paper_example.yaml"))
    assert network_box(ex.plant, ex.tuner) == [[40.0, 50.0], [250.0, 300.0], [0.2, 0.3]]
    rb = load_stack_config(find_config("paper_robustness.yaml"))
    box = network_box(rb.plant, rb.tuner)
    # mean - 2 std .. mean + pulse + 2 std, std = sqrt(variance): 45, 30, 10; 250, 50, 60; 0.8, 0.05, 0.2
    assert box[0] == pytest.approx([45 - 2 * 30 ** 0.5, 55 + 2 * 30 ** 0.5])
    assert box[1] == pytest.approx([250 - 2 * 50 ** 0.5, 310 + 2 * 50 ** 0.5])
    assert box[2] == pytest.approx([0.8 - 2 * 0.05 ** 0.5, 1.0 + 2 * 0.05 ** 0.5])


def test_stat_text():
    assert Stat.of([1.0, 2.0, 3.0]).text() == "2 ± 1"
    assert Stat.of([5.0, None, math.nan]).text() == "5 (1/3)"
    assert Stat.of([None, None]).text() == "-" and Stat.of([4.0]).text() == "4"
    x = 100.00000000000001                    # equal runs: no rounding noise as a spread
    assert Stat.of([x, x, x]).std == 0.0 and Stat.of([x, x, x]).mean == x


def _result(rows):
    return CompareResult(["example"], sorted({r.entry for r in rows}), ["fluid"], [1], {"example": 100.0},
                         20.0, {"example": {}}, rows, {}, [], {}, "", 0.0, {})


def test_claims_follow_the_numbers():
    def row(entry, **m):
        return Row("example", entry, entry, "fluid", [1], {k: Stat.of([v]) for k, v in m.items()})

    res = _result([row("paper_optimum", overshoot=0.5, settling_time=10.0, rise_time=2.0),
                   row("pi_hollot", settling_time=math.nan, rise_time=1.0),
                   row("pi_hollot_pm", settling_time=20.0, rise_time=1.0)])
    got = {c.claim.split(" (")[0]: c.verdict for c in claims(res)}
    assert got["no overshoot for the proposed PID"] == "reproduces"
    assert got["shorter settling time than the PI"] == "reproduces"
    res.rows[0].metrics["overshoot"] = Stat.of([9.0])
    res.rows[0].metrics["settling_time"] = Stat.of([30.0])
    got = {c.claim.split(" (")[0]: c.verdict for c in claims(res)}
    assert got["no overshoot for the proposed PID"] == "does not reproduce"
    assert got["shorter settling time than the PI"] == "partly"     # shorter than one PI only
    from aqm_bringup.compare_report import _m

    assert np.isnan(_m(res, "example", "optimum", "fluid", "ise"))


def test_the_decay_entry_asks_for_the_decay_rate_on_the_design_and_the_real_network():
    """The decay entry: sigma = DECAY_SIGMA (or as given) on the network the tuner designs for and,
    with the same gains, on the case's real plant; both certified (issue 12: the overshoot on the
    real plant is then below the plain optimum's, measured in docs/results.md)."""
    cfg = load_stack_config(find_config("paper_example.yaml"))
    spec = {"entry": "decay", "tuner": cfg.tuner, "controller": cfg.controller, "plant": cfg.plant}
    out = compare.design_cell(spec)
    assert out["info"]["sigma"] == compare.DECAY_SIGMA == 0.6 and out["values"]["law"] == "pid"
    assert "real plant (N, C, Tp) = (40, 250, 0.3)" in out["info"]["rule"]
    assert out["info"]["design_abscissa"] <= -0.6
    # the real plant's loop at the entry's gains, computed apart from the design (linear_analysis)
    assert out["info"]["stable_real"] and out["info"]["abscissa_real"] <= -0.6 + 1e-6
    out = compare.design_cell({**spec, "options": {"decay": 0.5}})
    assert out["info"]["sigma"] == 0.5 and "-0.5 1/s" in out["info"]["rule"]
    assert out["info"]["design_abscissa"] <= -0.5 and out["info"]["abscissa_real"] <= -0.5 + 1e-6


def test_the_old_controller_names_are_aliases_with_a_warning(capsys):
    got = compare._names("seed_optimum,red,paper_remark,seed_remark", compare.ENTRIES, "laws", [])
    assert got == ["paper_optimum", "red", "paper_remark"]
    err = capsys.readouterr().err
    assert "--laws seed_optimum is now paper_optimum" in err and "deprecated" in err
    assert set(compare.RENAMED_ENTRIES.values()) <= set(compare.ENTRIES)


def test_the_robust_entry_designs_over_the_case_box():
    """The robust entry: one PID stable on every vertex of the case's box (its worst-case Psi
    is the robust design's), built from the tuner's loop like every other design."""
    cfg = load_stack_config(find_config("paper_example.yaml"))
    spec = {"entry": "robust", "tuner": cfg.tuner, "controller": cfg.controller, "plant": cfg.plant,
            "options": {}}
    out = compare.design_cell(spec)
    assert out["values"]["law"] == "pid" and out["info"]["rule"].startswith("min worst-case Psi")
    assert math.isfinite(out["info"]["design_psi"]) and out["info"]["design_psi"] > 0
    assert out["info"]["stable_nominal"] and out["info"]["stable_real"]


def test_the_packet_entry_is_the_profile_designed_from_the_cases_calibration(monkeypatch):
    """The packet profile: designed for the network the router measured (the example's calibration:
    told (50, 300, 0.2), measured (40, 250, 0.304)) with the gain, delay and noise measured and the
    profile's anti-windup; the calibration's content is in the cell's spec (a new file, a new cell),
    the same design as `aqm design --profile packet --calibration FILE`."""
    import dataclasses

    from aqm_tuner.calibration import load_calibration
    from aqm_tuner.design import design
    from aqm_tuner.params import calibrated_values, design_inputs
    from aqm_tuner.profiles import profile

    cfg = load_stack_config(find_config("paper_example.yaml"))
    opts = compare.design_options("example", "packet", {})
    from aqm_bringup.compare_defs import calibration_path

    path = calibration_path("packet_example.json")
    assert opts["calibration"]["file"] == "packet_example.json" == compare.CASES["example"].calibration
    assert opts["calibration"]["document"] == json.loads(path.read_text())
    out = compare.design_cell({"entry": "packet", "tuner": cfg.tuner, "controller": cfg.controller,
                               "plant": cfg.plant, "options": opts})
    cal = load_calibration(path)
    assert out["values"]["anti_windup"] == profile("packet").controller["anti_windup"]
    assert out["info"]["calibration"]["network"] == list(cal.network[:3])
    lib = design(**design_inputs(calibrated_values({**cfg.tuner, **profile("packet").tuner},
                                                   calibration=cal))).to_dict()
    assert out["info"]["gains"] == pytest.approx(lib["gains"], rel=1e-9)
    assert out["values"]["derivative_filter_tc"] == lib["loop"]["derivative_filter_tc"]
    assert out["info"]["stable_real"] and "the network the router measured" in out["info"]["rule"]
    monkeypatch.setitem(compare.CASES, "example", dataclasses.replace(compare.CASES["example"], calibration=""))
    with pytest.raises(ValueError, match="case 'example' has no calibration file for the packet profile"):
        compare.design_options("example", "packet", {})


def test_the_robustness_case_runs_at_both_hold_times(tmp_path, capsys):
    """`robustness_slow` is the robustness scenario with its random values held HOLD_PACKET s: the
    same controllers (one design cell for both cases), other runs; the ISE after the transient is
    part of every row."""
    out = tmp_path / "cmp"
    argv = ["compare", "--cases", "robustness,robustness_slow", "--laws", "red", "--plants", "fluid",
            "--seeds", "1", "--duration", "12", "--transient", "6", "--out", str(out), "--workers", "1",
            "--json", "--no-plot", "--doc", str(tmp_path / "results.md")]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["scenarios"]["robustness"]["hold"] == 0.1 and got["scenarios"]["robustness_slow"]["hold"] == 5.0
    assert [(got["scenarios"][c]["Tp_slew"], got["scenarios"][c]["rto"]) for c in ("robustness", "robustness_slow")] \
        == [(0.0, "ns3"), (0.1, "linux")]
    doc = (tmp_path / "results.md").read_text()
    assert "**Why a physical case.**" in doc and "`packet_rto: linux`" in doc
    assert "0.1 s per second (0.12 s within a round trip, 10 % of R0" in doc
    assert got["scenarios"]["robustness"]["flow_starts"] > 10 * got["scenarios"]["robustness_slow"]["flow_starts"]
    assert got["designs"]["robustness"]["red"] == got["designs"]["robustness_slow"]["red"]
    specs = [json.loads(f.read_text())["spec"] for f in (out / "cells").glob("*.json")]
    holds = sorted(s["values"]["aqm_plant"]["robust_resample_period"] for s in specs if "values" in s)
    assert holds == [0.1, 5.0] and sum("entry" in s for s in specs) == 1       # one design cell
    # the physical case: Tp slews, the senders' timer is Linux's (the default case keeps both as they were)
    plants = {s["values"]["aqm_plant"]["robust_resample_period"]: s["values"]["aqm_plant"] for s in specs
              if "values" in s}
    assert (plants[5.0]["robust_Tp_slew"], plants[5.0]["packet_rto"]) == (0.1, "linux")
    assert (plants[0.1]["robust_Tp_slew"], plants[0.1]["packet_rto"]) == (0.0, "ns3")
    assert got["scenarios"]["robustness_slow"]["Tp_rate_max"] == pytest.approx(0.1)
    fast, slow = (next(r["metrics"] for r in got["rows"] if r["case"] == c) for c in ("robustness", "robustness_slow"))
    assert fast["ise"]["mean"] != slow["ise"]["mean"]
    for m in (fast, slow):
        assert 0 < m["ise_after"]["mean"] < m["ise"]["mean"]


def test_the_report_only_reads_the_shared_definitions():
    """compare_report imports compare_defs (cases, catalogue, result types) and its step-scenario
    part compare_steps, never the sweep."""
    code = ("import sys, aqm_bringup.compare_report; "
            "print(sorted(m for m in sys.modules if m.startswith('aqm_bringup.compare')))")
    import subprocess
    import sys

    mods = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True).stdout.replace("'", '"'))
    assert mods == ["aqm_bringup.compare_defs", "aqm_bringup.compare_report", "aqm_bringup.compare_steps"]


def test_a_document_of_the_packet_plant_alone(tmp_path, capsys):
    """`--plants packet --doc` without the fluid plant: the packet plant's discussion has no Kendall's
    tau to give (it compares with the fluid plant) and says nothing of it, instead of failing."""
    if plant_models()["packet"] is not None:
        pytest.skip(plant_models()["packet"])
    argv = ["compare", "--cases", "example", "--laws", "red", "--plants", "packet", "--seeds", "1",
            "--duration", "3", "--transient", "1", "--out", str(tmp_path / "cmp"), "--workers", "1",
            "--no-plot", "--doc", str(tmp_path / "results.md")]
    assert main(argv) == 0
    doc = (tmp_path / "results.md").read_text()
    assert "**The packet-level plant**" in doc and "Kendall's tau between the fluid and the packet" not in doc
