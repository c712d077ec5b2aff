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

A landmark update of i alone (A = I - K H) moves its cross-covariances
exactly: s_il <- A s_il. So does a prediction (A = G).

Messages: the pair's exchange only. The observer needs the target's X_j,
S_jj and s_ji (3 + 6 + 9 numbers); the target needs its own corrected X_j,
S_jj (9 numbers), so a request that carries the observer's side and the
measurement, answered by the result, is two messages per detection. This
module is the maths of it (the pair update in numpy); the runtime does not
run it yet.
"""

from __future__ import annotations

import numpy as np

from agent.ekf import Correction, Outcome
from agent.filter import RobotFilter
from agent.joint import Mat, cov3_to_matrix, update_detection
from agent.models import Cov3, MotionStep, Pose, cov3_of
from protocol.messages import is_psd3


class PairwiseFactors:
    """The pairwise rule's state of one robot, beside its pose and covariance:
    a 3x3 factor per teammate. A ``agent.fusion.FusionRule`` for what moves
    one robot alone (predictions, landmarks); a detection goes through
    ``pair_fuse``, which corrects both robots."""

    name = "pairwise"
    shared_size = 0

    def __init__(self, robot_id: str, team: tuple[str, ...]) -> None:
        self.factors: dict[str, Mat] = {j: np.zeros((3, 3)) for j in team if j != robot_id}  # independent priors

    def shared(self) -> tuple[float, ...]:
        return ()

    def restore(self, shared: tuple[float, ...], cov: Cov3) -> None:
        raise ValueError("the pairwise rule's factors are not restored from a snapshot")

    def predicted(self, step: MotionStep, m_v: float, m_w: float) -> None:
        # G is the identity but for its yaw column (g_xt, g_yt, 1): two rows move.
        for s in self.factors.values():
            s[0] += step.g_xt * s[2]
            s[1] += step.g_yt * s[2]

    def given(self) -> None:
        pass

    def step_started(self) -> None:
        pass

    def corrected(self, c: Correction) -> None:
        if c.transition is not None:
            a = np.array(c.transition).reshape(3, 3)
            for j, s in self.factors.items():
                self.factors[j] = a @ s

    def fuse(self, *args: object) -> Correction:
        raise TypeError("the pairwise rule corrects both robots: use agent.pairwise.pair_fuse")


def factors_of(f: RobotFilter) -> dict[str, Mat]:
    rule = f.fusion
    if not isinstance(rule, PairwiseFactors):
        raise TypeError(f"robot {f.robot_id} does not run the pairwise rule")
    return rule.factors


def pair_fuse(
    observer: RobotFilter,
    target: RobotFilter,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float,
) -> Outcome:
    """The observer's detection of the target, fused into both, in place."""
    i, j = observer.robot_id, target.robot_id
    fi, fj = factors_of(observer), factors_of(target)
    x = np.array([*observer.pose, *target.pose])
    p_i, p_j = cov3_to_matrix(observer.cov), cov3_to_matrix(target.cov)
    cross = fi[j] @ fj[i].T
    p = np.block([[p_i, cross], [cross.T, p_j]])
    outcome = update_detection(x, p, 0, 1, range_m, bearing_rad, var_range_m2, var_bearing_rad2, gate_nis)
    if outcome is not Outcome.FUSED:
        return outcome
    if not (is_psd3(*cov3_of(list(p[:3, :3].ravel()))) and is_psd3(*cov3_of(list(p[3:, 3:].ravel())))):
        return Outcome.DEGENERATE  # rounding broke a covariance: keep the priors
    for f, factors, old, k, other in ((observer, fi, p_i, 0, j), (target, fj, p_j, 3, i)):
        new = p[k : k + 3, k : k + 3]
        carry = np.linalg.solve(old.T, new.T).T  # S_ii+ S_ii^-1
        for l, s in factors.items():
            if l != other:
                factors[l] = carry @ s
        f.pose = Pose(float(x[k]), float(x[k + 1]), float(x[k + 2]))
        f.cov = cov3_of(list(new.ravel()))
    fi[j] = p[:3, 3:].copy()
    fj[i] = np.eye(3)
    return outcome
