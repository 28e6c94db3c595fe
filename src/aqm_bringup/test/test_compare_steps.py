"""`aqm compare`'s self-tuning pieces (issue 17): the step scenario's segments, the per-segment
metrics, the `adaptive` controller on the fluid plant (short runs), the criteria in the report."""

import json

import numpy as np
import pytest

from aqm_bringup.cli import main
from aqm_bringup.compare_defs import CASES, ENTRIES, Stat, network_box, real_network, segments
from aqm_bringup.loop_cells import segment_metrics
from aqm_bringup.stack_config import find_config, load_stack_config


def _steps_plant(**changes):
    plant = load_stack_config(find_config("steps.yaml"), {}).plant
    return {**plant, **changes}


def test_the_step_scenarios_segments_box_and_mean():
    plant = _steps_plant()
    assert segments(plant) == [(0.0, 60.0, (40.0, 250.0, 0.3)), (60.0, 120.0, (60.0, 250.0, 0.3)),
                               (120.0, 180.0, (60.0, 400.0, 0.3)), (180.0, 240.0, (60.0, 400.0, 0.5))]
    # a shorter run has the segments that begin before its end
    assert segments({**plant, "duration": 90.0}) == [(0.0, 60.0, (40.0, 250.0, 0.3)),
                                                     (60.0, 90.0, (60.0, 250.0, 0.3))]
    # two changes at one time make one step
    both = {**plant, "step_C_times": [60.0], "duration": 100.0}
    assert segments(both) == [(0.0, 60.0, (40.0, 250.0, 0.3)), (60.0, 100.0, (60.0, 400.0, 0.3))]
    tuner = {"N": 40.0, "C": 250.0, "Tp": 0.3}
    assert network_box(plant, tuner) == [[40.0, 60.0], [250.0, 400.0], [0.3, 0.5]]
    # the time average over the run: N 40 for 60 s and 60 for 180 s
    assert real_network(plant) == pytest.approx((55.0, 325.0, 0.35))
    assert segments({**plant, "scenario": "constant"}) == [(0.0, 240.0, (40.0, 250.0, 0.3))]
    assert segments({**plant, "scenario": "paper_robustness"}) == []
    assert ENTRIES["adaptive"].applies("steps") and ENTRIES["adaptive"].applies("robustness_slow")
    assert not ENTRIES["adaptive"].applies("example") and CASES["steps"].duration == 240.0


def test_segment_metrics_on_a_known_trace():
    """A trace with a known queue and estimates: the percentiles from 10 s after each step, the
    estimates' median and their largest relative error against each segment's truth."""
    plant = _steps_plant(duration=120.0)
    t = np.arange(0.0, 120.0, 0.01)
    q = np.where(t < 60.0, 100.0 + np.sin(t), 90.0 + 0.1 * (t - 60.0))
    N = np.where(t < 60.0, 40.0, np.where(t < 70.0, 10.0, 63.0))      # wrong only in its first 10 s
    trace = {"t": t, "q": q, "est.N": N, "est.C": np.full(t.size, 250.0), "est.Tp": np.full(t.size, 0.27)}
    m = segment_metrics(trace, plant)
    seg0 = q[(t >= 10.0) & (t < 60.0)]
    assert m["seg0_q_p50"] == pytest.approx(np.percentile(seg0, 50), abs=1e-12)
    assert m["seg0_q_p5"] == pytest.approx(np.percentile(seg0, 5)) and m["seg0_q_p95"] > 100.9
    assert m["seg1_q_p5"] == pytest.approx(90.0 + 0.1 * (10.0 + 0.05 * 50.0), abs=0.01)
    assert m["seg0_est_N"] == 40.0 and m["seg0_est_N_err"] == 0.0
    assert m["seg1_est_N"] == 63.0 and m["seg1_est_N_err"] == pytest.approx(0.05)
    assert m["seg1_est_Tp_err"] == pytest.approx(0.1) and "seg0_est_N_window" not in m
    assert segment_metrics(trace, {**plant, "scenario": "constant"}) == {}   # one segment: none
    assert not any(k.startswith("seg2") for k in m)


