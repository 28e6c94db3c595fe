"""Test-wide network hygiene, domain ids, and the independent reading of every recording.

``make test`` already runs pytest through ``scripts/isolated`` (loopback-only
discovery, a private network namespace when root).  When pytest is started
some other way, this file still forces loopback-only discovery and a private
ROS log directory before anything imports rclpy.

Domain ids follow the one rule of ``aqm_common.rosenv``: this run's id is
``ROS_DOMAIN_ID`` as scripts/isolated set it (else :func:`choose_domain_id`), and
each ROS test gets the next one of :data:`DOMAIN_IDS` (the ``ros_env`` fixture,
or :func:`next_ros_env` for module-scoped fixtures).

Every MCAP recording that any test makes (anywhere under pytest's temporary
directory) is read back after the test with ``rosbags``, a rosbag2 reader
independent of this project (``rosutil.read_with_rosbags``): a recording that
rosbag2's readers could not open fails the test that made it.
"""

import os
import sys
import tempfile
import warnings
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# one BLAS thread, as `aqm` and the tuner node run (docs/performance.md: two threads make a
# design several times slower on this kind of machine); set before numpy is imported, and
# inherited by every node process a test starts; a setting of the caller's wins
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.pop("ROS_STATIC_PEERS", None)
if not os.environ.get("ROS_LOG_DIR"):
    os.environ["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="aqm-test-roslog.")
if os.environ.get("AQM_PRIVATE_NETNS") != "1":
    warnings.warn("tests are not running in a private network namespace; "
                  "run them with `make test` (scripts/isolated) for full isolation")
sys.path.insert(0, str(Path(__file__).resolve().parent / "test"))   # rosutil

from aqm_common.rosenv import choose_domain_id, domain_ids, ros_environment  # noqa: E402

_DOMAINS = domain_ids(choose_domain_id(os.environ.get("ROS_DOMAIN_ID") or None))


def next_ros_env(log_dir) -> dict:
    """Environment for the ROS processes of one test or fixture: the next domain id of
    this run and ``log_dir`` (created) as ROS_LOG_DIR."""
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    return ros_environment(next(_DOMAINS), str(log_dir))


@pytest.fixture
def ros_env(tmp_path):
    """Environment for ROS processes started by one test: own domain id and log dir."""
    return next_ros_env(tmp_path / "roslog")


@pytest.fixture(scope="session")
def ros_env_factory():
    """``ros_env_factory(log_dir)``: :func:`next_ros_env` for module-scoped fixtures."""
    return next_ros_env


_READ: set = set()


@pytest.fixture(autouse=True)
def _every_recording_read_by_rosbags(tmp_path_factory):
    yield
    new = [p for p in sorted(tmp_path_factory.getbasetemp().rglob("*.mcap")) if p not in _READ]
    if not new:
        return
    from rosutil import read_with_rosbags

    for path in new:
        _READ.add(path)
        read_with_rosbags(path)
