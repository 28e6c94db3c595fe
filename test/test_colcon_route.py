"""The colcon route: build the workspace as an overlay and start every executable as
``ros2 run`` would find it (ament index -> ``<prefix>/lib/<pkg>/<exe>``).

The ros2 CLI itself is not installable here; ``ros2 run pkg exe`` resolves the
package prefix through the ament index on ``AMENT_PREFIX_PATH`` and executes
``<prefix>/lib/<pkg>/<exe>``, which is exactly what these tests do with the
environment that ``install/setup.bash`` sets up.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rosutil import Probe, start_node, wait_until

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
EXECUTABLES = [("aqm_plant", "aqm_plant"), ("aqm_pid_controller", "aqm_pid_controller"),
               ("aqm_tuner", "aqm_tuner"), ("aqm_bringup", "aqm_stack")]
#: the nodes each executable brings up (aqm_stack: the three in one process)
NODES = {"aqm_stack": ("aqm_plant", "aqm_pid_controller", "aqm_tuner")}


@pytest.fixture(scope="module")
def overlay(tmp_path_factory):
    """``colcon build`` of src/ into a temporary build/install; the overlay's environment."""
    if shutil.which("colcon", path=str(VENV_BIN)) is None:
        pytest.fail("colcon is not installed in the venv (requirements.txt has colcon-common-extensions)")
    base = tmp_path_factory.mktemp("colcon")
    env = dict(os.environ)
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env['PATH']}"
    env["AMENT_PREFIX_PATH"] = sys.prefix  # the underlay: the venv's ROS message packages
    build = subprocess.run(
        ["colcon", "--log-base", str(base / "log"), "build", "--base-paths", str(ROOT / "src"),
         "--build-base", str(base / "build"), "--install-base", str(base / "install")],
        cwd=base, env=env, capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    install = base / "install"
    # the environment `source install/setup.bash` gives
    dump = subprocess.run(["bash", "-c", f"source {install}/setup.bash && {sys.executable} -c "
                           "'import json, os; print(json.dumps(dict(os.environ)))'"],
                          env=env, capture_output=True, text=True, timeout=60, check=True)
    return install, json.loads(dump.stdout.strip().splitlines()[-1])


def test_build_installs_executables_and_index_markers(overlay):
    install, _ = overlay
    for pkg, exe in EXECUTABLES + [("aqm_bringup", "aqm")]:
        path = install / pkg / "lib" / pkg / exe
        assert path.is_file() and os.access(path, os.X_OK), path
        assert (install / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()
        assert (install / pkg / "share" / pkg / "package.xml").is_file()
    for name in ("paper_example.yaml", "paper_robustness.yaml", "live_demo.yaml"):
        assert (install / "aqm_bringup" / "share" / "aqm_bringup" / "config" / name).is_file(), name


def test_ament_index_resolves_the_overlay(overlay):
    install, env = overlay
    code = ("from ament_index_python.packages import get_package_prefix as g; import aqm_plant; "
            "print(g('aqm_plant')); print(g('std_msgs')); print(aqm_plant.__file__)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert Path(out[0]) == install / "aqm_plant"
    assert Path(out[1]) == Path(sys.prefix)          # messages from the underlay
    assert Path(out[2]).is_relative_to(install)       # the overlay's code, not the source tree


@pytest.mark.parametrize("pkg, exe", EXECUTABLES)
def test_executable_starts_from_the_overlay(overlay, ros_env, tmp_path, pkg, exe):
    install, env = overlay
    env = {**env, **{k: ros_env[k] for k in ("ROS_DOMAIN_ID", "ROS_LOG_DIR",
                                             "ROS_AUTOMATIC_DISCOVERY_RANGE")}}
    path = str(install / pkg / "lib" / pkg / exe)
    params = {"duration": 0.0, "real_time_factor": 1.0} if exe in ("aqm_plant", "aqm_stack") else {}
    nodes = NODES.get(exe, (exe,))
    with Probe(ros_env, "colcon_probe") as probe:
        proc = start_node(path, env, tmp_path, params=params)
        try:
            seen = wait_until(lambda: set(nodes) <= set(probe.node.get_node_names()), 30)
            assert seen, f"{exe}: {nodes} did not appear in the ROS graph:\n{proc.output()}"
            assert proc.alive(), proc.output()
        finally:
            rc = proc.stop()
    assert rc == 0, proc.output()


def test_aqm_cli_from_the_overlay(overlay):
    install, env = overlay
    out = subprocess.run([str(install / "aqm_bringup" / "lib" / "aqm_bringup" / "aqm"), "--help"],
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "design" in out.stdout and "run" in out.stdout
