"""Pairing of the two views' images by header stamp (message_filters is not available).

:class:`PairSynchroniser` is a two-input approximate-time policy: a message is
paired with the other view's message whose stamp is nearest, if the two
differ by at most ``slop``. Pairs are emitted in stamp order; a message that
can no longer be paired (the other view has moved past it, or the queue is
full) is dropped and counted, so that the caller can report it.

Sequences: a stamp going back by more than ``slop`` (a replay started again,
``bag play --loop``) starts a new sequence on its view; a stamp going back by
less is out of order and dropped. Messages pair only within a sequence, so
the last images of one replay and the first of the next, which may arrive
interleaved on the two views, are neither mixed nor lost; each pair carries
its sequence number, and the first pair of a new one says so.

:class:`CalibrationBuffer` keeps each view's recent calibrations, so that an
image is processed with the calibration valid at its stamp (in the paper's
protocol the views move every frame).

:class:`PublicationGaps` counts the messages of a topic that the middleware
lost before the subscription saw them, from the publisher's sequence numbers.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple


@dataclass
class SyncCounters:
    """What the synchroniser did so far (for diagnostics)."""

    received_a: int = 0
    received_b: int = 0
    paired: int = 0
    dropped_a: int = 0
    dropped_b: int = 0
    out_of_order: int = 0
    sequences: int = 0  # new sequences started (stamps jumping back by more than the slop)


class Pair(NamedTuple):
    """One pair: view a's stamp, the two messages, the sequence it belongs to (0, 1, ... as stamps restart)."""

    stamp_ns: int
    message_a: Any
    message_b: Any
    sequence: int


class PairSynchroniser:
    """Approximate-time pairing of two message streams.

    Parameters
    ----------
    slop_ns : int
        Largest stamp difference of a pair, ns.
    queue_size : int
        Unpaired messages kept per stream; the oldest is dropped beyond it.
    """

    def __init__(self, slop_ns: int, queue_size: int = 10):
        if slop_ns < 0:
            raise ValueError(f"slop_ns: expected >= 0, got {slop_ns}")
        if queue_size < 1:
            raise ValueError(f"queue_size: expected >= 1, got {queue_size}")
        self._slop = int(slop_ns)
        self._size = int(queue_size)
        self._queues = (deque(), deque())
        self._last_stamp = [None, None]
        self._sequence = [0, 0]  # each view's current sequence
        self._last_pair_sequence = 0
        self.counters = SyncCounters()

    def add(self, stream: int, stamp_ns: int, message: Any) -> list[Pair]:
        """Add a message of stream 0 (view a) or 1 (view b).

        Returns
        -------
        pairs : list of Pair
            Pairs completed by this message, oldest first; ``stamp_ns`` is
            view a's stamp.
        """
        if stream not in (0, 1):
            raise ValueError(f"stream: expected 0 (view a) or 1 (view b), got {stream!r}")
        if stream == 0:
            self.counters.received_a += 1
        else:
            self.counters.received_b += 1
        last = self._last_stamp[stream]
        if last is not None and last - stamp_ns > self._slop:
            # The stream started again: join the other view's new sequence if it
            # restarted first, else lead a new one.
            other = self._sequence[1 - stream]
            self._sequence[stream] = other if other > self._sequence[stream] else self._sequence[stream] + 1
        elif last is not None and stamp_ns <= last:
            # A stamp going backwards cannot be paired in order: drop it.
            self.counters.out_of_order += 1
            self._count_drop(stream)
            return []
        self._last_stamp[stream] = stamp_ns
        queue = self._queues[stream]
        queue.append((self._sequence[stream], stamp_ns, message))
        if len(queue) > self._size:
            queue.popleft()
            self._count_drop(stream)
        return self._match()

    def _match(self) -> list:
        pairs = []
        queue_a, queue_b = self._queues
        while queue_a and queue_b:
            sequence_a, stamp_a, message_a = queue_a[0]
            sequence_b, stamp_b, message_b = queue_b[0]
            if sequence_a != sequence_b:
                # The head of the older sequence has no partner left: the other
                # view's queue holds only messages of a later sequence.
                self._count_drop(0 if sequence_a < sequence_b else 1)
                (queue_a if sequence_a < sequence_b else queue_b).popleft()
                continue
            if abs(stamp_a - stamp_b) <= self._slop:
                # The best partner may be a later message of the other stream
                # (of the same sequence): take it if it is nearer, dropping the worse head.
                if len(queue_b) > 1 and queue_b[1][0] == sequence_a and abs(queue_b[1][1] - stamp_a) < abs(
                        stamp_b - stamp_a):
                    queue_b.popleft()
                    self._count_drop(1)
                    continue
                if len(queue_a) > 1 and queue_a[1][0] == sequence_b and abs(queue_a[1][1] - stamp_b) < abs(
                        stamp_a - stamp_b):
                    queue_a.popleft()
                    self._count_drop(0)
                    continue
                queue_a.popleft()
                queue_b.popleft()
                self.counters.paired += 1
                if sequence_a != self._last_pair_sequence:
                    self.counters.sequences += 1
                    self._last_pair_sequence = sequence_a
                pairs.append(Pair(stamp_a, message_a, message_b, sequence_a))
            elif stamp_a < stamp_b:
                queue_a.popleft()  # no b message can come closer to it any more
                self._count_drop(0)
            else:
                queue_b.popleft()
                self._count_drop(1)
        return pairs

    def _count_drop(self, stream: int) -> None:
        if stream == 0:
            self.counters.dropped_a += 1
        else:
            self.counters.dropped_b += 1

    def pending(self) -> tuple[int, int]:
        """Unpaired messages waiting in each stream."""
        return len(self._queues[0]), len(self._queues[1])

    def clear(self) -> None:
        """Forget waiting messages (e.g. on deactivate); counters are kept."""
        for queue in self._queues:
            queue.clear()
        self._last_stamp = [None, None]
        self._sequence = [max(self._sequence)] * 2


