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

Across processes one half of an update can be lost (an Answer after the
observer's deadline): the two factors then disagree, and s_ij s_ji^T may be
no cross-covariance of the two at all, the pair's joint covariance not
positive semi-definite. The next update of the pair then drops it, as if the
two were uncorrelated, and leaves factors that agree again; without that,
every later update of the pair would fail.

Messages: the pair's exchange only. ``pair_update`` is pure, so each robot
of the pair computes the same update from the same numbers: the observer
sends its side (X_i, S_ii, s_ij) with the measurement, the target computes
the update, applies its half and answers with its side as it was (X_j, S_jj,
s_ji), and the observer computes it again and applies its own half: two
messages per detection (Seen and Answer, ``agent.timed``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from agent.ekf import Correction, Outcome
from agent.filter import RobotFilter
from agent.fusion import PAIRWISE
from agent.joint import Mat, cov3_to_matrix, update_detection
from agent.models import Cov3, MotionStep, Pose, cov3_of
from protocol.messages import is_psd3


class PairwiseFactors:
    """The pairwise rule's state of one robot, beside its pose and covariance:
    a 3x3 factor per teammate. A ``agent.fusion.FusionRule`` for what moves
    one robot alone (predictions, landmarks); a detection goes through
    ``pair_fuse``, which corrects both robots."""

    name = PAIRWISE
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

    # Across processes each robot of the pair computes the same update from the two sides
    # (pose, covariance, and its factor for the other, as the 9 numbers a message carries).

    def side(self, f: RobotFilter, partner: str) -> PairSide:
        """This robot's side of an update with ``partner``, as it is now (``f``: the robot whose rule this is)."""
        return PairSide(f.pose, f.cov, tuple(self.factors[partner].ravel().tolist()))

    def update(self, f: RobotFilter, ours: PairSide, partner: str, theirs: tuple[Pose, Cov3, tuple[float, ...]],
               range_m: float, bearing_rad: float, observer: bool) -> PairUpdate:
        """The pair's update for a detection (``observer``: this robot made it) from the two sides, ours as we
        gave it, theirs as their message did; applied to this robot if FUSED."""
        var_r, var_b = f.measurement_noise.variances(range_m)
        first, second = (ours, PairSide(*theirs)) if observer else (PairSide(*theirs), ours)
        u = pair_update(first.pose, first.cov, factor_matrix(first.factor), second.pose, second.cov,
                        factor_matrix(second.factor), range_m, bearing_rad, var_r, var_b, f.gate_nis)
        if u.outcome is Outcome.FUSED:
            apply_pair_update(f, u, partner, observer)
        return u


class PairSide(NamedTuple):
    """One robot's side of a pair update: its belief, and its factor for the other (row-major)."""

    pose: Pose
    cov: Cov3
    factor: tuple[float, ...]


def factor_matrix(numbers: tuple[float, ...]) -> Mat:
    """A factor as a message carries it (row-major, 9 numbers) as a matrix."""
    return np.array(numbers, dtype=float).reshape(3, 3)


def factors_of(f: RobotFilter) -> dict[str, Mat]:
    rule = f.fusion
    if not isinstance(rule, PairwiseFactors):
        raise TypeError(f"robot {f.robot_id} does not run the pairwise rule")
    return rule.factors


class PairUpdate(NamedTuple):
    """One detection's update of a pair: both robots' new beliefs, the
    pair's new cross-covariance S_ij+ (rows the observer's), and the two
    covariances it started from, when FUSED; otherwise the outcome alone
    matters (nothing is to be applied)."""

    outcome: Outcome
    observer: tuple[Pose, Cov3]
    target: tuple[Pose, Cov3]
    cross: Mat
    prior_covs: tuple[Cov3, Cov3]  # (S_ii, S_jj) before the update
    factors_disagreed: bool = False  # s_ij s_ji^T was no cross-covariance: the update took it as zero


def pair_update(
    observer_pose: Pose,
    observer_cov: Cov3,
    observer_factor: Mat,
    target_pose: Pose,
    target_cov: Cov3,
    target_factor: Mat,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float,
) -> PairUpdate:
    """The joint EKF update of the pair for the observer's detection of the
    target, with S_ij = s_ij s_ji^T (``observer_factor`` is s_ij, ``target_factor``
    s_ji). Pure: either robot, given the other's side, computes the same."""
    x = np.array([*observer_pose, *target_pose])
    cross = observer_factor @ target_factor.T
    p = np.block([[cov3_to_matrix(observer_cov), cross], [cross.T, cov3_to_matrix(target_cov)]])
    disagreed = not _joint_is_covariance(p)
    if disagreed:
        cross = np.zeros((3, 3))
        p[:3, 3:] = p[3:, :3] = 0.0
    outcome = update_detection(x, p, 0, 1, range_m, bearing_rad, var_range_m2, var_bearing_rad2, gate_nis)
    if outcome is Outcome.FUSED:
        new_i, new_j = cov3_of(list(p[:3, :3].ravel())), cov3_of(list(p[3:, 3:].ravel()))
        if not (is_psd3(*new_i) and is_psd3(*new_j)):
            outcome = Outcome.DEGENERATE  # rounding broke a covariance: keep the priors
        else:
            return PairUpdate(outcome, (Pose(float(x[0]), float(x[1]), float(x[2])), new_i),
                              (Pose(float(x[3]), float(x[4]), float(x[5])), new_j), p[:3, 3:].copy(),
                              (observer_cov, target_cov), disagreed)
    return PairUpdate(outcome, (observer_pose, observer_cov), (target_pose, target_cov), cross,
                      (observer_cov, target_cov), disagreed)


# A joint covariance's smallest eigenvalue may be below zero by rounding, relative to its trace.
_PSD_TOLERANCE = 1e-9


def _joint_is_covariance(p: Mat) -> bool:
    """Whether the pair's joint covariance is positive semi-definite, up to rounding.
    A Cholesky factorization settles the usual, definite case at a quarter of
    the cost of the eigenvalues, which decide the rest (a yaw known exactly)."""
    try:
        np.linalg.cholesky(p)
        return True
    except np.linalg.LinAlgError:
        return bool(np.linalg.eigvalsh(p)[0] >= -_PSD_TOLERANCE * float(np.trace(p)))


def apply_pair_update(f: RobotFilter, update: PairUpdate, partner: str, observer: bool) -> None:
    """Apply a FUSED pair update to one of its two robots (``observer``: the
    one that detected): its new belief, the factor with the partner (s_ij =
    S_ij+ for the observer, s_ji = I for the target), and every other factor
    carried by S_ii+ S_ii^-1, with S_ii the covariance the update started from."""
    factors = factors_of(f)
    pose, cov = update.observer if observer else update.target
    old, new = cov3_to_matrix(update.prior_covs[0 if observer else 1]), cov3_to_matrix(cov)
    try:
        carry = np.linalg.solve(old.T, new.T).T  # S_ii+ S_ii^-1
    except np.linalg.LinAlgError:  # a singular prior (a yaw known exactly): the pseudo-inverse
        carry = new @ np.linalg.pinv(old)
    with np.errstate(over="ignore", invalid="ignore"):
        for l, s in factors.items():
            if l != partner:
                carried = carry @ s
                # Past what a float holds (a prior all but singular): that correlation is taken as none, as for a
                # pair whose factors disagree, rather than kept as NaN, which would poison every later update with l.
                factors[l] = carried if np.isfinite(carried).all() else np.zeros((3, 3))
    factors[partner] = update.cross.copy() if observer else np.eye(3)
    f.pose, f.cov = pose, cov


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
    u = pair_update(observer.pose, observer.cov, factors_of(observer)[j], target.pose, target.cov,
                    factors_of(target)[i], range_m, bearing_rad, var_range_m2, var_bearing_rad2, gate_nis)
    if u.outcome is Outcome.FUSED:
        apply_pair_update(observer, u, j, observer=True)
        apply_pair_update(target, u, i, observer=False)
    return u.outcome
