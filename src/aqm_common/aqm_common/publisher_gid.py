"""A subscription whose message info carries the publisher's GID (imports rclpy).

The controller locks onto the stream of one publisher (docs/controller.md,
"Which samples are the plant's"), so it must know, for every queue sample,
which publisher sent it.  rmw gives that with every message taken
(``rmw_message_info_t.publisher_gid``), and rclpy passes it on since rclpy
PR 1466 (rolling, June 2025: ``MessageInfo.publisher_gid``); rclpy in Jazzy
(7.1.6, the PyPI wheel this project runs) does not: its ``take_message``
builds the info dict from the two time stamps and the two sequence numbers
only (``rclpy/src/rclpy/subscription.cpp``, jazzy branch).

:func:`create_subscription_with_publisher_gid` makes an ordinary rclpy
subscription (any executor runs it, its callback takes ``(msg, info)`` like any
rclpy callback with message info) whose handle takes each message with
``rcl_take_serialized_message`` through ctypes, from the same librcl the
rclpy extension runs on, and deserialises it with rclpy's own
``deserialize_message``; ``info`` then has the usual four keys and
``publisher_gid``: the 16 bytes of the publisher's GID, equal to
``Node.get_publishers_info_by_topic(...)[i].endpoint_gid`` for Fast DDS.

Where that is not possible (another rmw layout, librcl not found, a newer
rclpy that gives the GID itself is preferred), :func:`publisher_gid_supported`
says why and the function falls back to ``node.create_subscription``: the
info then has no ``publisher_gid`` (or rclpy's own).
"""

from __future__ import annotations

import ctypes
from typing import Any, Callable

__all__ = ["create_subscription_with_publisher_gid", "publisher_gid_supported", "GID_SIZE"]

#: RMW_GID_STORAGE_SIZE in Jazzy's rmw/types.h (24 before Iron)
GID_SIZE = 16
#: rcl_ret_t RCL_RET_SUBSCRIPTION_TAKE_FAILED: nothing to take
_TAKE_FAILED = 401
#: RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED
_SEQ_UNSUPPORTED = 2**64 - 1


class _Allocator(ctypes.Structure):  # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class _Bytes(ctypes.Structure):  # rcutils_uint8_array_t = rcl_serialized_message_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):  # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p), ("data", ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


def _loaded_library(stem: str) -> str | None:
    """The path of the shared library ``<stem>.so`` this process has loaded (rclpy's), or None."""
    try:
        with open("/proc/self/maps", encoding="ascii", errors="replace") as f:
            for line in f:
                path = line.rstrip("\n").partition("/")[2]
                if path and path.rsplit("/", 1)[-1] == f"{stem}.so":
                    return "/" + path
    except OSError:
        return None
    return None


_libs: tuple[Any, Any] | None = None
_problem: str | None = None


def _load() -> tuple[Any, Any] | None:
    global _libs, _problem
    if _libs is not None or _problem is not None:
        return _libs
    from rclpy.impl.implementation_singleton import rclpy_implementation  # loads librcl

    rclpy_implementation.Subscription  # noqa: B018 - the extension module is loaded lazily
    rcl_path, rcutils_path = _loaded_library("librcl"), _loaded_library("librcutils")
    if rcl_path is None or rcutils_path is None:
        _problem = "librcl.so / librcutils.so are not loaded by rclpy in this process"
        return None
    try:
        rcl, rcutils = ctypes.CDLL(rcl_path), ctypes.CDLL(rcutils_path)
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_get_default_allocator.argtypes = []
        rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_Bytes), ctypes.c_size_t,
                                                     ctypes.POINTER(_Allocator)]
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Bytes)]
        rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Bytes),
                                                    ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        rcl.rcl_take_serialized_message.restype = ctypes.c_int
    except (OSError, AttributeError) as exc:
        _problem = f"cannot bind rcl_take_serialized_message: {exc}"
        return None
    _libs = (rcl, rcutils)
    return _libs


