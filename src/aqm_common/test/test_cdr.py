"""aqm_common.cdr against rclpy's own serialisation: every field, bit for bit."""

import math
import struct

import pytest
from hypothesis import given, settings, strategies as st

from aqm_common import cdr
from aqm_common.interfaces import diagnostic_values

rclpy_serialization = pytest.importorskip("rclpy.serialization")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

serialize, deserialize = rclpy_serialization.serialize_message, rclpy_serialization.deserialize_message

doubles = st.floats(allow_nan=True, allow_infinity=True, width=64)
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=12)
secs = st.integers(-2**31, 2**31 - 1)
nanos = st.integers(0, 2**32 - 1)


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def padding(fields) -> list[int]:
    """Positions (in the whole message, header included) of CDR's alignment padding for
    ``fields`` in order: ("u8" | "i32" | "u32" | "f64", value) or ("str", text); an
    independent walk of the layout (plain CDR: alignment counted after the 4-byte header)."""
    size = {"u8": 1, "i32": 4, "u32": 4, "f64": 8, "str": 4}
    pads, offset = [], 0
    for kind, value in fields:
        pad = -offset % size[kind]
        pads += [4 + offset + i for i in range(pad)]
        offset += pad + size[kind]
        if kind == "str":
            offset += len(value.encode()) + 1
    return pads


def same_but_padding(ours: bytes, theirs: bytes, pads: list[int]) -> None:
    """Equal bytes everywhere but the padding; ours zero there.  rmw_fastrtps leaves its
    padding bytes as its buffer had them (bytes of an earlier message: serialising the
    same message twice can give different padding), so there equality cannot hold."""
    assert len(ours) == len(theirs)
    mask = bytearray(len(ours))
    for i in pads:
        mask[i] = 1
    assert bytes(b for b, m in zip(ours, mask) if not m) == bytes(b for b, m in zip(theirs, mask) if not m)
    assert all(ours[i] == 0 for i in pads)


# edge values on purpose: empty and multi-byte strings, NaN, infinities, the largest stamps
edge_secs = st.one_of(st.sampled_from([0, -1, 2**31 - 1, -2**31]), secs)
edge_nanos = st.one_of(st.sampled_from([0, 999_999_999, 2**32 - 1]), nanos)
edge_text = st.one_of(st.sampled_from(["", "a", "ab", "abc", "abcd", "µs", "\u00e9t\u00e9"]), text)
edge_doubles = st.one_of(st.sampled_from([math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324]),
                         doubles)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(edge_secs, edge_nanos, edge_text, edge_doubles, edge_doubles, edge_doubles)
def test_point_stamped_bytes_are_rclpys(sec, nanosec, frame_id, x, y, z):
    m = PointStamped()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
    m.point.x, m.point.y, m.point.z = x, y, z
    ours, theirs = cdr.point_stamped(sec, nanosec, frame_id, x, y, z), serialize(m)
    same_but_padding(ours, theirs, padding([("i32", sec), ("u32", nanosec), ("str", frame_id),
                                            ("f64", x), ("f64", y), ("f64", z)]))
    # and both read back to the same fields, bit for bit
    for data in (ours, theirs):
        back = deserialize(data, PointStamped)
        assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (sec, nanosec,
                                                                                             frame_id)
        assert [bits(v) for v in (back.point.x, back.point.y, back.point.z)] == [bits(v) for v in (x, y, z)]
        got = cdr.read_point_stamped(data)
        assert got[:2] == (sec, nanosec) and [bits(v) for v in got[2:]] == [bits(v) for v in (x, y, z)]


@settings(max_examples=100, deadline=None, derandomize=True)
@given(edge_secs, edge_nanos)
def test_clock_bytes_are_rclpys(sec, nanosec):
    c = Clock()
    c.clock.sec, c.clock.nanosec = sec, nanosec
    assert cdr.clock(sec, nanosec) == serialize(c)         # no padding: every byte
    back = deserialize(cdr.clock(sec, nanosec), Clock)
    assert (back.clock.sec, back.clock.nanosec) == (sec, nanosec)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(edge_secs, edge_nanos, edge_text, st.integers(0, 255), edge_text, edge_text, edge_text,
       st.lists(st.tuples(edge_text, st.one_of(edge_text, edge_doubles.map(repr))), max_size=30))
def test_diagnostic_array_bytes_are_rclpys(sec, nanosec, frame_id, level, name, message, hardware_id,
                                           values):
    m = DiagnosticArray()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
    m.status = [DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=hardware_id,
                                 values=[KeyValue(key=k, value=v) for k, v in values])]
    ours = cdr.diagnostic_array(sec, nanosec, frame_id, level, name, message, hardware_id, values)
    fields = [("i32", sec), ("u32", nanosec), ("str", frame_id), ("u32", 1), ("u8", level), ("str", name),
              ("str", message), ("str", hardware_id), ("u32", len(values))]
    for k, v in values:
        fields += [("str", k), ("str", v)]
    same_but_padding(ours, serialize(m), padding(fields))
    back = deserialize(ours, DiagnosticArray)
    assert back == m


@settings(max_examples=200, deadline=None, derandomize=True)
@given(edge_secs, edge_nanos, edge_text, st.integers(0, 255), edge_text, edge_text, edge_text,
       st.lists(st.tuples(edge_text, st.one_of(edge_text, edge_doubles.map(repr))), max_size=30),
       st.integers(1, 3))