class CalibrationBuffer:
    """Recent calibrations of one view, looked up by stamp.

    Parameters
    ----------
    size : int
        Calibrations kept (by stamp).
    """

    def __init__(self, size: int = 64):
        if size < 1:
            raise ValueError(f"size: expected >= 1, got {size}")
        self._entries: deque = deque(maxlen=size)

    def add(self, stamp_ns: int, calibration: Any) -> None:
        self._entries.append((stamp_ns, calibration))

    def lookup(self, stamp_ns: int):
        """The calibration with the latest stamp <= ``stamp_ns``; else the earliest one; ``None`` if empty.

        A static rig publishes its calibration once (any stamp); a moving one
        publishes one per frame with the image's stamp.
        """
        if not self._entries:
            return None
        best = None
        for stamp, calibration in self._entries:
            if stamp <= stamp_ns and (best is None or stamp >= best[0]):
                best = (stamp, calibration)
        return (best or min(self._entries, key=lambda entry: entry[0]))[1]

    def clear(self) -> None:
        self._entries.clear()


#: rmw's sequence number when the middleware does not provide one (``RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED``).
SEQUENCE_NUMBER_UNSUPPORTED = 2 ** 64 - 1


class PublicationGaps:
    """Messages of one topic lost before they were taken, counted from publication sequence numbers.

    A DDS writer numbers its messages 1, 2, 3, ... (``publication_sequence_number``
    in rclpy's message info, Fast DDS and Cyclone DDS provide it); a jump from
    ``n`` to ``n + k`` means ``k - 1`` messages were published and never reached
    the callback (lost on the way, or overwritten in a full KEEP_LAST history).
    rclpy does not say which writer sent a message, so a number at or below the
    last one is taken as a new publisher (restarted): counting starts again
    there. One publisher per topic is assumed (several interleave their numbers).
    """

    def __init__(self):
        self._last: int | None = None
        #: Messages lost so far.
        self.lost = 0

    def add(self, sequence_number: int) -> int:
        """Note a message's publication sequence number; returns how many were lost just before it."""
        if sequence_number == SEQUENCE_NUMBER_UNSUPPORTED:
            return 0
        last, self._last = self._last, sequence_number
        if last is None or sequence_number <= last:
            return 0
        gap = sequence_number - last - 1
        self.lost += gap
        return gap

    def restart(self) -> None:
        """Forget the last number (the subscription was re-created: what was published meanwhile is not lost)."""
        self._last = None
