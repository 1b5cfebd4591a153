"""rosbag2-compatible MCAP bags, written and read without rosbag2.

A bag is laid out as rosbag2's MCAP storage plugin lays it out in ROS 2 Jazzy,
so that ``ros2 bag info|play`` and Foxglove open it on a full ROS install::

    NAME/
      metadata.yaml      rosbag2 bag metadata, version 9
      NAME_0.mcap        MCAP, profile "ros2": ros2msg schemas, cdr messages

Inside the MCAP file, as rosbag2 writes it:

* one schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``,
  data the ``.msg`` text with its dependencies appended, each after a
  ``=====...\\nMSG: pkg/Type`` delimiter (rosbag2_cpp's
  LocalMessageDefinitionSource);
* one channel per topic: message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (the publishers' QoS as a YAML string) and
  ``topic_type_hash`` (RIHS01 type description hash);
* messages: the CDR bytes that ``rclpy.serialization.serialize_message``
  produces (exactly what a raw subscription receives), log and publish time
  in ns;
* a metadata record ``rosbag2`` holding the bag metadata (without it, rosbag2
  would take the QoS strings for version 8 and fail to parse them).

Crash safety: the MCAP file is written as ``NAME_0.mcap.partial`` and renamed
to ``NAME_0.mcap`` by :meth:`BagWriter.close`, which also writes
``metadata.yaml``; so a bag that looks complete is complete. Each chunk is
handed to the operating system as soon as it fills, so a writer that is killed
(SIGKILL, power aside: there is no fsync) leaves a ``.partial`` file whose
complete chunks :class:`BagReader` can recover with ``recover=True``. What is
lost is the chunk being filled: at most ``chunk_size`` bytes of messages
(768 KiB by default, rosbag2's MCAP default), plus the summary (statistics,
QoS of topics whose messages were all lost).
"""

from __future__ import annotations

import functools
import importlib
import io
import json
import os
import re
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple, Sequence

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message, serialize_message

__all__ = [
    "BagError",
    "BagInfo",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "TopicInfo",
    "TopicSummary",
    "message_class",
    "message_definition",
    "playback_qos",
    "qos_profiles_from_yaml",
    "qos_profiles_to_yaml",
    "subscription_qos_for_publishers",
    "type_description_hash",
    "type_name_of",
]

METADATA_VERSION = 9  # what rosbag2 writes in Jazzy
ROS_DISTRO = "jazzy"
STORAGE_IDENTIFIER = "mcap"
SERIALIZATION_FORMAT = "cdr"
SCHEMA_ENCODING = "ros2msg"
MCAP_PROFILE = "ros2"
LIBRARY = f"femtrack_ros.bag (femtrack); {LIBRARY_IDENTIFIER}"
DEFAULT_CHUNK_SIZE = 768 * 1024  # mcap::McapWriterOptions::chunkSize, which rosbag2 keeps
PARTIAL_SUFFIX = ".partial"
METADATA_FILE = "metadata.yaml"
# rosbag2 starts an empty bag at time_point::max() (its starting_time is a running minimum).
EMPTY_BAG_START_NS = 2**63 - 1
MCAP_MAGIC = b"\x89MCAP0\r\n"

_DEFINITION_DELIMITER = "=" * 80 + "\n"
# rosbag2_cpp local_message_definition_source.cpp: the first token of each line is a
# field type; the same regular expression, so that dependencies come out the same.
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVE_TYPES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string".split()
)
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME = re.compile(rf"^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$")
_MAX_DEFINITION_DEPTH = 50
# What the mcap library raises on damaged bytes: its own errors, short reads (struct.error), bad
# lengths and text, and MemoryError when a damaged length field asks for an impossible buffer.
_MCAP_READ_ERRORS = (McapError, ValueError, EOFError, KeyError, UnicodeDecodeError, struct.error, MemoryError)


class BagError(ValueError):
    """A bag cannot be written or read; the message is one line naming the file or topic."""


def _reason(error: BaseException) -> str:
    """A library's error as one line (YAML and struct errors span several)."""
    return " ".join(str(error).split()) or type(error).__name__


class BagMessage(NamedTuple):
    """One stored message, still serialized."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


class TopicInfo(NamedTuple):
    """A topic's type and the QoS profiles its publishers offered when recorded."""

    type_name: str
    offered_qos: tuple[QoSProfile, ...]


