"""The centralized filter (C-EKF) on its robots' own clocks.

One joint state of every robot that has started; each robot's block has
its own stamp and held control (``agent.timeline``), and takes that robot's
time-stamped inputs: odometry predicts the block to its stamp and holds the
new control; a camera frame predicts it to the frame's stamp and then fuses
each detection, of a landmark of known position or of a teammate (whose
block is predicted to the stamp first), with the cross-correlations kept.

A prediction moves only its robot's block: Sigma_ii <- G Sigma_ii G^T + V M V^T
and Sigma_ij <- G Sigma_ij. Each G is the identity but for its yaw column,
so a run of them multiplies to one matrix of the same form, with the
columns summed. Each robot's pose and block are therefore predicted alone
(the agents' kernel), and the run's G is applied to the cross-covariances
only when an update needs the joint matrix: the same result as predicting
the joint state at every input, far cheaper.

The in-process log replay runs it as C-EKF on every input; the relay rule
(``agent.relay``) runs one per robot, on the inputs that robot holds.
"""

from __future__ import annotations

from collections import Counter
from typing import Mapping

import numpy as np

from agent import joint
from agent.ekf import Outcome
from agent.filter import ControlNoise, MeasurementNoise, RobotFilter
from agent.models import Cov3, KnownLandmark, Pose, cov3_of, landmark_cov
from agent.timeline import TimedFilter

SKIPPED = "skipped"  # the kind of a detection of a robot that had not started at its stamp


class TimedJoint:
    """The joint EKF over a team, each robot on its own clock."""

    def __init__(self, team: tuple[str, ...], landmarks: Mapping[str, KnownLandmark], control: ControlNoise,
                 measurement: MeasurementNoise, gate_nis: float) -> None:
        self.team = team
        self.index = {r: i for i, r in enumerate(team)}
        self.landmarks = landmarks
        self.control, self.measurement, self.gate_nis = control, measurement, gate_nis
        n = len(team)
        self.x = np.zeros(3 * n)
        self.p = np.zeros((3 * n, 3 * n))
        self.blocks: dict[str, TimedFilter] = {}
        self.pending: dict[str, tuple[float, float]] = {}  # the run's summed yaw column of G, per robot
        # What became of each robot's detections: (observer, "fused" | "gated" | "degenerate" | SKIPPED).
        self.outcomes: Counter[tuple[str, str]] = Counter()

    def start(self, robot: str, stamp_s: float, pose: Pose, cov: Cov3) -> None:
        """A robot's block from its start: its prior, uncorrelated with every other."""
        k = 3 * self.index[robot]
        self.x[k:k + 3] = pose
        self.p[k:k + 3, :] = 0.0
        self.p[:, k:k + 3] = 0.0
        self.p[k:k + 3, k:k + 3] = joint.cov3_to_matrix(cov)
        self.blocks[robot] = TimedFilter(RobotFilter(robot, pose, cov, self.control, self.measurement,
                                                     self.gate_nis), stamp_s)
        self.pending[robot] = (0.0, 0.0)

    def _predict_to(self, robot: str, stamp_s: float) -> None:
        step = self.blocks[robot].predict_to(stamp_s)
        if step is None:
            return
        gx, gy = self.pending[robot]
        self.pending[robot] = (gx + step.g_xt, gy + step.g_yt)

    def _flush(self) -> None:
        """Bring the joint state up to every block's prediction."""
        n = len(self.team)
        f = np.eye(3 * n)
        for rid, (gx, gy) in self.pending.items():
            k = 3 * self.index[rid]
            f[k, k + 2] = gx
            f[k + 1, k + 2] = gy
            self.pending[rid] = (0.0, 0.0)
        self.p = f @ self.p @ f.T
        for rid, b in self.blocks.items():
            k = 3 * self.index[rid]
            self.x[k:k + 3] = b.pose
            self.p[k:k + 3, k:k + 3] = joint.cov3_to_matrix(b.cov)

    def _absorb(self) -> None:
        """Take the updated joint state back into the blocks."""
        for rid, b in self.blocks.items():
            k = 3 * self.index[rid]
            b.filter.pose = joint.pose_of(self.x, self.index[rid])
            b.filter.cov = cov3_of(self.p[k:k + 3, k:k + 3].ravel())

    def odometry(self, robot: str, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        self._predict_to(robot, stamp_s)
        b = self.blocks[robot]
        b.v_mps, b.omega_radps = v_mps, omega_radps

    def frame(self, robot: str, stamp_s: float, sightings: tuple[tuple[str, float, float], ...]) -> None:
        """The robot's detections at ``stamp_s``, in order. A detection of a robot that has
        not started by then, or of neither a landmark nor a teammate, is skipped (counted)."""
        self._predict_to(robot, stamp_s)
        i = self.index[robot]
        for target, range_m, bearing_rad in sightings:
            lm = self.landmarks.get(target)
            other = self.blocks.get(target)
            if lm is None and (other is None or other.stamp_s > stamp_s):
                self.outcomes[robot, SKIPPED] += 1
                continue
            var_r, var_b = self.measurement.variances(range_m)
            if other is not None:
                self._predict_to(target, stamp_s)
            self._flush()
            if lm is not None:
                outcome = joint.update_landmark(self.x, self.p, i, lm.x_m, lm.y_m, landmark_cov(lm), range_m,
                                                bearing_rad, var_r, var_b, self.gate_nis)
            else:
                outcome = joint.update_detection(self.x, self.p, i, self.index[target], range_m, bearing_rad,
                                                 var_r, var_b, self.gate_nis)
            if outcome is Outcome.FUSED:
                self._absorb()
            self.outcomes[robot, outcome.value] += 1

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        b = self.blocks.get(robot)
        return None if b is None else b.belief_at(stamp_s)
