"""``aqm simulate`` and ``aqm run`` in-process (``aqm_bringup.cli.main``): every refusal is
exit 2 with one line naming the value and its range, before anything starts or is
written; accepted values run; the JSON is strict; every design is reported; one q_ref.

``aqm run`` is run up to the point where it would start processes: ``_start_run`` (the
part that starts the stack) and the network-namespace re-exec are replaced by recorders,
so a refused run is shown to start nothing, and an accepted one costs nothing.
"""

import contextlib
import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from aqm_bringup import cli, cli_loop
from aqm_common.jsonutil import loads as strict_loads
from aqm_bringup.stack_config import find_config, load_stack_config


def aqm(argv):
    """Run ``aqm ARGV`` in this process: (status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def _refused(rc, out, err, text):
    """A refusal: exit 2, nothing on stdout, one ``error:`` line on stderr containing ``text``."""
    assert rc == 2, (rc, out, err)
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert text in lines[0], err


class StartRecorder:
    """Stands in for what ``aqm run`` does after its checks: re-exec, start the stack."""

    def __init__(self):
        self.reexec = []
        self.started = []

    def start(self, args, config, retunes, domain, out, loops=1):
        assert out.is_dir() and loops == 1
        self.started.append((config, retunes, domain, out))
        return 0


@pytest.fixture
def no_start(monkeypatch):
    rec = StartRecorder()
    monkeypatch.setattr("aqm_common.rosenv.reexec_in_private_netns", rec.reexec.append)
    monkeypatch.setattr(cli_loop, "_start_run", rec.start)
    return rec


@pytest.fixture
def files(tmp_path):
    d = tmp_path / "files"
    d.mkdir()
    (d / "binary.yaml").write_bytes(Path("/bin/sh").resolve().read_bytes()[:400])
    (d / "latin1.yaml").write_bytes("aqm_plant:\n  ros__parameters:\n    scenario: caf\u00e9\n".encode("latin-1"))
    (d / "empty.yaml").write_text("")
    (d / "list.yaml").write_text("- aqm_plant\n- aqm_tuner\n")
    (d / "tuner_n.yaml").write_text("aqm_tuner:\n  ros__parameters:\n    N: 1e308\n")
    (d / "typo.yaml").write_text("aqm_plnt:\n  ros__parameters:\n    N: 40\n")
    return d


# (arguments, a text the one-line refusal must contain); {d} is the directory of `files`
REFUSED = [
    (["--duration", "0"], "duration = 0 (the plant's 'run until stopped') is not a run"),
    (["--duration", "0.001"], "duration = 0.001 s is out of range: must be in [0.02, 10000] s"),
    # the loop's range, not the plant node's [0, 1e9] ("0 = run until stopped"), issue 18
    (["--duration", "1e12"], "duration = 1000000000000.0 s is out of range: must be in [0.02, 10000] s"),
    (["--duration", "-1"], "duration = -1.0 s is out of range: must be in [0.02, 10000] s"),
    (["--duration", "nan"], "duration = nan s is out of range: must be in [0.02, 10000] s"),
    (["--duration", "abc"], "duration = 'abc' has the wrong type"),
    (["--duration", "1e999"], "duration = '1e999' has the wrong type"),   # out of double range: a string
    (["--config", "{d}/binary.yaml"], "is a binary file"),
    (["--config", "{d}/latin1.yaml"], "is not UTF-8 text: byte 0xe9"),
    (["--config", "{d}/empty.yaml"], "it is empty"),
    (["--config", "{d}/list.yaml"], "the top level (line 1) must map node names"),
    (["--config", "{d}"], "is a directory"),
    (["--config", "{d}/nope.yaml"], "not found"),
    (["--config", "{d}/typo.yaml"], "unknown node section 'aqm_plnt'"),
    (["--config", "{d}/tuner_n.yaml"], "N = 1e+308"),
    (["--set", "aqm_plant.N"], "must look like node.param=value"),
    (["--set", "aqm_plnt.N=3"], "unknown node 'aqm_plnt' (did you mean 'aqm_plant'?)"),
    (["--set", "aqm_plant.NN=3"], "aqm_plant has no parameter 'NN' (did you mean 'N'?)"),
    (["--set", "aqm_plant.N=nan"], "N = nan is not finite: must be in (0, 1e+09]"),
    (["--set", "aqm_plant.N=.inf"], "N = inf is not finite"),
    (["--set", "aqm_plant.N="], "empty value"),
    (["--set", "aqm_plant.N=[1, 2]"], "N = [1, 2] has the wrong type"),
    (["--set", "aqm_tuner.w1_num=[1, 2.5]"], "mixes double and integer"),
    (["--set", "aqm_tuner.N=1e308"], "N = 1e+308"),
    (["--set", "aqm_plant.seed=3.0"], "seed = 3.0 is a double"),
    (["--retune-at", "5"], "--retune-at needs at least one of --N, --C, --Tp"),
    (["--N", "60"], "--N set a retune event and need --retune-at T"),
    (["--retune-at", "-1", "--N", "60"], "--retune-at = -1 s is out of range: must be in (0, 60) s"),
    (["--retune-at", "nan", "--N", "60"], "--retune-at = nan s is out of range"),
    (["--retune-at", "60", "--N", "60"], "--retune-at = 60 s is out of range"),
    (["--retune-at", "x", "--N", "60"], "--retune-at = 'x' is not a number"),
    (["--retune-at", "5", "--N", "0"], "N = 0.0 is out of range: must be > 0"),
    (["--retune-at", "5", "--C", "-1"], "C = -1.0 is out of range"),
    (["--retune-at", "5", "--N", "5000"], "the retune --N 5000 would be refused by the tuner"),
    (["--seed", "-1"], "seed = -1 is out of range: must be an integer in [0, 9223372036854775807]"),
    (["--seed", "1.5"], "seed = 1.5 is a double"),
    (["--law", "foo"], "law = 'foo' is not allowed: must be one of 'pid'"),
    (["--model", "tcp"], "model = 'tcp' is not allowed"),
    (["--scenario", "wave"], "scenario = 'wave' is not allowed"),
]
REFUSED_RUN = [
    (["--real-time-factor", "-1"], "real_time_factor = -1.0 is out of range: must be in [0, 1e+06]"),
    (["--real-time-factor", "nan"], "real_time_factor = nan is not finite"),
    (["--domain-id", "300"], "ROS_DOMAIN_ID = 300 is out of range: must be in [0, 101]"),
    (["--domain-id", "-1"], "ROS_DOMAIN_ID = -1 is out of range"),
    (["--domain-id", "1.5"], "--domain-id = 1.5 is not an integer"),
    (["--domain-id", "x"], "--domain-id = 'x' is not a number"),
]


@pytest.mark.parametrize("args, text", REFUSED)
def test_simulate_refuses_before_anything_starts(tmp_path, files, args, text):
    out_dir = tmp_path / "out"
    rc, out, err = aqm(["simulate", "--out", out_dir, *(a.format(d=files) for a in args)])
    _refused(rc, out, err, text)
    assert not out_dir.exists(), "a refused run wrote its output directory"


@pytest.mark.parametrize("args, text", REFUSED + REFUSED_RUN)
def test_run_refuses_before_anything_starts(tmp_path, files, no_start, args, text):
    out_dir = tmp_path / "out"
    rc, out, err = aqm(["run", "--out", out_dir, *(a.format(d=files) for a in args)])
    _refused(rc, out, err, text)
    assert not out_dir.exists()
    assert no_start.reexec == [] and no_start.started == []


@pytest.mark.parametrize("verb", ["simulate", "run"])
def test_unwritable_output_directory_is_refused(tmp_path, no_start, verb):
    (tmp_path / "file").write_text("x")
    for where, text in ((Path("/proc/aqm-x"), "No such file or directory"),
                        (tmp_path / "file" / "sub", "Not a directory")):
        rc, out, err = aqm([verb, "--out", where, "--duration", "1", "--no-tune" if verb == "simulate"
                            else "--no-compare"])
        _refused(rc, out, err, f"--out '{where}': cannot write there: {text}")
    assert no_start.started == []


def test_argparse_refusals_are_status_2_in_process():
    assert aqm(["simulate", "--duration"])[0] == 2
    assert aqm(["simulate", "--no-such-flag"])[0] == 2
    assert aqm(["simulate", "--help"])[0] == 0


def test_run_checks_then_reexecs_with_its_own_command_line(tmp_path, no_start):
    argv = ["run", "--out", str(tmp_path / "o"), "--duration", "1e1", "--set", "aqm_plant.N=1e2",
            "--retune-at", "5", "--N", "6e1", "--domain-id", "0x10"]
    rc, out, err = aqm(argv)
    assert rc == 0, err
    assert no_start.reexec and no_start.reexec[0][-len(argv):] == argv
    config, retunes, domain, out_dir = no_start.started[0]
    assert config.plant["duration"] == 10.0 and config.plant["N"] == 100.0
    assert config.overrides["aqm_plant"] == {"N": 100.0, "duration": 10.0}   # typed, passed on as -p
    assert retunes == [(5, {"N": 60.0})] and domain == 16 and out_dir == tmp_path / "o"


def test_numbers_read_as_ros_reads_them():
    """The forms of issue 9.5: 1e3 on the command line and 1e1 in YAML are numbers."""
    rc, out, err = aqm(["simulate", "--no-tune", "--no-plot", "--json", "--duration", "1e0",
                        "--set", "aqm_plant.N=1e3", "--set", "aqm_plant.C=0x3e8", "--seed", "010"])
    assert rc == 0, err
    doc = strict_loads(out)
    assert doc["metrics"]["samples"] == 100


def test_simulate_json_is_strict_with_undefined_values(tmp_path):
    # 2 s: the loop never settles, settling_time is undefined (NaN -> null)
    rc, out, err = aqm(["simulate", "--duration", "2", "--json", "--out", tmp_path])
    assert rc == 0, err
    doc = strict_loads(out)
    assert doc["metrics"]["settling_time"] is None
    assert Path(doc["outputs"]["plot"]).is_file()
    assert all(math.isfinite(v) for v in doc["designs"][0]["design"]["gains"].values())


def test_every_design_is_reported_with_the_time_it_went_live():
    # (a nominal network other than the paper's: no comparison runs, a faster test)
    args = ["--duration", "8", "--no-plot", "--set", "aqm_tuner.N=49", "--retune-at", "7.005", "--N", "60"]
    rc, out, err = aqm(["simulate", "--json", *args])
    assert rc == 0, err
    doc = strict_loads(out)
    first, second = doc["designs"]
    assert first["live_from"] == 0.0 and second["seen_at"] == 7.01 and second["live_from"] == 7.01
    assert second["design"]["gains"] != first["design"]["gains"]
    assert doc["design"] == first["design"]
    assert doc["events"] == [{"at": 7.005, "applied_at": 7.01, "event": "retune N = 60",
                              "values": {"N": 60.0}, "outcome": "accepted"}]
    rc, out, err = aqm(["simulate", *args])
    assert "== design 2 (retune; seen at t = 7.01 s, gains live from t = 7.01 s)" in out
    assert out.count("optimum r ") == 2


def test_designs_live_from_the_sample_their_gains_act():
    """The rule of both verbs, on a trace: the first sample at or after the design's
    appearance at which the controller ran its three gains."""
    from aqm_bringup.trace import Trace

    t = np.arange(6) * 0.5
    kp = np.array([1, 1, 1, 2, 2, 2], float)
    cols = {"t": t, "q": t, "ctl.kp": kp, "ctl.ki": kp, "ctl.kd": kp}
    designs = [(t0, {"gains": {"Kp": g, "Ki": g, "Kd": g}}) for t0, g in ((math.nan, 1.0), (1.0, 2.0), (2.0, 3.0))]
    got = [(d["seen_at"], d["live_from"]) for d in cli_loop._designs(Trace(cols, designs))]
    assert got[:2] == [(0.0, 0.0), (1.0, 1.5)]
    assert got[2][0] == 2.0 and math.isnan(got[2][1])       # never live


def test_one_q_ref_rule_for_both_verbs():
    """The controller's q_ref (its state), else the q_ref it started with after the push."""
    from aqm_bringup.trace import Trace

    config = load_stack_config(find_config("paper_example.yaml"),
                               {"aqm_pid_controller": {"q_ref": 80.0}, "aqm_tuner": {"q0": 120.0}})
    t = np.arange(3.0)
    with_state = Trace({"t": t, "q": t, "ctl.q_ref": np.array([np.nan, 120.0, 120.0])})
    without = Trace({"t": t, "q": t})                  # e.g. RED: no q_ref in its state
    assert cli_loop._q_ref(with_state, config, tuned=False) == 120.0
    assert cli_loop._q_ref(without, config, tuned=True) == 120.0        # the tuner pushed q0
    assert cli_loop._q_ref(without, config, tuned=False) == 80.0        # --no-tune
    untuned = load_stack_config(find_config("paper_example.yaml"),
                                {"aqm_pid_controller": {"q_ref": 80.0}, "aqm_tuner": {"auto_push": False}})
    assert cli_loop._q_ref(without, untuned, tuned=True) == 80.0
    # simulate --no-tune: metrics against the controller's own set point
    rc, out, err = aqm(["simulate", "--no-tune", "--no-plot", "--json", "--duration", "1",
                        "--set", "aqm_pid_controller.q_ref=80"])
    assert rc == 0 and strict_loads(out)["q_ref"] == 80.0


