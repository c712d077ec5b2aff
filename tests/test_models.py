"""The motion and measurement models: Jacobians, continuity, angle wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.models import (
    Pose,
    control_noise_alpha,
    control_noise_density,
    control_noise_fixed,
    motion_step,
    range_bearing,
    wrap_angle_rad,
)
from agent.joint import motion_jacobians, observer_jacobian, target_jacobian

coord = st.floats(-20.0, 20.0)
yaw = st.floats(-math.pi, math.pi)
speed = st.floats(-1.0, 1.0)
turn = st.one_of(st.floats(-3.0, 3.0), st.floats(-1e-6, 1e-6), st.just(0.0))
dt = st.floats(0.001, 1.0)


def _g(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    return np.array(motion_step(Pose(*x), u[0], u[1], dt_s).pose)


def _numeric_jacobian(f, x0: np.ndarray, eps: float = 1e-6, angle_rows: tuple[int, ...] = ()) -> np.ndarray:
    cols = []
    for k in range(len(x0)):
        d = np.zeros_like(x0)
        d[k] = eps
        diff = f(x0 + d) - f(x0 - d)
        for r in angle_rows:
            diff[r] = wrap_angle_rad(diff[r])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


@settings(max_examples=300, deadline=None)
@given(coord, coord, yaw, speed, turn, dt)
def test_motion_jacobians_match_finite_differences(x, y, t, v, w, dt_s):
    step = motion_step(Pose(x, y, t), v, w, dt_s)
    g, vj = motion_jacobians(step)
    xs = np.array([x, y, t])
    us = np.array([v, w])
    g_num = _numeric_jacobian(lambda s: _g(s, us, dt_s), xs, angle_rows=(2,))
    v_num = _numeric_jacobian(lambda u: _g(xs, u, dt_s), us, angle_rows=(2,))
    np.testing.assert_allclose(g, g_num, atol=1e-7)
    np.testing.assert_allclose(vj, v_num, atol=1e-7)


@settings(max_examples=300, deadline=None)
@given(coord, coord, yaw, coord, coord)
def test_range_bearing_jacobians_match_finite_differences(x, y, t, tx, ty):
    if math.hypot(tx - x, ty - y) < 0.5:
        tx += 1.0
    rb = range_bearing(Pose(x, y, t), tx, ty)

    def h_obs(s):
        r = range_bearing(Pose(*s), tx, ty)
        return np.array([r.range_m, r.bearing_rad])

    def h_tgt(s):
        r = range_bearing(Pose(x, y, t), s[0], s[1])
        return np.array([r.range_m, r.bearing_rad])

    hi_num = _numeric_jacobian(h_obs, np.array([x, y, t]), angle_rows=(1,))
    hj_num = _numeric_jacobian(lambda s: h_tgt(s[:2]), np.array([tx, ty, 0.0]), angle_rows=(1,))
    np.testing.assert_allclose(observer_jacobian(rb), hi_num, atol=1e-6)
    np.testing.assert_allclose(target_jacobian(rb), hj_num, atol=1e-6)


def test_range_bearing_values():
    rb = range_bearing(Pose(1.0, 1.0, math.pi / 2), 1.0, 3.0)
    assert rb.range_m == pytest.approx(2.0)
    assert rb.bearing_rad == pytest.approx(0.0, abs=1e-15)
    rb = range_bearing(Pose(0.0, 0.0, 0.0), -1.0, 0.0)
    assert abs(rb.bearing_rad) == pytest.approx(math.pi)
    with pytest.raises(ValueError):
        range_bearing(Pose(1.0, 2.0, 0.0), 1.0, 2.0)


def test_straight_line_limit_is_continuous():
    pose = Pose(0.3, -1.2, 0.7)
    at_zero = motion_step(pose, 0.2, 0.0, 0.05)
    near_zero = motion_step(pose, 0.2, 1e-10, 0.05)
    for a, b in zip(at_zero, near_zero):
        a_vals = a if isinstance(a, tuple) else (a,)
        b_vals = b if isinstance(b, tuple) else (b,)
        np.testing.assert_allclose(a_vals, b_vals, rtol=0, atol=1e-11)
    # At w = 0 the robot moves v dt along its heading.
    assert at_zero.pose.x_m == pytest.approx(0.3 + 0.01 * math.cos(0.7), abs=1e-15)
    assert at_zero.pose.y_m == pytest.approx(-1.2 + 0.01 * math.sin(0.7), abs=1e-15)


@pytest.mark.parametrize("w", [1e-4, 1e-3, 0.0021, 0.5, -2.0, 7.0])
def test_chord_form_equals_arc_form(w):
    x, y, t, v, dt_s = 1.0, 2.0, 0.4, 0.3, 0.05
    p = motion_step(Pose(x, y, t), v, w, dt_s).pose
    r = v / w
    assert p.x_m == pytest.approx(x - r * math.sin(t) + r * math.sin(t + w * dt_s), abs=1e-12)
    assert p.y_m == pytest.approx(y + r * math.cos(t) - r * math.cos(t + w * dt_s), abs=1e-12)
    assert p.yaw_rad == pytest.approx(t + w * dt_s)


def test_series_switch_is_smooth():
    """Across the Taylor-series threshold, g and V agree to float precision."""
    pose = Pose(0.0, 0.0, 0.3)
    dt_s = 0.05
    w_switch = 2 * 1e-3 / dt_s
    below = motion_step(pose, 0.4, w_switch * (1 - 1e-9), dt_s)
    above = motion_step(pose, 0.4, w_switch * (1 + 1e-9), dt_s)
    np.testing.assert_allclose(below.pose, above.pose, atol=1e-12)
    np.testing.assert_allclose(below[1:], above[1:], atol=1e-12)


@pytest.mark.parametrize(
    "angle, expected",
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (-3 * math.pi, math.pi),
        (math.pi + 0.1, -math.pi + 0.1),
        (-math.pi - 0.1, math.pi - 0.1),
        (2 * math.pi, 0.0),
        (100.0, 100.0 - 32 * math.pi),
    ],
)
def test_wrap_angle(angle, expected):
    assert wrap_angle_rad(angle) == pytest.approx(expected, abs=1e-12)


@given(st.floats(-1e4, 1e4))
def test_wrap_angle_range(a):
    w = wrap_angle_rad(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_yaw_wraps_across_pi_in_motion():
    p = motion_step(Pose(0.0, 0.0, math.pi - 0.01), 0.0, 1.0, 0.05).pose
    assert p.yaw_rad == pytest.approx(-math.pi + 0.04)


def test_control_noise_models():
    assert control_noise_fixed(0.01, 0.05) == pytest.approx((1e-4, 2.5e-3))
    assert control_noise_alpha(2.0, 0.5, (0.1, 0.2, 0.3, 0.4)) == pytest.approx((0.45, 1.3))
    with pytest.raises(ValueError):
        control_noise_density(1e-4, 1e-3, 0.0)


def test_density_noise_does_not_depend_on_the_sample_rate():
    """One second of motion grows the covariance alike at 10 Hz and at 100 Hz."""
    from agent.ekf import predict

    def covariance_after_1s(dt_s):
        pose, cov = Pose(0.0, 0.0, 0.0), (0.0,) * 6
        for _ in range(round(1.0 / dt_s)):
            pose, cov = predict(pose, cov, 0.3, 0.0, dt_s, *control_noise_density(1e-3, 1e-3, dt_s))
        return cov

    slow, fast = covariance_after_1s(0.1), covariance_after_1s(0.01)
    assert fast[5] == pytest.approx(slow[5], rel=1e-9)  # yaw variance: q_w * 1 s
    assert fast[0] == pytest.approx(slow[0], rel=0.05)  # along-track
