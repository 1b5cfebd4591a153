"""A short soak (about 20 s): image pairs at 30 Hz through the live node; count in = count out, memory flat.

No landmarks are published, so the node pairs, checks and reports every frame
(WAITING_FOR_LANDMARKS, or LOST "skipped" if the worker was busy) without tracking: the pipeline (DDS, pairing, queue,
state publishing) is soaked while the CPU stays moderate. The 10-minute run with
tracking is ``python -m femtrack_ros.benchmarks.soak --minutes 10``.
"""

import pytest
from _ros_env import domain_for

from femtrack_ros.benchmarks.soak import run_soak


def test_short_soak_loses_nothing_and_keeps_memory_flat(monkeypatch):
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain_for("test_soak"))
    result = run_soak(20.0, rate_hz=30.0, landmarks=False)
    assert result.frames_in >= 0.8 * 20 * 30, result.summary()
    assert result.frames_out == result.frames_in, result.summary()  # every pair yields one state
    assert result.frames_answered_once, result.summary()
    # queue_policy latest: a frame that came while the worker was busy is skipped (LOST, answered at once).
    assert result.statuses.get("LOST", 0) == result.skipped, result.summary()
    assert result.lost_reasons == {}, result.lost_reasons  # only skipped frames are LOST, and they are not counted
    assert result.statuses.get("WAITING_FOR_LANDMARKS", 0) + result.skipped == result.frames_in, result.summary()
    assert result.refused == 0, result.summary()
    # The node's own counts: every pair formed, no image lost by DDS.
    assert result.never_paired == 0 and result.dds_lost == (0, 0), result.summary()
    # Loose bound: 600 frames of 2 x 16 KiB must not leave more than 50 MiB behind.
    assert result.rss_start_kib and result.rss_end_kib, result.summary()
    assert result.rss_end_kib - result.rss_start_kib < 50 * 1024, result.summary()


def test_the_shipped_image_publisher_profile_sets_a_50_ms_heartbeat_a_large_segment_and_a_soak_takes_it(monkeypatch):
    import os
    import xml.etree.ElementTree as ElementTree
    from pathlib import Path

    import femtrack_ros

    profile = Path(femtrack_ros.__file__).parent / "fastdds_image_publisher.xml"
    namespace = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    period = ElementTree.parse(profile).getroot().find("dds:data_writer/dds:times/dds:heartbeatPeriod", namespace)
    assert (int(period.find("dds:sec", namespace).text), int(period.find("dds:nanosec", namespace).text)) == (0, 50_000_000)
    # The shared-memory segment holds whole 1024 x 1024 mono16 images (2 MiB; Fast DDS's default is 512 KiB), and
    # the participant uses it with UDPv4, as Fast DDS's builtin transports but for the segment's size.
    root = ElementTree.parse(profile).getroot()
    descriptors = {d.find("dds:transport_id", namespace).text: d
                   for d in root.findall("dds:transport_descriptors/dds:transport_descriptor", namespace)}
    used = [t.text for t in root.findall("dds:participant/dds:rtps/dds:userTransports/dds:transport_id", namespace)]
    assert sorted(descriptors[name].find("dds:type", namespace).text for name in used) == ["SHM", "UDPv4"]
    segment = next(descriptors[name] for name in used if descriptors[name].find("dds:type", namespace).text == "SHM")
    assert int(segment.find("dds:segment_size", namespace).text) >= 4 * 2 * 1024 * 1024
    assert root.find("dds:participant/dds:rtps/dds:useBuiltinTransports", namespace).text == "false"
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain_for("test_soak"))
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    result = run_soak(10.0, rate_hz=30.0, landmarks=False, image_publisher_profile=profile)
    assert result.frames_out == result.frames_in and result.never_paired == 0, result.summary()
    # Set for this process's participants only, and unset after (Fast DDS reads it with the process's first
    # participant: here that of the test above, so this checks the plumbing, not the heartbeat's effect).
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ
    with pytest.raises(ValueError, match="image_publisher_profile: expected an existing XML file"):
        run_soak(1.0, image_publisher_profile=profile.with_name("missing.xml"))


def test_the_transport_probe_times_every_image_from_publish_to_a_subscriber_process(monkeypatch):
    import os

    from femtrack_ros.benchmarks.transport import line, run_probe

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_DOMAIN_ID", domain_for("test_soak"))
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    result = run_probe(size=64, rate_hz=20.0, seconds=1.0)
    # Every image after the warm-up arrives (reliable, loopback), each within a second of its publish().
    assert result["received"] == result["published"] >= 15, result
    assert all(0.0 < latency < 1.0 for latency in result["latencies_s"])
    assert line(result, 64, 20.0).startswith("transport: 64 x 64 mono8 (4 KiB) at 20.0 Hz, received ")
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ  # this process's environment restored
    with pytest.raises(ValueError, match=r"size: expected an integer in \[1, 8192\] px, got 0"):
        run_probe(size=0)
    with pytest.raises(ValueError, match="publisher_profile: expected an existing XML file, got 'missing.xml'"):
        run_probe(publisher_profile="missing.xml")