# ------------------------------------------------------------------ properties
def _texts(*good):
    """A flag's value: good ones, and what a user could type wrongly."""
    bad = st.sampled_from(["", "x", "nan", ".inf", "-1", "0", "1e999", "[1]", "true", "{a: 1}", "'3'", "1e-400"])
    return st.one_of(st.sampled_from(good), bad, st.floats(allow_nan=True).map(repr), st.text(max_size=6))


_SET = st.tuples(
    st.sampled_from(["aqm_plant", "aqm_pid_controller", "aqm_tuner", "aqm_plnt", ""]),
    st.sampled_from(["N", "C", "Tp", "q0", "kp", "q_ref", "p_min", "p_max", "q_init", "W_init", "model",
                     "coefficients", "auto_push", "NN", "seed", "duration"]),
    _texts("40", "1e2", "0.25", "0x10", "fluid", "paper", "yes", "off", "3"),
).map(lambda t: f"{t[0]}.{t[1]}={t[2]}")

_FLAGS = st.fixed_dictionaries({}, optional={
    "--duration": _texts("0.05", "1e-1", "0.3", "0x1p-3"),
    "--seed": _texts("0", "7", "010"),
    "--model": st.sampled_from(["fluid", "flows", "tcp", "FLUID"]),
    "--law": st.sampled_from(["pid", "pie", "red", "pi_hollot", "lqr"]),
    "--scenario": st.sampled_from(["constant", "steps", "paper_robustness", "sine"]),
    "--retune-at": _texts("0.05", "0.1"),
    "--N": _texts("40", "6e1"),
    "--Tp": _texts("0.25", "3e-1"),
    "--set": st.lists(_SET, max_size=3),
})


