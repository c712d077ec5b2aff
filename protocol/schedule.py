"""Who stands still when: a pure function every process computes alone.

The stationary robot of period q (steps q*K .. q*K+K-1) is drawn from a hash
of (seed, q), never the same robot twice in a row. Agents and the simhub
agree on it without exchanging a single message.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence


def _draw(seed: int, period: int, n_choices: int) -> int:
    digest = hashlib.blake2b(f"swarmloc-anchor:{seed}:{period}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % n_choices


@lru_cache(maxsize=64)
def _anchor_indices(seed: int, n_robots: int, n_periods: int) -> tuple[int, ...]:
    picks = [_draw(seed, 0, n_robots)]
    for q in range(1, n_periods):
        # Pick among the other n-1 robots: an offset of 1..n-1 from the last one.
        picks.append((picks[-1] + 1 + _draw(seed, q, n_robots - 1)) % n_robots)
    return tuple(picks)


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
    if len(team) == 1:
        return team[0]
    period = step // period_steps
    # Grow the cached prefix in chunks so a long run costs O(periods) in all.
    n_periods = (period // 256 + 1) * 256
    return team[_anchor_indices(seed, len(team), n_periods)[period]]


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