class TopicSummary(NamedTuple):
    """One line of :class:`BagInfo`'s topic list."""

    name: str
    type_name: str
    message_count: int
    serialization_format: str


@dataclass(frozen=True)
class BagInfo:
    """Summary of a bag, as ``ros2 bag info`` shows it.

    Attributes
    ----------
    files : list of Path
        The MCAP files read.
    size_bytes : int
        Their total size.
    storage_identifier, ros_distro : str
        From the bag metadata (``ros_distro`` empty when unknown).
    start_ns, end_ns : int or None
        Log time of the first and last message (None for an empty bag).
    message_count : int
    topics : list of TopicSummary
        In order of appearance in the file.
    complete : bool
        False when read with ``recover=True`` from a file without footer.
    """

    files: list[Path]
    size_bytes: int
    storage_identifier: str
    ros_distro: str
    start_ns: int | None
    end_ns: int | None
    message_count: int
    topics: list[TopicSummary]
    complete: bool

    @property
    def duration_ns(self) -> int:
        """Time from the first to the last message, ns (0 for an empty bag)."""
        return 0 if self.start_ns is None else self.end_ns - self.start_ns


# --- message types -----------------------------------------------------------------


def _split_type_name(type_name: str) -> tuple[str, str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> (pkg, "msg", Type); BagError otherwise."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise BagError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    package, namespace, name = match.groups()
    return package, namespace or "msg", name


def _normalized_type_name(type_name: str) -> str:
    package, namespace, name = _split_type_name(type_name)
    return f"{package}/{namespace}/{name}"


def type_name_of(message) -> str:
    """The ``pkg/msg/Type`` name of an rclpy message object or class."""
    cls = message if isinstance(message, type) else type(message)
    package, namespace = cls.__module__.split(".")[:2]
    return f"{package}/{namespace}/{cls.__name__}"


def _package_share_directories(package: str) -> list[Path]:
    """Where ``share/<package>`` may be: the ament index first, then this interpreter's prefix."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(package)))
    # The index raises OSError when AMENT_PREFIX_PATH is unset (a plain venv) and
    # PackageNotFoundError (a KeyError) when the package is not in it.
    except (ImportError, OSError, KeyError, LookupError):
        pass
    candidates.append(Path(sys.prefix) / "share" / package)
    return candidates


def _interface_file(type_name: str, suffix: str) -> Path | None:
    package, namespace, name = _split_type_name(type_name)
    for share in _package_share_directories(package):
        path = share / namespace / f"{name}{suffix}"
        if path.is_file():
            return path
    return None


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    path = _interface_file(type_name, ".msg")
    if path is None:
        package = _split_type_name(type_name)[0]
        searched = ", ".join(str(p) for p in _package_share_directories(package))
        raise BagError(f"no .msg definition for {type_name!r} (searched {searched})")
    return path.read_text(encoding="utf-8")


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, sorted as rosbag2's std::set sorts them."""
    dependencies = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        dependencies.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(dependencies)


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The full ``ros2msg`` text of a message type, with its dependencies, as rosbag2 stores it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type``.

    Returns
    -------
    str
        The type's ``.msg`` file, then for each dependency not yet included (depth
        first, sorted by name) a line of 80 ``=``, ``MSG: pkg/Type`` and its ``.msg`` file.

    Raises
    ------
    BagError
        If a ``.msg`` file of the type or of a dependency is not installed.
    """
    seen: set[str] = set()

    def append_recursive(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f"message definition of {type_name!r} nests deeper than {_MAX_DEFINITION_DEPTH}")
        text = _msg_text(name)
        result = text
        for dependency in _msg_dependencies(text, _split_type_name(name)[0]):
            if dependency not in seen:
                seen.add(dependency)
                result += "\n" + _DEFINITION_DELIMITER + f"MSG: {dependency}\n"
                result += append_recursive(dependency, depth - 1)
        return result

    return append_recursive(_normalized_type_name(type_name), _MAX_DEFINITION_DEPTH)


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """The RIHS01 type hash that rosidl generated into ``share/<pkg>/msg/<Type>.json``, or ""."""
    path = _interface_file(type_name, ".json")
    if path is None:
        return ""
    normalized = _normalized_type_name(type_name)
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except (OSError, ValueError, KeyError):
        return ""
    return next((h["hash_string"] for h in hashes if h.get("type_name") == normalized), "")


def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Type``; BagError if its package is not importable."""
    normalized = _normalized_type_name(type_name)
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    try:
        if get_message is not None:
            return get_message(normalized)
        package, namespace, name = _split_type_name(normalized)
        return getattr(importlib.import_module(f"{package}.{namespace}"), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise BagError(f"unknown message type {normalized!r}: {_reason(error)}") from None


# --- QoS as rosbag2 serializes it ---------------------------------------------------

_POLICIES = {
    "history": HistoryPolicy,
    "reliability": ReliabilityPolicy,
    "durability": DurabilityPolicy,
    "liveliness": LivelinessPolicy,
}
_DURATIONS = ("deadline", "lifespan", "liveliness_lease_duration")


def _qos_to_dict(qos: QoSProfile) -> dict:
    """One profile as rosbag2 (metadata version 9) writes it: policy names, durations as sec/nsec."""

    def sec_nsec(duration: Duration) -> dict:
        sec, nsec = divmod(duration.nanoseconds, 10**9)
        return {"sec": sec, "nsec": nsec}

    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": sec_nsec(qos.deadline),
        "lifespan": sec_nsec(qos.lifespan),
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": sec_nsec(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def _qos_from_dict(entry: dict) -> QoSProfile:
    """Inverse of :func:`_qos_to_dict`; also takes version <= 8 integer policies."""
    policies = {}
    for key, policy_type in _POLICIES.items():
        value = entry[key]
        policies[key] = policy_type(value) if isinstance(value, int) else policy_type[str(value).upper()]
    durations = {key: Duration(seconds=entry[key]["sec"], nanoseconds=entry[key]["nsec"]) for key in _DURATIONS}
    return QoSProfile(
        depth=int(entry.get("depth", 0)),
        avoid_ros_namespace_conventions=bool(entry.get("avoid_ros_namespace_conventions", False)),
        **policies,
        **durations,
    )


def qos_profiles_to_yaml(profiles: Sequence[QoSProfile]) -> str:
    """The YAML string rosbag2 stores in the MCAP channel's ``offered_qos_profiles``."""
    return _dump_yaml([_qos_to_dict(q) for q in profiles]).rstrip("\n")


def qos_profiles_from_yaml(text: str | list | None) -> tuple[QoSProfile, ...]:
    """Parse ``offered_qos_profiles`` (YAML string, or the list metadata.yaml v9 holds).

    Raises
    ------
    BagError
        If the text is not a list of QoS profiles.
    """
    if not text:
        return ()
    try:
        entries = yaml.safe_load(text) if isinstance(text, str) else text
        return tuple(_qos_from_dict(entry) for entry in entries or ())
    except (yaml.YAMLError, TypeError, KeyError, ValueError, AttributeError) as error:
        raise BagError(f"offered_qos_profiles is not a list of QoS profiles: {_reason(error)}") from None


def playback_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """The profile to publish a recorded topic with, adapted as rosbag2's player adapts it.

    If all recorded publishers offered the same compatibility-relevant policies
    (reliability, durability, deadline, liveliness), that profile is used with a
    history of keep-last 10 (the endpoint info of DDS does not carry history:
    recorded offers say "unknown", depth 0); otherwise, and when nothing was
    recorded, reliable / volatile / keep-last 10.
    """
    default = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )
    if not offered:
        return default

    def compatibility(q: QoSProfile):
        return (q.reliability, q.durability, q.deadline, q.liveliness, q.liveliness_lease_duration)

    first = offered[0]
    if any(compatibility(q) != compatibility(first) for q in offered[1:]):
        return default
    depth = first.depth if first.history == HistoryPolicy.KEEP_LAST and first.depth > 0 else 10
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=first.reliability,
        durability=first.durability,
        deadline=first.deadline,
        lifespan=first.lifespan,
        liveliness=first.liveliness,
        liveliness_lease_duration=first.liveliness_lease_duration,
    )


