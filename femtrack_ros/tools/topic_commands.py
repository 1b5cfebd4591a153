"""``femtrack topic list|info|echo|hz``: a small stand-in for ``ros2 topic`` on rclpy.

Runs as its own process (no daemon): ``list`` and ``info`` first let DDS
discovery fill in the graph until it settles (the topics unchanged over
several intervals); ``echo`` and ``hz`` wait for the topic's publishers.

Examples
--------
::

    python -m femtrack_ros.tools.topic_commands list -t
    python -m femtrack_ros.tools.topic_commands info /tracker/state -v
    python -m femtrack_ros.tools.topic_commands echo /tracker/state --once --field pose.position
    python -m femtrack_ros.tools.topic_commands hz /xray/image_a --window 50 -n 5
"""

from __future__ import annotations

import argparse
import array
import math
import os
import re
import sys
import time

import numpy
import rclpy
import yaml
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from femtrack_ros.bag import BagError, message_class, subscription_qos_for_publishers
from femtrack_ros.shutdown import is_shutdown_race

DISCOVERY_TIME_S = 1.0  # `list` and `info` let discovery run at least this long
SETTLE_INTERVAL_S = 0.5  # ... and then until the topics are unchanged over SETTLE_INTERVALS intervals
SETTLE_INTERVALS = 4
SETTLE_TIMEOUT_S = 10.0  # ... or this long in all
INFO_TIMEOUT_S = 3.0  # how long `info` waits for an unknown topic to appear
DEFAULT_TIMEOUT_S = 10.0  # how long `echo` and `hz` wait for the topic to appear
HZ_REPORT_PERIOD_S = 1.0  # ros2 topic hz prints once a second
DEFAULT_HZ_WINDOW = 10000  # ros2 topic hz default window


class TopicCommandError(Exception):
    """A command cannot run; the message is one line naming the topic or field."""


def message_to_ordered_data(message, no_arr: bool = False):
    """A message as nested dicts / lists / scalars, fields in declaration order.

    Parameters
    ----------
    message : rclpy message
    no_arr : bool
        Replace arrays and sequences by ``<array type: T[N]>`` and
        ``<sequence type: T, length: N>``, as ``ros2 topic echo --no-arr`` does.
    """
    data = {}
    for field, field_type in message.get_fields_and_field_types().items():
        value = getattr(message, field)
        data[field] = _field_to_data(value, field_type, no_arr)
    return data


_SEQUENCE_TYPE = re.compile(r"sequence<([^,>]+)(?:, ?(\d+))?>")
_ARRAY_TYPE = re.compile(r"(.+)\[(\d+)\]")


def _element_type(field_type: str) -> str:
    """``sequence<double, 5>`` or ``double[36]`` -> ``double``."""
    for pattern in (_SEQUENCE_TYPE, _ARRAY_TYPE):
        match = pattern.fullmatch(field_type)
        if match:
            return match.group(1)
    return field_type


def _abbreviated(value, field_type: str) -> str:
    """What rosidl_runtime_py prints for an array with ``no_arr``."""
    sequence = _SEQUENCE_TYPE.fullmatch(field_type)
    if sequence is None:
        return f"<array type: {field_type}>"
    element, bound = sequence.groups()
    return f"<sequence type: {element}{f'[{bound}]' if bound else ''}, length: {len(value)}>"


def _field_to_data(value, field_type: str, no_arr: bool):
    if hasattr(value, "get_fields_and_field_types"):
        return message_to_ordered_data(value, no_arr)
    if isinstance(value, (list, tuple, array.array, numpy.ndarray)):
        if no_arr:
            return _abbreviated(value, field_type)
        return [_field_to_data(v, _element_type(field_type), no_arr) for v in value]
    if isinstance(value, numpy.generic):
        return value.item()
    if isinstance(value, bytes):
        return list(value)
    return value


def message_to_yaml(message, no_arr: bool = False) -> str:
    """A message as ``ros2 topic echo`` prints it (block YAML, declaration order)."""
    try:
        from rosidl_runtime_py.convert import message_to_yaml as rosidl_message_to_yaml
    except ImportError:
        rosidl_message_to_yaml = None
    if rosidl_message_to_yaml is not None:
        return rosidl_message_to_yaml(message, no_arr=no_arr)
    return yaml.safe_dump(message_to_ordered_data(message, no_arr), sort_keys=False, default_flow_style=False)


def select_field(message, field_path: str):
    """The value at ``a.b.c`` in a message; TopicCommandError naming the missing field."""
    value = message
    for name in field_path.split("."):
        if not hasattr(value, "get_fields_and_field_types") or name not in value.get_fields_and_field_types():
            raise TopicCommandError(f"field {field_path!r}: {type(value).__name__} has no field {name!r}")
        value = getattr(value, name)
    return value


