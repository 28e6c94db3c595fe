"""aqm_common.ros, the glue of every node: parameter types, refusal messages, start-up errors.

In-process against a real rclpy node (NodeParameters), and as processes for each of
the three executables (run_node: one-line errors with exit status 2).
"""

import pytest

from rosutil import Probe, start_node, wait_until

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from aqm_common.params import ParameterError, ParamSpec  # noqa: E402
from aqm_common.ros import (NodeParameters, explain_refusal, quiet_on_shutdown,  # noqa: E402
                            ros_arguments_problem)

SPECS = [ParamSpec("N", 40.0, "number of TCP flows", min=0.0, min_exclusive=True),
         ParamSpec("w", (1.0, 2.0), "weights", min_length=1, max_length=4),
         ParamSpec("count", 3, "an integer", min=0)]
NODES = ["aqm_tuner", "aqm_pid_controller", "aqm_plant"]


def bare_check(candidate, changed):
    """A veto whose reason names no parameter (what a ZeroDivisionError gives)."""
    return "float division by zero" if candidate["N"] > 1e300 else None


@pytest.fixture
def context(ros_env):
    made = []

    def make(*args):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]),
                   args=["--ros-args", *args] if args else None)
        node = rclpy.create_node("glue_test", context=ctx)
        made.append((ctx, node))
        return node

    yield make
    for ctx, node in made:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def types(node, *names):
    return [node.get_parameter(n).type_ for n in names]


def test_an_integer_for_a_float_parameter_stays_a_double(context):
    node = context()
    params = NodeParameters(node, SPECS)
    assert node.set_parameters([Parameter("N", value=12)])[0].successful
    assert node.set_parameters([Parameter("w", value=[1, 3])])[0].successful
    assert params["N"] == 12.0 and params["w"] == (1.0, 3.0)
    assert types(node, "N", "w") == [Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY]
    assert node.get_parameter("N").value == 12.0 and isinstance(node.get_parameter("N").value, float)
    # integers stay integers
    assert node.set_parameters([Parameter("count", value=5)])[0].successful
    assert types(node, "count") == [Parameter.Type.INTEGER]
    # the descriptor keeps the declared type, also after a refused value of another type
    res = node.set_parameters([Parameter("N", value="abc")])
    assert not res[0].successful and "N = 'abc' has the wrong type" in res[0].reason
    assert node.describe_parameter("N").type == ParameterType.PARAMETER_DOUBLE
    assert types(node, "N") == [Parameter.Type.DOUBLE] and params["N"] == 12.0


def test_start_up_integers_for_float_parameters_are_doubles(context):
    node = context("-p", "N:=7", "-p", "w:=[4, 5]")
    params = NodeParameters(node, SPECS)
    assert params["N"] == 7.0 and params["w"] == (4.0, 5.0)
    assert types(node, "N", "w") == [Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY]


def test_a_bare_veto_reason_names_the_refused_values(context):
    node = context()
    params = NodeParameters(node, SPECS, check=bare_check)
    res = node.set_parameters_atomically([Parameter("N", value=1e308), Parameter("count", value=1)])
    assert not res.successful
    assert res.reason == "refused N = 1e+308, count = 1: float division by zero"
    assert params["N"] == 40.0 and params["count"] == 3


def test_a_bare_veto_at_start_up_names_the_given_values(context):
    node = context("-p", "N:=1e308")
    with pytest.raises(ParameterError, match=r"^refused N = 1e\+308: float division by zero$"):
        NodeParameters(node, SPECS, check=bare_check)


def test_explain_refusal_keeps_a_reason_that_names_the_value():
    reason = "no TCP equilibrium for N = 2000.0, C = 250.0"
    assert explain_refusal(reason, {"N": 2000.0}) == reason
    assert explain_refusal("boom", {}) == "boom"
    assert explain_refusal("boom", {"C": 1.0}) == "refused C = 1.0: boom"


