"""``femtrack track`` as a command (issue 14.6): the exit status says whether any frame got a pose, and an
interrupted run leaves nothing that blocks the next."""

import signal
import subprocess
import sys
import time

import pytest

from _ros_env import REPO
from _sequences import copy_bag, write_small_bag, write_small_bag_shape

from femtrack_ros import topics
from femtrack_ros.bag import BagReader


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("track")
    source = write_small_bag(folder / "input", n_frames=2)
    without_landmarks = copy_bag(source, folder / "no_landmarks", skip={topics.resolve(topics.LANDMARKS)})
    return source, without_landmarks


def track(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "femtrack_ros.cli", "track", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=REPO, **kwargs)


def test_no_frame_with_a_pose_is_a_failure_that_says_why(bags, tmp_path):
    # Before: exit 0 although nothing was tracked.
    _, without_landmarks = bags
    result = track(without_landmarks, "-o", tmp_path / "out", "-p", "initialisation:=landmarks")
    assert result.returncode == 1, result.stderr
    assert "no frame got a pose: waiting for landmarks" in result.stderr and "Traceback" not in result.stderr
    states = list(BagReader(tmp_path / "out").messages([topics.resolve(topics.STATE)]))
    assert len(states) == 2  # the output is kept: its states show what happened


def test_a_bag_without_landmarks_is_tracked_from_the_images_with_a_known_shape(bags, tmp_path):
    # initialisation "auto": the femur is found in frame 0's images (a silhouette scene), then tracked.
    _, without_landmarks = bags
    mesh, landmarks = write_small_bag_shape(tmp_path)
    result = track(without_landmarks, "-o", tmp_path / "out", "-p", f"model_path:={mesh}", "-p",
                   f"model_landmarks:={landmarks}")  # the default initialisation, auto
    assert result.returncode == 0, result.stderr
    assert "initialising 1" in result.stdout and "ok 1" in result.stdout, result.stdout
    reader = BagReader(tmp_path / "out")
    first = reader.deserialize(next(iter(reader.messages([topics.resolve(topics.STATE)]))))
    assert "initialised from the images (global search" in first.message, first.message


def test_a_shape_model_fitted_without_landmarks_gives_no_trusted_pose(bags, tmp_path):
    # The SSM's shape fitted from the images alone: its turn about the long axis is not verified, so every frame
    # is LOST (with its pose on the state) and the run fails, saying why.
    _, without_landmarks = bags
    result = track(without_landmarks, "-o", tmp_path / "out")
    assert result.returncode == 1, result.stderr
    assert "no frame got a pose: track lost: not verified about the long axis" in result.stderr, result.stderr
    reader = BagReader(tmp_path / "out")
    first = reader.deserialize(next(iter(reader.messages([topics.resolve(topics.STATE)]))))
    assert "(the femur was found in the images: global search" in first.message, first.message
    assert first.pose.orientation.w != 0.0 or first.pose.orientation.x != 0.0  # the pose the images support


def test_a_tracked_bag_exits_0(bags, tmp_path):
    source, _ = bags
    result = track(source, "-o", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "initialising 1" in result.stdout and "ok 1" in result.stdout


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_run_leaves_nothing_that_blocks_the_next(bags, tmp_path, stop):
    # Before: SIGTERM left a 0-byte NAME_0.mcap.partial, and the rerun refused the existing directory.
    source, _ = bags
    output = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "femtrack_ros.cli", "track", str(source), "-o", str(output)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    deadline = time.monotonic() + 120
    while not output.exists():  # the output is open: tracking (frame 0 takes seconds)
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.02)
    process.send_signal(stop)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted; no output written" in stderr and "Traceback" not in stderr
    assert not output.exists()
    assert track(source, "-o", output).returncode == 0  # the rerun is not blocked


def test_a_signal_during_deserialisation_is_an_interruption(bags, tmp_path, monkeypatch):
    # Before: a SIGTERM that arrived while rclpy deserialised a message became the bag reader's
    # "cannot deserialize" error (exit 1, the output left behind) instead of an interruption.
    from femtrack_ros.bag import reader
    from femtrack_ros.tools import track_command

    def signal_arrives(data, cls):
        track_command._raise_interrupted(signal.SIGTERM, None)

    monkeypatch.setattr(reader, "deserialize_message", signal_arrives)
    source, _ = bags
    output = tmp_path / "out"
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        assert track_command.main([str(source), "-o", str(output)]) == 130
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    assert not output.exists()
