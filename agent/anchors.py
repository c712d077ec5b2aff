"""Anchor policies: what holds a team's estimates to the world, and who is
corrected when one robot sees another.

A team that follows the paper's schedule has a stationary robot at every
step (``protocol.schedule``). A real team usually does not, so an agent is
told one of these policies:

- ``schedule``: the paper's schedule on the robots' clock: duty d is the
  stamps [d * DUTY_S, (d + 1) * DUTY_S), and the robot on duty is the
  stationary robot of period d (``protocol.schedule``, one step a duty). A
  robot on duty is an anchor (never corrected by a moving robot) unless its
  odometry shows motion during the duty: then it is no anchor for the rest
  of that duty, and the broken duty is counted (``DutyWatch``).
- ``landmarks``: landmarks of known position and small covariance are the
  anchors. Between two robots, the less certain one is corrected.
- ``stationary``: a robot that is truly standing still is an anchor; the
  robot that moves is corrected when the two meet.
- ``none``: robot-to-robot detections only; the less certain of the two is
  corrected.

Why the less certain: the robot with the smaller covariance gains little
from a detection, and a belief that is used once as an independent
landmark by a robot that knows less does the least harm if it is wrong.
Correcting the observer always lets a lost robot drag a well-localized one
it happens to see.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import NamedTuple

from agent.models import Cov3
from protocol.schedule import MAX_PERIODS, Schedule

ANCHOR_POLICIES = ("schedule", "landmarks", "stationary", "none")

# The paper's schedule on a robot's own clock: each duty lasts this long.
DUTY_S = 10.0

# Standing still: odometry reads zero for at least this long, without a break.
# One or two zero samples are dropouts of a moving robot, not a standstill
# (about 0.03 s at 67 Hz; 0.25 s at 8 Hz is two samples too).
STILL_AFTER_S = 1.0


class Corrected(str, Enum):
    OBSERVER = "observer"
    TARGET = "target"


def position_uncertainty_m2(cov: Cov3) -> float:
    """Trace of the position block: the sum of the x and y variances."""
    return cov[0] + cov[3]


def corrected_side(observer_cov: Cov3, target_cov: Cov3, observer_still: bool = False,
                   target_still: bool = False) -> Corrected:
    """Who a robot-robot detection corrects.

    A robot standing still is never corrected by one that moves; otherwise
    the less certain of the two is (ties: the observer).
    """
    if observer_still != target_still:
        return Corrected.TARGET if observer_still else Corrected.OBSERVER
    if position_uncertainty_m2(target_cov) > position_uncertainty_m2(observer_cov):
        return Corrected.TARGET
    return Corrected.OBSERVER


class StillnessDetector:
    """Whether a robot is standing still, from its own odometry alone.

    Still from ``STILL_AFTER_S`` after the first zero sample of a run of
    zero samples, until the first sample that is not zero. A robot's controller
    may also know it stands still; this is what the odometry shows.
    """

    __slots__ = ("still_after_s", "_zero_since_s")

    def __init__(self, still_after_s: float = STILL_AFTER_S) -> None:
        self.still_after_s = still_after_s
        self._zero_since_s: float | None = None

    def odometry(self, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        if v_mps == 0.0 and omega_radps == 0.0:
            if self._zero_since_s is None:
                self._zero_since_s = stamp_s
        else:
            self._zero_since_s = None

    def still_at(self, stamp_s: float) -> bool:
        since = self._zero_since_s
        return since is not None and stamp_s - since >= self.still_after_s


class Duty(NamedTuple):
    """A standing duty: ``robot`` is to stand still from ``start_s`` to ``end_s``."""

    index: int
    robot: str
    start_s: float
    end_s: float


class DutyRoster:
    """Who is on duty when, computed alone by every process from (seed, team, duty_s)."""

    def __init__(self, team: tuple[str, ...], seed: int = 0, duty_s: float = DUTY_S) -> None:
        if not duty_s > 0:
            raise ValueError(f"duty_s must be > 0, got {duty_s}")
        self.schedule = Schedule(seed, team, 1)
        self.duty_s = duty_s

    @property
    def end_s(self) -> float:
        """Where the schedule ends (``protocol.schedule.MAX_PERIODS`` duties from stamp 0)."""
        return MAX_PERIODS * self.duty_s

    def duty(self, index: int) -> Duty:
        return Duty(index, self.schedule.stationary_at(index), index * self.duty_s, (index + 1) * self.duty_s)

    def at(self, stamp_s: float) -> Duty:
        return self.duty(max(0, math.floor(stamp_s / self.duty_s)))

    def next_of(self, robot: str, stamp_s: float) -> Duty | None:
        """The robot's duty in progress at ``stamp_s``, or its next one (None: a team of others only)."""
        if robot not in self.schedule.team:
            return None
        first = self.at(stamp_s).index
        # No robot waits more than twice the team's size for its turn, in practice; look further to be sure.
        for index in range(first, first + 64 * len(self.schedule.team)):
            if self.schedule.stationary_at(index) == robot:
                return self.duty(index)
        return None


class DutyWatch:
    """One robot's duties, and whether its odometry broke the one in progress."""

    __slots__ = ("roster", "robot", "broken", "_broken_index")

    def __init__(self, roster: DutyRoster, robot: str) -> None:
        self.roster = roster
        self.robot = robot
        self.broken = 0  # duties during which the robot moved
        self._broken_index = -1

    def odometry(self, stamp_s: float, v_mps: float, omega_radps: float) -> Duty | None:
        """Note a sample; return the duty it breaks (the first motion during a duty), else None."""
        if v_mps == 0.0 and omega_radps == 0.0:
            return None
        duty = self.roster.at(stamp_s)
        if duty.robot != self.robot or duty.index == self._broken_index:
            return None
        self._broken_index = duty.index
        self.broken += 1
        return duty

    def standing(self, stamp_s: float) -> bool:
        """Whether the robot serves as an anchor at ``stamp_s``: on duty, and not moved during it."""
        duty = self.roster.at(stamp_s)
        return duty.robot == self.robot and duty.index != self._broken_index
