"""Soak benchmark: image pairs at a fixed rate through the live node for a long time.

``python -m femtrack_ros.benchmarks.soak --minutes 10`` starts the node in a process of its
own (default parameters, overlays off), publishes a simulated biplane
sequence (the default SSM's silhouettes, ``--frames`` frames ``--step`` deg
of flexion apart, 8 by default, ``--image-size`` px, 128 by default) forwards
and backwards (so that the motion stays continuous for the tracker) at
``--rate`` Hz with increasing stamps, the rig's calibrations once and (unless
``--no-landmarks``) the landmark clicks once, and listens to
``/femtrack/state`` and ``/diagnostics``. It prints, every ``--report-every``
seconds and at the end: frames in (pairs published) and out (states
received), frames the node skipped (``queue_policy: latest``, tracker busy) or
refused (``all``, queue full), drops (pairs that never got a state), images DDS
lost before the node saw them and pairs that never formed (the node's
diagnostics), latency p50/p95/p99 (node-reported: image received to state
built; and end to end: pair published to state received; over the last
interval in the progress lines, over the whole run in the final line) and the
node's resident memory (``VmRSS`` of its process) at the start, now and at
most (sampled every second). ``make benchmark-live``
(:mod:`femtrack_ros.benchmarks.live`) is this run at 1024^2 with its targets.
``--image-publisher-profile femtrack_ros/fastdds_image_publisher.xml`` gives
the publisher (this process, not the node) the shipped Fast DDS profile.

DDS stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``); the
domain is ``ROS_DOMAIN_ID`` if set, else one picked from the process id.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NOT_PROCESSED = "frame not processed"
SKIPPED = "skipped: tracker busy"  # femtrack_ros.node.SKIPPED (not imported: the node imports rclpy at load)
#: Statuses of a frame the tracker gave a pose.
TRACKED = ("OK", "INITIALISING")


@contextlib.contextmanager
def publisher_environment(profile, *, argument: str = "image_publisher_profile"):
    """This process and a child process on loopback in one DDS domain, ``profile`` for this process only.

    Yields the child's environment: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
    and this process's ``ROS_DOMAIN_ID`` (one of its own if unset), both set
    here too. ``profile``, a Fast DDS XML file, becomes this process's
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` and not the child's (Fast DDS reads it
    when rclpy creates the process's first participant); ``None`` leaves that
    variable as it is for both. This process's variables are restored on exit.

    Raises
    ------
    ValueError
        If ``profile`` is not an existing file (the message names ``argument``).
    """
    if profile is not None and not Path(profile).is_file():
        raise ValueError(f"{argument}: expected an existing XML file, got {str(profile)!r}")
    names = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE")
    before = {name: os.environ.get(name) for name in names}
    child = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    child.setdefault("ROS_DOMAIN_ID", str(1 + (os.getpid() + 37) % 99))
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=child["ROS_DOMAIN_ID"])
    if profile is not None:
        child.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(Path(profile).resolve())
    try:
        yield child
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def rss_kib(pid: int) -> int | None:
    """Resident memory of a process (``VmRSS`` in /proc/PID/status), KiB; None if it is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system, all threads) a process used so far, s (``/proc/PID/stat``); None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def percentiles(values) -> tuple[float, float, float]:
    """p50, p95, p99 (NaN for no values)."""
    if not len(values):
        return (float("nan"),) * 3
    return tuple(float(v) for v in np.percentile(np.asarray(values, dtype=float), [50, 95, 99]))


@dataclass
class SoakResult:
    frames_in: int = 0
    frames_out: int = 0
    refused: int = 0
    skipped: int = 0
    statuses: dict = field(default_factory=dict)
    #: LOST states of frames the tracker worked on, by message with its numbers as ``#`` (why they were lost).
    lost_reasons: dict = field(default_factory=dict)
    node_latencies: list = field(default_factory=list)
    end_to_end_latencies: list = field(default_factory=list)
    #: End-to-end latencies of the frames the tracker worked on (neither skipped nor refused), s.
    processed_latencies: list = field(default_factory=list)
    rss_start_kib: int | None = None
    rss_end_kib: int | None = None
    rss_max_kib: int | None = None
    #: CPU seconds (all threads) over the publishing and draining: the node's, and this process's (publisher, listener).
    node_cpu_s: float | None = None
    publisher_cpu_s: float | None = None
    frame_indices_in_order: bool = True
    #: No frame_index answered twice (with ``queue_policy: latest`` states of skipped frames overtake).
    frames_answered_once: bool = True
    #: The node's last diagnostics: images DDS lost (view a, view b), pairs formed, images never paired.
    dds_lost: tuple = (0, 0)
    node_paired: int | None = None
    not_paired: tuple = (0, 0)
    duration_s: float = 0.0

    @property
    def tracked(self) -> int:
        """States with a pose (OK or INITIALISING)."""
        return sum(self.statuses.get(name, 0) for name in TRACKED)

    @property
    def never_paired(self) -> int | None:
        """Pairs published that the node never formed (an image of it lost or unmatched); None if unknown."""
        return None if self.node_paired is None else self.frames_in - self.node_paired

    @property
    def dropped(self) -> int:
        """Pairs published that never got a state (after the drain)."""
        return self.frames_in - self.frames_out

    def summary(self, since: tuple[int, int] = (0, 0)) -> str:
        """Counts so far; latency percentiles of the states after ``since`` (indices into the two lists)."""
        node = percentiles(self.node_latencies[since[0]:])
        total = percentiles(self.end_to_end_latencies[since[1]:])
        statuses = ", ".join(f"{name} {count}" for name, count in sorted(self.statuses.items()))
        return (f"{self.duration_s:.0f} s: frames in {self.frames_in}, out {self.frames_out}, "
                f"skipped (tracker busy) {self.skipped}, refused (queue full) {self.refused}, dropped {self.dropped}; "
                f"DDS lost images {self.dds_lost[0]}, {self.dds_lost[1]}, never paired {self.never_paired}; "
                f"statuses: {statuses or '-'}; "
                f"latency node p50/p95/p99 {node[0] * 1e3:.1f}/{node[1] * 1e3:.1f}/{node[2] * 1e3:.1f} ms, "
                f"end to end {total[0] * 1e3:.1f}/{total[1] * 1e3:.1f}/{total[2] * 1e3:.1f} ms; "
                f"node RSS start {_mib(self.rss_start_kib)}, now {_mib(self.rss_end_kib)}, "
                f"max {_mib(self.rss_max_kib)}; CPU s node {_seconds(self.node_cpu_s)}, publisher "
                f"{_seconds(self.publisher_cpu_s)}")

    def sample_rss(self, pid: int) -> None:
        """Note the node's resident memory now (and the maximum so far)."""
        self.rss_end_kib = rss_kib(pid)
        if self.rss_end_kib is not None:
            self.rss_max_kib = max(self.rss_max_kib or 0, self.rss_end_kib)


def _ping_pong(step: int, count: int) -> int:
    """Frame of ``step`` when playing ``count`` frames forwards, backwards, forwards...: 0, 1, .., n-1, n-2, .., 1, 0, 1."""
    if count == 1:
        return 0
    phase = step % (2 * count - 2)
    return phase if phase < count else 2 * count - 2 - phase


def _seconds(value) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _mib(kib) -> str:
    return "n/a" if kib is None else f"{kib / 1024:.1f} MiB"


def run_soak(duration_s: float, *, rate_hz: float = 30.0, landmarks: bool = True, n_frames: int = 4,
             flexion_step_deg: float = 8.0, image_size=(128, 128), drain_s: float = 900.0, stall_s: float = 15.0,
             report_every_s: float | None = None, node_parameters=(), startup_timeout_s: float = 60.0,
             image_publisher_profile=None, out=None) -> SoakResult:
    """Run the soak (see the module docstring); returns the counts, latencies and memory.

    ``image_publisher_profile``: a Fast DDS XML profile file (e.g.
    ``femtrack_ros/fastdds_image_publisher.xml``) for this process, the
    images' publisher, and not for the node (``None``: Fast DDS's defaults, or
    whatever ``FASTRTPS_DEFAULT_PROFILES_FILE`` already says for both). Fast
    DDS reads it when the process creates its first participant: give it to
    the first soak of a process.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    from femtrack.msg import Landmarks, TrackerState, XRayCalibration
    from femtrack_core.validation.simulate import simulate_sequence
    from femtrack_core.ssm import default_model
    from femtrack_ros import topics
    from femtrack_ros.conversions import array_to_image, arrays_to_landmarks, ns_to_stamp, stamp_to_ns, \
        view_to_calibration
    from femtrack_ros.tools.sequence_bag import START_NS

    with publisher_environment(image_publisher_profile) as environment:
        model = default_model()
        sequence = simulate_sequence(model, n_frames=n_frames, flexion_step_deg=flexion_step_deg, image_size=image_size,
                                     pixel_spacing_mm=2.4 * 128 / image_size[0], seed=3)
        # The messages are made once; only their stamps change (the publisher's own cost stays small).
        messages = [tuple(array_to_image((image * 255).astype(np.uint8), "mono8", Header(frame_id=name))
                          for image, name in zip(frame.images, ("view_a", "view_b"))) for frame in sequence.frames]
        period_ns = int(round(1e9 / rate_hz))

        arguments = [sys.executable, "-m", "femtrack_ros.node", "--ros-args", "-p", "publish_overlays:=false"]
        if not landmarks:
            # Without clicks the node waits for them (initialisation "auto" would search every frame).
            arguments += ["-p", "initialisation:=landmarks"]
        for parameter in node_parameters:
            arguments += ["-p", parameter]
        node_process = subprocess.Popen(arguments, env=environment, stdout=subprocess.DEVNULL)
        context = rclpy.Context()
        rclpy.init(context=context)
        result = SoakResult()
        published_at: dict[int, float] = {}
        last_index = [-1]
        answered: set[int] = set()

        names = {getattr(TrackerState, n): n[len("STATUS_"):] for n in dir(TrackerState) if n.startswith("STATUS_")}

        def on_state(state):
            result.frames_out += 1
            name = names.get(state.status, str(state.status))
            result.statuses[name] = result.statuses.get(name, 0) + 1
            not_tracked = state.message.startswith((NOT_PROCESSED, SKIPPED))
            result.refused += state.message.startswith(NOT_PROCESSED)
            result.skipped += state.message.startswith(SKIPPED)
            if name == "LOST" and not not_tracked:
                reason = re.sub(r"\d+(\.\d+)?", "#", state.message)[:160]
                result.lost_reasons[reason] = result.lost_reasons.get(reason, 0) + 1
            if state.frame_index <= last_index[0]:
                result.frame_indices_in_order = False
            last_index[0] = state.frame_index
            if state.frame_index in answered:
                result.frames_answered_once = False
            answered.add(state.frame_index)
            result.node_latencies.append(state.latency)
            sent = published_at.pop(stamp_to_ns(state.header.stamp), None)
            if sent is not None:
                result.end_to_end_latencies.append(time.monotonic() - sent)
                if not not_tracked:
                    result.processed_latencies.append(result.end_to_end_latencies[-1])

        diagnosed = [0.0]  # when the last diagnostics arrived (monotonic)

        def on_diagnostics(array):
            for status in array.status:
                if status.name.endswith(": tracker"):
                    values = {value.key: value.value for value in status.values}
                    result.dds_lost = tuple(int(v) for v in values["images lost by DDS (view a, view b)"].split(","))
                    result.not_paired = tuple(int(v) for v in values["images not paired (view a, view b)"].split(","))
                    result.node_paired = int(values["frames paired"])
                    diagnosed[0] = time.monotonic()

        # In the node's namespace: the relative topic names resolve as the node's do.
        node = rclpy.create_node("femtrack_soak", namespace=topics.DEFAULT_NAMESPACE, context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            node.create_subscription(TrackerState, topics.STATE, on_state, topics.OUTPUT_QOS)
            node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diagnostics, 10)
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            calibrations = [node.create_publisher(XRayCalibration, name, latched)
                            for name in (topics.CALIBRATION_A, topics.CALIBRATION_B)]
            images = [node.create_publisher(Image, name, topics.RELIABLE_IMAGE_QOS)
                      for name in (topics.IMAGE_A, topics.IMAGE_B)]
            landmark_publisher = node.create_publisher(Landmarks, topics.LANDMARKS, topics.RELIABLE_INPUT_QOS)

            def spin_for(seconds):
                deadline = time.monotonic() + seconds
                while True:
                    executor.spin_once(timeout_sec=max(0.0, min(0.01, deadline - time.monotonic())))
                    if time.monotonic() >= deadline:
                        return

            deadline = time.monotonic() + startup_timeout_s
            while not all(p.get_subscription_count() for p in (*images, *calibrations, landmark_publisher)) \
                    or node.count_publishers(topics.STATE) == 0:
                if time.monotonic() > deadline or node_process.poll() is not None:
                    raise RuntimeError("the node did not come up")
                spin_for(0.1)
            spin_for(1.0)  # let the node finish activating
            world = Header(stamp=ns_to_stamp(START_NS - period_ns), frame_id="world")
            for publisher, view in zip(calibrations, sequence.frames[0].views):
                publisher.publish(view_to_calibration(view, world))
            if landmarks:
                landmark_publisher.publish(arrays_to_landmarks(model.landmark_names, sequence.landmarks_a,
                                                               sequence.landmarks_b, world))
            spin_for(0.5)
            result.rss_start_kib = rss_kib(node_process.pid)
            result.sample_rss(node_process.pid)
            node_cpu, own_cpu = cpu_seconds(node_process.pid), time.process_time()
            start = time.monotonic()
            next_sample = start + 1.0
            next_report = start + report_every_s if report_every_s else None
            since = (0, 0)  # progress lines: latency percentiles over the last interval only
            frame = 0
            while time.monotonic() - start < duration_s:
                stamp = START_NS + frame * period_ns
                header_stamp = ns_to_stamp(stamp)
                for publisher, message in zip(images, messages[_ping_pong(frame, len(messages))]):
                    message.header.stamp = header_stamp
                    publisher.publish(message)
                published_at[stamp] = time.monotonic()
                result.frames_in += 1
                frame += 1
                target = start + frame / rate_hz
                spin_for(max(0.0, target - time.monotonic()))
                if time.monotonic() >= next_sample:
                    result.sample_rss(node_process.pid)
                    next_sample += 1.0
                if next_report is not None and time.monotonic() >= next_report:
                    result.duration_s = time.monotonic() - start
                    print(result.summary(since), file=out or sys.stdout, flush=True)
                    since = (len(result.node_latencies), len(result.end_to_end_latencies))
                    next_report += report_every_s
            result.duration_s = time.monotonic() - start
            # Drain: wait while states still come (an overloaded node works through its queue), at most drain_s.
            deadline = time.monotonic() + drain_s
            last_count, last_change = result.frames_out, time.monotonic()
            while result.frames_out < result.frames_in and time.monotonic() < deadline:
                spin_for(0.1)
                if result.frames_out != last_count:
                    last_count, last_change = result.frames_out, time.monotonic()
                elif time.monotonic() - last_change > stall_s:
                    break
            spin_for(0.5)  # nothing more should arrive: count in = count out
            drained = time.monotonic()
            while diagnosed[0] < drained and time.monotonic() < drained + 3.0:  # the node's counts after the drain
                spin_for(0.1)
            result.sample_rss(node_process.pid)
            result.node_cpu_s = cpu_seconds(node_process.pid) - node_cpu
            result.publisher_cpu_s = time.process_time() - own_cpu
        finally:
            executor.shutdown()
            node.destroy_node()
            rclpy.shutdown(context=context)
            node_process.terminate()
            try:
                node_process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                node_process.kill()
                node_process.wait()
        return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m femtrack_ros.benchmarks.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="how long to publish (default 10)")
    parser.add_argument("--rate", type=float, default=30.0, help="image pairs per second (default 30)")
    parser.add_argument("--no-landmarks", action="store_true",
                        help="publish no landmarks: the node pairs and reports WAITING_FOR_LANDMARKS (no tracking)")
    parser.add_argument("--frames", type=int, default=4, help="frames of the simulated sequence (default 4)")
    parser.add_argument("--step", type=float, default=8.0, metavar="DEG", help="flexion between frames (default 8)")
    parser.add_argument("--image-size", type=int, default=128, metavar="PX", help="detector side (default 128)")
    parser.add_argument("--report-every", type=float, default=60.0, metavar="S", help="progress line period, s")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="extra node parameter (repeatable)")
    parser.add_argument("--image-publisher-profile", type=Path, default=None, metavar="XML",
                        help="Fast DDS profile of the images' publisher only (e.g. femtrack_ros/"
                             "fastdds_image_publisher.xml; default: Fast DDS's defaults)")
    arguments = parser.parse_args(argv)
    if arguments.minutes <= 0 or arguments.rate <= 0 or arguments.frames < 1 or arguments.image_size < 16:
        print("soak: --minutes and --rate must be > 0, --frames >= 1, --image-size >= 16", file=sys.stderr)
        return 2
    try:
        result = run_soak(arguments.minutes * 60.0, rate_hz=arguments.rate, landmarks=not arguments.no_landmarks,
                          n_frames=arguments.frames, flexion_step_deg=arguments.step,
                          image_size=(arguments.image_size,) * 2,
                          report_every_s=arguments.report_every, node_parameters=arguments.param,
                          image_publisher_profile=arguments.image_publisher_profile)
    except (RuntimeError, ValueError) as error:
        print(f"soak: {error}", file=sys.stderr)
        return 1
    print("final: " + result.summary())
    return 0 if result.dropped == 0 and result.frames_answered_once else 1


if __name__ == "__main__":
    sys.exit(main())
