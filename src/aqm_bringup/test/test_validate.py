"""`aqm validate`: a short validation as a user runs it, its metrics, refused input."""

import math

import pytest

from aqm_bringup import validate
from aqm_bringup.cli import main
from aqm_plant import packet_ns3


def _argv(tmp_path, models, laws="red", duration="10"):
    return ["validate", "--cases", "n40", "--laws", laws, "--models", models, "--seeds", "1",
            "--duration", duration, "--transient", "5", "--out", str(tmp_path / "val"), "--workers", "1",
            "--doc", str(tmp_path / "docs" / "validation.md"), "--figures", str(tmp_path / "docs" / "figures")]


def test_short_validation_fluid_and_flows(tmp_path, capsys):
    assert main(_argv(tmp_path, "fluid,flows")) == 0
    out = capsys.readouterr().out
    # the table: one row per metric, each model's mean; no error columns without the reference
    assert out.count("n40 (40, 250, 0.3, 100)  red") == 4 and "vs packet" not in out
    doc = (tmp_path / "docs" / "validation.md").read_text()
    assert "aqm validate --cases n40 --laws red --models fluid,flows --seeds 1 --duration 10" in doc
    assert "| n40 (40, 250, 0.3, 100) | red | mean queue [packets] |" in doc
    assert "](figures/validation_queues.png)" in doc and validate.DISCUSSION_MARK in doc
    for name in ("validation_queues.png", "validation_bars.png"):
        assert (tmp_path / "docs" / "figures" / name).stat().st_size > 10_000
    # the hand-written discussion below the mark is kept when the document is regenerated
    (tmp_path / "docs" / "validation.md").write_text(doc + "\nkept text 123\n")
    assert main(_argv(tmp_path, "fluid,flows") + ["--no-plot"]) == 0
    assert "kept text 123" in (tmp_path / "docs" / "validation.md").read_text()
    assert "cached" in capsys.readouterr().err


def test_cell_metrics_on_the_fluid_equilibrium():
    # the tuner's PID on the fluid model holds q at q0 = 100; the fluid equilibrium is then
    # W0 = R0 C / N = (100/250 + 0.3) 250 / 40 = 4.375 packets and p0 W0^2 = 2
    v = validate.case_values("n40", 40.0)
    from aqm_bringup.compare import design_cell

    d = design_cell({"entry": "optimum", "tuner": v["aqm_tuner"], "controller": v["aqm_pid_controller"],
                     "plant": v["aqm_plant"], "options": {}})
    spec = {"values": {"aqm_plant": {**v["aqm_plant"], "model": "fluid"},
                       "aqm_pid_controller": {**v["aqm_pid_controller"], **d["values"]},
                       "aqm_tuner": v["aqm_tuner"]}, "q_ref": 100.0, "transient_end": 25.0}
    m = validate.validate_cell(spec)["metrics"]
    assert m["q_mean"] == pytest.approx(100.0, rel=1e-3) and m["q_std"] < 0.5
    assert m["W_mean"] == pytest.approx(4.375, rel=1e-3)
    assert m["signal_rate"] == pytest.approx(2 / 4.375 ** 2, rel=1e-2)
    assert m["pW2"] == pytest.approx(2.0, rel=1e-2) and m["in_band"] == 1.0


def test_pie_drops_above_its_ecn_threshold():
    assert validate.law_plant_values("pie") == {"packet_drop_above": 0.1}
    assert validate.law_plant_values("red") == {} == validate.law_plant_values("pid")


def test_short_validation_with_the_packet_plant(tmp_path, capsys):
    if not packet_ns3.install_in_ci():
        pytest.skip(packet_ns3.SKIP_REASON)
    assert main(_argv(tmp_path, "packet,native,fluid,flows", laws="pid,pie")) == 0
    out = capsys.readouterr().out
    assert "fluid vs packet" in out and "per-flow vs packet" in out and "packet vs ns-3 native" in out
    res_doc = (tmp_path / "docs" / "validation.md").read_text()
    assert "## The targets" in res_doc and "ns3" in res_doc
    assert "- **packet** within 10 % of ns-3 native on mean queue, queue std, signal rate under pie" in res_doc
    # ns-3 has no PID: no native cells for it (its column stays empty)
    lines = res_doc.splitlines()
    header = next(line for line in lines if line.startswith("| case | law | metric |")).split(" | ")
    row = next(line for line in lines if line.startswith("| n40 (40, 250, 0.3, 100) | pid | mean")).split(" | ")
    assert row[header.index("ns-3 native")] == "-" and row[header.index("packet")] != "-"


