"""femtrack_ros.bag and ``femtrack bag``: rosbag2-layout MCAP bags, offline and live.

Live tests run the commands as subprocesses with DDS on loopback
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain of this test run.
"""

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _ros_env import domain_for, loopback_environment
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Header, String

from femtrack.msg import Landmark, Landmarks, Silhouette, TrackerState, XRayCalibration
from femtrack_ros.tools import bag_commands
from femtrack_ros.bag import (
    BagError,
    BagReader,
    BagWriter,
    message_definition,
    playback_qos,
    qos_profiles_from_yaml,
    type_description_hash,
)

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = domain_for("test_bag")  # this test run's own DDS domain
COMMAND_TIMEOUT_S = 30
DELIMITER = "\n" + "=" * 80 + "\n"

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 20_000_000  # 50 Hz


def _header(i: int) -> Header:
    stamp_ns = START_NS + i * PERIOD_NS
    return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="world")


def tracker_state(i: int) -> TrackerState:
    state = TrackerState(
        header=_header(i),
        status=TrackerState.STATUS_OK,
        message=f"frame {i}",
        frame_index=i,
        pose=Pose(position=Point(x=0.01 * i, y=-0.2, z=0.3), orientation=Quaternion(x=0.0, y=0.0, z=0.6, w=0.8)),
        scale=1.0 + 1e-3 * i,
        cost=1.25e-4,
        generations=40 + i,
        cost_evaluations=4000 + i,
        latency=0.031,
    )
    state.shape_weights = [0.5 * i, -1.25, 3.0]
    state.covariance = [float(k) * 1e-6 for k in range(36)]
    return state


def landmarks(i: int) -> Landmarks:
    return Landmarks(
        header=_header(i),
        landmarks=[
            Landmark(name="lateral_epicondyle", u_a=100.5, v_a=200.25, u_b=300.0, v_b=400.75 + i),
            Landmark(name="medial_epicondyle", u_a=110.5, v_a=210.25, u_b=310.0, v_b=410.75),
        ],
    )


def silhouette(i: int) -> Silhouette:
    message = Silhouette(header=_header(i), view="view_a")
    message.silhouette_u = [1.5, 2.5, 3.5 + i]
    message.silhouette_v = [4.5, 5.5, 6.5]
    message.contour_u = [7.0]
    message.contour_v = [8.0]
    return message


def calibration() -> XRayCalibration:
    return XRayCalibration(
        header=_header(0),
        source=Point(x=0.0, y=-1.0, z=0.0),
        detector_origin=Point(x=-0.15, y=0.2, z=-0.15),
        detector_u=Vector3(x=1.0, y=0.0, z=0.0),
        detector_v=Vector3(x=0.0, y=0.0, z=1.0),
        pixel_spacing_u=3e-4,
        pixel_spacing_v=3e-4,
        width=1024,
        height=1024,
    )


def pose_stamped(i: int) -> PoseStamped:
    return PoseStamped(header=_header(i), pose=Pose(position=Point(x=float(i))))


#: topic -> (type, QoS offered, message factory, count)
TOPICS = {
    "/bag_test/state": ("femtrack/msg/TrackerState", RELIABLE, tracker_state, 12),
    "/bag_test/landmarks": ("femtrack/msg/Landmarks", RELIABLE, landmarks, 3),
    "/bag_test/silhouette": ("femtrack/msg/Silhouette", RELIABLE, silhouette, 12),
    "/bag_test/calibration": ("femtrack/msg/XRayCalibration", LATCHED, lambda i: calibration(), 1),
    "/bag_test/chatter": ("std_msgs/msg/String", RELIABLE, lambda i: String(data=f"hello {i}"), 12),
    "/bag_test/pose": ("geometry_msgs/msg/PoseStamped", RELIABLE, pose_stamped, 12),
}


def expected_messages():
    """(topic, message, log time) in log-time order, topics interleaved 1 ms apart."""
    rows = []
    for offset, (topic, (_, _, factory, count)) in enumerate(TOPICS.items()):
        rows += [(topic, factory(i), START_NS + i * PERIOD_NS + offset * 1_000_000) for i in range(count)]
    return sorted(rows, key=lambda row: row[2])


