"""The shipped parameter files apply under any namespace, for the real nodes (rcl's
``/**/<node>:`` matching) and for ``aqm``'s own loader alike."""

from pathlib import Path

import pytest
import yaml

from aqm_bringup.stack_config import NODE_SPECS, load_stack_config
from aqm_common.params import ParameterError
from rosutil import Probe, start_node, wait_until

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "config").glob("*.yaml"))


def file_values(path: Path) -> dict[str, dict]:
    """The file's own sections, node -> parameters (nested ones flattened like ROS)."""
    from aqm_common.params import flatten

    doc = yaml.safe_load(path.read_text())
    return {key: flatten(body["ros__parameters"]) for key, body in doc.items()}


def test_every_config_is_shipped_in_the_any_namespace_form():
    assert {p.name for p in CONFIGS} >= {"paper_example.yaml", "paper_robustness.yaml", "live_demo.yaml"}
    for path in CONFIGS:
        assert sorted(file_values(path)) == sorted(f"/**/{n}" for n in NODE_SPECS), path


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_the_loader_reads_every_value_of_the_any_namespace_sections(path):
    config = load_stack_config(path)
    for key, values in file_values(path).items():
        node = key.removeprefix("/**/")
        for name, value in values.items():
            got = config.ros[node][name] if name in config.ros[node] else config.values[node][name]
            got = list(got) if isinstance(got, tuple) else got     # float arrays are tuples
            assert got == (list(value) if isinstance(value, list) else value), (path.name, node, name)


def test_live_demo_runs_in_real_time_until_stopped():
    config = load_stack_config(ROOT / "config" / "live_demo.yaml")
    assert config.plant["real_time_factor"] == 1.0 and config.plant["duration"] == 0.0
    # otherwise the paper's example
    example = load_stack_config(ROOT / "config" / "paper_example.yaml")
    for node in NODE_SPECS:
        diff = {k for k in example.values[node] if example.values[node][k] != config.values[node][k]}
        assert diff == ({"real_time_factor", "duration"} if node == "aqm_plant" else set()), node


def test_the_loader_refuses_a_section_for_a_namespace_it_would_not_apply(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/router1/aqm_plant:\n  ros__parameters:\n    N: 40.0\n")
    with pytest.raises(ParameterError, match="unknown node section"):
        load_stack_config(bad)


@pytest.mark.ros
def test_nodes_in_a_namespace_apply_the_shipped_config(ros_env, tmp_path):
    # the reproduction: -r __ns:=/router1 --params-file config/paper_example.yaml
    config = ROOT / "config" / "paper_example.yaml"
    remaps = {"__ns": "/router1", "/clock": "clock"}
    procs = [start_node(exe, ros_env, tmp_path, params_files=[str(config)], remaps=remaps,
                        params={"paused": True} if exe == "aqm_plant" else None)
             for exe in ("aqm_plant", "aqm_pid_controller")]
    try:
        with Probe(ros_env, "config_probe") as probe:
            want = {"/router1/aqm_plant": {"N": 40.0, "real_time_factor": 0.0, "duration": 60.0},
                    "/router1/aqm_pid_controller": {"use_sim_time": True, "red.max_th": 150.0,
                                                    "q_ref": 100.0}}
            for node, values in want.items():
                assert wait_until(lambda: probe.parameter_client(node).services_are_ready(), 30), node
                assert probe.get_parameters(node, list(values)) == values, node
    finally:
        for proc in procs:
            assert proc.stop() == 0, proc.output()