def subscription_qos_for_publishers(publishers) -> QoSProfile:
    """The QoS to subscribe with so that every publisher matches (rosbag2's adapt_request_to_offers).

    Reliable only if all publishers are reliable, transient-local only if all are
    (then their latched messages arrive too); history keep-last 100, which only
    sizes the local queue.

    Parameters
    ----------
    publishers : sequence of rclpy.topic_endpoint_info.TopicEndpointInfo
        From ``Node.get_publishers_info_by_topic``.
    """
    profiles = [p.qos_profile for p in publishers]
    all_reliable = bool(profiles) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in profiles)
    all_transient = bool(profiles) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
        reliability=ReliabilityPolicy.RELIABLE if all_reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if all_transient else DurabilityPolicy.VOLATILE,
    )


# --- writing -------------------------------------------------------------------------


@dataclass
class _WrittenTopic:
    type_name: str
    channel_id: int
    offered_qos: list[QoSProfile]
    type_hash: str
    message_count: int = 0


class BagWriter:
    """Write a rosbag2-layout MCAP bag directory.

    Parameters
    ----------
    path : str or Path
        The bag directory to create; it must not exist, or be an empty directory.
    chunk_size : int
        MCAP chunk size in bytes (uncompressed, as rosbag2: no compression). A
        killed writer loses at most the chunk being filled.

    Examples
    --------
    >>> with BagWriter("run1") as bag:                       # doctest: +SKIP
    ...     bag.add_topic("/state", "femtrack/msg/TrackerState")
    ...     bag.write("/state", state_message, stamp_ns)
    """

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = DEFAULT_CHUNK_SIZE):
        self.path = Path(path)
        if self.path.exists() and not (self.path.is_dir() and not any(self.path.iterdir())):
            raise BagError(f"{self.path}: exists already; a bag is written to a new directory")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise BagError(f"{self.path}: cannot create bag directory: {error.strerror}") from None
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self.partial_path = self.mcap_path.with_name(self.mcap_path.name + PARTIAL_SUFFIX)
        self._file = open(self.partial_path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        self._written_bytes = self._file.tell()
        self._schema_ids: dict[str, int] = {}
        self._topics: dict[str, _WrittenTopic] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._message_count = 0
        self._closed = False

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        # Also on an exception: what was written so far is worth a complete bag.
        self.close()

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {name: topic.message_count for name, topic in self._topics.items()}

    def add_topic(
        self,
        name: str,
        type_name: str,
        qos_profile: QoSProfile | Sequence[QoSProfile] | None = None,
        *,
        type_hash: str | None = None,
    ) -> None:
        """Declare a topic before writing to it.

        Parameters
        ----------
        name : str
            Topic name.
        type_name : str
            ``pkg/msg/Type``; its ``.msg`` files must be installed (they become the schema).
        qos_profile : QoSProfile or sequence of QoSProfile, optional
            The profile(s) the topic's publishers offered (one per publisher); stored
            for playback. None records no offer (playback then uses reliable/volatile).
        type_hash : str, optional
            RIHS01 type description hash; by default the one rosidl installed.

        Raises
        ------
        BagError
            If the topic was added with another type, or the type's definition is missing.
        """
        self._check_open()
        normalized = _normalized_type_name(type_name)
        existing = self._topics.get(name)
        if existing is not None:
            if existing.type_name != normalized:
                raise BagError(f"topic {name!r}: already added with type {existing.type_name}, not {normalized}")
            return
        if normalized not in self._schema_ids:
            self._schema_ids[normalized] = self._writer.register_schema(
                name=normalized, encoding=SCHEMA_ENCODING, data=message_definition(normalized).encode()
            )
        if qos_profile is None:
            offered = []
        elif isinstance(qos_profile, QoSProfile):
            offered = [qos_profile]
        else:
            offered = list(qos_profile)
        topic_hash = type_description_hash(normalized) if type_hash is None else type_hash
        channel_id = self._writer.register_channel(
            topic=name,
            message_encoding=SERIALIZATION_FORMAT,
            schema_id=self._schema_ids[normalized],
            metadata={"offered_qos_profiles": qos_profiles_to_yaml(offered), "topic_type_hash": topic_hash},
        )
        self._topics[name] = _WrittenTopic(normalized, channel_id, offered, topic_hash)

    def write(self, topic: str, message, stamp_ns: int, *, publish_time_ns: int | None = None) -> None:
        """Append one message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        message : rclpy message or bytes
            A message of the topic's type, or its CDR serialization (as a raw
            subscription receives it), stored unchanged.
        stamp_ns : int
            Log (receive) time, ns; playback timing follows it.
        publish_time_ns : int, optional
            Publication time, ns; defaults to ``stamp_ns``.
        """
        self._check_open()
        written = self._topics.get(topic)
        if written is None:
            raise BagError(f"topic {topic!r}: not added to bag {self.path} (call add_topic first)")
        if isinstance(message, (bytes, bytearray, memoryview)):
            data = bytes(message)
        else:
            if type_name_of(message) != written.type_name:
                raise BagError(f"topic {topic!r}: message is a {type_name_of(message)}, not a {written.type_name}")
            data = serialize_message(message)
        stamp_ns = int(stamp_ns)
        self._writer.add_message(
            channel_id=written.channel_id,
            log_time=stamp_ns,
            data=data,
            publish_time=stamp_ns if publish_time_ns is None else int(publish_time_ns),
        )
        written.message_count += 1
        self._message_count += 1
        self._start_ns = stamp_ns if self._start_ns is None else min(self._start_ns, stamp_ns)
        self._end_ns = stamp_ns if self._end_ns is None else max(self._end_ns, stamp_ns)
        # The writer emits a chunk when it fills; hand it to the OS at once, so that a
        # killed writer leaves it readable (buffered bytes would die with the process).
        if self._file.tell() != self._written_bytes:
            self._file.flush()
            self._written_bytes = self._file.tell()

    def close(self) -> None:
        """Finish the MCAP summary, rename the file to its final name, write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        metadata = self._bag_metadata()
        try:
            self._writer.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(metadata)})
            self._writer.finish()
        finally:
            self._file.close()
        os.replace(self.partial_path, self.mcap_path)
        metadata_path = self.path / METADATA_FILE
        temporary = metadata_path.with_name(METADATA_FILE + PARTIAL_SUFFIX)
        temporary.write_text(_dump_yaml({"rosbag2_bagfile_information": metadata}), encoding="utf-8")
        os.replace(temporary, metadata_path)

    def discard(self) -> None:
        """Abandon the bag: close and delete its files (for a writer whose input failed).

        A tool that cannot finish its output (``femtrack track`` on a corrupt
        input) calls this instead of :meth:`close`, so that no half-written bag is
        left looking valid.
        """
        if not self._closed:
            self._closed = True
            self._file.close()
        for path in (self.partial_path, self.mcap_path, self.path / METADATA_FILE):
            path.unlink(missing_ok=True)
        try:
            self.path.rmdir()
        except OSError:
            pass  # the directory holds other files: leave them

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    def _bag_metadata(self) -> dict:
        """The rosbag2 BagMetadata (version 9), field order as rosbag2's yaml.hpp encodes it."""
        start = EMPTY_BAG_START_NS if self._start_ns is None else self._start_ns
        duration = 0 if self._start_ns is None else self._end_ns - self._start_ns
        return {
            "version": METADATA_VERSION,
            "storage_identifier": STORAGE_IDENTIFIER,
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self._message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": topic.type_name,
                        "serialization_format": SERIALIZATION_FORMAT,
                        "offered_qos_profiles": [_qos_to_dict(q) for q in topic.offered_qos],
                        "type_description_hash": topic.type_hash,
                    },
                    "message_count": topic.message_count,
                }
                for name, topic in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.mcap_path.name],
            "files": [
                {
                    "path": self.mcap_path.name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": self._message_count,
                }
            ],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }


