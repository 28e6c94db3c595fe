"""CDR bytes of the loop's messages, written and read with ``struct`` (pure Python).

The loop publishes and takes a handful of fixed message types thousands of times
a second, and rclpy's conversion between a Python message object and its C
struct costs more than the middleware's send itself: publishing a
``PointStamped`` object took 53 µs, its serialised bytes 34 µs; a telemetry
``DiagnosticArray`` of 24 key/values 135 µs as an object; deserialising a
``PointStamped`` 29 µs (docs/performance.md).  rclpy publishes serialised bytes
as they are (``Publisher.publish(bytes)``) and raw subscriptions hand them over
untouched, so these functions write and read the bytes directly.

The format is what rmw_fastrtps sends for ROS 2 messages: the 4-byte
encapsulation header (``00 01 00 00``: plain CDR, little endian; ``00 00``: big
endian), then the fields in order, each primitive aligned to its size counted
from the end of the header; a string is a uint32 length including its NUL, the
UTF-8 bytes and the NUL; a sequence a uint32 count and its elements.  The
padding bytes are zero here (rmw_fastrtps leaves whatever was in its buffer);
readers ignore them.  ``test_cdr.py`` checks every encoder against rclpy's
``deserialize_message`` and every decoder against ``serialize_message``.
"""

from __future__ import annotations

import struct

__all__ = ["ENCAPSULATION_LE", "point_stamped", "read_point_stamped", "clock", "diagnostic_array",
           "read_diagnostic_array", "diagnostic_number", "CdrError"]

#: plain CDR, little endian, no options
ENCAPSULATION_LE = b"\x00\x01\x00\x00"

_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_XYZ = struct.Struct("<3d")
_PAD = (b"", b"\x00", b"\x00\x00", b"\x00\x00\x00", b"\x00\x00\x00\x00", b"\x00" * 5, b"\x00" * 6,
        b"\x00" * 7)


class CdrError(ValueError):
    """Bytes that are not a message of the expected type in a form this module reads."""


def _string(parts: list, offset: int, text: str) -> int:
    """Append the CDR string ``text`` (at ``offset``, counted after the header); the new offset."""
    pad = -offset & 3
    data = text.encode()
    parts.append(_PAD[pad] + _U32.pack(len(data) + 1) + data + b"\x00")
    return offset + pad + 4 + len(data) + 1


def point_stamped(sec: int, nanosec: int, frame_id: str, x: float, y: float, z: float) -> bytes:
    """``geometry_msgs/msg/PointStamped`` (header stamp, frame_id, point x, y, z)."""
    if not frame_id:
        # stamp (8), length 1, the NUL and 3 bytes of padding: the doubles at 16
        return (ENCAPSULATION_LE + _STAMP.pack(sec, nanosec) + b"\x01\x00\x00\x00\x00\x00\x00\x00"
                + _XYZ.pack(x, y, z))
    parts = [ENCAPSULATION_LE, _STAMP.pack(sec, nanosec)]
    offset = _string(parts, 8, frame_id)
    parts.append(_PAD[-offset & 7])
    parts.append(_XYZ.pack(x, y, z))
    return b"".join(parts)


def clock(sec: int, nanosec: int) -> bytes:
    """``rosgraph_msgs/msg/Clock``."""
    return ENCAPSULATION_LE + _STAMP.pack(sec, nanosec)


def read_point_stamped(data: bytes) -> tuple[int, int, float, float, float]:
    """``(sec, nanosec, x, y, z)`` of a serialised ``PointStamped`` (the frame_id is skipped).

    Raises :class:`CdrError` for bytes in another encapsulation (XCDR2, options) or
    too short for the type.
    """
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1) or data[2] or data[3]:
        raise CdrError(f"not plain CDR (encapsulation {bytes(data[:4]).hex()})")
    end = "<" if data[1] == 1 else ">"
    try:
        sec, nanosec, length = struct.unpack_from(end + "iII", data, 4)
        offset = 12 + length          # after the string, counted after the header
        offset += -offset & 7
        x, y, z = struct.unpack_from(end + "3d", data, 4 + offset)
    except struct.error as exc:
        raise CdrError(f"too short for a PointStamped ({len(data)} bytes)") from exc
    return sec, nanosec, x, y, z


def diagnostic_array(sec: int, nanosec: int, frame_id: str, level: int, name: str, message: str,
                     hardware_id: str, values) -> bytes:
    """``diagnostic_msgs/msg/DiagnosticArray`` with one ``DiagnosticStatus``.

    ``values``: (key, value) string pairs, the status's ``KeyValue`` list.
    """
    parts = [ENCAPSULATION_LE, _STAMP.pack(sec, nanosec)]
    offset = _string(parts, 8, frame_id)
    pad = -offset & 3
    # one status; its level (a byte) follows the count directly
    parts.append(_PAD[pad] + b"\x01\x00\x00\x00" + bytes((level,)))
    offset += pad + 5
    offset = _string(parts, offset, name)
    offset = _string(parts, offset, message)
    offset = _string(parts, offset, hardware_id)
    pad = -offset & 3
    parts.append(_PAD[pad] + _U32.pack(len(values)))
    offset += pad + 4
    for key, value in values:
        offset = _string(parts, offset, key)
        offset = _string(parts, offset, value)
    return b"".join(parts)


