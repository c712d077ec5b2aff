"""Motion and measurement models of one planar robot, in plain floats.

Model (REP-103: metres, radians, yaw counter-clockwise from the world x axis):

- State X = [x_m, y_m, yaw_rad] in the world frame.
- Control u = [v_mps, omega_radps], held constant over one interval dt_s.
- Motion g(X, u): the velocity model (Han et al., eq. 1) in its exact chord
  form, x' = x + v dt sinc(w dt / 2) cos(yaw + w dt / 2), likewise y with
  sin, yaw' = yaw + w dt. It equals the arc form for w != 0 and is the
  straight line for w == 0, with no 1/w singularity in g or its Jacobians.
- Measurement h(Xi, Xj) of robot (or landmark) j by robot i: range and
  bearing, z = [r_m, phi_rad], phi measured from i's heading.

Covariances are symmetric 3x3 matrices stored as their upper triangle,
``Cov3 = (xx, xy, xt, yy, yt, tt)``, where t is yaw. 2x2 ones likewise as
``(aa, ab, bb)``. Everything here is pure: no I/O, no globals, and no numpy
import (``wrap_angles_rad`` takes numpy arrays through their operators).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol, Sequence

TWO_PI = 2.0 * math.pi

# Below this |w dt / 2| the sinc terms switch to their Taylor series; the
# dropped terms are below 1e-18, far under float resolution of the result.
_SERIES_HALF_ANGLE = 1e-3


class Pose(NamedTuple):
    x_m: float
    y_m: float
    yaw_rad: float


class KnownLandmark(Protocol):
    """A landmark of known position: its coordinates and their standard deviations."""

    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def x_std_m(self) -> float: ...
    @property
    def y_std_m(self) -> float: ...


def landmark_cov(lm: KnownLandmark) -> tuple[float, float, float]:
    """The landmark's position covariance (xx, xy, yy)."""
    return lm.x_std_m * lm.x_std_m, 0.0, lm.y_std_m * lm.y_std_m


Cov3 = tuple[float, float, float, float, float, float]
Cov2 = tuple[float, float, float]

# Names of the upper-triangle entries of Cov3, in order, for files and messages.
COV3_FIELDS: tuple[str, ...] = ("cov_xx", "cov_xy", "cov_xt", "cov_yy", "cov_yt", "cov_tt")


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.fmod(angle_rad + math.pi, TWO_PI)
    if wrapped <= 0.0:
        wrapped += TWO_PI
    return wrapped - math.pi


def wrap_angles_rad(angles_rad: Any) -> Any:
    """``wrap_angle_rad`` for a numpy array of angles, element by element."""
    return math.pi - (math.pi - angles_rad) % TWO_PI


def rowmajor_of(cov: Cov3) -> tuple[float, ...]:
    """A covariance as the 9 row-major numbers that messages carry."""
    a, b, c, d, e, f = cov
    return (a, b, c, b, d, e, c, e, f)


def cov3_of(rowmajor: Sequence[float]) -> Cov3:
    """The upper triangle of 9 row-major numbers (as messages carry them)."""
    return (rowmajor[0], rowmajor[1], rowmajor[2], rowmajor[4], rowmajor[5], rowmajor[8])


def _sinc_and_derivative(half_angle_rad: float) -> tuple[float, float]:
    """sin(h)/h and its derivative d/dh, continuous through h = 0."""
    h = half_angle_rad
    if abs(h) < _SERIES_HALF_ANGLE:
        h2 = h * h
        return 1.0 - h2 / 6.0 + h2 * h2 / 120.0, h * (-1.0 / 3.0 + h2 / 30.0)
    s = math.sin(h)
    c = math.cos(h)
    return s / h, (h * c - s) / (h * h)


class MotionStep(NamedTuple):
    """The moved pose and the Jacobians of g at (X, u).

    G = dg/dX = [[1, 0, g_xt], [0, 1, g_yt], [0, 0, 1]].
    V = dg/du = [[v_xv, v_xw], [v_yv, v_yw], [0, v_tw]].
    """

    pose: Pose
    g_xt: float
    g_yt: float
    v_xv: float
    v_xw: float
    v_yv: float
    v_yw: float
    v_tw: float


