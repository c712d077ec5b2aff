"""EKF predict and range-bearing update for one 3-state robot, unrolled.

The partner of an update (another robot, or a landmark) is uncertain in its
position only: its yaw does not enter h. Under the paper's assumption that
the two beliefs are independent, the partner's uncertainty is measurement
noise for the observer, R = Hj Sigma_j Hj^T + Q.

Plain floats are used on purpose: for 3x3 maths they are several times
faster than numpy (see scripts/bench_core.py). ``agent.joint`` holds
the same steps in numpy matrix form; the tests prove the two agree.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import NamedTuple

from agent.models import (
    Cov2,
    Cov3,
    Pose,
    motion_step,
    propagate_cov,
    range_bearing,
    wrap_angle_rad,
)
from protocol.messages import is_psd3

# chi-square(2) 99 % quantile: the default innovation gate.
CHI2_2DOF_99 = 9.210340371976184
# chi-square(2) 99.9 % quantile: the gate for real logs, whose errors have heavy tails.
CHI2_2DOF_999 = 13.815510557964274


class Outcome(str, Enum):
    FUSED = "fused"
    GATED = "gated"  # the innovation failed the gate
    DEGENERATE = "degenerate"  # no update exists: coincident positions, or S not positive definite


class Correction(NamedTuple):
    """Result of one measurement update. Unless FUSED, pose and cov are the prior.

    ``transition``: A = I - K H of the corrected state, row-major, when FUSED
    (the new covariance is A Sigma A^T + K R K^T): a fusion rule that splits
    the covariance into parts carries each part through it.
    """

    pose: Pose
    cov: Cov3
    outcome: Outcome
    nis: float
    transition: tuple[float, ...] | None = None


def predict(
    pose: Pose, cov: Cov3, v_mps: float, omega_radps: float, dt_s: float, m_v: float, m_w: float
) -> tuple[Pose, Cov3]:
    """One velocity-model prediction with control noise M = diag(m_v, m_w)."""
    step = motion_step(pose, v_mps, omega_radps, dt_s)
    return step.pose, propagate_cov(cov, step, m_v, m_w)


def position_block(cov: Cov3) -> Cov2:
    """The (x, y) block of a pose covariance."""
    return cov[0], cov[1], cov[3]


def update_range_bearing(
    pose: Pose,
    cov: Cov3,
    target_x_m: float,
    target_y_m: float,
    target_cov_xy: Cov2,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float = CHI2_2DOF_99,
) -> Correction:
    """Correct ``pose`` with a range-bearing measurement of an uncertain point.

    The bearing innovation is wrapped to (-pi, pi]. A measurement whose
    normalized innovation squared exceeds ``gate_nis`` leaves the belief as
    it is and returns GATED. Where no update exists (the two positions
    coincide, so the bearing is undefined, or the innovation covariance is
    not positive definite or not finite) it returns DEGENERATE, also with
    the belief unchanged: the caller counts it and carries on. The covariance is updated in Joseph form: the
    short form (I - K H) Sigma loses symmetry and definiteness to rounding
    after many updates, the Joseph form keeps both.
    """
    try:
        rb = range_bearing(pose, target_x_m, target_y_m)
    except ValueError:
        return Correction(pose, cov, Outcome.DEGENERATE, math.nan)
    prx, pry, pbx, pby = rb.p_rx, rb.p_ry, rb.p_bx, rb.p_by
    a, b, c, d, e, f = cov
    # Columns of Sigma H^T. H's rows are -(prx, pry, 0) and -(pbx, pby, 1).
    h0x = -(a * prx + b * pry)
    h0y = -(b * prx + d * pry)
    h0t = -(c * prx + e * pry)
    h1x = -(a * pbx + b * pby + c)
    h1y = -(b * pbx + d * pby + e)
    h1t = -(c * pbx + e * pby + f)
    # R = Hj Sigma_j Hj^T + Q.
    ja, jb, jd = target_cov_xy
    r00 = prx * prx * ja + 2.0 * prx * pry * jb + pry * pry * jd + var_range_m2
    r01 = prx * pbx * ja + (prx * pby + pry * pbx) * jb + pry * pby * jd
    r11 = pbx * pbx * ja + 2.0 * pbx * pby * jb + pby * pby * jd + var_bearing_rad2
    s00 = -(prx * h0x + pry * h0y) + r00
    s01 = -(prx * h1x + pry * h1y) + r01
    s11 = -(pbx * h1x + pby * h1y + h1t) + r11
    det = s00 * s11 - s01 * s01
    if not (s00 > 0.0 and det > 0.0 and math.isfinite(det)):
        return Correction(pose, cov, Outcome.DEGENERATE, math.nan)
    i00 = s11 / det
    i01 = -s01 / det
    i11 = s00 / det
    nu_r = range_m - rb.range_m
    nu_b = wrap_angle_rad(bearing_rad - rb.bearing_rad)
    nis = nu_r * (i00 * nu_r + i01 * nu_b) + nu_b * (i01 * nu_r + i11 * nu_b)
    if not math.isfinite(nis):
        return Correction(pose, cov, Outcome.DEGENERATE, nis)
    if nis > gate_nis:
        return Correction(pose, cov, Outcome.GATED, nis)
    # K = Sigma H^T S^-1, rows for x, y, yaw.
    kx0 = h0x * i00 + h1x * i01
    kx1 = h0x * i01 + h1x * i11
    ky0 = h0y * i00 + h1y * i01
    ky1 = h0y * i01 + h1y * i11
    kt0 = h0t * i00 + h1t * i01
    kt1 = h0t * i01 + h1t * i11
    new_pose = Pose(
        pose.x_m + kx0 * nu_r + kx1 * nu_b,
        pose.y_m + ky0 * nu_r + ky1 * nu_b,
        wrap_angle_rad(pose.yaw_rad + kt0 * nu_r + kt1 * nu_b),
    )
    # A = I - K H, with H's rows -(prx, pry, 0) and -(pbx, pby, 1).
    a00 = 1.0 + kx0 * prx + kx1 * pbx
    a01 = kx0 * pry + kx1 * pby
    a02 = kx1
    a10 = ky0 * prx + ky1 * pbx
    a11 = 1.0 + ky0 * pry + ky1 * pby
    a12 = ky1
    a20 = kt0 * prx + kt1 * pbx
    a21 = kt0 * pry + kt1 * pby
    a22 = 1.0 + kt1
    # B = A Sigma, then A Sigma A^T + K R K^T.
    b00 = a00 * a + a01 * b + a02 * c
    b01 = a00 * b + a01 * d + a02 * e
    b02 = a00 * c + a01 * e + a02 * f
    b10 = a10 * a + a11 * b + a12 * c
    b11 = a10 * b + a11 * d + a12 * e
    b12 = a10 * c + a11 * e + a12 * f
    b20 = a20 * a + a21 * b + a22 * c
    b21 = a20 * b + a21 * d + a22 * e
    b22 = a20 * c + a21 * e + a22 * f
    # K R rows.
    qx0 = kx0 * r00 + kx1 * r01
    qx1 = kx0 * r01 + kx1 * r11
    qy0 = ky0 * r00 + ky1 * r01
    qy1 = ky0 * r01 + ky1 * r11
    qt0 = kt0 * r00 + kt1 * r01
    qt1 = kt0 * r01 + kt1 * r11
    new_cov = (
        b00 * a00 + b01 * a01 + b02 * a02 + qx0 * kx0 + qx1 * kx1,
        b00 * a10 + b01 * a11 + b02 * a12 + qx0 * ky0 + qx1 * ky1,
        b00 * a20 + b01 * a21 + b02 * a22 + qx0 * kt0 + qx1 * kt1,
        b10 * a10 + b11 * a11 + b12 * a12 + qy0 * ky0 + qy1 * ky1,
        b10 * a20 + b11 * a21 + b12 * a22 + qy0 * kt0 + qy1 * kt1,
        b20 * a20 + b21 * a21 + b22 * a22 + qt0 * kt0 + qt1 * kt1,
    )
    # A prior far wider than any real one (say 1e100 m^2) can round the result out
    # of the covariances a message may carry: keep the prior then, as for S.
    # NaN and infinity carry through a sum: one test for all nine numbers.
    if not (math.isfinite(sum(new_pose) + sum(new_cov)) and is_psd3(*new_cov)):
        return Correction(pose, cov, Outcome.DEGENERATE, nis)
    return Correction(new_pose, new_cov, Outcome.FUSED, nis, (a00, a01, a02, a10, a11, a12, a20, a21, a22))


def update_as_target(
    pose: Pose,
    cov: Cov3,
    observer: Pose,
    observer_cov: Cov3,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    gate_nis: float = CHI2_2DOF_99,
) -> Correction:
    """Correct the belief of the robot that was *seen*, with the observer's
    belief as given: z = h(observer, target) as in ``update_range_bearing``,
    but the state corrected is the target's.

    Only the target's position enters h from its side (dh/dXj = [[prx, pry, 0],
    [pbx, pby, 0]]); the observer's whole pose, yaw included, is independent
    noise: R = Hi Sigma_i Hi^T + Q. Same gate, same Joseph form, same
    DEGENERATE cases as ``update_range_bearing``.
    """
    try:
        rb = range_bearing(observer, pose.x_m, pose.y_m)
    except ValueError:
        return Correction(pose, cov, Outcome.DEGENERATE, math.nan)
    prx, pry, pbx, pby = rb.p_rx, rb.p_ry, rb.p_bx, rb.p_by
    a, b, c, d, e, f = cov
    # Columns of Sigma_j Hj^T.
    h0x = a * prx + b * pry
    h0y = b * prx + d * pry
    h0t = c * prx + e * pry
    h1x = a * pbx + b * pby
    h1y = b * pbx + d * pby
    h1t = c * pbx + e * pby
    # R = Hi Sigma_i Hi^T + Q, Hi's rows -(prx, pry, 0) and -(pbx, pby, 1).
    oa, ob, oc, od, oe, of = observer_cov
    r00 = prx * prx * oa + 2.0 * prx * pry * ob + pry * pry * od + var_range_m2
    r01 = prx * (pbx * oa + pby * ob + oc) + pry * (pbx * ob + pby * od + oe)
    r11 = (pbx * pbx * oa + 2.0 * pbx * pby * ob + pby * pby * od + 2.0 * (pbx * oc + pby * oe) + of
           + var_bearing_rad2)
    s00 = prx * h0x + pry * h0y + r00
    s01 = prx * h1x + pry * h1y + r01
    s11 = pbx * h1x + pby * h1y + r11
    det = s00 * s11 - s01 * s01
    if not (s00 > 0.0 and det > 0.0 and math.isfinite(det)):
        return Correction(pose, cov, Outcome.DEGENERATE, math.nan)
    i00 = s11 / det
    i01 = -s01 / det
    i11 = s00 / det
    nu_r = range_m - rb.range_m
    nu_b = wrap_angle_rad(bearing_rad - rb.bearing_rad)
    nis = nu_r * (i00 * nu_r + i01 * nu_b) + nu_b * (i01 * nu_r + i11 * nu_b)
    if not math.isfinite(nis):
        return Correction(pose, cov, Outcome.DEGENERATE, nis)
    if nis > gate_nis:
        return Correction(pose, cov, Outcome.GATED, nis)
    kx0 = h0x * i00 + h1x * i01
    kx1 = h0x * i01 + h1x * i11
    ky0 = h0y * i00 + h1y * i01
    ky1 = h0y * i01 + h1y * i11
    kt0 = h0t * i00 + h1t * i01
    kt1 = h0t * i01 + h1t * i11
    new_pose = Pose(
        pose.x_m + kx0 * nu_r + kx1 * nu_b,
        pose.y_m + ky0 * nu_r + ky1 * nu_b,
        wrap_angle_rad(pose.yaw_rad + kt0 * nu_r + kt1 * nu_b),
    )
    # A = I - K Hj.
    a00 = 1.0 - kx0 * prx - kx1 * pbx
    a01 = -kx0 * pry - kx1 * pby
    a10 = -ky0 * prx - ky1 * pbx
    a11 = 1.0 - ky0 * pry - ky1 * pby
    a20 = -kt0 * prx - kt1 * pbx
    a21 = -kt0 * pry - kt1 * pby
    # B = A Sigma (A's third column is (0, 0, 1)), then A Sigma A^T + K R K^T.
    b00 = a00 * a + a01 * b
    b01 = a00 * b + a01 * d
    b02 = a00 * c + a01 * e
    b10 = a10 * a + a11 * b
    b11 = a10 * b + a11 * d
    b12 = a10 * c + a11 * e
    b20 = a20 * a + a21 * b + c
    b21 = a20 * b + a21 * d + e
    b22 = a20 * c + a21 * e + f
    qx0 = kx0 * r00 + kx1 * r01
    qx1 = kx0 * r01 + kx1 * r11
    qy0 = ky0 * r00 + ky1 * r01
    qy1 = ky0 * r01 + ky1 * r11
    qt0 = kt0 * r00 + kt1 * r01
    qt1 = kt0 * r01 + kt1 * r11
    new_cov = (
        b00 * a00 + b01 * a01 + qx0 * kx0 + qx1 * kx1,
        b00 * a10 + b01 * a11 + qx0 * ky0 + qx1 * ky1,
        b00 * a20 + b01 * a21 + b02 + qx0 * kt0 + qx1 * kt1,
        b10 * a10 + b11 * a11 + qy0 * ky0 + qy1 * ky1,
        b10 * a20 + b11 * a21 + b12 + qy0 * kt0 + qy1 * kt1,
        b20 * a20 + b21 * a21 + b22 + qt0 * kt0 + qt1 * kt1,
    )
    if not (math.isfinite(sum(new_pose) + sum(new_cov)) and is_psd3(*new_cov)):
        return Correction(pose, cov, Outcome.DEGENERATE, nis)
    return Correction(new_pose, new_cov, Outcome.FUSED, nis, (a00, a01, 0.0, a10, a11, 0.0, a20, a21, 1.0))