def test_red_wait_spaces_the_marks_as_ns3_does():
    """``red_wait`` is RED with red.spacing = wait: the per-flow router then marks about 2 p_b / 3
    per packet instead of count's 2 p_b, so the same RED holds a longer queue."""
    assert validate.LAWS["red_wait"] == ("red", {"red.spacing": "wait"})
    res = validate.validate(["n40"], ["red", "red_wait"], ["flows"], [1], duration=30.0, transient=10.0,
                            out=_cache_dir(), fresh=True)
    count, wait = (res.mean("n40", law, "flows", "q_mean") for law in ("red", "red_wait"))
    assert wait > count + 10.0, (count, wait)


def _cache_dir():
    import tempfile

    return tempfile.mkdtemp(prefix="aqm_validate_test.")


def test_pie_on_the_packet_plant_is_ns3s_pie():
    """Issue 18: the project's PIE on the packet plant, configured as ns-3's PieQueueDisc is
    by default (its sojourn-time delay estimate, target q0/C, T_UPDATE 15 ms, ECN below 0.1,
    ns-3's TCP with its 1 s minimum RTO), against ns-3's own PieQueueDisc on the same network:
    mean queue, queue std and signals per packet within 10 %.  With q/C for the delay (the
    project's PIE before) the queue std was 60 % lower than ns-3's."""
    if not packet_ns3.install_in_ci():
        pytest.skip(packet_ns3.SKIP_REASON)
    from aqm_bringup.compare import design_cell

    v = validate.case_values("n40", 50.0)
    d = design_cell({"entry": "pie", "tuner": v["aqm_tuner"], "controller": v["aqm_pid_controller"],
                     "plant": v["aqm_plant"], "options": {}})

    def metrics(native, **controller):
        spec = {"values": {"aqm_plant": {**v["aqm_plant"], **validate.law_plant_values("pie"),
                                         "model": "packet", "seed": 2},
                           "aqm_pid_controller": {**v["aqm_pid_controller"], **d["values"], **controller},
                           "aqm_tuner": v["aqm_tuner"]},
                "q_ref": 100.0, "transient_end": 20.0, "native": native}
        return validate.validate_cell(spec)["metrics"]

    ns3, ours = metrics(True), metrics(False)
    assert ours["q_std"] > 30.0                          # PIE's limit cycle, as ns-3's
    for key in ("q_mean", "q_std", "signal_rate"):
        assert ours[key] == pytest.approx(ns3[key], rel=0.10), key
    before = metrics(False, **{"pie.qdelay_estimator": "capacity"})
    assert before["q_std"] < 0.6 * ns3["q_std"]


@pytest.mark.parametrize("flags, message", [
    (["--cases", "n41"], "unknown 'n41'"),
    (["--laws", "pie,rde"], "did you mean 'red'"),
    (["--models", "fluid,nope"], "unknown 'nope'"),
    (["--seeds", "0"], "--seeds"),
    (["--duration", "-1"], "--duration = -1.0 is out of range"),
    (["--transient", "nan"], "--transient"),
    (["--workers", "0"], "--workers = 0"),
    (["--set", "aqm_plant.flows_min_rto=-1"], "flows_min_rto"),
])
def test_refused_input_exits_2(flags, message, capsys, tmp_path):
    argv = ["validate", "--out", str(tmp_path / "v"), "--models", "fluid", "--no-plot"] + flags
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "v").exists()          # nothing ran


def test_relative_error_against_the_reference():
    res = validate.ValidationResult(["n40"], ["red"], ["packet", "flows"], [1, 2], 10.0, 5.0,
                                    {("n40", "red", "packet"): {"q_mean": [80.0, 120.0]},
                                     ("n40", "red", "flows"): {"q_mean": [110.0, None]}},
                                    {}, {}, [], "", 0.0)
    assert res.mean("n40", "red", "packet", "q_mean") == 100.0
    assert res.rel("n40", "red", "flows", "q_mean") == pytest.approx(0.10)
    assert math.isnan(res.rel("n40", "red", "flows", "W_mean"))
    checks = validate.target_check(res)
    assert ("flows", "n40", "red", "q_mean", pytest.approx(0.10), True) in checks
