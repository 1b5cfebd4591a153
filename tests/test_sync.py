"""The approximate-time pairing of the two views and the calibration lookup."""

import numpy as np
import pytest

from femtrack_ros.sync import (
    SEQUENCE_NUMBER_UNSUPPORTED,
    CalibrationBuffer,
    PairSynchroniser,
    PublicationGaps,
)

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
    for (stamp, a, b, _), nominal in zip(pairs, stamps):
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
    feed(synchroniser, [(0, 100 * MS), (0, 97 * MS)])  # back by less than the slop
    assert synchroniser.counters.out_of_order == 1 and synchroniser.pending() == (1, 0)


def replay(start_ms, frames, period_ms=100):
    """Both views of ``frames`` frames from ``start_ms``, view a first."""
    return [(view, (start_ms + i * period_ms) * MS) for i in range(frames) for view in (0, 1)]


def test_a_replay_that_starts_again_is_a_new_sequence_and_loses_nothing():
    synchroniser = PairSynchroniser(slop_ns=10 * MS)
    first, second = replay(1000, 6), replay(1000, 6)
    # The two views' streams interleave differently at the restart: view a's
    # first image of the second replay arrives before view b's last of the first.
    events = first[:-1] + [second[0], first[-1]] + second[1:]
    pairs = feed(synchroniser, events)
    assert [(p.stamp_ns // MS, p.sequence) for p in pairs] == [(1000 + 100 * i, s) for s in (0, 1) for i in range(6)]
    assert all(p.message_a[1] == p.message_b[1] for p in pairs)
    counters = synchroniser.counters
    assert counters.sequences == 1 and counters.out_of_order == 0
    assert counters.dropped_a == counters.dropped_b == 0


def test_a_view_that_restarts_alone_pairs_again_once_the_other_restarts():
    synchroniser = PairSynchroniser(slop_ns=10 * MS)
    pairs = feed(synchroniser, replay(1000, 3) + [(0, 1000 * MS), (0, 1100 * MS), (0, 1000 * MS), (1, 1000 * MS)])
    # View a restarted twice before view b once: b joins a's latest sequence;
    # view a's images of the sequence view b never had are dropped and counted.
    assert [(p.stamp_ns // MS, p.sequence) for p in pairs] == [(1000, 0), (1100, 0), (1200, 0), (1000, 2)]
    assert synchroniser.counters.sequences == 1 and synchroniser.counters.dropped_a == 2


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


def test_publication_gaps_count_the_images_dds_lost():
    gaps = PublicationGaps()
    assert [gaps.add(n) for n in (1, 2, 3, 6, 7, 9)] == [0, 0, 0, 2, 0, 1]
    assert gaps.lost == 3
    # A number at or below the last: a new publisher (restarted), nothing counted; then counting goes on.
    assert [gaps.add(n) for n in (1, 2, 5)] == [0, 0, 2] and gaps.lost == 5
    # The middleware gives no number: nothing is known, nothing counted.
    assert gaps.add(SEQUENCE_NUMBER_UNSUPPORTED) == 0 and gaps.add(6) == 0 and gaps.lost == 5
    # A re-created subscription: what was published meanwhile was not lost by DDS.
    gaps.restart()
    assert gaps.add(40) == 0 and gaps.add(41) == 0 and gaps.lost == 5