class _Rosbag2YamlDumper(yaml.SafeDumper):
    """Lays YAML out as yaml-cpp does in rosbag2's metadata.yaml: indented sequences, ``~`` for null."""

    def increase_indent(self, flow=False, indentless=False):
        return super().increase_indent(flow, False)


_Rosbag2YamlDumper.add_representer(type(None), lambda dumper, _: dumper.represent_scalar("tag:yaml.org,2002:null", "~"))


def _dump_yaml(data) -> str:
    return yaml.dump(data, Dumper=_Rosbag2YamlDumper, sort_keys=False, default_flow_style=False)


# --- reading -------------------------------------------------------------------------


@dataclass
class _McapFile:
    """What one MCAP file holds, read from its summary (or, recovering, from its records)."""

    path: Path
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    message_counts: dict[int, int]
    start_ns: int | None
    end_ns: int | None
    complete: bool
    recovered_messages: list[tuple[Channel, Message]] | None = None


def _check_magic(path: Path, handle) -> None:
    if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise BagError(f"{path}: not an MCAP file (no MCAP magic at the start)")


def _read_complete(path: Path) -> _McapFile:
    """Read the summary of a finished MCAP file; BagError if truncated or corrupt."""
    with open(path, "rb") as handle:
        _check_magic(path, handle)
        handle.seek(0, io.SEEK_END)
        size = handle.tell()
        handle.seek(max(0, size - len(MCAP_MAGIC)))
        if size < 2 * len(MCAP_MAGIC) or handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            hint = " (an unfinished recording? BagReader(..., recover=True) reads its complete chunks)"
            raise BagError(f"{path}: truncated MCAP file, no footer{hint}")
        handle.seek(0)
        try:
            summary = make_reader(handle, validate_crcs=True).get_summary()
        except (*_MCAP_READ_ERRORS, OSError) as error:
            raise BagError(f"{path}: corrupt MCAP summary: {_reason(error)}") from None
    if summary is None or summary.statistics is None:
        raise BagError(f"{path}: MCAP file without summary statistics (not written by rosbag2 or femtrack)")
    statistics = summary.statistics
    has_messages = statistics.message_count > 0
    return _McapFile(
        path=path,
        schemas=dict(summary.schemas),
        channels=dict(summary.channels),
        message_counts=dict(statistics.channel_message_counts),
        start_ns=statistics.message_start_time if has_messages else None,
        end_ns=statistics.message_end_time if has_messages else None,
        complete=True,
    )


