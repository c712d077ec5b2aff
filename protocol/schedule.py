"""Who stands still when: a pure function every process computes alone.

The stationary robot of period q (steps q*K .. q*K+K-1) is drawn from a hash
of (seed, q), never the same robot twice in a row. Agents and the simhub
agree on it without exchanging a single message.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass
from typing import Sequence


def _draw(seed: int, period: int, n_choices: int) -> int:
    digest = hashlib.blake2b(f"swarmloc-anchor:{seed}:{period}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % n_choices


# The picks of each (seed, team size) so far, period by period: each depends on the one before, so
# the list only grows, and a long run costs O(periods) in all. Agents ask from several threads.
_PICKS: dict[tuple[int, int], list[int]] = {}
_PICKS_LOCK = threading.Lock()


# The schedule's length in periods: each pick needs the one before, so period q costs q hashes once (about
# a second and 8 MB for the last one). Some 58 days of the paper's 5 s periods, 116 of 10 s duties.
MAX_PERIODS = 10**6


def _anchor_index(seed: int, n_robots: int, period: int) -> int:
    picks = _PICKS.get((seed, n_robots))
    if picks is not None and period < len(picks):  # the common case: no hash, no lock (the list only grows)
        return picks[period]
    with _PICKS_LOCK:
        picks = _PICKS.setdefault((seed, n_robots), [_draw(seed, 0, n_robots)])
        while len(picks) <= period:
            # Pick among the other n-1 robots: an offset of 1..n-1 from the last one.
            picks.append((picks[-1] + 1 + _draw(seed, len(picks), n_robots - 1)) % n_robots)
        return picks[period]


def stationary_robot(seed: int, step: int, team: Sequence[str], period_steps: int) -> str:
    """The id of the robot that stands still during ``step``.

    ``team`` is ordered; every process must pass the same order.
    """
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if period_steps < 1:
        raise ValueError(f"period_steps must be >= 1, got {period_steps}")
    if not team:
        raise ValueError("team is empty")
    period = step // period_steps
    if period >= MAX_PERIODS:
        raise ValueError(f"step {step} is in period {period}, past the schedule's {MAX_PERIODS}")
    if len(team) == 1:
        return team[0]
    return team[_anchor_index(seed, len(team), period)]


@dataclass(frozen=True)
class Schedule:
    """The stationary schedule of one team: who stands still at each step.

    Every process (simhub, agents, launcher, in-process methods) builds the
    same value from the same (seed, team, period) and needs no message to
    agree on it. ``team`` is ordered; every process must use the same order.
    """

    seed: int
    team: tuple[str, ...]
    period_steps: int

    def __post_init__(self) -> None:
        if self.period_steps < 1:
            raise ValueError(f"period_steps must be >= 1, got {self.period_steps}")
        if not self.team:
            raise ValueError("team is empty")

    def period_of(self, step: int) -> int:
        """The stationary period that ``step`` belongs to."""
        return step // self.period_steps

    def stationary_at(self, step: int) -> str:
        """The id of the robot that stands still during ``step``."""
        return stationary_robot(self.seed, step, self.team, self.period_steps)