def _value_to_yaml(value, no_arr: bool) -> str:
    if hasattr(value, "get_fields_and_field_types"):
        return message_to_yaml(value, no_arr)
    text = yaml.safe_dump(_field_to_data(value, "", no_arr), sort_keys=False, default_flow_style=False)
    # A scalar dumps as a document ("5\n...\n"); echo shows just the value.
    return text.removesuffix("...\n")


class RateStatistics:
    """Inter-arrival statistics over a sliding window, as ``ros2 topic hz`` computes them."""

    def __init__(self, window: int):
        self.window = window
        self._last_arrival: float | None = None
        self._intervals: list[float] = []
        self.received = 0

    def add(self, arrival_s: float) -> None:
        """Record one message arrival (monotonic seconds)."""
        self.received += 1
        if self._last_arrival is not None:
            self._intervals.append(arrival_s - self._last_arrival)
            del self._intervals[: -self.window]
        self._last_arrival = arrival_s

    def summary(self) -> str | None:
        """``average rate: ...`` and ``min max std dev window`` lines; None before two messages."""
        if not self._intervals:
            return None
        count = len(self._intervals)
        mean = sum(self._intervals) / count
        std_dev = math.sqrt(sum((x - mean) ** 2 for x in self._intervals) / count)
        rate = 1.0 / mean if mean > 0 else float("inf")
        return (
            f"average rate: {rate:.3f}\n"
            f"\tmin: {min(self._intervals):.3f}s max: {max(self._intervals):.3f}s "
            f"std dev: {std_dev:.5f}s window: {count + 1}"
        )


class TopicCommandNode(Node):
    """The node behind all ``femtrack topic`` commands: graph queries and one subscription."""

    def __init__(self):
        # Hidden (leading "_"), like ros2cli's nodes, so that it does not clutter the graph.
        super().__init__(f"_femtrack_topic_{os.getpid()}")

    def spin_for(self, seconds: float) -> None:
        """Process callbacks (and let discovery run) for a while."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            rclpy.spin_once(self, timeout_sec=min(remaining, 0.05))

    def settle(self, minimum_s: float, timeout_s: float = SETTLE_TIMEOUT_S, *,
               interval_s: float = SETTLE_INTERVAL_S, intervals: int = SETTLE_INTERVALS) -> None:
        """Let discovery run at least ``minimum_s``, then until the graph's topics and types have not
        changed for ``intervals`` consecutive intervals of ``interval_s`` (at most ``timeout_s`` in all).

        A loaded machine can take seconds to discover another process: a fixed
        spin time then shows only this command's own topics.
        """
        start = time.monotonic()
        self.spin_for(minimum_s)
        seen, unchanged = self.topic_types(include_hidden=True), 0
        while unchanged < intervals and time.monotonic() - start < timeout_s:
            self.spin_for(interval_s)
            now = self.topic_types(include_hidden=True)
            unchanged = unchanged + 1 if now == seen else 0
            seen = now

    def topic_types(self, include_hidden: bool = False) -> dict[str, list[str]]:
        """Topic name -> type names, as the graph shows them now."""
        return {
            name: types
            for name, types in self.get_topic_names_and_types()
            if include_hidden or not topic_or_service_is_hidden(name)
        }

    def wait_for_publishers(self, topic: str, timeout_s: float):
        """The topic's type and publishers, once it has any; TopicCommandError after the timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            types = self.topic_types(include_hidden=True).get(topic)
            publishers = self.get_publishers_info_by_topic(topic) if types else []
            if publishers:
                return types[0], publishers
            if time.monotonic() > deadline:
                raise TopicCommandError(f"topic {topic!r}: no publisher appeared within {timeout_s:g} s")
            self.spin_for(0.05)

    def subscribe(self, topic: str, timeout_s: float, callback, raw: bool = False) -> str:
        """Subscribe with a QoS every publisher matches; returns the topic type."""
        type_name, publishers = self.wait_for_publishers(topic, timeout_s)
        try:
            msg_type = message_class(type_name)
        except BagError as error:
            raise TopicCommandError(f"topic {topic!r}: {error}") from None
        self.create_subscription(msg_type, topic, callback, subscription_qos_for_publishers(publishers), raw=raw)
        return type_name


def _list(node: TopicCommandNode, args: argparse.Namespace) -> int:
    node.settle(args.spin_time, args.timeout)
    for name, types in sorted(node.topic_types(include_hidden=args.include_hidden_topics).items()):
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def _info(node: TopicCommandNode, args: argparse.Namespace) -> int:
    deadline = time.monotonic() + args.timeout
    node.settle(args.spin_time, args.timeout)
    # A loaded machine may need longer than the settling to discover the topic.
    while not (types := node.topic_types(include_hidden=True).get(args.topic)):
        if time.monotonic() > deadline:
            raise TopicCommandError(f"Unknown topic '{args.topic}'")
        node.spin_for(0.05)
    publishers = node.get_publishers_info_by_topic(args.topic)
    subscriptions = node.get_subscriptions_info_by_topic(args.topic)
    lines = [f"Type: {', '.join(types)}"]
    if args.verbose:
        lines += ["", f"Publisher count: {len(publishers)}", ""]
        lines += [f"{endpoint}\n" for endpoint in publishers]
        lines += [f"Subscription count: {len(subscriptions)}", ""]
        lines += [f"{endpoint}\n" for endpoint in subscriptions]
    else:
        lines += [f"Publisher count: {len(publishers)}", f"Subscription count: {len(subscriptions)}"]
    print("\n".join(lines))
    return 0