def publisher_gid_supported() -> str | None:
    """None when the subscriptions of this module give ``publisher_gid``; else why not."""
    _load()
    return _problem


def _handle_class():
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.serialization import deserialize_message

    rcl, rcutils = _libs

    class GidSubscriptionHandle(_rclpy.Subscription):
        """rclpy's subscription handle whose ``take_message`` adds the publisher's GID."""

        def __init__(self, *args: Any) -> None:
            super().__init__(*args)
            self._bytes = _Bytes()
            self._info = _MessageInfo()
            allocator = rcutils.rcutils_get_default_allocator()
            if rcutils.rcutils_uint8_array_init(ctypes.byref(self._bytes), 256,
                                                ctypes.byref(allocator)) != 0:
                raise MemoryError("rcutils_uint8_array_init failed")
            # made once: the take is on the loop's critical path
            self._take = rcl.rcl_take_serialized_message
            self._args = (ctypes.c_void_p(self.pointer), ctypes.byref(self._bytes),
                          ctypes.byref(self._info), None)

        def take_message(self, msg_type, raw: bool):
            ret = self._take(*self._args)
            if ret == _TAKE_FAILED:
                return None
            if ret != 0:
                raise RuntimeError(f"rcl_take_serialized_message failed ({ret})")
            buf = self._bytes
            data = ctypes.string_at(buf.buffer, buf.buffer_length)
            info = self._info
            pub_seq, rec_seq = info.publication_sequence_number, info.reception_sequence_number
            return (data if raw else deserialize_message(data, msg_type), {
                "source_timestamp": info.source_timestamp,
                "received_timestamp": info.received_timestamp,
                "publication_sequence_number": None if pub_seq == _SEQ_UNSUPPORTED else pub_seq,
                "reception_sequence_number": None if rec_seq == _SEQ_UNSUPPORTED else rec_seq,
                "publisher_gid": bytes(info.publisher_gid.data)})

        def __del__(self) -> None:
            buf = getattr(self, "_bytes", None)
            if buf is not None and buf.buffer:
                rcutils.rcutils_uint8_array_fini(ctypes.byref(buf))

    return GidSubscriptionHandle


_handle_type = None


def create_subscription_with_publisher_gid(node, msg_type, topic: str,
                                           callback: Callable[[Any, dict], None], qos,
                                           raw: bool = False):
    """``node.create_subscription(msg_type, topic, callback, qos, raw=raw)`` whose info has
    ``publisher_gid``.

    ``callback(msg, info)``: ``info["publisher_gid"]`` is the publisher's GID
    (:data:`GID_SIZE` bytes); ``msg`` the message's CDR bytes when ``raw`` (no
    deserialisation: the caller reads the fields it needs).  The subscription is in the node's default
    callback group and is destroyed with ``node.destroy_subscription`` as any
    other.  Falls back to ``node.create_subscription`` (no ``publisher_gid``)
    when :func:`publisher_gid_supported` gives a reason.
    """
    global _handle_type
    if _load() is None:
        return node.create_subscription(msg_type, topic, callback, qos, raw=raw)
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.subscription import Subscription
    from rclpy.type_support import check_is_valid_msg_type

    if _handle_type is None:
        _handle_type = _handle_class()
    check_is_valid_msg_type(msg_type)   # imports the type support
    # what Node.create_subscription does (rclpy jazzy), with the handle above
    group = node.default_callback_group
    with node.handle:
        handle = _handle_type(node.handle, msg_type, topic, qos.get_c_qos_profile())
    try:
        sub = Subscription(handle, msg_type, topic, callback, group, qos, raw,
                           event_callbacks=SubscriptionEventCallbacks())
    except Exception:
        handle.destroy_when_not_in_use()
        raise
    group.add_entity(sub)
    node._subscriptions.append(sub)
    node._wake_executor()
    for event_handler in sub.event_handlers:
        node.add_waitable(event_handler)
    return sub