def write_test_bag(path: Path) -> Path:
    with BagWriter(path, chunk_size=4096) as bag:
        for topic, (type_name, qos, _, _) in TOPICS.items():
            bag.add_topic(topic, type_name, qos)
        for topic, message, stamp in expected_messages():
            bag.write(topic, message, stamp, publish_time_ns=stamp - 1000)
    return path


@pytest.fixture(scope="module")
def test_bag(tmp_path_factory) -> Path:
    return write_test_bag(tmp_path_factory.mktemp("bags") / "reference")


def assert_messages_equal(actual, expected, path: str = "message") -> None:
    """Field-by-field equality, naming the first differing field."""
    assert type(actual) is type(expected), f"{path}: {type(actual).__name__} != {type(expected).__name__}"
    for field in expected.get_fields_and_field_types():
        a, e = getattr(actual, field), getattr(expected, field)
        if hasattr(e, "get_fields_and_field_types"):
            assert_messages_equal(a, e, f"{path}.{field}")
        elif isinstance(e, (str, int, float, bool, bytes)):
            assert a == e, f"{path}.{field}: {a!r} != {e!r}"
        elif len(e) and hasattr(e[0], "get_fields_and_field_types"):
            assert len(a) == len(e), f"{path}.{field}: length {len(a)} != {len(e)}"
            for k, (x, y) in enumerate(zip(a, e)):
                assert_messages_equal(x, y, f"{path}.{field}[{k}]")
        else:
            assert list(a) == list(e), f"{path}.{field}: {list(a)} != {list(e)}"


def read_all(path, **kwargs):
    reader = BagReader(path, **kwargs)
    return reader, list(reader.messages())


def assert_one_line_bag_error(excinfo, *fragments: str) -> None:
    text = str(excinfo.value)
    assert "\n" not in text, text
    for fragment in fragments:
        assert fragment in text, text


# --- offline ----------------------------------------------------------------------


def test_round_trip_std_and_femtrack_messages_equal_field_by_field(test_bag):
    reader, stored = read_all(test_bag)
    expected = expected_messages()
    assert reader.complete
    assert [(m.topic, m.log_time_ns, m.publish_time_ns) for m in stored] == [
        (topic, stamp, stamp - 1000) for topic, _, stamp in expected
    ]
    for bag_message, (topic, message, _) in zip(stored, expected):
        assert bag_message.type_name == TOPICS[topic][0]
        # Not compared with serialize_message(message): Fast CDR leaves alignment
        # padding uninitialised, so two serializations of one message may differ.
        assert_messages_equal(reader.deserialize(bag_message), message, topic)
    only_state = list(reader.messages(topics=["/bag_test/state"]))
    assert [m.topic for m in only_state] == ["/bag_test/state"] * TOPICS["/bag_test/state"][3]


def test_reader_accepts_the_mcap_file_itself(test_bag):
    _, from_directory = read_all(test_bag)
    _, from_file = read_all(test_bag / "reference_0.mcap")
    assert from_file == from_directory


