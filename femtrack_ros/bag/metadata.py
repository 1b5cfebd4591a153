"""What a rosbag2-layout MCAP bag says about itself: layout constants, message types, QoS, metadata.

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
import json
import re
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import yaml
from mcap.exceptions import McapError
from mcap.writer import LIBRARY_IDENTIFIER
from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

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
# lengths and text, and MemoryError or OverflowError when a damaged length field asks for an
# impossible buffer (OverflowError: a length beyond the index range, e.g. 2^63 + 3128), and OSError
# when a damaged offset makes it seek before the file's start (EINVAL).
MCAP_READ_ERRORS = (McapError, ValueError, EOFError, KeyError, UnicodeDecodeError, struct.error, MemoryError,
                    OverflowError, OSError)


class BagError(ValueError):
    """A bag cannot be written or read; the message is one line naming the file or topic."""


def one_line_reason(error: BaseException) -> str:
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


def normalized_type_name(type_name: str) -> str:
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

    return append_recursive(normalized_type_name(type_name), _MAX_DEFINITION_DEPTH)


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """The RIHS01 type hash that rosidl generated into ``share/<pkg>/msg/<Type>.json``, or ""."""
    path = _interface_file(type_name, ".json")
    if path is None:
        return ""
    normalized = normalized_type_name(type_name)
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except (OSError, ValueError, KeyError):
        return ""
    return next((h["hash_string"] for h in hashes if h.get("type_name") == normalized), "")


def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Type``; BagError if its package is not importable."""
    normalized = normalized_type_name(type_name)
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
        raise BagError(f"unknown message type {normalized!r}: {one_line_reason(error)}") from None


# --- QoS as rosbag2 serializes it ---------------------------------------------------

_POLICIES = {
    "history": HistoryPolicy,
    "reliability": ReliabilityPolicy,
    "durability": DurabilityPolicy,
    "liveliness": LivelinessPolicy,
}
_DURATIONS = ("deadline", "lifespan", "liveliness_lease_duration")


def qos_to_dict(qos: QoSProfile) -> dict:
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


def qos_from_dict(entry: dict) -> QoSProfile:
    """Inverse of :func:`qos_to_dict`; also takes version <= 8 integer policies."""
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
    return dump_yaml([qos_to_dict(q) for q in profiles]).rstrip("\n")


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
        return tuple(qos_from_dict(entry) for entry in entries or ())
    except (yaml.YAMLError, TypeError, KeyError, ValueError, AttributeError) as error:
        raise BagError(f"offered_qos_profiles is not a list of QoS profiles: {one_line_reason(error)}") from None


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


class TopicRecord(NamedTuple):
    """What the bag metadata says about one topic."""

    name: str
    type_name: str
    offered_qos: Sequence[QoSProfile]
    type_hash: str
    message_count: int


def bag_metadata(file_name: str, start_ns: int | None, end_ns: int | None, topics: Sequence[TopicRecord]) -> dict:
    """The rosbag2 BagMetadata (version 9) of a one-file bag, field order as rosbag2's yaml.hpp encodes it."""
    start = EMPTY_BAG_START_NS if start_ns is None else start_ns
    duration = 0 if start_ns is None else end_ns - start_ns
    message_count = sum(topic.message_count for topic in topics)
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_IDENTIFIER,
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": message_count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic.name,
                    "type": topic.type_name,
                    "serialization_format": SERIALIZATION_FORMAT,
                    "offered_qos_profiles": [qos_to_dict(q) for q in topic.offered_qos],
                    "type_description_hash": topic.type_hash,
                },
                "message_count": topic.message_count,
            }
            for topic in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": message_count,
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


def dump_yaml(data) -> str:
    return yaml.dump(data, Dumper=_Rosbag2YamlDumper, sort_keys=False, default_flow_style=False)
