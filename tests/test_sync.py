"""The approximate-time pairing of the two views and the calibration lookup."""

import numpy as np
import pytest

from femtrack_ros.sync import CalibrationBuffer, PairSynchroniser

MS = 1_000_000


def feed(synchroniser, events):
    pairs = []
    for stream, stamp in events:
        pairs += synchroniser.add(stream, stamp, (stream, stamp))
    return pairs


def test_jittered_stamps_pair_in_order():
    rng = np.random.default_rng(0)
    stamps = np.arange(20) * 33 * MS
    events = []
    for stamp in stamps:
        events.append((0, int(stamp + rng.integers(-3, 4) * MS)))
        events.append((1, int(stamp + rng.integers(-3, 4) * MS)))
    # Arrival order of the two views varies too.
    for index in range(0, len(events) - 1, 4):
        events[index], events[index + 1] = events[index + 1], events[index]
    synchroniser = PairSynchroniser(slop_ns=8 * MS, queue_size=5)
    pairs = feed(synchroniser, events)
    assert len(pairs) == 20
    for (stamp, a, b), nominal in zip(pairs, stamps):
        assert a[0] == 0 and b[0] == 1
        assert abs(a[1] - nominal) <= 3 * MS and abs(b[1] - nominal) <= 3 * MS
    assert synchroniser.counters.paired == 20
    assert synchroniser.counters.dropped_a == synchroniser.counters.dropped_b == 0


def test_missing_view_frames_are_dropped_and_counted():
    synchroniser = PairSynchroniser(slop_ns=5 * MS, queue_size=10)
    events = [(0, 0), (1, 0), (0, 100 * MS), (0, 200 * MS), (1, 200 * MS), (0, 300 * MS), (1, 300 * MS)]
    pairs = feed(synchroniser, events)
    assert [p[0] for p in pairs] == [0, 200 * MS, 300 * MS]
    assert synchroniser.counters.dropped_a == 1  # view a at 100 ms had no partner
    assert synchroniser.counters.dropped_b == 0


def test_one_view_stops_and_the_queue_stays_bounded():
    synchroniser = PairSynchroniser(slop_ns=5 * MS, queue_size=3)
    pairs = feed(synchroniser, [(0, i * 33 * MS) for i in range(10)])
    assert pairs == []
    assert synchroniser.pending() == (3, 0)
    assert synchroniser.counters.dropped_a == 7


def test_nearest_partner_wins():
    synchroniser = PairSynchroniser(slop_ns=20 * MS, queue_size=5)
    pairs = feed(synchroniser, [(1, 0), (1, 15 * MS), (0, 14 * MS), (1, 40 * MS)])
    assert len(pairs) == 1 and pairs[0][2] == (1, 15 * MS)
    assert synchroniser.counters.dropped_b == 1


def test_out_of_order_stamp_is_dropped():
    synchroniser = PairSynchroniser(slop_ns=5 * MS)
    feed(synchroniser, [(0, 100 * MS), (0, 50 * MS)])
    assert synchroniser.counters.out_of_order == 1 and synchroniser.pending() == (1, 0)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="slop_ns: expected >= 0"):
        PairSynchroniser(-1)
    with pytest.raises(ValueError, match="queue_size: expected >= 1"):
        PairSynchroniser(0, 0)
    with pytest.raises(ValueError, match="stream: expected 0"):
        PairSynchroniser(0).add(2, 0, None)


def test_calibration_lookup_by_stamp():
    buffer = CalibrationBuffer(size=4)
    assert buffer.lookup(0) is None
    for stamp in (100, 200, 300):
        buffer.add(stamp, f"calibration {stamp}")
    assert buffer.lookup(250) == "calibration 200"
    assert buffer.lookup(300) == "calibration 300"
    # Before any calibration's stamp (a static rig latched later): the earliest.
    assert buffer.lookup(50) == "calibration 100"
