"""Repairing a bag whose writer was killed: rebuild its MCAP index and summary from the chunks, and its metadata.

A recorder killed by SIGKILL (or a crash, or a full disk) leaves an MCAP file
without its summary, index and footer (``NAME_0.mcap.partial`` as
:class:`~femtrack_ros.bag.BagWriter` writes it, or ``NAME_0.mcap`` from
rosbag2) and no ``metadata.yaml``: readers that need the index (``ros2 bag
play``, Foxglove, ``femtrack bag play`` and ``track``) refuse it. As ``mcap
recover`` does, :func:`reindex_bag` reads every record up to the last complete
chunk (CRCs checked), writes them to a new, complete MCAP file (schemas and
channels as recorded, so topics whose types are not installed survive too;
messages in log-time order), and writes ``metadata.yaml``; the damaged file is
replaced only once the new one is complete.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from femtrack_ros.bag.metadata import (DEFAULT_CHUNK_SIZE, LIBRARY, MCAP_PROFILE, METADATA_FILE, PARTIAL_SUFFIX,
                                       BagError, TopicRecord, bag_metadata, dump_yaml, qos_profiles_from_yaml)
from femtrack_ros.bag.reader import _read_complete, _read_recovering

_TEMPORARY_SUFFIX = ".reindex"


@dataclass(frozen=True)
class ReindexResult:
    """What :func:`reindex_bag` did.

    Attributes
    ----------
    mcap_path : Path
        The complete MCAP file now in the bag.
    messages : int
        Messages in it.
    recovered : bool
        False if the file was complete already (only ``metadata.yaml`` was written).
    """

    mcap_path: Path
    messages: int
    recovered: bool


def reindex_bag(path) -> ReindexResult:
    """Make the bag at ``path`` complete again (see the module docstring).

    Parameters
    ----------
    path : str or Path
        A bag directory holding one MCAP file (``.mcap`` or ``.mcap.partial``).

    Raises
    ------
    BagError
        If ``path`` is not a directory with exactly one MCAP file, the file is
        not MCAP, or a topic has no schema.
    """
    directory = Path(path)
    if not directory.is_dir():
        raise BagError(f"{directory}: not a bag directory")
    candidates = sorted(directory.glob("*.mcap")) + sorted(directory.glob("*.mcap" + PARTIAL_SUFFIX))
    if len(candidates) != 1:
        found = ", ".join(p.name for p in candidates) or "none"
        raise BagError(f"{directory}: expected one .mcap or .mcap{PARTIAL_SUFFIX} file, found {found}")
    source = candidates[0]
    target = source.with_name(source.name.removesuffix(PARTIAL_SUFFIX))
    try:
        content = _read_complete(source)
        recovered = False
        messages = sum(content.message_counts.values())
    except BagError:
        content = _read_recovering(source)
        recovered = True
        messages = _rewrite(content, target.with_name(target.name + _TEMPORARY_SUFFIX))
        os.replace(target.with_name(target.name + _TEMPORARY_SUFFIX), target)
        if source != target:
            source.unlink()
    metadata = bag_metadata(target.name, content.start_ns, content.end_ns, _topic_records(content))
    temporary = directory / (METADATA_FILE + _TEMPORARY_SUFFIX)
    temporary.write_text(dump_yaml({"rosbag2_bagfile_information": metadata}), encoding="utf-8")
    os.replace(temporary, directory / METADATA_FILE)
    return ReindexResult(target, messages, recovered)


def _topic_records(content) -> list[TopicRecord]:
    records = []
    for channel_id, channel in content.channels.items():
        schema = content.schemas.get(channel.schema_id)
        if schema is None:
            raise BagError(f"{content.path}: topic {channel.topic!r} has no schema (schema id {channel.schema_id})")
        try:
            offered = qos_profiles_from_yaml(channel.metadata.get("offered_qos_profiles", ""))
        except BagError as error:
            raise BagError(f"{content.path}: topic {channel.topic!r}: {error}") from None
        records.append(TopicRecord(channel.topic, schema.name, offered, channel.metadata.get("topic_type_hash", ""),
                                   content.message_counts.get(channel_id, 0)))
    return records


def _rewrite(content, path: Path) -> int:
    """Write the recovered records of ``content`` as a complete MCAP file; returns the message count."""
    with open(path, "wb") as handle:
        writer = Writer(handle, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.NONE)
        writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        schema_ids = {schema_id: writer.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
                      for schema_id, schema in content.schemas.items()}
        channel_ids = {}
        for channel_id, channel in content.channels.items():
            if channel.schema_id not in schema_ids:
                raise BagError(f"{content.path}: topic {channel.topic!r} has no schema (schema id {channel.schema_id})")
            channel_ids[channel_id] = writer.register_channel(topic=channel.topic,
                                                              message_encoding=channel.message_encoding,
                                                              schema_id=schema_ids[channel.schema_id],
                                                              metadata=dict(channel.metadata))
        for channel, message in content.recovered_messages:
            writer.add_message(channel_id=channel_ids[channel.id], log_time=message.log_time, data=message.data,
                               publish_time=message.publish_time, sequence=message.sequence)
        metadata = bag_metadata(path.name.removesuffix(_TEMPORARY_SUFFIX), content.start_ns, content.end_ns,
                                _topic_records(content))
        writer.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(metadata)})
        writer.finish()
    return len(content.recovered_messages)
