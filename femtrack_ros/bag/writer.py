"""Writing a rosbag2-layout MCAP bag (:mod:`femtrack_ros.bag.metadata` describes the layout)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from mcap.writer import CompressionType, Writer
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message

from femtrack_ros.bag.metadata import (DEFAULT_CHUNK_SIZE, LIBRARY, MCAP_PROFILE, METADATA_FILE, PARTIAL_SUFFIX,
                                       SCHEMA_ENCODING, SERIALIZATION_FORMAT, BagError, TopicRecord, bag_metadata,
                                       dump_yaml, message_definition, normalized_type_name, qos_profiles_to_yaml,
                                       type_description_hash, type_name_of)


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
            unfinished = self.path.is_dir() and any(self.path.glob("*" + PARTIAL_SUFFIX))
            hint = (f" (an unfinished recording: `femtrack bag reindex {self.path}` completes it; remove it "
                    "to write anew)" if unfinished else "")
            raise BagError(f"{self.path}: exists already; a bag is written to a new directory{hint}")
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self.partial_path = self.mcap_path.with_name(self.mcap_path.name + PARTIAL_SUFFIX)
        created = not self.path.exists()
        self._file = None
        try:
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise BagError(f"{self.path}: cannot create bag directory: {error.strerror}") from None
            self._file = open(self.partial_path, "wb")
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.NONE)
            self._writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        except BaseException:  # e.g. Ctrl-C right now: leave nothing that blocks the next run
            if self._file is not None:
                self._file.close()
            self.partial_path.unlink(missing_ok=True)
            if created and self.path.is_dir():
                self.path.rmdir()
            raise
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
        normalized = normalized_type_name(type_name)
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
            self._writer.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(metadata)})
            self._writer.finish()
        finally:
            self._file.close()
        os.replace(self.partial_path, self.mcap_path)
        metadata_path = self.path / METADATA_FILE
        temporary = metadata_path.with_name(METADATA_FILE + PARTIAL_SUFFIX)
        temporary.write_text(dump_yaml({"rosbag2_bagfile_information": metadata}), encoding="utf-8")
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
        return bag_metadata(self.mcap_path.name, self._start_ns, self._end_ns,
                            [TopicRecord(name, topic.type_name, topic.offered_qos, topic.type_hash, topic.message_count)
                             for name, topic in self._topics.items()])
