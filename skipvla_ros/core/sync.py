"""Approximate-time pairing of several message streams by their stamps (no rclpy; message_filters'
ApproximateTimeSynchronizer is not on PyPI).

Each stream keeps its last ``queue_size`` messages. When a message arrives, it is the pivot: every
other stream contributes its message nearest in time to it; if the spread of the set's stamps is within
``max_skew`` the set is complete and returned, and every message up to the chosen ones is dropped (a
message is used once). A message whose stamp is not after the last one of its stream is out of order:
:class:`OutOfOrder` says why, and it is not queued.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Sequence


class OutOfOrder(ValueError):
    """A message not newer than the last one of its stream; ``str()`` is the reason."""


class ApproximateSync:
    def __init__(self, names: Sequence[str], max_skew: float, queue_size: int = 10):
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"stream names must be distinct and non-empty, got {list(names)}")
        if max_skew < 0 or queue_size < 1:
            raise ValueError("max_skew must be >= 0 and queue_size >= 1")
        self.names = tuple(names)
        self.max_skew = float(max_skew)
        self.queues: dict[str, deque] = {n: deque(maxlen=queue_size) for n in names}
        self.last_stamp: dict[str, float] = {n: float("-inf") for n in names}

    def reset(self) -> None:
        """Forget everything (e.g. after the clock jumped back: a sim reset or a bag loop)."""
        for n in self.names:
            self.queues[n].clear()
            self.last_stamp[n] = float("-inf")

    def add(self, name: str, stamp: float, item: Any) -> dict[str, tuple[float, Any]] | None:
        """Queue ``item`` of stream ``name`` stamped ``stamp`` [s]; the complete set {name: (stamp, item)}
        if this message completes one, else None. OutOfOrder for a message that goes back in time."""
        if name not in self.queues:
            raise KeyError(f"unknown stream {name!r}; streams are {list(self.names)}")
        if not math.isfinite(stamp):   # NaN compares false both ways: it passed the order check and disabled it
            raise OutOfOrder(f"{name}: stamp {stamp} is not a time")
        if stamp <= self.last_stamp[name]:
            raise OutOfOrder(f"{name}: stamp {stamp:.6f} s is not after the previous one on this stream"
                             f" ({self.last_stamp[name]:.6f} s)")
        self.last_stamp[name] = stamp
        self.queues[name].append((stamp, item))
        chosen = {name: (stamp, item)}
        for other in self.names:
            if other == name:
                continue
            if not self.queues[other]:
                return None
            chosen[other] = min(self.queues[other], key=lambda entry: abs(entry[0] - stamp))
        stamps = [s for s, _ in chosen.values()]
        if max(stamps) - min(stamps) > self.max_skew:
            return None
        for n, (s, _) in chosen.items():
            while self.queues[n] and self.queues[n][0][0] <= s:
                self.queues[n].popleft()
        return chosen
