"""The Linux plant's pure parts (no root needed): its parameter rules, the messages of its
data plane, TCP_INFO parsing and the state-entry counts; where the machine allows it, the
compiled helper's message layouts."""

import struct
import subprocess

import pytest

from aqm_common.params import ParameterError, resolve
from aqm_plant import linux_flows, linux_net
from aqm_plant.params import MODEL_VALUES, PLANT_PARAMS, check_plant_values


def linux_values(**changes):
    return resolve(PLANT_PARAMS, {"model": "linux", "real_time_factor": 1.0, **changes})


def test_a_linux_plant_set_is_accepted_with_real_time():
    check_plant_values(linux_values())
    check_plant_values(linux_values(linux_tcp="cubic", scenario="steps", step_C_times=[5.0],
                                    step_C_values=[400.0]))
    assert MODEL_VALUES["linux"] == {"real_time_factor": 1.0}


@pytest.mark.parametrize("changes, words", [
    ({"real_time_factor": 0.0}, ["real_time_factor = 0.0", "lockstep", "--real-time-factor 1"]),
    ({"real_time_factor": 10.0}, ["real_time_factor = 10.0", "must be 1"]),
    ({"q_init": 5.0}, ["q_init = 5.0", "empty queue"]),
    ({"pause_at": 5.0}, ["pause_at = 5.0", "cannot pause"]),
    ({"Tp_spread": 0.1}, ["Tp_spread = 0.1", "one path"]),
    ({"C": 50000.0}, ["C = 50000.0", "<= 20000"]),
    ({"scenario": "steps", "step_C_times": [1.0], "step_C_values": [30000.0]}, ["step_C_values[0] = 30000.0"]),
])
def test_a_linux_plant_set_is_refused_with_the_reason(changes, words):
    with pytest.raises(ParameterError) as err:
        check_plant_values(linux_values(**changes))
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize("name, value", [("linux_tcp", "vegas"), ("linux_mtu", 200), ("linux_mtu", 9000),
                                         ("linux_rt_priority", 100), ("linux_rt_priority", -1)])
def test_the_linux_parameters_have_ranges(name, value):
    with pytest.raises(ParameterError) as err:
        resolve(PLANT_PARAMS, {"model": "linux", name: value})
    assert name in str(err.value)


def test_tcp_info_is_parsed_field_by_field():
    fields = linux_flows._TCP_INFO_FIELDS
    values = list(range(1, len(fields) + 1))
    raw = struct.pack(linux_flows.TCP_INFO_FORMAT, *values)
    info = linux_flows.parse_tcp_info(raw)
    assert info["state"] == 1 and info["ca_state"] == 2 and info["options"] == 6
    assert info["snd_cwnd"] == fields.index("snd_cwnd") + 1
    assert info["delivered_ce"] == fields.index("delivered_ce") + 1
    assert info["total_rto_time"] == len(fields)
    # a shorter answer (an older kernel): the fields it has, zeros after
    short = linux_flows.parse_tcp_info(raw[:104])
    assert short["total_retrans"] == fields.index("total_retrans") + 1 and short["pacing_rate"] == 0
    # the offsets of struct tcp_info (include/uapi/linux/tcp.h): rtt at 68, snd_cwnd at 80,
    # pacing_rate at 104, delivered_ce at 196, snd_wnd at 228
    for name, offset in (("rtt", 68), ("snd_cwnd", 80), ("total_retrans", 100), ("pacing_rate", 104),
                         ("min_rtt", 148), ("delivery_rate", 160), ("delivered_ce", 196), ("snd_wnd", 228), ("total_rto", 240),
                         ("total_rto_time", 244)):
        i = fields.index(name)
        assert struct.calcsize(_prefix(i)) == offset, name


def _prefix(n):
    """The format of the first n fields of TCP_INFO_FORMAT."""
    import re

    out, count = "=", 0
    for num, code in re.findall(r"(\d*)([BIQ])", linux_flows.TCP_INFO_FORMAT):
        take = min(int(num or 1), n - count)
        if take <= 0:
            break
        out += f"{take}{code}"
        count += take
    return out


def test_state_entries_are_counted_once_per_entry():
    st = linux_flows.TcpStats()
    for state in (0, 2, 2, 2, 0, 2, 3, 3, 4, 0):
        st.update(7, state)
    st.update(8, 2)
    assert st.entries == {"cwr": 3, "recovery": 1, "loss": 1}
    st.forget(8)
    st.update(8, 2)          # a new flow on a reused descriptor enters from Open
    assert st.entries["cwr"] == 4


def test_a_sample_message_round_trips():
    fields = [linux_net.MSG_SAMPLE, 2, 7, 1234, 55, 0.25, 250.0, 0.3] + list(range(16))
    s = linux_net.Sample.unpack(linux_net.SAMPLE.pack(*fields))
    assert (s.index, s.q, s.p, s.C, s.Tp, s.arrivals, s.reads) == (7, 55, 0.25, 250.0, 0.3, 0, 15)


def test_the_helper_has_the_message_layouts_of_linux_net():
    if linux_net._compiler() is None:
        pytest.skip("no C compiler here")
    out = subprocess.run([str(linux_net.build_helper()), "sizes"], capture_output=True, text=True, check=True)
    sample, cmd, ready = map(int, out.stdout.split())
    assert (sample, cmd, ready) == (linux_net.SAMPLE.size, linux_net._CMD.size, linux_net._READY.size)


@pytest.mark.parametrize("what, patch, words", [
    ("root", {"geteuid": 1000}, ["needs root", "uid 1000"]),
    ("tun", {"tun": False}, ["/dev/net/tun"]),
    ("compiler", {"cc": None}, ["C compiler", "apt-get install gcc"]),
])
def test_what_is_missing_is_said_in_one_line(monkeypatch, tmp_path, what, patch, words):
    import os
    import shutil

    monkeypatch.setattr(os, "geteuid", lambda: patch.get("geteuid", 0))
    real_exists = os.path.exists
    monkeypatch.setattr(os.path, "exists", lambda p: patch.get("tun", True) if p == "/dev/net/tun"
                        else real_exists(p))
    real_which = shutil.which
    monkeypatch.setattr(shutil, "which", lambda t: "/usr/bin/" + t if t in ("ip", "nsenter")
                        else (patch["cc"] if "cc" in patch else real_which(t)))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))      # no helper built there
    why = linux_net.missing()
    assert why is not None and "\n" not in why
    for w in words:
        assert w in why
