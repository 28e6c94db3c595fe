"""aqm_common.cdr against rclpy's own serialisation: every field, bit for bit."""

import math
import struct

import pytest
from hypothesis import given, settings, strategies as st

from aqm_common import cdr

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


@settings(max_examples=300, deadline=None, derandomize=True)
@given(secs, nanos, text, doubles, doubles, doubles)
def test_point_stamped_reads_back_through_rclpy(sec, nanosec, frame_id, x, y, z):
    m = deserialize(cdr.point_stamped(sec, nanosec, frame_id, x, y, z), PointStamped)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (sec, nanosec, frame_id)
    assert [bits(v) for v in (m.point.x, m.point.y, m.point.z)] == [bits(v) for v in (x, y, z)]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(secs, nanos, text, doubles, doubles, doubles)
def test_read_point_stamped_reads_rclpys_bytes(sec, nanosec, frame_id, x, y, z):
    m = PointStamped()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
    m.point.x, m.point.y, m.point.z = x, y, z
    got = cdr.read_point_stamped(serialize(m))
    assert got[:2] == (sec, nanosec)
    assert [bits(v) for v in got[2:]] == [bits(v) for v in (x, y, z)]


def test_our_bytes_are_rclpys_bytes_but_the_padding():
    """Same length, same bytes wherever rclpy's are not padding (rmw leaves padding
    uninitialised; ours is zero)."""
    for frame_id in ("", "a", "ab", "abc", "abcd", "map"):
        m = PointStamped()
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 7, 9, frame_id
        m.point.x, m.point.y, m.point.z = 1.5, -2.0, math.inf
        ours, theirs = cdr.point_stamped(7, 9, frame_id, 1.5, -2.0, math.inf), serialize(m)
        assert len(ours) == len(theirs)
        string_end = 4 + 12 + len(frame_id) + 1
        doubles_at = len(theirs) - 24
        assert ours[:string_end] == theirs[:string_end] and ours[doubles_at:] == theirs[doubles_at:]
        assert set(ours[string_end:doubles_at]) <= {0}


def test_big_endian_point_stamped_is_read():
    body = struct.pack(">iII", -3, 5, 1) + b"\x00" + b"\x00" * 3 + struct.pack(">3d", 1.0, 2.0, 3.0)
    assert cdr.read_point_stamped(b"\x00\x00\x00\x00" + body) == (-3, 5, 1.0, 2.0, 3.0)


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00\x01", b"\x00\x07\x00\x00" + b"\x00" * 40,
                                  b"\x00\x01\x00\x00" + struct.pack("<iII", 0, 0, 1000) + b"\x00" * 8])
def test_other_encodings_and_short_bytes_are_refused(data):
    with pytest.raises(cdr.CdrError):
        cdr.read_point_stamped(data)


def test_clock():
    m = deserialize(cdr.clock(123, 456), Clock)
    assert (m.clock.sec, m.clock.nanosec) == (123, 456)
    c = Clock()
    c.clock.sec, c.clock.nanosec = 123, 456
    assert serialize(c) == cdr.clock(123, 456)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(secs, nanos, text, st.integers(0, 255), text, text, text,
       st.lists(st.tuples(text, text), max_size=40))
def test_diagnostic_array_reads_back_through_rclpy(sec, nanosec, frame_id, level, name, message,
                                                   hardware_id, values):
    m = deserialize(cdr.diagnostic_array(sec, nanosec, frame_id, level, name, message, hardware_id,
                                         values), DiagnosticArray)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (sec, nanosec, frame_id)
    (s,) = m.status
    assert (s.level, s.name, s.message, s.hardware_id) == (bytes([level]), name, message, hardware_id)
    assert [(kv.key, kv.value) for kv in s.values] == list(values)


def test_diagnostic_array_has_rclpys_length():
    values = [("t", "0.5"), ("qq", "1.25"), ("abc", repr(math.pi))]
    m = DiagnosticArray()
    m.header.stamp.sec = 1
    m.status = [DiagnosticStatus(level=b"\x01", name="aqm_plant", message="hi", hardware_id="aqm",
                                 values=[KeyValue(key=k, value=v) for k, v in values])]
    assert len(cdr.diagnostic_array(1, 0, "", 1, "aqm_plant", "hi", "aqm", values)) == len(serialize(m))
