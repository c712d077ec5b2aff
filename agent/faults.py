"""Fault injection on the messages an agent sends its teammates.

For testing how a team degrades when its radio does: a chosen fraction of
inter-agent messages (belief requests and replies, anchors) is dropped, the
rest is delayed, and some are held back so that later ones overtake them.
The agent's own logic never knows: a lost reply is a reply that did not
come, skipped and counted at its deadline. Seeded, so a run can be repeated;
no I/O here (``agent.process`` publishes what ``due`` returns).
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")

# A message picked for reordering waits this much longer than the others, so
# that the next messages overtake it.
REORDER_HOLD_S = 0.010


class FaultError(ValueError):
    """A fault setting out of its range."""


@dataclass(frozen=True)
class FaultSettings:
    loss: float = 0.0  # fraction of messages dropped
    delay_s: float = 0.0  # added to the latency of every message kept
    reorder: float = 0.0  # fraction of the kept messages held back behind later ones
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise FaultError(f"{name} must be a fraction in [0, 1], got {value!r}")
        if not 0.0 <= self.delay_s <= 10.0:
            raise FaultError(f"delay must be within [0, 10] s, got {self.delay_s!r}")

    @property
    def active(self) -> bool:
        return self.loss > 0.0 or self.delay_s > 0.0 or self.reorder > 0.0


@dataclass
class FaultCounters:
    offered: int = 0
    dropped: int = 0
    delayed: int = 0
    reordered: int = 0


@dataclass
class FaultyLink(Generic[T]):
    """Messages in, messages out when they are due: some never."""

    settings: FaultSettings
    counters: FaultCounters = field(default_factory=FaultCounters)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.settings.seed)
        self._held: list[tuple[float, int, T]] = []  # (due_s, order of arrival, message)
        self._n = 0

    def offer(self, msg: T, now_s: float) -> list[T]:
        """Take one outgoing message; return what goes out now (it, or nothing)."""
        self.counters.offered += 1
        s = self.settings
        if self._rng.random() < s.loss:
            self.counters.dropped += 1
            return []
        hold_s = s.delay_s
        if s.reorder > 0.0 and self._rng.random() < s.reorder:
            self.counters.reordered += 1
            hold_s += REORDER_HOLD_S
        if hold_s <= 0.0:
            return [msg]
        self.counters.delayed += 1
        self._n += 1
        heapq.heappush(self._held, (now_s + hold_s, self._n, msg))
        return []

    def due(self, now_s: float) -> list[T]:
        """The held messages whose time has come, in the order they are due."""
        out = []
        while self._held and self._held[0][0] <= now_s:
            out.append(heapq.heappop(self._held)[2])
        return out

    def next_due_s(self) -> float | None:
        return self._held[0][0] if self._held else None
