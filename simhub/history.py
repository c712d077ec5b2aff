"""What a robot's agent missed while it was cut off: the team's recent odometry.

An agent that is paused, or whose link is down, loses the inputs published
meanwhile. Once it is back, the simhub sends it the odometry of those steps
(``Missed`` messages, before any newer input), so that it dead-reckons
through them as the robot's own odometry would have carried it. The
history holds the last ``MISSED_HISTORY_STEPS`` steps of every robot in one
array: 32 bytes per robot and step.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from protocol.messages import MAX_MISSED_STEPS, Missed, Odometry

# As many steps as a paused agent may miss and still rejoin: its 60 s wait for
# the simhub plus Zenoh's 10 s lease, at 20 steps a second of robot time and
# up to some 70 steps a second of wall time in lockstep.
MISSED_HISTORY_STEPS = 5000


class OdometryHistory:
    """Each robot's (stamp_s, v_mps, omega_radps, dt_s) of the last ``capacity`` steps."""

    def __init__(self, team: tuple[str, ...], capacity: int = MISSED_HISTORY_STEPS) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._row = {r: i for i, r in enumerate(team)}
        self._values = np.zeros((capacity, len(team), 4))
        self._newest = -1  # the newest step recorded

    def record(self, step: int, odometry: Iterable[Odometry]) -> None:
        """Step ``step``'s odometry; steps are recorded in order, one after the other."""
        if step != self._newest + 1:
            raise ValueError(f"step {step} recorded after step {self._newest}")
        slot = self._values[step % self.capacity]
        for o in odometry:
            slot[self._row[o.sender]] = (o.stamp_s, o.v_mps, o.omega_radps, o.dt_s)
        self._newest = step

    def missed(self, robot: str, after_step: int) -> list[Missed]:
        """``robot``'s odometry of the steps after ``after_step``, up to the newest
        recorded (only the last ``capacity`` are kept), in messages of at most
        MAX_MISSED_STEPS steps, oldest first."""
        first = max(after_step + 1, self._newest - self.capacity + 1, 0)
        row = self._row[robot]
        out = []
        for start in range(first, self._newest + 1, MAX_MISSED_STEPS):
            steps = range(start, min(start + MAX_MISSED_STEPS, self._newest + 1))
            controls = tuple(tuple(float(v) for v in self._values[k % self.capacity, row]) for k in steps)
            out.append(Missed(robot, controls[-1][0], start, controls))  # type: ignore[arg-type]
        return out
