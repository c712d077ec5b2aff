"""Anchor policies: what holds a team's estimates to the world, and who is
corrected when one robot sees another.

A team that follows the paper's schedule has a stationary robot at every
step (``protocol.schedule``). A real team usually does not, so an agent is
told one of these policies:

- ``schedule``: the paper's schedule. A robot that moves during its duty
  does not serve as the anchor for that period (``StillnessDetector``).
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

from enum import Enum

from agent.models import Cov3

ANCHOR_POLICIES = ("schedule", "landmarks", "stationary", "none")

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