def test_a_callback_running_during_shutdown_ends_quietly(ros_env):
    """What printed "exception was never retrieved: failed to check service availability"."""
    from std_srvs.srv import Trigger

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("glue_shutdown", context=ctx)
    client = node.create_client(Trigger, "somewhere")
    guarded = quiet_on_shutdown(node, client.service_is_ready)
    assert guarded() is False
    rclpy.shutdown(context=ctx)          # what SIGINT does while a timer callback runs
    try:
        with pytest.raises(Exception, match="failed to check service availability"):
            client.service_is_ready()
        assert guarded() is None
        # a failure while the context is fine is not hidden
        ctx2 = rclpy.Context()
        rclpy.init(context=ctx2, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
        node2 = rclpy.create_node("glue_alive", context=ctx2)
        with pytest.raises(ZeroDivisionError):
            quiet_on_shutdown(node2, lambda: 1 / 0)()
        node2.destroy_node()
        rclpy.shutdown(context=ctx2)
    finally:
        node.destroy_node()


def test_params_file_problems(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("aqm_tuner:\n  ros__parameters:\n    N: 40.0\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text("aqm_tuner:\n  ros__parameters: [1,\n")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\x00\x01\x02\xff")
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    assert ros_arguments_problem(["x", "--ros-args", "--params-file", str(good)]) is None
    assert ros_arguments_problem(["x", "--params-file", str(tmp_path / "no.yaml")]) is None  # not a ROS arg
    cases = {str(tmp_path / "no.yaml"): "No such file or directory", str(bad): "not valid YAML (line 3",
             str(binary): "not a text file", str(scalar): "must map node names",
             str(tmp_path): "Is a directory"}
    for path, text in cases.items():
        problem = ros_arguments_problem(["x", "--ros-args", "--params-file", path])
        assert problem.startswith(f"--params-file {path}: ") and text in problem, problem
    assert ros_arguments_problem(["x", "--ros-args", "--params-file"]) == "--params-file needs a file name"


@pytest.mark.parametrize("exe", NODES)
def test_refused_command_lines_end_with_one_line_and_status_2(ros_env, tmp_path, exe):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"{exe}:\n  ros__parameters: [1,\n")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\x00\x01binary")
    for args, text in (
            (["--params-file", str(tmp_path / "missing.yaml")], "No such file or directory"),
            (["--params-file", str(bad)], "not valid YAML"),
            (["--params-file", str(binary)], "not a text file"),
            (["-p", "x:=[1,"], "Couldn't parse parameter override rule"),
            (["--remap"], "--remap")):
        proc = start_node(exe, ros_env, tmp_path, extra_args=["--ros-args", *args])
        assert proc.wait(30) == 2, proc.output()
        lines = proc.output().strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], (args, lines)


@pytest.mark.parametrize("exe, name, value", [("aqm_tuner", "N", 40), ("aqm_pid_controller", "q_ref", 1),
                                              ("aqm_plant", "Tp", 1)])
def test_every_node_keeps_float_parameters_double(ros_env, tmp_path, exe, name, value):
    with Probe(ros_env) as probe:
        proc = start_node(exe, ros_env, tmp_path)
        try:
            assert wait_until(lambda: _has_service(probe, f"/{exe}/set_parameters"), 30), proc.output()
            res = probe.set_parameters(f"/{exe}", {name: value})       # an integer
            assert res[0].successful, res[0].reason
            got = probe.get_parameters(f"/{exe}", [name])[name]
            assert got == float(value) and isinstance(got, float)
        finally:
            assert proc.stop() == 0, proc.output()


def _has_service(probe, name):
    return any(n == name for n, _ in probe.node.get_service_names_and_types())


def test_undeclared_and_out_of_range_parameters_are_refused_in_the_nodes_words(context):
    """Issue 18, item 10: ``ros2 param set /aqm_tuner nonexistent 1`` answered "undeclared
    parameter(s): []" (rclpy consumes its generator of names before formatting it), and a value
    outside a descriptor's closed range was refused in rclpy's generic words."""
    from rclpy.exceptions import ParameterNotDeclaredException

    node = context()
    specs = SPECS + [ParamSpec("q_ref", 100.0, "set point", min=0.0, max=1e12)]
    params = NodeParameters(node, specs)
    with pytest.raises(ParameterNotDeclaredException) as exc:
        node.set_parameters_atomically([Parameter("nonexistent", value=1)])
    assert "'nonexistent': glue_test has no such parameter" in str(exc.value)
    with pytest.raises(ParameterNotDeclaredException) as exc:
        node.set_parameters_atomically([Parameter("n", value=1.0)])
    assert "did you mean 'N'?" in str(exc.value)
    for value, text in ((-5.0, "q_ref = -5.0 is out of range: must be in [0, 1e+12] (set point)"),
                        (float("nan"), "q_ref = nan is not finite: must be in [0, 1e+12]")):
        res = node.set_parameters([Parameter("q_ref", value=value)])[0]
        assert not res.successful and res.reason.startswith(text), res.reason
    assert params["q_ref"] == 100.0 and node.get_parameter("q_ref").value == 100.0
    assert node.set_parameters([Parameter("q_ref", value=150.0)])[0].successful
    assert params["q_ref"] == 150.0
    # the descriptor keeps its range (ros2 param describe, rqt)
    d = node.describe_parameter("q_ref")
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 1e12)


def test_the_parameter_service_names_an_undeclared_parameter(ros_env, tmp_path):
    with Probe(ros_env) as probe:
        proc = start_node("aqm_tuner", ros_env, tmp_path)
        try:
            assert wait_until(lambda: _has_service(probe, "/aqm_tuner/set_parameters"), 30), proc.output()
            res = probe.set_parameters("/aqm_tuner", {"nonexistent": 1})[0]
            assert not res.successful
            assert "'nonexistent': aqm_tuner has no such parameter" in res.reason, res.reason
            res = probe.set_parameters("/aqm_tuner", {"n": 40.0})[0]
            assert "did you mean 'N'?" in res.reason, res.reason
        finally:
            assert proc.stop() == 0, proc.output()