def test_metadata_yaml_is_rosbag2_version_9(test_bag):
    assert sorted(p.name for p in test_bag.iterdir()) == ["metadata.yaml", "reference_0.mcap"]
    metadata = yaml.safe_load((test_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    expected = expected_messages()
    stamps = [stamp for _, _, stamp in expected]
    assert list(metadata) == [
        "version", "storage_identifier", "duration", "starting_time", "message_count",
        "topics_with_message_count", "compression_format", "compression_mode",
        "relative_file_paths", "files", "custom_data", "ros_distro",
    ]  # fmt: skip
    assert metadata["version"] == 9
    assert metadata["storage_identifier"] == "mcap"
    assert metadata["ros_distro"] == "jazzy"
    assert metadata["duration"] == {"nanoseconds": max(stamps) - min(stamps)}
    assert metadata["starting_time"] == {"nanoseconds_since_epoch": min(stamps)}
    assert metadata["message_count"] == len(expected)
    assert metadata["compression_format"] == "" and metadata["compression_mode"] == ""
    assert metadata["relative_file_paths"] == ["reference_0.mcap"]
    assert metadata["files"] == [
        {
            "path": "reference_0.mcap",
            "starting_time": {"nanoseconds_since_epoch": min(stamps)},
            "duration": {"nanoseconds": max(stamps) - min(stamps)},
            "message_count": len(expected),
        }
    ]
    topics = {t["topic_metadata"]["name"]: t for t in metadata["topics_with_message_count"]}
    assert list(topics) == list(TOPICS)
    for name, (type_name, qos, _, count) in TOPICS.items():
        entry = topics[name]
        assert entry["message_count"] == count
        topic_metadata = entry["topic_metadata"]
        assert list(topic_metadata) == [
            "name", "type", "serialization_format", "offered_qos_profiles", "type_description_hash",
        ]  # fmt: skip
        assert topic_metadata["type"] == type_name
        assert topic_metadata["serialization_format"] == "cdr"
        assert topic_metadata["type_description_hash"].startswith("RIHS01_")
        assert topic_metadata["type_description_hash"] == type_description_hash(type_name)
        # Version 9 stores the profiles as a YAML list with policy names.
        [offered] = topic_metadata["offered_qos_profiles"]
        assert offered["history"] == "keep_last" and offered["depth"] == qos.depth
        assert offered["reliability"] == "reliable"
        assert offered["durability"] == ("transient_local" if qos is LATCHED else "volatile")
        assert set(offered["deadline"]) == {"sec", "nsec"}


def test_mcap_file_has_ros2_profile_schemas_channels_and_rosbag2_metadata(test_bag):
    with open(test_bag / "reference_0.mcap", "rb") as handle:
        reader = make_reader(handle)
        header = reader.get_header()
        summary = reader.get_summary()
        rosbag2_records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    assert header.profile == "ros2"
    assert "femtrack" in header.library
    schemas = {s.name: s for s in summary.schemas.values()}
    assert sorted(schemas) == sorted({type_name for type_name, *_ in TOPICS.values()})
    for schema in schemas.values():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == message_definition(schema.name)
    channels = {c.topic: c for c in summary.channels.values()}
    for name, (type_name, qos, _, count) in TOPICS.items():
        channel = channels[name]
        assert channel.message_encoding == "cdr"
        assert summary.schemas[channel.schema_id].name == type_name
        assert channel.metadata["topic_type_hash"] == type_description_hash(type_name)
        # In the channel the profiles are a YAML string, as rosbag2 stores them.
        assert isinstance(channel.metadata["offered_qos_profiles"], str)
        [offered] = qos_profiles_from_yaml(channel.metadata["offered_qos_profiles"])
        assert (offered.reliability, offered.durability, offered.depth) == (qos.reliability, qos.durability, qos.depth)
        assert summary.statistics.channel_message_counts[channel.id] == count
    [record] = rosbag2_records
    serialized = yaml.safe_load(record.metadata["serialized_metadata"])
    assert serialized["version"] == 9 and serialized["message_count"] == len(expected_messages())


def test_schema_text_contains_dependencies_as_rosbag2_concatenates_them():
    text = message_definition("femtrack/msg/TrackerState")
    own = (Path(sys.prefix) / "share" / "femtrack" / "msg" / "TrackerState.msg").read_text()
    assert text.startswith(own)
    # Depth first, dependencies of each definition sorted by name, each type once.
    sections = [part.split("\n", 1)[0] for part in text.split(DELIMITER)[1:]]
    # (builtin_interfaces/Time first: TrackerState uses it itself, initialisation_stamp; then not again for Header.)
    assert sections == [
        "MSG: builtin_interfaces/Time",
        "MSG: geometry_msgs/Pose",
        "MSG: geometry_msgs/Point",
        "MSG: geometry_msgs/Quaternion",
        "MSG: std_msgs/Header",
    ]
    assert "MSG: femtrack/Landmark\n" in message_definition("femtrack/msg/Landmarks")
    assert DELIMITER not in message_definition("std_msgs/msg/String")


def test_schemas_decode_with_an_independent_ros2msg_parser(test_bag):
    """mcap-ros2-support parses our schema text and decodes the CDR bytes with it."""
    with open(test_bag / "reference_0.mcap", "rb") as handle:
        decoded = {}
        for _, channel, _, message in make_reader(handle, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            decoded.setdefault(channel.topic, message)
    state = decoded["/bag_test/state"]
    assert state.message == "frame 0" and state.pose.orientation.w == 0.8
    assert list(state.covariance) == [float(k) * 1e-6 for k in range(36)]
    assert decoded["/bag_test/landmarks"].landmarks[1].name == "medial_epicondyle"
    assert decoded["/bag_test/calibration"].width == 1024
    assert decoded["/bag_test/chatter"].data == "hello 0"


def test_info_summary_and_command(test_bag, capsys):
    info = BagReader(test_bag).info()
    expected = expected_messages()
    assert info.message_count == len(expected)
    assert info.start_ns == expected[0][2] and info.end_ns == expected[-1][2]
    assert info.duration_ns == expected[-1][2] - expected[0][2]
    assert info.storage_identifier == "mcap" and info.ros_distro == "jazzy"
    assert {t.name: (t.type_name, t.message_count) for t in info.topics} == {
        name: (type_name, count) for name, (type_name, _, _, count) in TOPICS.items()
    }
    assert info.size_bytes == (test_bag / "reference_0.mcap").stat().st_size

    assert bag_commands.main(["info", str(test_bag)]) == 0
    printed = capsys.readouterr().out
    assert "Files:             reference_0.mcap" in printed
    assert "Storage id:        mcap" in printed
    assert f"Messages:          {len(expected)}" in printed
    assert f"Duration:          0.{info.duration_ns:09d}s" in printed
    assert "Topic: /bag_test/state | Type: femtrack/msg/TrackerState | Count: 12 | Serialization Format: cdr" in printed


def test_playback_qos_follows_recorded_offers():
    assert playback_qos([]).reliability == ReliabilityPolicy.RELIABLE
    assert playback_qos([]).durability == DurabilityPolicy.VOLATILE and playback_qos([]).depth == 10
    latched = playback_qos([LATCHED])
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 1
    # Endpoint info from DDS carries no history: "unknown", depth 0 -> keep last 10.
    live_offer = QoSProfile(history=HistoryPolicy.UNKNOWN, depth=0, reliability=ReliabilityPolicy.BEST_EFFORT)
    adapted = playback_qos([live_offer])
    assert adapted.history == HistoryPolicy.KEEP_LAST and adapted.depth == 10
    assert adapted.reliability == ReliabilityPolicy.BEST_EFFORT
    # Publishers that disagree: rosbag2 falls back to the default offer.
    assert playback_qos([LATCHED, live_offer]).durability == DurabilityPolicy.VOLATILE


# --- bad input: one-line BagError -----------------------------------------------------


def test_missing_path_and_empty_directory(tmp_path):
    with pytest.raises(BagError) as excinfo:
        BagReader(tmp_path / "nothing_here")
    assert_one_line_bag_error(excinfo, "nothing_here", "no such")
    with pytest.raises(BagError) as excinfo:
        BagReader(tmp_path)
    assert_one_line_bag_error(excinfo, str(tmp_path), "not a bag")


def test_non_mcap_file(tmp_path):
    text_file = tmp_path / "notes.mcap"
    text_file.write_text("this is not an MCAP file\n" * 10)
    with pytest.raises(BagError) as excinfo:
        BagReader(text_file)
    assert_one_line_bag_error(excinfo, "notes.mcap", "not an MCAP file")


def test_truncated_mcap(test_bag, tmp_path):
    data = (test_bag / "reference_0.mcap").read_bytes()
    for cut in (len(data) // 2, len(data) - 3, 12):
        truncated = tmp_path / f"cut_{cut}.mcap"
        truncated.write_bytes(data[:cut])
        with pytest.raises(BagError) as excinfo:
            read_all(truncated)
        assert_one_line_bag_error(excinfo, truncated.name, "truncated")


def test_corrupt_mcap(test_bag, tmp_path):
    data = bytearray((test_bag / "reference_0.mcap").read_bytes())
    # Inside the first chunk's records: the chunk CRC no longer matches.
    position = data.index(b"hello 0")
    data[position : position + 7] = b"HELLO 0"
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(BagError) as excinfo:
        read_all(corrupt)
    assert_one_line_bag_error(excinfo, "corrupt.mcap", "corrupt")
    # The summary's footer offset pointing nowhere.
    data = bytearray((test_bag / "reference_0.mcap").read_bytes())
    data[-8 - 20 : -8 - 12] = (2**40).to_bytes(8, "little")
    broken_summary = tmp_path / "broken_summary.mcap"
    broken_summary.write_bytes(bytes(data))
    with pytest.raises(BagError) as excinfo:
        read_all(broken_summary)
    assert_one_line_bag_error(excinfo, "broken_summary.mcap")


def test_garbage_metadata_yaml(test_bag, tmp_path):
    bag = tmp_path / "bag"
    shutil.copytree(test_bag, bag)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(BagError) as excinfo:
        BagReader(bag)
    assert_one_line_bag_error(excinfo, "metadata.yaml")


def _foreign_mcap(path: Path, schema_name: str, schema_encoding: str, message_encoding: str) -> Path:
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start(profile="ros2", library="test")
        schema_id = writer.register_schema(schema_name, schema_encoding, b"int32 value\n")
        channel_id = writer.register_channel("/foreign", message_encoding, schema_id)
        writer.add_message(channel_id, log_time=1, data=b"\x00\x01\x00\x00\x07\x00\x00\x00", publish_time=1)
        writer.finish()
    return path


def test_unknown_type_and_non_ros_encodings(tmp_path):
    unknown = _foreign_mcap(tmp_path / "unknown.mcap", "no_such_pkg/msg/Thing", "ros2msg", "cdr")
    reader, [message] = read_all(unknown)
    assert reader.topics()["/foreign"].type_name == "no_such_pkg/msg/Thing"
    with pytest.raises(BagError) as excinfo:
        reader.deserialize(message)
    assert_one_line_bag_error(excinfo, "no_such_pkg/msg/Thing")

    with pytest.raises(BagError) as excinfo:
        BagReader(_foreign_mcap(tmp_path / "json.mcap", "Thing", "jsonschema", "json"))
    assert_one_line_bag_error(excinfo, "/foreign", "not cdr")

    with pytest.raises(BagError) as excinfo:
        BagWriter(tmp_path / "new").add_topic("/x", "no_such_pkg/msg/Thing")
    assert_one_line_bag_error(excinfo, "no_such_pkg/msg/Thing")


def test_writer_rejects_existing_bag_and_wrong_types(test_bag, tmp_path):
    with pytest.raises(BagError) as excinfo:
        BagWriter(test_bag)
    assert_one_line_bag_error(excinfo, "exists")
    with BagWriter(tmp_path / "typed") as bag:
        bag.add_topic("/chatter", "std_msgs/msg/String")
        with pytest.raises(BagError) as excinfo:
            bag.write("/chatter", calibration(), 1)
        assert_one_line_bag_error(excinfo, "/chatter", "XRayCalibration")
        with pytest.raises(BagError) as excinfo:
            bag.write("/elsewhere", String(), 1)
        assert_one_line_bag_error(excinfo, "/elsewhere")


def test_info_command_on_bad_input_one_line_no_traceback(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"junk" * 100)
    result = subprocess.run(
        [sys.executable, "-m", "femtrack_ros.tools.bag_commands", "info", str(tmp_path / "junk.mcap")],
        capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env(),
    )  # fmt: skip
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "junk.mcap" in result.stderr and "not an MCAP file" in result.stderr


# --- a writer killed mid-way ------------------------------------------------------------

KILLED_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    from std_msgs.msg import String
    from femtrack_ros.bag import BagWriter
    bag = BagWriter(sys.argv[1], chunk_size=1024)
    bag.add_topic("/chatter", "std_msgs/msg/String")
    for i in range(int(sys.argv[2])):
        bag.write("/chatter", String(data=f"message {i:04d} " + "x" * 80), 1000 + i)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_killed_writer_leaves_a_partial_file_readable_up_to_its_last_chunk(tmp_path):
    written = 200
    bag = tmp_path / "killed"
    result = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(bag), str(written)],
        capture_output=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env(),
    )  # fmt: skip
    assert result.returncode == -signal.SIGKILL, result.stderr
    # Nothing that looks like a finished bag.
    partial = bag / "killed_0.mcap.partial"
    assert sorted(p.name for p in bag.iterdir()) == [partial.name]

    with pytest.raises(BagError) as excinfo:
        BagReader(bag)
    assert_one_line_bag_error(excinfo, "not finished", "recover=True")
    with pytest.raises(BagError) as excinfo:
        BagReader(partial)
    assert_one_line_bag_error(excinfo, "truncated")

    reader, recovered = read_all(partial, recover=True)
    assert not reader.complete
    # Documented loss: only the chunk being filled (1024 bytes = a few 100-byte messages).
    message_size = len(serialize_message(String(data="message 0000 " + "x" * 80)))
    per_chunk = 1024 // message_size + 1
    assert written - per_chunk <= len(recovered) < written
    assert [reader.deserialize(m).data for m in recovered] == [
        f"message {i:04d} " + "x" * 80 for i in range(len(recovered))
    ]
    assert reader.info().message_count == len(recovered)
    assert reader.topics()["/chatter"].type_name == "std_msgs/msg/String"
    with pytest.raises(BagError) as excinfo:  # the next run is told how to get on
        BagWriter(bag)
    assert_one_line_bag_error(excinfo, "exists already", "femtrack bag reindex")

    # Before: the recovered messages could be listed but not played, tracked or opened
    # by Foxglove (no summary, no index). `bag reindex` rebuilds them from the chunks.
    result = subprocess.run([sys.executable, "-m", "femtrack_ros.tools.bag_commands", "reindex", str(bag)],
                            capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env())
    assert result.returncode == 0 and f"{len(recovered)} messages" in result.stdout, result.stderr
    assert sorted(p.name for p in bag.iterdir()) == ["killed_0.mcap", "metadata.yaml"]
    reindexed, messages = read_all(bag)  # an ordinary, complete bag now
    assert reindexed.complete and [m.data for m in messages] == [m.data for m in recovered]
    with open(bag / "killed_0.mcap", "rb") as handle:  # what an indexed reader (Foxglove) needs
        summary = make_reader(handle).get_summary()
    assert summary.statistics.message_count == len(recovered) and summary.chunk_indexes
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["message_count"] == len(recovered) and metadata["relative_file_paths"] == ["killed_0.mcap"]
    played = subprocess.run([sys.executable, "-m", "femtrack_ros.tools.bag_commands", "play", str(bag),
                             "--wait-timeout", "0.5", "--wait-for-all-acked", "100"],
                            capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env())
    assert played.returncode == 0 and f"Published {len(recovered)} messages" in played.stdout, played.stderr
    # A complete bag is left as it is, its metadata written again.
    again = subprocess.run([sys.executable, "-m", "femtrack_ros.tools.bag_commands", "reindex", str(bag)],
                           capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env())
    assert again.returncode == 0 and "was complete" in again.stdout, again.stderr


def test_play_takes_the_shipped_fastdds_profile_unless_one_is_named(monkeypatch, tmp_path):
    from femtrack_ros.topics import IMAGE_PUBLISHER_FASTDDS_PROFILE

    variable = "FASTRTPS_DEFAULT_PROFILES_FILE"
    monkeypatch.delenv(variable, raising=False)
    bag_commands._use_fastdds_profile(None)  # nothing named: the shipped one (whole images in shared memory)
    assert os.environ[variable] == str(IMAGE_PUBLISHER_FASTDDS_PROFILE) and IMAGE_PUBLISHER_FASTDDS_PROFILE.is_file()
    own = tmp_path / "own.xml"
    own.write_text("<profiles/>")
    monkeypatch.setenv(variable, str(own))
    bag_commands._use_fastdds_profile(None)  # the user's own profile stays
    assert os.environ[variable] == str(own)
    bag_commands._use_fastdds_profile("fastdds")  # Fast DDS's defaults
    assert variable not in os.environ
    with pytest.raises(BagError, match="--fastdds-profile: expected an existing XML file or 'fastdds', got '.*missing"):
        bag_commands._use_fastdds_profile(str(tmp_path / "missing.xml"))


# --- live: record -> play -> record ----------------------------------------------------


def ros_env() -> dict:
    return loopback_environment(DOMAIN_ID)


@pytest.fixture
def processes():
    """Start background commands; every one is killed at the end of the test."""
    started = []

    def start(*args, log: Path) -> subprocess.Popen:
        process = subprocess.Popen(
            [sys.executable, "-m", "femtrack_ros.tools.bag_commands", *args],
            stdout=open(log.with_suffix(".out"), "w"),
            stderr=open(log.with_suffix(".err"), "w"),
            cwd=REPO,
            env=ros_env(),
        )
        started.append(process)
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=COMMAND_TIMEOUT_S)


def record_while_playing(processes, source: Path, target: Path, record_args: list[str], stop_signal, play_args=()):
    """Record into ``target`` while ``source`` is played; returns the recorder's output."""
    recorder = processes("record", "-o", str(target), *record_args, log=target.with_name(target.name + "_record"))
    play = subprocess.run(
        [sys.executable, "-m", "femtrack_ros.tools.bag_commands", "play", str(source),
         "--wait-for-subscribers", "1", "--wait-timeout", "15", *play_args],
        capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S, cwd=REPO, env=ros_env(),
    )  # fmt: skip
    assert play.returncode == 0, play.stderr
    assert "playing without" not in play.stderr and "acknowledged" not in play.stderr, play.stderr
    recorder.send_signal(stop_signal)
    assert recorder.wait(timeout=COMMAND_TIMEOUT_S) == 0
    return target.with_name(target.name + "_record.out").read_text()


def per_topic(messages, topics):
    return {topic: [m.data for m in messages if m.topic == topic] for topic in topics}


def assert_same_payloads(received: dict, sent: dict) -> None:
    """Received CDR equals sent CDR, except that DDS pads a payload with zeros to a multiple of 4."""
    assert {t: len(v) for t, v in received.items()} == {t: len(v) for t, v in sent.items()}
    for topic in sent:
        for k, (got, original) in enumerate(zip(received[topic], sent[topic])):
            padding = len(got) - len(original)
            assert 0 <= padding < 4 and got == original + bytes(padding), f"{topic}[{k}]"


def test_record_play_record_round_trip_live(test_bag, tmp_path, processes):
    topics = list(TOPICS)
    _, reference = read_all(test_bag)

    # Leg 1: the offline bag played at half speed with /clock, recorded live (stopped by Ctrl-C).
    first = tmp_path / "first"
    output = record_while_playing(
        processes, test_bag, first, topics + ["/clock"], signal.SIGINT, ("--rate", "0.5", "--clock", "100")
    )
    assert "Recorded " in output
    first_reader, first_messages = read_all(first)
    assert_same_payloads(per_topic(first_messages, topics), per_topic(reference, topics))
    first_info = {t.name: t.message_count for t in first_reader.info().topics}
    for name, (_, _, _, count) in TOPICS.items():
        assert first_info[name] == count
        assert f"  {name}: {count}" in output
    # Live offers were recorded: reliability and durability as the player offered them.
    latched = first_reader.topics()["/bag_test/calibration"].offered_qos
    assert [q.durability for q in latched] == [DurabilityPolicy.TRANSIENT_LOCAL]
    assert [q.reliability for q in first_reader.topics()["/bag_test/state"].offered_qos] == [ReliabilityPolicy.RELIABLE]
    # Timing: the recorded span is the reference span doubled (rate 0.5), within scheduling slack.
    span = lambda messages: (messages[-1].log_time_ns - messages[0].log_time_ns) / 1e9  # noqa: E731
    state_only = [m for m in first_messages if m.topic == "/bag_test/state"]
    reference_state = [m for m in reference if m.topic == "/bag_test/state"]
    assert span(state_only) == pytest.approx(span(reference_state) * 2, abs=0.08)
    # /clock ran in bag time, forward, within the bag's span.
    clock = [first_reader.deserialize(m).clock for m in first_messages if m.topic == "/clock"]
    clock_ns = [c.sec * 10**9 + c.nanosec for c in clock]
    assert clock_ns and clock_ns == sorted(clock_ns)
    assert reference[0].log_time_ns <= clock_ns[0] and clock_ns[-1] <= reference[-1].log_time_ns + 10**8

    # Leg 2: the live-recorded bag (offers with history "unknown") played, waiting for
    # acknowledgements, and recorded again (stopped by SIGTERM): now byte for byte the
    # same, padding included.
    # With --all, the recorder (started first) finds the player's topics as they appear.
    second = tmp_path / "second"
    record_while_playing(
        processes, first, second, ["--all"], signal.SIGTERM, ("--topics", *topics, "--wait-for-all-acked", "5000")
    )
    second_reader, second_messages = read_all(second)
    assert per_topic(second_messages, topics) == per_topic(first_messages, topics)
    second_counts = {t.name: t.message_count for t in second_reader.info().topics}
    assert {name: second_counts[name] for name in TOPICS} == {name: count for name, (*_, count) in TOPICS.items()}
