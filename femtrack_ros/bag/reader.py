"""Reading a rosbag2-layout MCAP bag, also one whose writer was killed (``recover=True``)."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import yaml
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rclpy.serialization import deserialize_message

from femtrack_ros.bag.metadata import (MCAP_MAGIC, MCAP_READ_ERRORS, METADATA_FILE, PARTIAL_SUFFIX, SCHEMA_ENCODING,
                                       SERIALIZATION_FORMAT, STORAGE_IDENTIFIER, BagError, BagInfo, BagMessage,
                                       TopicInfo, TopicSummary, message_class, one_line_reason,
                                       qos_profiles_from_yaml)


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
        except MCAP_READ_ERRORS as error:
            raise BagError(f"{path}: corrupt MCAP summary: {one_line_reason(error)}") from None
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
        except MCAP_READ_ERRORS:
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
                raise BagError(f"{metadata_path}: not rosbag2 metadata: {one_line_reason(error)}") from None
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
                except MCAP_READ_ERRORS as error:
                    raise BagError(f"{mcap_file.path}: corrupt MCAP data: {one_line_reason(error)}") from None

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
                f"topic {bag_message.topic!r}: cannot deserialize a {bag_message.type_name}: {one_line_reason(error)}"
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