def _argv(flags, duration: str | None = "0.2") -> list[str]:
    argv = []
    for flag, value in flags.items():
        for v in (value if isinstance(value, list) else [value]):
            argv += [flag, v]
    if "--duration" not in flags and duration is not None:
        argv += ["--duration", duration]
    return argv


def _runs_or_refuses(rc, out, err):
    assert rc in (0, 2), (rc, err)
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and len(lines[0]) > 10, err


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_FLAGS, st.booleans())
def test_property_simulate_runs_or_exits_2(flags, tune):
    """Any combination of flags: a run (strict JSON) or one refusal line, never a traceback."""
    argv = ["simulate", "--no-plot", "--json", *_argv(flags)] + ([] if tune else ["--no-tune"])
    rc, out, err = aqm(argv)
    event(f"status {rc}")
    _runs_or_refuses(rc, out, err)
    if rc == 0:
        assert strict_loads(out)["metrics"]["samples"] >= 2


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(_FLAGS, st.fixed_dictionaries({}, optional={
    "--real-time-factor": _texts("0", "1", "2.5e0"), "--domain-id": _texts("0", "42", "101", "0x10")}))
def test_property_run_starts_or_refuses_without_starting(no_start, tmp_path, flags, run_flags):
    """Any flags: ``aqm run`` reaches the start of the stack with checked values, or exits 2
    with one line and starts nothing, writes nothing."""
    out_dir = tmp_path / f"out-{len(no_start.started)}-{len(no_start.reexec)}"
    before = len(no_start.started)
    rc, out, err = aqm(["run", "--out", out_dir, *_argv(flags), *_argv(run_flags, duration=None)])
    event(f"status {rc}")
    _runs_or_refuses(rc, out, err)
    if rc == 2:
        assert len(no_start.started) == before and not out_dir.exists()
    else:
        config = no_start.started[-1][0]
        assert 2 <= config.plant["duration"] / config.plant["sample_period"] <= 1e6 + 1e-6


