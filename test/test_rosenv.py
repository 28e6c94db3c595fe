"""The one domain-id rule (aqm_common.rosenv), and scripts/isolated's use of it."""

import itertools
import subprocess
from pathlib import Path

import pytest

from aqm_common.rosenv import (DISCOVERY_PROFILE, DOMAIN_IDS, FASTDDS_PROFILES_ENV, choose_domain_id, domain_ids,
                               ros_environment)

ROOT = Path(__file__).resolve().parents[1]


def test_requested_then_environment_then_random():
    assert choose_domain_id(17, {"AQM_DOMAIN_ID": "42"}) == 17
    assert choose_domain_id("0", {}) == 0 and choose_domain_id(101, {}) == 101
    assert choose_domain_id(None, {"AQM_DOMAIN_ID": "42"}) == 42
    drawn = {choose_domain_id(None, {}) for _ in range(200)}
    assert drawn <= set(DOMAIN_IDS) and len(drawn) > 20


@pytest.mark.parametrize("bad", [-1, 102, 1000, "x", "1.5"])
def test_out_of_range_or_not_an_integer_is_refused_with_the_range(bad):
    with pytest.raises(ValueError, match=r"ROS_DOMAIN_ID = .* must be in \[0, 101\]"):
        choose_domain_id(bad, {})
    with pytest.raises(ValueError, match=r"must be in \[0, 101\]"):
        choose_domain_id(None, {"AQM_DOMAIN_ID": str(bad)})


def test_the_tests_of_one_run_get_distinct_ids_after_the_runs_own():
    ids = list(itertools.islice(domain_ids(50), len(DOMAIN_IDS)))
    assert ids[0] == 51 and 50 not in ids[:-1] and ids[-1] == 50
    assert sorted(ids) == list(DOMAIN_IDS)
    assert next(domain_ids(0)) == DOMAIN_IDS[0]   # an id outside the range: start at its beginning


def test_ros_environment_sets_the_hygiene_variables():
    env = ros_environment(33, "/tmp/x", base={"ROS_STATIC_PEERS": "10.0.0.1", "PATH": "/bin"})
    assert env["ROS_DOMAIN_ID"] == "33" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_LOG_DIR"] == "/tmp/x" and "ROS_STATIC_PEERS" not in env


def test_the_discovery_profile_is_for_aqm_runs_own_process_only():
    import xml.etree.ElementTree as ET

    # the node processes keep Fast DDS's announcements (31 participants of --loops 10 each
    # announcing 40 times kept a parameter service from being found)
    assert FASTDDS_PROFILES_ENV not in ros_environment(33, "/tmp/x", base={})
    assert FASTDDS_PROFILES_ENV not in ros_environment(33, "/tmp/x",
                                                       base={FASTDDS_PROFILES_ENV: DISCOVERY_PROFILE})
    mine = ros_environment(33, "/tmp/x", base={FASTDDS_PROFILES_ENV: "/mine.xml"})
    assert mine[FASTDDS_PROFILES_ENV] == "/mine.xml"        # the user's own profile passes on
    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    part = ET.parse(DISCOVERY_PROFILE).getroot().find("f:profiles/f:participant", ns)
    assert part.get("is_default_profile") == "true"
    ann = part.find("f:rtps/f:builtin/f:discovery_config/f:initialAnnouncements", ns)
    assert int(ann.find("f:count", ns).text) * int(ann.find("f:period/f:nanosec", ns).text) * 1e-9 >= 3.0


def test_isolated_uses_the_rule_and_refuses_a_bad_id():
    ok = subprocess.run([str(ROOT / "scripts" / "isolated"), "--domain-id", "23", "sh", "-c",
                         'echo "$ROS_DOMAIN_ID $ROS_AUTOMATIC_DISCOVERY_RANGE"'],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and ok.stdout.split() == ["23", "LOCALHOST"], ok.stderr
    bad = subprocess.run([str(ROOT / "scripts" / "isolated"), "--domain-id", "200", "true"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "ROS_DOMAIN_ID = '200' is out of range: must be in [0, 101]" in bad.stderr
