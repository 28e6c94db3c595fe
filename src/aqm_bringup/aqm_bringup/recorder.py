"""Record ROS 2 topics to an MCAP file as rosbag2's MCAP storage plugin writes it.

What rosbag2 (Jazzy, ``rosbag2_storage_mcap``) writes, this writes too, so
``ros2 bag info``/``play``, Foxglove and independent readers (``rosbags``) open
the file:

- the ``ros2`` profile; one schema per type, named with the full type
  (``geometry_msgs/msg/PointStamped``), encoding ``ros2msg``: the type's
  installed ``.msg`` text, then ``MSG: pkg/Name`` and the text of every type it
  depends on (the dependency set is the one in the installed type description,
  ``share/<pkg>/msg/<Name>.json``; no ``.msg`` parsing here);
- one channel per topic, message encoding ``cdr``, with the channel metadata
  rosbag2's readers use: ``offered_qos_profiles`` (the YAML list of the
  publishers' QoS, metadata version 9 form) and ``topic_type_hash`` (the
  ``RIHS01_...`` hash from the same type description);
- at the end a metadata record ``rosbag2`` whose ``serialized_metadata`` is the
  bag's ``metadata.yaml`` content (version 9: topics with message counts,
  start, duration, files, ``ros_distro``).

The recorder subscribes in *raw* mode (the CDR bytes as they came off the wire,
no Python deserialisation), so it keeps up with the lockstep loop; it discovers
topics as they appear, and matches each topic's offered QoS (reliable or best
effort, volatile or transient local) as ``ros2 bag record -a`` does.

:func:`read_mcap` reads a recording back into Python objects (tests, plots).
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import yaml

from aqm_common.interfaces import LOOP_QOS_DEPTH

_SEPARATOR = "=" * 80 + "\n"
#: rosbag2's metadata version in Jazzy (rosbag2_storage/bag_metadata.hpp)
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"


def _share_dir(package: str) -> Path:
    from ament_index_python.packages import get_package_share_directory

    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    return Path(get_package_share_directory(package))


def _interface_file(full_type: str, suffix: str) -> Path:
    pkg, kind, name = _split_type(full_type)
    return _share_dir(pkg) / kind / f"{name}{suffix}"


def _split_type(full_type: str) -> tuple[str, str, str]:
    parts = full_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"type {full_type!r} is not of the form pkg/msg/Name")
    return parts[0], parts[1], parts[2]


@functools.lru_cache(maxsize=None)
def type_description(full_type: str) -> dict:
    """The installed type description of ``pkg/msg/Name`` (``<Name>.json`` beside the
    ``.msg``, made by rosidl_generator_type_description): the type, every type it
    references, and their RIHS01 hashes."""
    return json.loads(_interface_file(full_type, ".json").read_text())


def type_hash(full_type: str) -> str:
    """The ``RIHS01_<sha256>`` type hash of ``pkg/msg/Name`` (what ROS 2 Jazzy puts in
    discovery and rosbag2 in ``topic_type_hash``)."""
    for entry in type_description(full_type)["type_hashes"]:
        if entry["type_name"] == full_type:
            return entry["hash_string"]
    raise KeyError(f"no type hash for {full_type} in its type description")


def message_definition(full_type: str) -> str:
    """The rosbag2 ``ros2msg`` schema of ``pkg/msg/Name``: its ``.msg`` text, then for
    every type it references (directly or not, each once) a separator line,
    ``MSG: pkg/Name`` and that type's ``.msg`` text, as rosbag2's
    LocalMessageDefinitionSource writes it."""
    refs = type_description(full_type)["type_description_msg"]["referenced_type_descriptions"]
    chunks = [_interface_file(full_type, ".msg").read_text()]
    for ref in refs:
        pkg, _kind, name = _split_type(ref["type_name"])
        chunks.append(f"\n{_SEPARATOR}MSG: {pkg}/{name}\n"
                      + _interface_file(ref["type_name"], ".msg").read_text())
    return "".join(chunks)


def message_class(full_type: str):
    """Import the Python class of ``pkg/msg/Name``."""
    pkg, kind, name = _split_type(full_type)
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _duration(d) -> dict[str, int]:
    sec, nsec = divmod(int(d.nanoseconds), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def qos_profile_dict(qos) -> dict:
    """An rclpy QoS profile as rosbag2 serialises it (metadata version 9: policy names)."""
    def name(policy) -> str:
        return policy.name.lower()
    return {
        "history": name(qos.history), "depth": int(qos.depth),
        "reliability": name(qos.reliability), "durability": name(qos.durability),
        "deadline": _duration(qos.deadline), "lifespan": _duration(qos.lifespan),
        "liveliness": name(qos.liveliness),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def offered_qos_profiles(profiles) -> str:
    """The ``offered_qos_profiles`` channel metadata: a YAML list of profiles."""
    return yaml.safe_dump([qos_profile_dict(q) for q in profiles], sort_keys=False)


class McapRecorder:
    """Records every topic it can see (or a chosen set) to ``path``.

    The recorder has a node of its own in ``context`` that no executor spins: a
    thread of its own takes the raw messages of all its subscriptions in
    batches (``take_message``, no executor task per message), writes them, and
    every ``discovery_period`` s subscribes newly seen topics.  This keeps up
    with several thousand messages per second on one core, where an executor
    callback per message does not.  :meth:`close` takes what is still queued,
    then writes rosbag2's metadata record and finalises the file.

    ``known`` maps topics to ``(type, qos)`` to subscribe at once, before any
    publisher exists (so a fast publisher's first messages are not missed);
    other topics are found by discovery.  ``topics`` limits the recording to
    those names; ``namespace`` (e.g. ``/router1``) or ``namespaces`` (several loops
    in one recording) to the topics under them (plus ``known`` ones); ``exclude``
    lists topics not recorded.  A topic's
    channel is written when its first message arrives, with the QoS profiles its
    publishers offer at that moment.
    """

    def __init__(self, context, path: str | os.PathLike, *, topics: list[str] | None = None,
                 known: dict | None = None, exclude: tuple[str, ...] = (), namespace: str = "",
                 namespaces: list[str] | None = None, discovery_period: float = 0.1,
                 node_name: str = "aqm_recorder") -> None:
        import rclpy
        from mcap.writer import Writer

        spaces = [n for n in (namespaces if namespaces is not None else [namespace])]
        if any(not n.strip("/") for n in spaces):
            spaces = []          # the root namespace: every topic
        own = spaces[0] if len(spaces) == 1 else ""
        self._node = rclpy.create_node(node_name, namespace=own or None, context=context)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh)
        self._writer.start(profile="ros2", library="aqm_bringup.recorder")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._types: dict[str, str] = {}
        self._sub_qos: dict[str, object] = {}
        self._offered: dict[str, list[dict]] = {}
        self._subs = {}
        self._wanted = set(topics) if topics is not None else None
        self._prefixes = tuple(f"/{n.strip('/')}/" for n in spaces)
        self._exclude = set(exclude)
        self.counts: dict[str, int] = {}
        self._latest: dict[str, bytes] = {}
        self._first_ns: int | None = None
        self._last_ns = 0
        self._discovery_period = discovery_period
        self._closed = False
        self._stop = threading.Event()
        for topic, (full_type, qos) in (known or {}).items():
            self._subscribe(topic, full_type, qos)
        self._discover()
        self._thread = threading.Thread(target=self._run, name="aqm-recorder", daemon=True)
        self._thread.start()

    def _qos_for(self, topic: str):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        infos = self._node.get_publishers_info_by_topic(topic)
        reliable = bool(infos) and all(
            i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = bool(infos) and all(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=LOOP_QOS_DEPTH,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

    def _discover(self) -> None:
        for topic, types in self._node.get_topic_names_and_types():
            if topic in self._subs or topic in self._exclude:
                continue
            if self._wanted is not None and topic not in self._wanted:
                continue
            if self._prefixes and not topic.startswith(self._prefixes):
                continue
            if not self._node.get_publishers_info_by_topic(topic):
                continue  # only our own subscription so far: wait for a publisher
            self._subscribe(topic, types[0], self._qos_for(topic))

    def _subscribe(self, topic: str, full_type: str, qos) -> None:
        with self._lock:
            self._types[topic] = full_type
            self._sub_qos[topic] = qos
            self.counts[topic] = 0
        # the callback is never called: nobody spins this node, the thread takes
        self._subs[topic] = self._node.create_subscription(
            message_class(full_type), topic, lambda msg: None, qos, raw=True)

    def _channel(self, topic: str) -> int:
        """The channel of ``topic``, written on its first message (schema on first use)."""
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        full_type = self._types[topic]
        if full_type not in self._schemas:
            self._schemas[full_type] = self._writer.register_schema(
                name=full_type, encoding="ros2msg", data=message_definition(full_type).encode())
        infos = self._node.get_publishers_info_by_topic(topic)
        profiles = [i.qos_profile for i in infos] or [self._sub_qos[topic]]
        self._offered[topic] = [qos_profile_dict(q) for q in profiles]
        channel = self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[full_type],
            metadata={"offered_qos_profiles": offered_qos_profiles(profiles),
                      "topic_type_hash": type_hash(full_type)})
        return channel

    def _take_all(self) -> int:
        """Take and write every queued message of every subscription; return how many."""
        taken = 0
        for topic, sub in list(self._subs.items()):
            n = self.counts[topic]
            data = None
            with sub.handle:
                while True:
                    got = sub.handle.take_message(sub.msg_type, True)
                    if got is None:
                        break
                    data = got[0]
                    now = time.time_ns()
                    self._writer.add_message(self._channel(topic), log_time=now, data=data,
                                             publish_time=now, sequence=n)
                    if self._first_ns is None:
                        self._first_ns = now
                    self._last_ns = now
                    n += 1
            if data is not None:
                taken += n - self.counts[topic]
                self.counts[topic] = n
                self._latest[topic] = data
        return taken

    def _run(self) -> None:
        next_discovery = time.monotonic() + self._discovery_period
        while not self._stop.is_set():
            try:
                with self._lock:
                    taken = self._take_all()
                now = time.monotonic()
                if now >= next_discovery:
                    self._discover()
                    next_discovery = now + self._discovery_period
            except Exception:
                if not self._node.context.ok():   # shut down under us: nothing more to record
                    return
                raise
            if not taken:
                self._stop.wait(0.002)

    @property
    def topics(self) -> list[str]:
        return sorted(self._subs)

    def publisher_count(self, topic: str) -> int:
        """How many publishers the recorder's subscription to ``topic`` is matched with."""
        sub = self._subs.get(topic)
        return sub.get_publisher_count() if sub is not None else 0

    def latest(self, topic: str, msg_type):
        """The last message recorded on ``topic``, deserialised (None before the first)."""
        from rclpy.serialization import deserialize_message

        data = self._latest.get(topic)
        return deserialize_message(data, msg_type) if data is not None else None

    def latest_bytes(self, topic: str):
        """The serialised bytes of the last message recorded on ``topic`` (None before the first)."""
        return self._latest.get(topic)

    def bag_metadata(self) -> dict:
        """rosbag2's bag metadata of this recording (version 9), as its MCAP plugin writes
        it into the ``rosbag2`` metadata record (``metadata.yaml`` holds the same under
        ``rosbag2_bagfile_information``)."""
        start = self._first_ns or 0
        duration = self._last_ns - start if self._first_ns is not None else 0
        total = sum(self.counts[t] for t in self._channels)
        topics = [{
            "topic_metadata": {
                "name": topic, "type": self._types[topic], "serialization_format": "cdr",
                "offered_qos_profiles": self._offered[topic],
                "type_description_hash": type_hash(self._types[topic])},
            "message_count": self.counts[topic]} for topic in self._channels]
        return {
            "version": METADATA_VERSION, "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total, "topics_with_message_count": topics,
            "compression_format": "", "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": {}, "ros_distro": ROS_DISTRO}

    def close(self, quiet: float = 0.3, limit: float = 10.0) -> None:
        """Take what is still queued (until ``quiet`` s pass without a message, at most
        ``limit`` s), write rosbag2's metadata record, finalise the file (idempotent)."""
        if self._closed:
            return
        self._stop.set()
        self._thread.join(5)
        deadline = time.monotonic() + limit
        last = time.monotonic()
        with self._lock:
            while time.monotonic() < deadline and time.monotonic() - last < quiet:
                if self._take_all():
                    last = time.monotonic()
                else:
                    time.sleep(0.01)
            self._closed = True
            self._writer.add_metadata("rosbag2", {
                "serialized_metadata": yaml.safe_dump(self.bag_metadata(), sort_keys=False)})
            self._writer.finish()
            self._fh.close()
        self._node.destroy_node()


def read_mcap(path: str | os.PathLike, topics: list[str] | None = None) -> Iterator[tuple[str, int, object]]:
    """Yield ``(topic, log_time_ns, message)`` in log-time order, messages decoded."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
            yield channel.topic, message.log_time, decoded
