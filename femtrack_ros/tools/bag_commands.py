"""``femtrack bag record|play|info``: a small stand-in for ``ros2 bag`` on rclpy.

Bags are rosbag2-layout MCAP directories (see :mod:`femtrack_ros.bag`).

* ``record -o OUT TOPIC... | --all``: subscribes raw (bytes stored as
  received), with a QoS every publisher matches; with ``--all`` also topics
  that appear later. Ctrl-C (SIGINT) or SIGTERM finishes the bag.
* ``play BAG``: publishes each topic with its recorded QoS, keeping the
  recorded spacing of log times (scaled by ``--rate``), optionally ``/clock``;
  with the shipped image publisher's Fast DDS profile
  (:data:`~femtrack_ros.topics.IMAGE_PUBLISHER_FASTDDS_PROFILE`) unless
  ``FASTRTPS_DEFAULT_PROFILES_FILE`` or ``--fastdds-profile`` names another.
* ``info BAG``: what ``ros2 bag info`` shows.
* ``reindex BAG``: a recording cut by SIGKILL (no MCAP summary or index, no
  ``metadata.yaml``) made complete from its chunks, as ``mcap recover`` does,
  so that it can be played, tracked and opened in Foxglove.

Examples
--------
::

    python -m femtrack_ros.tools.bag_commands record -o run1 /tracker/state /xray/landmarks
    python -m femtrack_ros.tools.bag_commands play run1 --rate 2 --clock
    python -m femtrack_ros.tools.bag_commands info run1
    python -m femtrack_ros.tools.bag_commands reindex run1
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import signal
import sys
import threading
import time

import rclpy
from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rosgraph_msgs.msg import Clock

from femtrack_ros.bag import (
    BagError,
    BagInfo,
    BagReader,
    BagWriter,
    message_class,
    playback_qos,
    reindex_bag,
    subscription_qos_for_publishers,
)
from femtrack_ros.shutdown import is_shutdown_race
from femtrack_ros.topics import IMAGE_PUBLISHER_FASTDDS_PROFILE

DISCOVERY_PERIOD_S = 0.1  # rosbag2's default topic polling interval
DEFAULT_CLOCK_HZ = 40.0  # ros2 bag play --clock default
# Without --wait-for-subscribers: play once a subscriber matched and the matched subscriptions have not
# changed for this long (discovery of a subscriber's topics can take seconds on a loaded machine).
DEFAULT_DISCOVERY_DELAY_S = 2.0
STOP_CHECK_PERIOD_S = 0.1  # how soon the recorder notices SIGINT / SIGTERM
# At the end of play, before the publishers go: wait this long at most for reliable subscribers
# to acknowledge every message (a 1 MB image still on its way when the publisher is destroyed
# is lost). Fast DDS subscribers acknowledge on the writer's heartbeat, every 3 s by default.
DEFAULT_ACK_TIMEOUT_MS = 5000


class RecorderNode(Node):
    """Subscribes to topics as they appear and writes what arrives to a bag.

    Parameters
    ----------
    writer : BagWriter
        The open bag.
    topics : list of str or None
        Topics to record; None records every topic that is not hidden.
    """

    def __init__(self, writer: BagWriter, topics: list[str] | None):
        super().__init__("femtrack_bag_recorder")
        self._writer = writer
        self._wanted = None if topics is None else set(topics)
        self._topic_subscriptions: dict[str, object] = {}
        self._rejected: set[str] = set()
        self._discover()
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)

    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if name in self._topic_subscriptions or name in self._rejected:
                continue
            if self._wanted is None and topic_or_service_is_hidden(name):
                continue
            if self._wanted is not None and name not in self._wanted:
                continue
            publishers = self.get_publishers_info_by_topic(name)
            # Without publishers there is no offer to match the QoS to: wait for one.
            if publishers:
                self._subscribe(name, types, publishers)

    def _subscribe(self, name: str, types: list[str], publishers) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.get_logger().warning(f"topic '{name}' has several types {types}; recording {type_name}")
        type_hash = str(publishers[0].topic_type_hash)
        try:
            msg_type = message_class(type_name)
            self._writer.add_topic(
                name,
                type_name,
                [p.qos_profile for p in publishers],
                type_hash=None if type_hash == "INVALID" else type_hash,
            )
        except BagError as error:
            self._rejected.add(name)
            self.get_logger().error(f"not recording topic '{name}': {error}")
            return
        self._topic_subscriptions[name] = self.create_subscription(
            msg_type,
            name,
            functools.partial(self._on_message, name),
            subscription_qos_for_publishers(publishers),
            raw=True,
        )
        self.get_logger().info(f"Subscribed to topic '{name}'")

    def _on_message(self, topic: str, data: bytes, message_info: dict) -> None:
        received = message_info.get("received_timestamp") or self.get_clock().now().nanoseconds
        self._writer.write(topic, data, received, publish_time_ns=message_info.get("source_timestamp") or received)


class PlayerNode(Node):
    """Publishes the messages of a bag with their recorded timing and QoS.

    Parameters
    ----------
    reader : BagReader
        The bag.
    topics : list of str or None
        Topics to play (default all).
    rate : float
        Playback speed factor (2 = twice as fast).
    clock_hz : float or None
        Publish ``/clock`` (bag time) at this rate; None: no clock.
    start_offset_s : float
        Skip the first seconds of the bag.
    """

    def __init__(
        self,
        reader: BagReader,
        topics: list[str] | None,
        rate: float,
        clock_hz: float | None,
        start_offset_s: float,
    ):
        super().__init__("femtrack_bag_player")
        self._reader = reader
        recorded = reader.topics()
        unknown = sorted(set(topics or ()) - set(recorded))
        if unknown:
            raise BagError(f"{reader.path}: topic {unknown[0]!r} is not in the bag")
        self._topics = sorted(recorded) if topics is None else list(topics)
        self._rate = rate
        self._start_offset_ns = int(start_offset_s * 1e9)
        self._topic_publishers = {
            name: self.create_publisher(
                message_class(recorded[name].type_name), name, playback_qos(recorded[name].offered_qos)
            )
            for name in self._topics
        }
        self._clock_period = None if clock_hz is None else 1.0 / clock_hz
        self._clock_publisher = None if clock_hz is None else self.create_publisher(Clock, "/clock", 1)
        self.published = 0

    def wait_for_subscribers(self, count: int | None, timeout_s: float) -> None:
        """Wait until every publisher has ``count`` subscribers.

        ``count`` None: until some subscriber matched and the subscriptions
        matched to the publishers have not changed for
        :data:`DEFAULT_DISCOVERY_DELAY_S`, at most ``timeout_s`` (so that a
        subscriber whose topics are discovered one by one gets all of them,
        landmarks included, before the first message; with no subscriber at
        all the bag plays after ``timeout_s``).
        """
        deadline = time.monotonic() + timeout_s
        if count is None:
            counts, since = None, time.monotonic()
            while time.monotonic() < deadline:
                now = [p.get_subscription_count() for p in self._topic_publishers.values()]
                if now != counts:
                    counts, since = now, time.monotonic()
                elif any(now) and time.monotonic() - since >= DEFAULT_DISCOVERY_DELAY_S:
                    return
                self._sleep(0.05)
            return
        while True:
            waiting = [n for n, p in self._topic_publishers.items() if p.get_subscription_count() < count]
            if not waiting:
                return
            if time.monotonic() > deadline:
                self.get_logger().warning(f"playing without {count} subscriber(s) on {', '.join(waiting)}")
                return
            self._sleep(0.05)

    def play(self) -> None:
        """Publish the bag once, in log-time order, paced by the recorded log times."""
        start_ns = self._reader.info().start_ns
        if start_ns is None:
            return
        first_ns = start_ns + self._start_offset_ns
        wall_start = time.monotonic()
        next_clock = wall_start
        for message in self._reader.messages(self._topics):
            if message.log_time_ns < first_ns:
                continue
            due = wall_start + (message.log_time_ns - first_ns) / 1e9 / self._rate
            # Sleep in slices: /clock ticks meanwhile and a shutdown is noticed.
            while True:
                now = time.monotonic()
                if self._clock_publisher is not None and now >= next_clock:
                    self._publish_clock(first_ns + int((now - wall_start) * self._rate * 1e9))
                    next_clock += self._clock_period
                if now >= due:
                    break
                wake = due if self._clock_publisher is None else min(due, next_clock)
                self._sleep(min(wake - now, 0.05))
            self._topic_publishers[message.topic].publish(message.data)
            self.published += 1

    def finish(self, ack_timeout_ms: int) -> None:
        """Let subscribers receive the last messages before the publishers are destroyed.

        Parameters
        ----------
        ack_timeout_ms : int
            Wait until reliable subscribers acknowledged everything, at most this
            long (0: no limit), as ``ros2 bag play --wait-for-all-acked``.
        """
        timeout = Duration(seconds=-1) if ack_timeout_ms == 0 else Duration(nanoseconds=ack_timeout_ms * 10**6)
        for name, publisher in self._topic_publishers.items():
            if publisher.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            if not publisher.wait_for_all_acked(timeout):
                self.get_logger().warning(f"not all subscribers of '{name}' acknowledged within {ack_timeout_ms} ms")

    def _publish_clock(self, stamp_ns: int) -> None:
        sec, nanosec = divmod(stamp_ns, 10**9)
        self._clock_publisher.publish(Clock(clock=Time(sec=sec, nanosec=nanosec)))

    def _sleep(self, seconds: float) -> None:
        if not self.context.ok():
            raise ExternalShutdownException()
        time.sleep(max(seconds, 0.0))


def _record(args: argparse.Namespace) -> int:
    if not args.all and not args.topics:
        raise BagError("name topics to record, or --all")
    writer = BagWriter(args.output)
    # Own handlers instead of rclpy's: they only set a flag, so that Ctrl-C or SIGTERM
    # cannot interrupt a write half-way, and they also act when the shell started the
    # recorder in the background with SIGINT ignored.
    stop_requested = threading.Event()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    for signal_number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signal_number, lambda *_: stop_requested.set())
    node = None
    try:
        node = RecorderNode(writer, None if args.all else args.topics)
        while not stop_requested.is_set():
            rclpy.spin_once(node, timeout_sec=STOP_CHECK_PERIOD_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        writer.close()
        rclpy.try_shutdown()
    counts = writer.message_counts
    print(f"Recorded {sum(counts.values())} messages to {args.output}")
    for topic, count in counts.items():
        print(f"  {topic}: {count}")
    return 0


def _play(args: argparse.Namespace) -> int:
    if args.rate <= 0:
        raise BagError(f"--rate must be > 0, not {args.rate}")
    if args.clock is not None and args.clock <= 0:
        raise BagError(f"--clock rate must be > 0 Hz, not {args.clock}")
    reader = BagReader(args.bag)
    _use_fastdds_profile(args.fastdds_profile)
    rclpy.init()
    node = None
    try:
        node = PlayerNode(reader, args.topics, args.rate, args.clock, args.start_offset)
        node.wait_for_subscribers(args.wait_for_subscribers, args.wait_timeout)
        while True:
            node.play()
            if not args.loop:
                break
        node.finish(args.wait_for_all_acked)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as error:
        if not is_shutdown_race(error):
            raise
    finally:
        if node is not None:
            print(f"Published {node.published} messages from {args.bag}")
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _use_fastdds_profile(profile: str | None) -> None:
    """Give this process's participant a Fast DDS profile (read when rclpy creates it).

    ``None``: ``FASTRTPS_DEFAULT_PROFILES_FILE`` if set, else the shipped image
    publisher's profile (1 MiB images take ~13 ms from publish to subscriber with
    Fast DDS's 512 KiB shared-memory segment, ~2 ms with its 16 MiB one);
    ``"fastdds"``: Fast DDS's own defaults.
    """
    if profile is None:
        profile = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or str(IMAGE_PUBLISHER_FASTDDS_PROFILE)
    if profile == "fastdds":
        os.environ.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        return
    if not os.path.isfile(profile):
        raise BagError(f"--fastdds-profile: expected an existing XML file or 'fastdds', got {profile!r}")
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = os.path.abspath(profile)


def _format_size(size: int) -> str:
    if size < 1024:
        return f"{size} B"
    value, unit = size / 1024, "KiB"
    for larger in ("MiB", "GiB"):
        if value < 1024:
            break
        value, unit = value / 1024, larger
    return f"{value:.1f} {unit}"


def _format_time(stamp_ns: int | None) -> str:
    if stamp_ns is None:
        return "-"
    seconds, nanoseconds = divmod(stamp_ns, 10**9)
    local = datetime.datetime.fromtimestamp(seconds)
    return f"{local.strftime('%b %e %Y %H:%M:%S')}.{nanoseconds:09d} ({seconds}.{nanoseconds:09d})"


def format_info(info: BagInfo) -> str:
    """The bag summary laid out as ``ros2 bag info`` lays it out."""
    indent = " " * 19
    lines = [""]
    lines.append("Files:             " + f"\n{indent}".join(p.name for p in info.files))
    lines.append(f"Bag size:          {_format_size(info.size_bytes)}")
    lines.append(f"Storage id:        {info.storage_identifier}")
    lines.append(f"ROS Distro:        {info.ros_distro or 'unknown'}")
    seconds, nanoseconds = divmod(info.duration_ns, 10**9)
    lines.append(f"Duration:          {seconds}.{nanoseconds:09d}s")
    lines.append(f"Start:             {_format_time(info.start_ns)}")
    lines.append(f"End:               {_format_time(info.end_ns)}")
    lines.append(f"Messages:          {info.message_count}")
    topic_lines = [
        f"Topic: {t.name} | Type: {t.type_name} | Count: {t.message_count} | "
        f"Serialization Format: {t.serialization_format}"
        for t in info.topics
    ]
    lines.append("Topic information: " + f"\n{indent}".join(topic_lines))
    if not info.complete:
        lines.append("Recovered:         file has no footer; messages up to its last complete chunk")
    return "\n".join(lines) + "\n"


def _info(args: argparse.Namespace) -> int:
    print(format_info(BagReader(args.bag, recover=args.recover).info()), end="")
    return 0


def _reindex(args: argparse.Namespace) -> int:
    result = reindex_bag(args.bag)
    if result.recovered:
        print(f"Reindexed {args.bag}: {result.messages} messages (up to the last complete chunk) in "
              f"{result.mcap_path.name}, metadata.yaml written")
    else:
        print(f"{args.bag}: {result.mcap_path.name} was complete ({result.messages} messages); metadata.yaml written")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="femtrack bag", description="Record, play and inspect MCAP bags.")
    commands = parser.add_subparsers(dest="command", required=True)

    record = commands.add_parser("record", help="record live topics to a bag")
    record.add_argument("-o", "--output", required=True, help="bag directory to create")
    record.add_argument("topics", nargs="*", help="topics to record")
    record.add_argument("-a", "--all", action="store_true", help="record all (non-hidden) topics, also later ones")
    record.set_defaults(run=_record)

    play = commands.add_parser("play", help="publish the messages of a bag")
    play.add_argument("bag", help="bag directory or .mcap file")
    play.add_argument("-r", "--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    play.add_argument("-l", "--loop", action="store_true", help="play again and again until interrupted")
    play.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=DEFAULT_CLOCK_HZ,
        default=None,
        metavar="HZ",
        help=f"publish /clock at HZ (default {DEFAULT_CLOCK_HZ:g})",
    )
    play.add_argument("--topics", nargs="+", help="play only these topics")
    play.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    play.add_argument(
        "--wait-for-subscribers",
        type=int,
        metavar="N",
        help="wait for N subscribers on every topic before playing (default: until a subscriber matched and "
        f"the matched subscribers have not changed for {DEFAULT_DISCOVERY_DELAY_S:g} s, at most --wait-timeout)",
    )
    play.add_argument("--wait-timeout", type=float, default=10.0, metavar="S", help="give up waiting after S seconds")
    play.add_argument(
        "--wait-for-all-acked",
        type=int,
        default=DEFAULT_ACK_TIMEOUT_MS,
        metavar="MS",
        help="at the end, wait up to MS ms (0: forever) for reliable subscribers to acknowledge every message "
        f"(default {DEFAULT_ACK_TIMEOUT_MS})",
    )
    play.add_argument(
        "--fastdds-profile",
        metavar="XML",
        help="Fast DDS profile of this process (default: $FASTRTPS_DEFAULT_PROFILES_FILE if set, else the shipped "
        "femtrack_ros/fastdds_image_publisher.xml: a shared-memory segment that holds whole images); "
        "'fastdds' for Fast DDS's own defaults",
    )
    play.set_defaults(run=_play)

    info = commands.add_parser("info", help="summarise a bag")
    info.add_argument("bag", help="bag directory or .mcap file")
    info.add_argument("--recover", action="store_true", help="read an unfinished (.partial) file")
    info.set_defaults(run=_info)

    reindex = commands.add_parser("reindex", help="make a killed recording complete (index, summary, metadata)")
    reindex.add_argument("bag", help="bag directory")
    reindex.set_defaults(run=_reindex)
    return parser


def main(argv: list[str]) -> int:
    """Run ``femtrack bag``; returns the exit status (1 with a one-line reason on bad input)."""
    args = _parser().parse_args(argv)
    try:
        return args.run(args)
    except BagError as error:
        print(f"femtrack bag {args.command}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
