"""The C-EKF kernels: the EKF steps in numpy matrix form, for a joint state of many robots.

The centralized reference (C-EKF) stacks all N robot poses into one state
of size 3N with a full covariance, so it keeps the cross-correlations that
the decentralized filter drops. The single-robot case of these functions is
the matrix form of ``agent.ekf``; the tests check that the two agree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.ekf import Outcome
from agent.models import Cov3, MotionStep, Pose, RangeBearing, cov3_of, range_bearing, rowmajor_of, wrap_angle_rad

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]

# Index of each pose component inside one robot's 3-block.
IX, IY, IYAW = 0, 1, 2


def cov3_to_matrix(cov: Cov3) -> Mat:
    return np.array(rowmajor_of(cov), dtype=float).reshape(3, 3)


def matrix_to_cov3(m: Mat) -> Cov3:
    """Upper triangle of a 3x3 block, symmetrized."""
    s = 0.5 * (m + m.T)
    return cov3_of([float(v) for v in s.ravel()])


def motion_jacobians(step: MotionStep) -> tuple[Mat, Mat]:
    """G (3x3) and V (3x2) of a motion step as matrices."""
    g = np.array([[1.0, 0.0, step.g_xt], [0.0, 1.0, step.g_yt], [0.0, 0.0, 1.0]])
    v = np.array([[step.v_xv, step.v_xw], [step.v_yv, step.v_yw], [0.0, step.v_tw]])
    return g, v


def observer_jacobian(rb: RangeBearing) -> Mat:
    """dh/dX_observer, 2x3."""
    return np.array([[-rb.p_rx, -rb.p_ry, 0.0], [-rb.p_bx, -rb.p_by, -1.0]])


def target_jacobian(rb: RangeBearing) -> Mat:
    """dh/dX_target, 2x3 (its yaw column is zero)."""
    return np.array([[rb.p_rx, rb.p_ry, 0.0], [rb.p_bx, rb.p_by, 0.0]])


def pose_of(x: Vec, robot_index: int) -> Pose:
    k = 3 * robot_index
    return Pose(float(x[k + IX]), float(x[k + IY]), float(x[k + IYAW]))


def predict_blocks(
    x: Vec, p: Mat, robot_index: int, step: MotionStep, m_v: float, m_w: float
) -> None:
    """Apply one robot's motion step to the joint state, in place.

    F is the identity except for that robot's block G, so F P F^T touches
    only its rows and columns: the cross-covariances move with it.
    """
    k = 3 * robot_index
    blk = slice(k, k + 3)
    g, v = motion_jacobians(step)
    x[blk] = step.pose
    p[blk, :] = g @ p[blk, :]
    p[:, blk] = p[:, blk] @ g.T
    p[blk, blk] += v @ np.diag([m_v, m_w]) @ v.T


def positive_definite(s: Mat) -> bool:
    """Sylvester's criterion: every leading principal minor of the symmetric ``s``
    is > 0. A range-bearing S is 2x2: its minors in closed form."""
    if len(s) == 2:
        a, b, d = float(s[0, 0]), float(s[0, 1]), float(s[1, 1])
        return a > 0.0 and a * d - b * b > 0.0
    return bool(s[0, 0] > 0.0) and all(np.linalg.det(s[:k, :k]) > 0.0 for k in range(2, len(s) + 1))


def joseph_update(
    x: Vec,
    p: Mat,
    h: Mat,
    innovation: Vec,
    r: Mat,
    gate_nis: float,
    yaw_indices: list[int],
) -> tuple[Outcome, float]:
    """Generic EKF update in Joseph form, in place; returns outcome and NIS.

    DEGENERATE, with nothing changed, if the innovation covariance S is not
    positive definite (or not finite): no update exists then.
    """
    ph_t = p @ h.T
    s = h @ ph_t + r
    if not (np.isfinite(s).all() and positive_definite(s)):
        return Outcome.DEGENERATE, float("nan")
    try:
        s_inv = np.linalg.inv(s)
    except np.linalg.LinAlgError:  # positive definite by its minors, singular in floating point
        return Outcome.DEGENERATE, float("nan")
    nis = float(innovation @ s_inv @ innovation)
    if not np.isfinite(nis):
        return Outcome.DEGENERATE, nis
    if nis > gate_nis:
        return Outcome.GATED, nis
    k = ph_t @ s_inv
    new_x = x + k @ innovation
    a = np.eye(len(x)) - k @ h
    new_p = a @ p @ a.T + k @ r @ k.T
    new_p = 0.5 * new_p + 0.5 * new_p.T
    if not (np.all(np.isfinite(new_x)) and np.all(np.isfinite(new_p))):
        return Outcome.DEGENERATE, nis  # the update overflowed: keep the prior
    for i in yaw_indices:
        new_x[i] = wrap_angle_rad(float(new_x[i]))
    x[:] = new_x
    p[:, :] = new_p
    return Outcome.FUSED, nis


def update_detection(
    x: Vec,
    p: Mat,
    observer_index: int,
    target_index: int,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float,
) -> Outcome:
    """One robot-robot range-bearing detection fused into the joint state, in place.

    Both robots' blocks (and their cross-covariances) move. The bearing
    innovation is wrapped to (-pi, pi]. DEGENERATE, with nothing changed,
    when the two positions coincide or S is not positive definite.
    """
    i, j = observer_index, target_index
    try:
        rb = range_bearing(pose_of(x, i), float(x[3 * j + IX]), float(x[3 * j + IY]))
    except ValueError:
        return Outcome.DEGENERATE
    n = len(x)
    h = np.zeros((2, n))
    h[:, 3 * i : 3 * i + 3] = observer_jacobian(rb)
    h[:, 3 * j : 3 * j + 3] = target_jacobian(rb)
    innovation = np.array([range_m - rb.range_m, wrap_angle_rad(bearing_rad - rb.bearing_rad)])
    yaw_indices = list(range(IYAW, n, 3))
    outcome, _ = joseph_update(x, p, h, innovation, np.diag([var_range_m2, var_bearing_rad2]), gate_nis, yaw_indices)
    return outcome


def update_landmark(
    x: Vec,
    p: Mat,
    observer_index: int,
    landmark_x_m: float,
    landmark_y_m: float,
    landmark_cov_xy: tuple[float, float, float],
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float,
) -> Outcome:
    """One landmark detection fused into the joint state, in place.

    Only the observer's block enters h; every block correlated with it moves.
    The landmark's position uncertainty is measurement noise:
    R = Hl Sigma_l Hl^T + Q.
    """
    i = observer_index
    try:
        rb = range_bearing(pose_of(x, i), landmark_x_m, landmark_y_m)
    except ValueError:
        return Outcome.DEGENERATE
    n = len(x)
    h = np.zeros((2, n))
    h[:, 3 * i : 3 * i + 3] = observer_jacobian(rb)
    hl = target_jacobian(rb)[:, :2]
    a, b, d = landmark_cov_xy
    r = hl @ np.array([[a, b], [b, d]]) @ hl.T + np.diag([var_range_m2, var_bearing_rad2])
    innovation = np.array([range_m - rb.range_m, wrap_angle_rad(bearing_rad - rb.bearing_rad)])
    outcome, _ = joseph_update(x, p, h, innovation, r, gate_nis, list(range(IYAW, n, 3)))
    return outcome