def test_the_adaptive_controller_on_the_step_and_robustness_cases(tmp_path, capsys):
    """75 s of the step scenario (the first step at 60 s) on the fluid plant: the adaptive loop
    retunes for N = 60 and the report has its tables, its estimates against the truth, the
    issue's criteria and the step figure; 15 s of the robustness scenario: its criteria."""
    docs = tmp_path / "docs"
    common = ["--plants", "fluid", "--seeds", "1", "--out", str(tmp_path / "cmp"), "--workers", "1", "--json",
              "--laws", "optimum,adaptive"]
    argv = ["compare", "--cases", "steps", "--duration", "75", *common,
            "--doc", str(docs / "results.md"), "--figures", str(docs / "figures")]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["scenarios"]["steps"]["segments"] == [[0.0, 60.0, 40.0, 250.0, 0.3], [60.0, 75.0, 60.0, 250.0, 0.3]]
    rows = {e: r["metrics"] for r in got["rows"] for e in [r["entry"]]}
    ad = rows["adaptive"]
    assert ad["retunes"]["mean"] == 1.0 and "retunes" not in rows["optimum"]
    # the fluid plant's estimates are exact to a per cent after 10 s in each segment
    for i, truth in enumerate(((40.0, 250.0, 0.3), (60.0, 250.0, 0.3))):
        for q, x in zip(("N", "C", "Tp"), truth):
            assert ad[f"seg{i}_est_{q}"]["mean"] == pytest.approx(x, rel=0.01)
            assert ad[f"seg{i}_est_{q}_err"]["max"] < 0.01
        assert ad[f"seg{i}_q_p50"]["mean"] == pytest.approx(100.0, abs=1.0)
    # in the first segment the adaptive loop runs the optimum's gains: the same queue
    assert ad["seg0_q_p50"] == rows["optimum"]["seg0_q_p50"]
    # after N 40 -> 60 it runs the design for the estimate: a narrower spread than the fixed design's
    width = {e: rows[e]["seg1_q_p95"]["mean"] - rows[e]["seg1_q_p5"]["mean"] for e in rows}
    assert width["adaptive"] < width["optimum"]
    doc = (docs / "results.md").read_text()
    assert "| fluid | 60–75 s: N = 60 | 60/250/0.3 |" in doc
    assert "- fluid: median q within ±5 % of q0 = 100 in every segment: **met**" in doc
    # segment 0 runs the same gains: not narrower, and the report says where
    assert "- fluid: p5–p95 narrower than `optimum`'s in every segment: **not met** (0–60 s: (40, 250, 0.3)" in doc
    assert "](figures/results_steps.png)" in doc and (docs / "figures" / "results_steps.png").stat().st_size > 10_000
    assert main(["compare", "--cases", "robustness", "--duration", "15", *common, "--no-plot",
                 "--doc", str(docs / "robustness.md")]) == 0
    got = json.loads(capsys.readouterr().out)
    assert "seg0_q_p50" not in got["rows"][1]["metrics"] and got["rows"][1]["metrics"]["ise_after"]["mean"] > 0
    assert "- fluid: ISE after the transient below `optimum`'s: **" in (docs / "robustness.md").read_text()


def test_the_stat_keeps_the_largest_value():
    assert Stat.of([0.02, 0.07, None]).max == 0.07 and Stat.of([0.5, 0.5]).max == 0.5
    assert np.isnan(Stat.of([None]).max)


def test_adaptive_packet_is_the_packet_profile_with_adapt_on(tmp_path, capsys):
    """The `adaptive_packet` controller: the packet profile's design (its tuner values, its
    anti-windup) for the network the controller knows; the tuner values its loop runs with."""
    from aqm_tuner.profiles import PROFILES

    argv = ["compare", "--cases", "steps", "--laws", "adaptive_packet", "--plants", "fluid", "--seeds", "1",
            "--duration", "12", "--out", str(tmp_path / "cmp"), "--workers", "1", "--json", "--no-plot",
            "--doc", str(tmp_path / "r.md")]
    assert main(argv) == 0
    got = json.loads(capsys.readouterr().out)
    d = got["designs"]["steps"]["adaptive_packet"]
    prof = PROFILES["packet"]
    assert d["info"]["adapt"] and d["info"]["tuner_values"] == dict(prof.tuner)
    assert all(d["values"][k] == v for k, v in prof.controller.items())
    assert d["info"]["rule"].startswith("the `packet` profile's design for the network it knows")
    assert got["rows"][0]["metrics"]["q_p50"]["mean"] > 0