def _echo(node: TopicCommandNode, args: argparse.Namespace) -> int:
    limit = 1 if args.once else args.count
    printed = 0

    def print_message(message) -> None:
        nonlocal printed
        if limit is not None and printed >= limit:
            return
        value = message if args.field is None else select_field(message, args.field)
        print(_value_to_yaml(value, args.no_arr) + "---", flush=True)
        printed += 1

    node.subscribe(args.topic, args.timeout, print_message)
    while limit is None or printed < limit:
        rclpy.spin_once(node, timeout_sec=0.1)
    return 0


def _hz(node: TopicCommandNode, args: argparse.Namespace) -> int:
    statistics = RateStatistics(args.window)
    # Raw: the rate does not depend on how fast Python can deserialize.
    node.subscribe(args.topic, args.timeout, lambda _data: statistics.add(time.monotonic()), raw=True)
    start = time.monotonic()
    stop = None if args.duration is None else start + args.duration
    next_report = start + HZ_REPORT_PERIOD_S
    reported_count = 0
    while stop is None or time.monotonic() < stop:
        rclpy.spin_once(node, timeout_sec=0.02)
        if time.monotonic() >= next_report:
            next_report += HZ_REPORT_PERIOD_S
            summary = statistics.summary()
            if statistics.received == reported_count or summary is None:
                print("no new messages", flush=True)
            else:
                print(summary, flush=True)
            reported_count = statistics.received
    if statistics.received < 2:
        raise TopicCommandError(f"topic {args.topic!r}: fewer than 2 messages in {args.duration:g} s")
    print(statistics.summary(), flush=True)
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="femtrack topic", description="Inspect live ROS 2 topics.")
    commands = parser.add_subparsers(dest="command", required=True)

    listing = commands.add_parser("list", help="list the topics in the graph")
    listing.add_argument("-t", "--show-types", action="store_true", help="show each topic's type")
    listing.add_argument("--include-hidden-topics", action="store_true", help="also topics with _-prefixed parts")
    listing.add_argument("--spin-time", type=float, default=DISCOVERY_TIME_S,
                         help="least discovery time, s (then until the topics settle)")
    listing.add_argument("--timeout", type=float, default=SETTLE_TIMEOUT_S,
                         help="most discovery time, s (a graph that keeps changing)")
    listing.set_defaults(run=_list)

    info = commands.add_parser("info", help="type, publishers and subscriptions of a topic")
    info.add_argument("topic")
    info.add_argument("-v", "--verbose", action="store_true", help="list endpoints with node names and QoS")
    info.add_argument("--spin-time", type=float, default=DISCOVERY_TIME_S,
                      help="least discovery time, s (then until the topics settle)")
    info.add_argument(
        "--timeout", type=float, default=INFO_TIMEOUT_S, help="wait this long in all for the topic to appear, s"
    )
    info.set_defaults(run=_info)

    echo = commands.add_parser("echo", help="print the messages of a topic as YAML")
    echo.add_argument("topic")
    echo.add_argument("--once", action="store_true", help="print one message and exit")
    echo.add_argument("-n", "--count", type=int, help="print N messages and exit")
    echo.add_argument("--field", help="print only this field, e.g. pose.position")
    echo.add_argument("--no-arr", action="store_true", help="print arrays as their type and length")
    echo.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="wait for the topic this long, s")
    echo.set_defaults(run=_echo)

    hz = commands.add_parser("hz", help="print the publishing rate of a topic")
    hz.add_argument("topic")
    hz.add_argument("-w", "--window", type=int, default=DEFAULT_HZ_WINDOW, help="intervals averaged over")
    hz.add_argument("-n", "--duration", type=float, metavar="SECONDS", help="measure this long, then exit")
    hz.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="wait for the topic this long, s")
    hz.set_defaults(run=_hz)
    return parser


def main(argv: list[str]) -> int:
    """Run ``femtrack topic``; returns the exit status (1 with a one-line reason on failure)."""
    args = _parser().parse_args(argv)
    rclpy.init()
    node = None
    try:
        node = TopicCommandNode()
        return args.run(node, args)
    except TopicCommandError as error:
        print(f"femtrack topic {args.command}: error: {error}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except RuntimeError as error:
        if not is_shutdown_race(error):
            raise
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
