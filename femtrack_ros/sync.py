"""Pairing of the two views' images by header stamp (message_filters is not available).

:class:`PairSynchroniser` is a two-input approximate-time policy: a message is
paired with the other view's message whose stamp is nearest, if the two
differ by at most ``slop``. Pairs are emitted in stamp order; a message that
can no longer be paired (the other view has moved past it, or the queue is
full) is dropped and counted, so that the caller can report it.

:class:`CalibrationBuffer` keeps each view's recent calibrations, so that an
image is processed with the calibration valid at its stamp (in the paper's
protocol the views move every frame).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any


@dataclass
class SyncCounters:
    """What the synchroniser did so far (for diagnostics)."""

    received_a: int = 0
    received_b: int = 0
    paired: int = 0
    dropped_a: int = 0
    dropped_b: int = 0
    out_of_order: int = 0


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
        self.counters = SyncCounters()

    def add(self, stream: int, stamp_ns: int, message: Any) -> list[tuple[int, Any, Any]]:
        """Add a message of stream 0 (view a) or 1 (view b).

        Returns
        -------
        pairs : list of (stamp_ns, message_a, message_b)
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
        if last is not None and stamp_ns <= last:
            # A stamp going backwards cannot be paired in order: drop it.
            self.counters.out_of_order += 1
            self._count_drop(stream)
            return []
        self._last_stamp[stream] = stamp_ns
        queue = self._queues[stream]
        queue.append((stamp_ns, message))
        if len(queue) > self._size:
            queue.popleft()
            self._count_drop(stream)
        return self._match()

    def _match(self) -> list:
        pairs = []
        queue_a, queue_b = self._queues
        while queue_a and queue_b:
            stamp_a, message_a = queue_a[0]
            stamp_b, message_b = queue_b[0]
            if abs(stamp_a - stamp_b) <= self._slop:
                # The best partner may be a later message of the other stream:
                # take it if it is nearer, dropping the worse head.
                if len(queue_b) > 1 and abs(queue_b[1][0] - stamp_a) < abs(stamp_b - stamp_a):
                    queue_b.popleft()
                    self._count_drop(1)
                    continue
                if len(queue_a) > 1 and abs(queue_a[1][0] - stamp_b) < abs(stamp_a - stamp_b):
                    queue_a.popleft()
                    self._count_drop(0)
                    continue
                queue_a.popleft()
                queue_b.popleft()
                self.counters.paired += 1
                pairs.append((stamp_a, message_a, message_b))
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
