"""One robot's filter on its own clock: time-stamped odometry and measurements.

Real robots share no step. Each input carries its own stamp (seconds), and
the filter predicts to it:

- odometry at stamp t first predicts to t with the control held since the
  previous sample, then holds the new control (v, omega) until the next one;
- a measurement at stamp t predicts to t with the held control, then corrects;
- process noise comes from the control-noise model with the interval's dt
  (use the ``density`` model for logs with irregular dt: its state noise
  grows with dt, not with the number of samples);
- a duplicate stamp (dt = 0) predicts nothing; an input older than the
  filter's stamp is refused (``TooOld``), it would need the past rewritten.

``belief_at(t)`` answers a partner's request for this robot's belief at the
stamp of its detection. Ahead of the filter's stamp it is the prediction
with the held control (the filter itself is left alone). Behind it, it is
the prediction from the last snapshot at or before t. Snapshots are kept for
``history_s`` seconds behind the newest input (and the one just before that
window, which a stamp inside it may need): memory is bounded by the input
rate times ``history_s``. An older stamp returns None, and the partner is
told the belief is no longer held. A filter made with ``history_s`` 0 (the
in-process replay's) keeps none.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

from agent.ekf import predict
from agent.filter import RobotFilter
from agent.models import Cov3, MotionStep, Pose

# The kinds of time-stamped input, in the order they take at one stamp.
MOTION, FRAME = 0, 1
# How far back an agent's ``belief_at`` reaches (``agent.timed.TimedSettings.history_s``).
DEFAULT_HISTORY_S = 5.0


class TooOld(ValueError):
    """An input stamped before the filter's current stamp."""


class Snapshot(NamedTuple):
    stamp_s: float
    pose: Pose
    cov: Cov3
    v_mps: float
    omega_radps: float


class TimedFilter:
    """A ``RobotFilter`` with a stamp, the control it holds, and a short history."""

    __slots__ = ("filter", "stamp_s", "start_s", "v_mps", "omega_radps", "history_s", "_history")

    def __init__(self, robot_filter: RobotFilter, stamp_s: float, history_s: float = 0.0) -> None:
        self.filter = robot_filter
        self.stamp_s = stamp_s
        self.start_s = stamp_s
        self.v_mps = 0.0
        self.omega_radps = 0.0
        self.history_s = history_s
        self._history: deque[Snapshot] = deque()
        self._remember()

    @property
    def pose(self) -> Pose:
        return self.filter.pose

    @property
    def cov(self) -> Cov3:
        return self.filter.cov

    def _remember(self) -> None:
        if self.history_s <= 0.0:
            return
        h = self._history
        f = self.filter
        if h and h[-1].stamp_s == self.stamp_s:
            h.pop()  # the newest state at a stamp is the one to answer with
        h.append(Snapshot(self.stamp_s, f.pose, f.cov, self.v_mps, self.omega_radps))
        oldest_kept_s = self.stamp_s - self.history_s
        while len(h) > 1 and h[1].stamp_s <= oldest_kept_s:
            h.popleft()

    def predict_to(self, stamp_s: float) -> MotionStep | None:
        """Move the filter to ``stamp_s`` with the held control; the motion step
        applied, or None if the filter was there already."""
        dt_s = stamp_s - self.stamp_s
        if dt_s < 0.0:
            raise TooOld(f"stamp {stamp_s:.6f} s is before the filter's {self.stamp_s:.6f} s")
        if dt_s == 0.0:
            return None
        step = self.filter.predict(self.v_mps, self.omega_radps, dt_s)
        self.stamp_s = stamp_s
        return step

    def odometry(self, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        """Predict to the sample's stamp, then hold its control."""
        self.predict_to(stamp_s)
        self.v_mps = v_mps
        self.omega_radps = omega_radps
        self._remember()

    def corrected(self) -> None:
        """Record the state after a correction at the current stamp."""
        self._remember()

    def belief_at(self, stamp_s: float) -> tuple[Pose, Cov3] | None:
        """This robot's belief at ``stamp_s``, or None if that is older than the history."""
        if stamp_s >= self.stamp_s:
            return self._predicted(self.filter.pose, self.filter.cov, self.v_mps, self.omega_radps,
                                   stamp_s - self.stamp_s)
        h = self._history
        if not h or stamp_s < h[0].stamp_s:
            return None
        for snap in reversed(h):
            if snap.stamp_s <= stamp_s:
                return self._predicted(snap.pose, snap.cov, snap.v_mps, snap.omega_radps, stamp_s - snap.stamp_s)
        return None  # not reached: h[0] is at or before stamp_s

    def _predicted(self, pose: Pose, cov: Cov3, v_mps: float, omega_radps: float, dt_s: float) -> tuple[Pose, Cov3]:
        if dt_s <= 0.0:
            return pose, cov
        m_v, m_w = self.filter.control_noise.covariance(v_mps, omega_radps, dt_s)
        return predict(pose, cov, v_mps, omega_radps, dt_s, m_v, m_w)