def test_diagnostic_array_is_read_as_rclpy_deserialises_it(sec, nanosec, frame_id, level, name, message,
                                                           hardware_id, values, statuses):
    """The first status's key/values of rclpy's own bytes (several statuses: the others are
    skipped), as ``diagnostic_values`` reads the deserialised object; NaN stays NaN."""
    m = DiagnosticArray()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
    m.status = [DiagnosticStatus(level=bytes([level]), name=name * (i + 1), message=message,
                                 hardware_id=hardware_id,
                                 values=[KeyValue(key=k, value=v) for k, v in values[i:]])
                for i in range(statuses)]
    want = diagnostic_values(m)
    for data in (serialize(m), cdr.diagnostic_array(sec, nanosec, frame_id, level, name, message,
                                                    hardware_id, values)):
        got_sec, got_nanosec, got = cdr.read_diagnostic_array(data)
        assert (got_sec, got_nanosec) == (sec, nanosec)
        assert list(got) == list(want)
        for key, value in want.items():
            if isinstance(value, float):
                assert isinstance(got[key], float) and bits(got[key]) == bits(value), key
            else:
                assert got[key] == value


def test_diagnostic_array_without_a_status_reads_empty():
    m = DiagnosticArray()
    m.header.stamp.sec = 7
    assert cdr.read_diagnostic_array(serialize(m)) == (7, 0, {})


def test_big_endian_diagnostic_array_is_read():
    def string(text: bytes, pos: int) -> bytes:
        return b"\x00" * (-pos & 3) + struct.pack(">I", len(text) + 1) + text + b"\x00"

    body = struct.pack(">iI", 9, 8)
    body += string(b"f", len(body))
    body += b"\x00" * (-len(body) & 3) + struct.pack(">I", 1) + b"\x02"
    for text in (b"name", b"msg", b"hw"):
        body += string(text, len(body))
    body += b"\x00" * (-len(body) & 3) + struct.pack(">I", 2)
    for text in (b"q", b"1.5", b"mode", b"on"):
        body += string(text, len(body))
    assert cdr.read_diagnostic_array(b"\x00\x00\x00\x00" + body) == (9, 8, {"q": 1.5, "mode": "on"})


@pytest.mark.parametrize("cut", [0, 5, 15, 20, 33, -1])
def test_a_cut_or_foreign_diagnostic_array_is_refused(cut):
    data = cdr.diagnostic_array(1, 2, "frame", 0, "name", "message", "hw", [("key", "1.0"), ("k2", "x")])
    assert cdr.read_diagnostic_array(data)[2] == {"key": 1.0, "k2": "x"}
    with pytest.raises(cdr.CdrError):
        cdr.read_diagnostic_array(data[:cut])
    with pytest.raises(cdr.CdrError):
        cdr.read_diagnostic_array(b"\x00\x07\x00\x00" + data[4:])


def test_big_endian_point_stamped_is_read():
    body = struct.pack(">iII", -3, 5, 1) + b"\x00" + b"\x00" * 3 + struct.pack(">3d", 1.0, 2.0, 3.0)
    assert cdr.read_point_stamped(b"\x00\x00\x00\x00" + body) == (-3, 5, 1.0, 2.0, 3.0)


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00\x01", b"\x00\x07\x00\x00" + b"\x00" * 40,
                                  b"\x00\x01\x00\x00" + struct.pack("<iII", 0, 0, 1000) + b"\x00" * 8])
def test_other_encodings_and_short_bytes_are_refused(data):
    with pytest.raises(cdr.CdrError):
        cdr.read_point_stamped(data)


def test_rclpy_backend_gives_the_same_messages():
    """``AQM_CDR=rclpy`` (the benchmark's side by side) puts rclpy's serialisation behind
    the same functions: the same fields read back; another value is refused by name."""
    import os
    import subprocess
    import sys

    code = ("from aqm_common import cdr\n"
            "from rclpy.serialization import deserialize_message as d\n"
            "from geometry_msgs.msg import PointStamped\n"
            "from rosgraph_msgs.msg import Clock\n"
            "b = cdr.point_stamped(3, 4, 'x', 1.5, float('nan'), -0.0)\n"
            "assert cdr.point_stamped.__name__ == 'rclpy_point_stamped'\n"
            "m = d(b, PointStamped)\n"
            "assert (m.header.stamp.sec, m.header.frame_id, m.point.x) == (3, 'x', 1.5)\n"
            "assert cdr.read_point_stamped(b)[:3] == (3, 4, 1.5)\n"
            "assert d(cdr.clock(5, 6), Clock).clock.nanosec == 6\n"
            "assert cdr.read_diagnostic_array(cdr.diagnostic_array(1, 2, '', 1, 'n', 'm', 'h',"
            " [('k', '0.5'), ('s', 'on')])) == (1, 2, {'k': 0.5, 's': 'on'})\n"
            "assert cdr.read_diagnostic_array.__name__ == 'rclpy_read_diagnostic_array'\n"
            "print(len(cdr.diagnostic_array(1, 2, '', 1, 'n', 'm', 'h', [('k', '0.5')])))\n")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "AQM_CDR": "rclpy"},
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == len(cdr.diagnostic_array(1, 2, "", 1, "n", "m", "h", [("k", "0.5")]))
    bad = subprocess.run([sys.executable, "-c", "import aqm_common.cdr"], env={**os.environ, "AQM_CDR": "fast"},
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "AQM_CDR='fast'" in bad.stderr and "'rclpy'" in bad.stderr
