"""Image transport probe: how long an image takes from ``publish()`` to a bare subscriber on this machine.

``python -m femtrack_ros.benchmarks.transport [--size PX] [--rate HZ] [--seconds S]
[--publisher-profile XML | --no-publisher-profile]`` starts a subscriber in a
process of its own (a callback that only reads the stamp: no tracking, no
pairing) and publishes ``--size`` x ``--size`` mono8 images to it at ``--rate``
Hz over DDS on loopback, with the node's image QoS (reliable, depth 50). Each
image carries its publication time (``CLOCK_MONOTONIC``, which both processes
share) in its header stamp. It prints one line::

    transport: 1024 x 1024 mono8 (1024 KiB) at 30.0 Hz, received R of N, latency p50/p95/p99 X/Y/Z ms, subscriber CPU C ms per image

By default the publisher takes the shipped image publisher's profile
(:data:`~femtrack_ros.topics.IMAGE_PUBLISHER_FASTDDS_PROFILE`; the subscriber
keeps Fast DDS's defaults). It measured what README "Live" reports: with Fast
DDS's own defaults (``--no-publisher-profile``) a 1 MiB image took ~13 ms
(its 512 KiB shared-memory segment does not hold it), with the profile ~1-3 ms.
The first second's images are not counted (discovery, first allocations).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from femtrack_ros.benchmarks.soak import percentiles, publisher_environment

#: Images published before the latencies count (discovery, the first allocations).
WARM_UP_S = 1.0
TOPIC = "/femtrack_transport_probe/image"


#: The subscriber stops this long after the last image (it ran out of them), or at its time limit.
IDLE_S = 2.0


def subscribe(seconds: float) -> None:
    """The subscriber process: receive until :data:`IDLE_S` without an image after the first (at most
    ``seconds``), then print ``count stamp,latency ... cpu_s`` (one line; ns, ns ... s)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from femtrack_ros import topics
    from femtrack_ros.conversions import stamp_to_ns

    rclpy.init()
    node = rclpy.create_node("femtrack_transport_probe_subscriber")
    latencies = []
    node.create_subscription(Image, TOPIC, lambda message: latencies.append(
        (stamp_to_ns(message.header.stamp), time.monotonic_ns() - stamp_to_ns(message.header.stamp))),
        topics.RELIABLE_IMAGE_QOS)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    started_cpu, deadline = time.process_time(), time.monotonic() + seconds
    last = [None]
    while time.monotonic() < deadline:
        before = len(latencies)
        executor.spin_once(timeout_sec=0.05)
        if len(latencies) > before:
            last[0] = time.monotonic()
        elif last[0] is not None and time.monotonic() - last[0] > IDLE_S:
            break
    print(len(latencies), " ".join(f"{stamp},{latency}" for stamp, latency in latencies),
          time.process_time() - started_cpu, flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def run_probe(size: int = 1024, rate_hz: float = 30.0, seconds: float = 10.0, publisher_profile=None,
              startup_timeout_s: float = 30.0) -> dict:
    """Publish for ``seconds`` into a subscriber process; returns the counts and latencies (s).

    ``publisher_profile``: a Fast DDS XML profile for this process's participant and not the subscriber's
    (``None``: Fast DDS's defaults, or whatever ``FASTRTPS_DEFAULT_PROFILES_FILE`` already says for both);
    Fast DDS reads it with the process's first participant: give it to the first probe of a process. Both
    processes talk on loopback only (:func:`~femtrack_ros.benchmarks.soak.publisher_environment`).

    Returns
    -------
    dict
        ``published`` and ``received`` (after the warm-up), ``latencies_s`` (list, after the warm-up),
        ``subscriber_cpu_s`` and ``received_all`` (the whole run, warm-up included).

    Raises
    ------
    ValueError
        On a size, rate or duration out of range, or a missing profile file.
    RuntimeError
        If the subscriber does not come up or does not report.
    """
    if not (isinstance(size, int) and 1 <= size <= 8192):
        raise ValueError(f"size: expected an integer in [1, 8192] px, got {size!r}")
    if not rate_hz > 0 or not seconds > 0:
        raise ValueError(f"rate_hz, seconds: expected positive numbers, got {rate_hz!r}, {seconds!r}")
    with publisher_environment(publisher_profile, argument="publisher_profile") as environment:
        return _publish(environment, size, rate_hz, seconds, startup_timeout_s)


def _publish(environment, size, rate_hz, seconds, startup_timeout_s) -> dict:
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    from femtrack_ros import topics
    from femtrack_ros.conversions import array_to_image, ns_to_stamp

    limit_s = startup_timeout_s + WARM_UP_S + seconds + 2 * IDLE_S
    subscriber = subprocess.Popen([sys.executable, "-m", "femtrack_ros.benchmarks.transport", "--subscriber",
                                   f"{limit_s:.3f}"], env=environment, stdout=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("femtrack_transport_probe_publisher", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        publisher = node.create_publisher(Image, TOPIC, topics.RELIABLE_IMAGE_QOS)
        image = np.random.default_rng(0).integers(0, 256, (size, size), dtype=np.uint8)
        message = array_to_image(image, "mono8", Header(frame_id="probe"))
        deadline = time.monotonic() + startup_timeout_s
        while publisher.get_subscription_count() == 0:
            if time.monotonic() > deadline or subscriber.poll() is not None:
                raise RuntimeError("transport probe: the subscriber did not come up")
            executor.spin_once(timeout_sec=0.1)
        started, published, counted = time.monotonic_ns(), 0, 0
        counted_from = started + int(WARM_UP_S * 1e9)
        while time.monotonic_ns() < counted_from + int(seconds * 1e9):
            now = time.monotonic_ns()
            message.header.stamp = ns_to_stamp(now)  # CLOCK_MONOTONIC, which the subscriber's process shares
            publisher.publish(message)
            published += 1
            counted += now >= counted_from
            executor.spin_once(timeout_sec=max(0.0, (started - time.monotonic_ns()) * 1e-9 + published / rate_hz))
        node.destroy_node()
        output, _ = subscriber.communicate(timeout=limit_s)
    finally:
        rclpy.try_shutdown(context=context)
        if subscriber.poll() is None:  # the publisher failed: nothing to wait for
            subscriber.kill()
            subscriber.wait()
    fields = output.split()
    if subscriber.returncode != 0 or not fields:
        raise RuntimeError(f"transport probe: the subscriber failed (exit {subscriber.returncode})")
    count = int(fields[0])
    pairs = [tuple(int(value) for value in pair.split(",")) for pair in fields[1:1 + count]]
    latencies = [latency * 1e-9 for stamp, latency in pairs if stamp >= counted_from]
    return {"published": counted, "received": len(latencies), "latencies_s": latencies,
            "subscriber_cpu_s": float(fields[1 + count]), "received_all": count}


def line(result: dict, size: int, rate_hz: float) -> str:
    """The one-line summary (see the module docstring)."""
    p50, p95, p99 = (1e3 * value for value in percentiles(result["latencies_s"]))
    cpu_ms = 1e3 * result["subscriber_cpu_s"] / max(result["received_all"], 1)
    return (f"transport: {size} x {size} mono8 ({size * size // 1024} KiB) at {rate_hz:.1f} Hz, received "
            f"{result['received']} of {result['published']}, latency p50/p95/p99 {p50:.1f}/{p95:.1f}/{p99:.1f} ms, "
            f"subscriber CPU {cpu_ms:.2f} ms per image")


def main(argv=None) -> int:
    from femtrack_ros.topics import IMAGE_PUBLISHER_FASTDDS_PROFILE

    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.transport",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024, metavar="PX", help="image side (default 1024)")
    parser.add_argument("--rate", type=float, default=30.0, help="images per second (default 30)")
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to publish (default 10)")
    profile = parser.add_mutually_exclusive_group()
    profile.add_argument("--publisher-profile", type=Path, default=IMAGE_PUBLISHER_FASTDDS_PROFILE, metavar="XML",
                         help="Fast DDS profile of the publisher (default: the shipped image publisher's)")
    profile.add_argument("--no-publisher-profile", action="store_true", help="the publisher with Fast DDS's defaults (or $FASTRTPS_DEFAULT_PROFILES_FILE's)")
    parser.add_argument("--subscriber", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    arguments = parser.parse_args(argv)
    if arguments.subscriber is not None:
        subscribe(arguments.subscriber)
        return 0
    result = run_probe(arguments.size, arguments.rate, arguments.seconds,
                       None if arguments.no_publisher_profile else arguments.publisher_profile)
    print(line(result, arguments.size, arguments.rate))
    return 0


if __name__ == "__main__":
    sys.exit(main())
