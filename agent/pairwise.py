"""Pairwise cross-covariance factors (Luft, Schubert, Roumeliotis and Burgard,
"Recursive decentralized localization for multi-robot systems with
asynchronous pairwise communication", IJRR 2018).

Each robot i keeps its pose X_i, its covariance S_ii and, per teammate j, a
3x3 factor s_ij such that the cross-covariance of the pair is
S_ij = s_ij s_ji^T. Nobody holds the team's covariance, yet any pair that
meets can rebuild its own 6x6 joint covariance from what the two hold.

- Prediction of i (X_i' = g(X_i, u), G its Jacobian): S_ii' = G S_ii G^T + V M V^T,
  and every factor s_ij' = G s_ij (so S_ij' = G S_ij, as in a joint EKF).
- A detection of j by i: one joint EKF update of the pair, both robots
  corrected, with S_ij = s_ij s_ji^T. Then s_ij = S_ij+ and s_ji = I: the
  pair's new cross-covariance, exactly.
- The cross-covariance of i with a third robot l after that update needs
  S_jl, which neither i nor j knows. As in Luft et al., it is taken as
  S_il+ = S_ii+ S_ii^-1 S_il, that is s_il <- S_ii+ S_ii^-1 s_il (and the
  same for j). This is exact in a team of two, where no third robot exists:
  the rule then equals the centralized filter. With three or more it is an
  approximation, and nothing bounds it: the team may grow overconfident.

Messages: the pair's exchange only. The observer needs the target's X_j,
S_jj and s_ji (3 + 6 + 9 numbers); the target needs its own corrected X_j,
S_jj (9 numbers), so a request that carries the observer's side and the
measurement, answered by the result, is two messages per detection. This
module is the maths of it, in numpy; the runtime does not run it yet.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.ekf import Outcome
from agent.joint import Mat, Vec, joseph_update, motion_jacobians, observer_jacobian, target_jacobian
from agent.models import MotionStep, Pose, range_bearing, wrap_angle_rad


@dataclass
class PairwiseBelief:
    """One robot's state under the pairwise rule."""

    robot_id: str
    x: Vec  # pose (x, y, yaw)
    p: Mat  # own 3x3 covariance S_ii
    factors: dict[str, Mat] = field(default_factory=dict)  # s_ij per teammate j

    @classmethod
    def start(cls, robot_id: str, pose: Pose, cov: Mat, team: tuple[str, ...]) -> PairwiseBelief:
        """Independent priors: every cross-covariance is zero."""
        return cls(robot_id, np.array(pose, dtype=float), np.array(cov, dtype=float),
                   {j: np.zeros((3, 3)) for j in team if j != robot_id})

    @property
    def pose(self) -> Pose:
        return Pose(float(self.x[0]), float(self.x[1]), float(self.x[2]))

    def predict(self, step: MotionStep, m_v: float, m_w: float) -> None:
        g, v = motion_jacobians(step)
        self.x = np.array(step.pose, dtype=float)
        self.p = g @ self.p @ g.T + v @ np.diag([m_v, m_w]) @ v.T
        for j, s in self.factors.items():
            self.factors[j] = g @ s


def pair_update(
    observer: PairwiseBelief,
    target: PairwiseBelief,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float,
) -> Outcome:
    """The observer's detection of the target, fused into both, in place."""
    i, j = observer.robot_id, target.robot_id
    try:
        rb = range_bearing(observer.pose, float(target.x[0]), float(target.x[1]))
    except ValueError:
        return Outcome.DEGENERATE
    x = np.concatenate([observer.x, target.x])
    cross = observer.factors[j] @ target.factors[i].T
    p = np.block([[observer.p, cross], [cross.T, target.p]])
    h = np.hstack([observer_jacobian(rb), target_jacobian(rb)])
    innovation = np.array([range_m - rb.range_m, wrap_angle_rad(bearing_rad - rb.bearing_rad)])
    outcome, _ = joseph_update(x, p, h, innovation, np.diag([var_range_m2, var_bearing_rad2]), gate_nis, [2, 5])
    if outcome is not Outcome.FUSED:
        return outcome
    for belief, new_x, new_p, other in ((observer, x[:3], p[:3, :3], j), (target, x[3:], p[3:, 3:], i)):
        carry = np.linalg.solve(belief.p.T, new_p.T).T  # S_ii+ S_ii^-1
        for l, s in belief.factors.items():
            if l != other:
                belief.factors[l] = carry @ s
        belief.x, belief.p = new_x.copy(), new_p.copy()
    observer.factors[j] = p[:3, 3:].copy()
    target.factors[i] = np.eye(3)
    return outcome