def motion_step(pose: Pose, v_mps: float, omega_radps: float, dt_s: float) -> MotionStep:
    """Move ``pose`` by the velocity model and return g with G and V."""
    half = 0.5 * omega_radps * dt_s
    sinc, dsinc = _sinc_and_derivative(half)
    chord_m = v_mps * dt_s * sinc
    heading = pose.yaw_rad + half
    cos_h = math.cos(heading)
    sin_h = math.sin(heading)
    moved = Pose(
        pose.x_m + chord_m * cos_h,
        pose.y_m + chord_m * sin_h,
        wrap_angle_rad(pose.yaw_rad + omega_radps * dt_s),
    )
    # d(chord)/dw = v dt dsinc dt/2 and d(heading)/dw = dt/2.
    dchord_dw = v_mps * dt_s * dsinc * 0.5 * dt_s
    half_dt = 0.5 * dt_s
    return MotionStep(
        pose=moved,
        g_xt=-chord_m * sin_h,
        g_yt=chord_m * cos_h,
        v_xv=dt_s * sinc * cos_h,
        v_xw=dchord_dw * cos_h - chord_m * sin_h * half_dt,
        v_yv=dt_s * sinc * sin_h,
        v_yw=dchord_dw * sin_h + chord_m * cos_h * half_dt,
        v_tw=dt_s,
    )


def control_noise_fixed(sigma_v_mps: float, sigma_omega_radps: float) -> tuple[float, float]:
    """M = diag(sigma_v^2, sigma_w^2): white noise on each commanded sample."""
    return sigma_v_mps * sigma_v_mps, sigma_omega_radps * sigma_omega_radps


def control_noise_alpha(
    v_mps: float, omega_radps: float, alphas: tuple[float, float, float, float]
) -> tuple[float, float]:
    """Thrun's model M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2)."""
    a1, a2, a3, a4 = alphas
    v2 = v_mps * v_mps
    w2 = omega_radps * omega_radps
    return a1 * v2 + a2 * w2, a3 * v2 + a4 * w2


def control_noise_density(
    density_v: float, density_omega: float, dt_s: float
) -> tuple[float, float]:
    """M for a white-noise density (units^2 * s) averaged over dt_s.

    The variance of a mean over dt_s is density / dt_s, so the state noise
    V M V^T ~ dt_s * density no longer depends on the sample rate.
    """
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    return density_v / dt_s, density_omega / dt_s


def propagate_cov(cov: Cov3, step: MotionStep, m_v: float, m_w: float) -> Cov3:
    """Sigma' = G Sigma G^T + V M V^T with M = diag(m_v, m_w), unrolled."""
    a, b, c, d, e, f = cov
    gx = step.g_xt
    gy = step.g_yt
    cx = c + gx * f
    cy = e + gy * f
    vxv, vxw, vyv, vyw, vtw = step.v_xv, step.v_xw, step.v_yv, step.v_yw, step.v_tw
    return (
        a + gx * (c + cx) + vxv * vxv * m_v + vxw * vxw * m_w,
        b + gx * e + gy * cx + vxv * vyv * m_v + vxw * vyw * m_w,
        cx + vxw * vtw * m_w,
        d + gy * (e + cy) + vyv * vyv * m_v + vyw * vyw * m_w,
        cy + vyw * vtw * m_w,
        f + vtw * vtw * m_w,
    )


class RangeBearing(NamedTuple):
    """Predicted z = h(Xi, Xj) and the Jacobians.

    dh/dXi = [[-p_rx, -p_ry, 0], [-p_bx, -p_by, -1]] and
    dh/dXj = [[ p_rx,  p_ry, 0], [ p_bx,  p_by,  0]]:
    the target's position enters with the opposite sign of the observer's,
    and only the observer's yaw enters at all.
    """

    range_m: float
    bearing_rad: float
    p_rx: float
    p_ry: float
    p_bx: float
    p_by: float


def range_bearing(observer: Pose, target_x_m: float, target_y_m: float) -> RangeBearing:
    """Range and bearing from ``observer`` to a point, with Jacobians.

    Raises ValueError when the two positions coincide, where the bearing and
    the Jacobians are undefined.
    """
    dx = target_x_m - observer.x_m
    dy = target_y_m - observer.y_m
    q = dx * dx + dy * dy
    if q <= 1e-18:
        raise ValueError("range-bearing is undefined for coincident positions")
    r = math.sqrt(q)
    return RangeBearing(
        range_m=r,
        bearing_rad=wrap_angle_rad(math.atan2(dy, dx) - observer.yaw_rad),
        p_rx=dx / r,
        p_ry=dy / r,
        p_bx=-dy / q,
        p_by=dx / q,
    )