def test_the_report_says_which_steady_state_window_it_used(tmp_path):
    """Issue 18, defect 9: the summary names the window and its number of samples."""
    rc, out, err = aqm(["simulate", "--duration", "20", "--no-plot", "--transient", "12"])
    assert rc == 0, err
    assert "steady state over t >= 12 s, 800 samples, fixed by --transient 12" in out
    rc, out, err = aqm(["simulate", "--duration", "20", "--no-plot", "--json"])
    doc = strict_loads(out)
    w = doc["window"]
    assert w["samples"] == doc["metrics"]["window_samples"] and w["from"] == doc["metrics"]["transient_end"]
    assert w["rule"] in ("from the 2 % settling time",
                         "from half the run: no 2 % settling before the last quarter of the run")
    for bad in ("-1", "20", "nan", "x"):
        _refused(*aqm(["simulate", "--duration", "20", "--no-plot", "--transient", bad]), "--transient")


def test_run_without_out_writes_into_the_directory_it_made(tmp_path, no_start, monkeypatch):
    """Issue 18: the directory made before the network-namespace re-exec was left empty (the
    re-executed run chose a new results/run-<time>); now the re-exec is told to use it."""
    monkeypatch.chdir(tmp_path)
    rc, out, err = aqm(["run", "--duration", "1"])
    assert rc == 0, err
    made = [p for p in (tmp_path / "results").iterdir()]
    assert len(made) == 1 and made[0].name.startswith("run-")
    argv = no_start.reexec[0]
    assert argv[-2:] == ["--out", str(made[0].resolve())]