def diagnostic_number(value: str):
    """A ``KeyValue`` value as :func:`aqm_common.interfaces.diagnostic_values` reads it: a
    float where it parses as one, else the string."""
    try:
        return float(value)
    except ValueError:
        return value


def read_diagnostic_array(data: bytes) -> tuple[int, int, dict]:
    """``(sec, nanosec, values)`` of a serialised ``diagnostic_msgs/msg/DiagnosticArray``:
    the key/values of its first status, numbers as floats and other values as strings
    (what :func:`aqm_common.interfaces.diagnostic_values` gives for the message object;
    no status: an empty dict).  The frame_id, level, name, message and hardware_id are
    skipped.

    Raises :class:`CdrError` for bytes in another encapsulation or that end inside a field.
    """
    n = len(data)
    if n < 16 or data[0] != 0 or data[1] not in (0, 1) or data[2] or data[3]:
        raise CdrError(f"not plain CDR (encapsulation {bytes(data[:4]).hex()})")
    u32 = _U32.unpack_from if data[1] == 1 else struct.Struct(">I").unpack_from
    stamp = _STAMP if data[1] == 1 else struct.Struct(">iI")
    # positions below are in ``data``; CDR aligns to (position - 4)
    try:
        sec, nanosec = stamp.unpack_from(data, 4)
        pos = 16 + u32(data, 12)[0]                      # after the frame_id
        pos += -pos & 3
        (statuses,) = u32(data, pos)
        if statuses == 0:
            return sec, nanosec, {}
        pos += 5                                         # the count and the level byte
        for _ in range(3):                               # name, message, hardware_id
            pos += -pos & 3
            pos += 4 + u32(data, pos)[0]
        pos += -pos & 3
        (count,) = u32(data, pos)
        pos += 4                   # aligned: the strings below start at multiples of 4
        end = pos
        values = {}
        for _ in range(count):
            # a string at an aligned pos: its length, its bytes, the NUL; the next string at
            # the next multiple of 4 (the header is 4 bytes, so data's alignment is CDR's)
            length = u32(data, pos)[0]
            key = data[pos + 4:pos + 3 + length]
            pos = (pos + length + 7) & -4
            length = u32(data, pos)[0]
            end = pos + 4 + length
            value = data[pos + 4:end - 1]
            pos = (end + 3) & -4
            try:
                values[key.decode()] = float(value)
            except ValueError:
                values[key.decode()] = value.decode()
    except struct.error as exc:
        raise CdrError(f"too short for a DiagnosticArray ({n} bytes)") from exc
    except UnicodeDecodeError as exc:
        raise CdrError(f"a DiagnosticArray string is not UTF-8: {exc}") from exc
    if end > n:
        raise CdrError(f"too short for a DiagnosticArray ({n} bytes, a string ends at {end})")
    return sec, nanosec, values


#: the environment variable that puts rclpy's serialisation behind these functions
#: (``AQM_CDR=rclpy``): the same bytes through ``rclpy.serialization`` (message objects,
#: ``serialize_message``/``deserialize_message``), for the side by side of
#: ``bench/bench_loop.py`` (docs/performance.md); unset, the module never imports rclpy
CDR_ENV = "AQM_CDR"


def _use_rclpy() -> None:
    """Replace this module's encoders and decoder with rclpy's serialisation."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    def rclpy_point_stamped(sec, nanosec, frame_id, x, y, z):
        m = PointStamped()
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
        m.point.x, m.point.y, m.point.z = x, y, z
        return serialize_message(m)

    def rclpy_clock(sec, nanosec):
        m = Clock()
        m.clock.sec, m.clock.nanosec = sec, nanosec
        return serialize_message(m)

    def rclpy_read_point_stamped(data):
        m = deserialize_message(bytes(data), PointStamped)
        return m.header.stamp.sec, m.header.stamp.nanosec, m.point.x, m.point.y, m.point.z

    def rclpy_read_diagnostic_array(data):
        m = deserialize_message(bytes(data), DiagnosticArray)
        values = {} if not m.status else {kv.key: diagnostic_number(kv.value) for kv in m.status[0].values}
        return m.header.stamp.sec, m.header.stamp.nanosec, values

    def rclpy_diagnostic_array(sec, nanosec, frame_id, level, name, message, hardware_id, values):
        m = DiagnosticArray()
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = sec, nanosec, frame_id
        m.status = [DiagnosticStatus(level=bytes((level,)), name=name, message=message,
                                     hardware_id=hardware_id,
                                     values=[KeyValue(key=k, value=v) for k, v in values])]
        return serialize_message(m)

    g = globals()
    g.update(point_stamped=rclpy_point_stamped, clock=rclpy_clock,
             read_point_stamped=rclpy_read_point_stamped, diagnostic_array=rclpy_diagnostic_array,
             read_diagnostic_array=rclpy_read_diagnostic_array)


def _select() -> None:
    import os

    kind = os.environ.get(CDR_ENV, "")
    if kind == "rclpy":
        _use_rclpy()
    elif kind not in ("", "hand"):
        raise ValueError(f"{CDR_ENV}={kind!r}: allowed 'hand' (the default) or 'rclpy'")


_select()