def _read_recovering(path: Path) -> _McapFile:
    """Read every complete record of a possibly unfinished MCAP file (CRCs checked per chunk)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[tuple[Channel, Message]] = []
    complete = False
    with open(path, "rb") as handle:
        _check_magic(path, handle)
        handle.seek(0)
        try:
            for record in StreamReader(handle, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    messages.append((channels[record.channel_id], record))
            complete = True
        # The end of what the killed writer flushed: a cut record or a cut chunk.
        except _MCAP_READ_ERRORS:
            pass
    messages.sort(key=lambda item: item[1].log_time)
    counts: dict[int, int] = {}
    for channel, _ in messages:
        counts[channel.id] = counts.get(channel.id, 0) + 1
    return _McapFile(
        path=path,
        schemas=schemas,
        channels=channels,
        message_counts=counts,
        start_ns=messages[0][1].log_time if messages else None,
        end_ns=messages[-1][1].log_time if messages else None,
        complete=complete,
        recovered_messages=messages,
    )


class BagReader:
    """Read a bag written by :class:`BagWriter` or by rosbag2's MCAP storage.

    Parameters
    ----------
    path : str or Path
        The bag directory (with ``metadata.yaml``), or one ``.mcap`` file.
    recover : bool
        Read a file that was never finished (a killed recorder's ``.partial``
        file) up to its last complete chunk, instead of refusing it. The
        messages are then held in memory.

    Raises
    ------
    BagError
        If the path is neither a bag directory nor an MCAP file, if a file is
        not MCAP, truncated (unless ``recover``) or corrupt, or if a topic is
        not a cdr-encoded ros2msg topic.
    """

    def __init__(self, path: str | os.PathLike, *, recover: bool = False):
        self.path = Path(path)
        self._metadata: dict = {}
        mcap_paths = self._locate_files(recover)
        read = _read_recovering if recover else _read_complete
        self._files = [read(p) for p in mcap_paths]
        self._topics: dict[str, TopicInfo] = {}
        for mcap_file in self._files:
            for channel in mcap_file.channels.values():
                self._topics.setdefault(channel.topic, self._topic_info(mcap_file, channel))

    def _locate_files(self, recover: bool) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        if not self.path.is_dir():
            raise BagError(f"{self.path}: no such bag directory or MCAP file")
        metadata_path = self.path / METADATA_FILE
        if metadata_path.is_file():
            try:
                document = yaml.safe_load(metadata_path.read_text(encoding="utf-8"))
                self._metadata = document["rosbag2_bagfile_information"]
                storage = self._metadata.get("storage_identifier", "")
                relative_paths = list(self._metadata["relative_file_paths"])
            except (yaml.YAMLError, OSError, UnicodeDecodeError, TypeError, KeyError) as error:
                raise BagError(f"{metadata_path}: not rosbag2 metadata: {_reason(error)}") from None
            if storage != STORAGE_IDENTIFIER:
                raise BagError(f"{metadata_path}: storage {storage!r} is not supported, only mcap")
            paths = [self.path / p for p in relative_paths]
            missing = [p for p in paths if not p.is_file()]
            if missing:
                raise BagError(f"{missing[0]}: listed in {metadata_path} but missing")
            return paths
        paths = sorted(self.path.glob("*.mcap"))
        if paths:
            return paths
        partial = sorted(self.path.glob("*.mcap" + PARTIAL_SUFFIX))
        if partial:
            if recover:
                return partial
            raise BagError(
                f"{self.path}: recording was not finished (writer killed?); its complete chunks are "
                f"in {partial[0]} (BagReader(..., recover=True), femtrack bag info --recover)"
            )
        raise BagError(f"{self.path}: not a bag (no {METADATA_FILE} and no .mcap file)")

    @staticmethod
    def _topic_info(mcap_file: _McapFile, channel: Channel) -> TopicInfo:
        where = f"{mcap_file.path}: topic {channel.topic!r}"
        if channel.message_encoding != SERIALIZATION_FORMAT:
            raise BagError(f"{where} is encoded as {channel.message_encoding!r}, not cdr")
        schema = mcap_file.schemas.get(channel.schema_id)
        if schema is None:
            raise BagError(f"{where} has no schema (schema id {channel.schema_id})")
        if schema.encoding != SCHEMA_ENCODING:
            raise BagError(f"{where} has a {schema.encoding!r} schema, not ros2msg")
        try:
            offered = qos_profiles_from_yaml(channel.metadata.get("offered_qos_profiles", ""))
        except BagError as error:
            raise BagError(f"{where}: {error}") from None
        return TopicInfo(schema.name, offered)

    @property
    def complete(self) -> bool:
        """False if a file was recovered without reaching its footer."""
        return all(f.complete for f in self._files)

    def topics(self) -> dict[str, TopicInfo]:
        """Topic name -> (type name, QoS profiles offered when recorded)."""
        return dict(self._topics)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Yield the stored messages in log-time order (per file; files in bag order).

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics (default: all).

        Raises
        ------
        BagError
            If a chunk is corrupt (CRC mismatch) or cannot be read.
        """
        wanted = None if topics is None else set(topics)
        for mcap_file in self._files:
            if mcap_file.recovered_messages is not None:
                for channel, message in mcap_file.recovered_messages:
                    if wanted is None or channel.topic in wanted:
                        yield self._bag_message(channel, message)
                continue
            with open(mcap_file.path, "rb") as handle:
                try:
                    reader = make_reader(handle, validate_crcs=True)
                    for _, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                        yield self._bag_message(channel, message)
                except _MCAP_READ_ERRORS as error:
                    raise BagError(f"{mcap_file.path}: corrupt MCAP data: {_reason(error)}") from None

    def _bag_message(self, channel: Channel, message: Message) -> BagMessage:
        return BagMessage(
            topic=channel.topic,
            type_name=self._topics[channel.topic].type_name,
            data=bytes(message.data),
            log_time_ns=message.log_time,
            publish_time_ns=message.publish_time,
        )

    def deserialize(self, bag_message: BagMessage):
        """The rclpy message object of a :class:`BagMessage`.

        Raises
        ------
        BagError
            If the type is not installed or the bytes are not a message of that type.
        """
        cls = message_class(bag_message.type_name)
        try:
            return deserialize_message(bag_message.data, cls)
        except Exception as error:  # rclpy raises its own C-level error types here
            raise BagError(
                f"topic {bag_message.topic!r}: cannot deserialize a {bag_message.type_name}: {_reason(error)}"
            ) from None

    def info(self) -> BagInfo:
        """Files, size, time span and message counts, as ``ros2 bag info`` reports them."""
        counts: dict[str, int] = {}
        for mcap_file in self._files:
            for channel_id, channel in mcap_file.channels.items():
                counts[channel.topic] = counts.get(channel.topic, 0) + mcap_file.message_counts.get(channel_id, 0)
        starts = [f.start_ns for f in self._files if f.start_ns is not None]
        ends = [f.end_ns for f in self._files if f.end_ns is not None]
        return BagInfo(
            files=[f.path for f in self._files],
            size_bytes=sum(f.path.stat().st_size for f in self._files),
            storage_identifier=self._metadata.get("storage_identifier", STORAGE_IDENTIFIER),
            ros_distro=str(self._metadata.get("ros_distro", "") or ""),
            start_ns=min(starts) if starts else None,
            end_ns=max(ends) if ends else None,
            message_count=sum(counts.values()),
            topics=[
                TopicSummary(name, info.type_name, counts.get(name, 0), SERIALIZATION_FORMAT)
                for name, info in self._topics.items()
            ],
            complete=self.complete,
        )