def test_a_config_without_a_node_section_says_so(tmp_path):
    """Issue 18: a config without a tuner section ran on the tuner's built-in defaults without a word."""
    cfg = tmp_path / "no_tuner.yaml"
    cfg.write_text("aqm_plant:\n  ros__parameters:\n    duration: 2.0\n"
                   "/**/aqm_pid_controller:\n  ros__parameters:\n    q_ref: 100.0\n")
    rc, out, err = aqm(["simulate", "--config", cfg, "--no-plot", "--set", "aqm_tuner.N=40"])
    assert rc == 0, err
    notes = [line for line in err.splitlines() if line.startswith("note: ")]
    assert len(notes) == 1 and "has no section for aqm_tuner" in notes[0], err
    assert "built-in defaults (N = 40.0, C = 300.0, Tp = 0.2, q0 = 100.0, ...) and the command line's values" in notes[0]
    rc, out, err = aqm(["simulate", "--no-plot", "--duration", "2"])     # the shipped config: no note
    assert rc == 0 and "note:" not in err


@pytest.mark.parametrize("args, text", [
    (["--set", "aqm_plant.n=40"], "aqm_plant has no parameter 'n' (did you mean 'N'?)"),
    (["--set", "aqm_tuner.tp=0.2"], "aqm_tuner has no parameter 'tp' (did you mean 'Tp'?)"),
    (["--set", "aqm_tuner.w1_num=[0.0, 0.0]"], "w1 numerator = [0.0, 0.0] is the zero polynomial"),
])
def test_small_refusals_of_issue_18(tmp_path, args, text):
    """Issue 18, item 10: no did-you-mean for a case slip; numpy reprs ([np.float64(0.0), ...])."""
    rc, out, err = aqm(["simulate", "--no-plot", *args])
    _refused(rc, out, err, text)
    assert "np.float64" not in err


def test_profile_and_calibration_flags_set_the_tuner_and_the_controller(tmp_path, no_start):
    """--profile packet --calibration FILE (issue 16): the profile's tuner and controller values and
    the calibration file (absolute, the nodes need not share the directory), before --set; the
    in-process loop designs for the network the calibration measured."""
    cal = Path(__file__).resolve().parents[3] / "config" / "calibration" / "packet_example.json"
    rc, out, err = aqm(["simulate", "--profile", "packet", "--calibration", cal, "--duration", "2",
                        "--no-plot", "--json", "--out", tmp_path / "s"])
    assert rc == 0, err
    d = strict_loads(out)["designs"][0]["design"]
    assert d["operating_point"]["N"] == pytest.approx(40.0) and d["derivative_filter"]["range"] == [0.01, 1.0]
    rc, out, err = aqm(["run", "--profile", "packet", "--calibration", cal.relative_to(Path.cwd()) if
                        cal.is_relative_to(Path.cwd()) else cal, "--set", "aqm_tuner.noise_weight=3",
                        "--out", tmp_path / "r"])
    assert rc == 0, err
    config = no_start.started[0][0]
    assert config.tuner["calibration_file"] == str(cal) and config.tuner["noise_weight"] == 3.0
    assert config.controller["anti_windup"] == "conditional_integration_pi"
    assert config.tuner["derivative_filter_max"] == 1.0
