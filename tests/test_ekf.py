"""EKF steps: unrolled floats against the numpy matrix form, gating, and
symmetric positive definite covariances under long random sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.ekf import CHI2_2DOF_99, Outcome, predict, update_range_bearing
from agent.joint import (
    cov3_to_matrix,
    joseph_update,
    motion_jacobians,
    observer_jacobian,
    predict_blocks,
    target_jacobian,
)
from agent.models import Pose, motion_step, range_bearing, wrap_angle_rad


def _random_cov(rng: np.random.Generator, scale: float = 0.1) -> tuple:
    a = rng.standard_normal((3, 3)) * scale
    m = a @ a.T + np.eye(3) * 1e-6
    return (m[0, 0], m[0, 1], m[0, 2], m[1, 1], m[1, 2], m[2, 2])


@pytest.mark.parametrize("seed", range(20))
def test_predict_matches_matrix_form(seed):
    rng = np.random.default_rng(seed)
    pose = Pose(*rng.uniform(-5, 5, 2), rng.uniform(-3, 3))
    cov = _random_cov(rng)
    v, w, dt_s = rng.uniform(-1, 1), rng.uniform(-2, 2), 0.05
    m_v, m_w = 1e-4, 2.5e-3
    new_pose, new_cov = predict(pose, cov, v, w, dt_s, m_v, m_w)
    g, vj = motion_jacobians(motion_step(pose, v, w, dt_s))
    expected = g @ cov3_to_matrix(cov) @ g.T + vj @ np.diag([m_v, m_w]) @ vj.T
    np.testing.assert_allclose(cov3_to_matrix(new_cov), expected, rtol=1e-12, atol=1e-15)
    # The joint form applied to a single robot gives the same.
    x = np.array(pose, dtype=float)
    p = cov3_to_matrix(cov)
    predict_blocks(x, p, 0, motion_step(pose, v, w, dt_s), m_v, m_w)
    np.testing.assert_allclose(x, new_pose, rtol=0, atol=1e-15)
    np.testing.assert_allclose(p, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("seed", range(20))
def test_update_matches_matrix_form(seed):
    """Unrolled update == joint numpy update of [observer, partner] where the
    partner's block is uncorrelated, restricted to the observer."""
    rng = np.random.default_rng(100 + seed)
    pose = Pose(*rng.uniform(-5, 5, 2), rng.uniform(-3, 3))
    cov = _random_cov(rng, 0.05)
    partner = Pose(*(np.array(pose[:2]) + rng.uniform(1, 4, 2) * rng.choice([-1, 1], 2)), 0.3)
    partner_cov = _random_cov(rng, 0.05)
    rb_true = range_bearing(pose, partner.x_m, partner.y_m)
    z_r = rb_true.range_m + rng.normal(0, 0.05)
    z_b = wrap_angle_rad(rb_true.bearing_rad + rng.normal(0, 0.05))
    var_r, var_b = 0.01**2, 0.02**2
    pc = partner_cov
    c = update_range_bearing(
        pose, cov, partner.x_m, partner.y_m, (pc[0], pc[1], pc[3]), z_r, z_b, var_r, var_b, gate_nis=1e9
    )
    assert c.outcome is Outcome.FUSED
    # Matrix form: observer-only update with R = Hj Sj Hj^T + Q, Joseph form.
    rb = range_bearing(pose, partner.x_m, partner.y_m)
    hi, hj = observer_jacobian(rb), target_jacobian(rb)
    r = hj @ cov3_to_matrix(partner_cov) @ hj.T + np.diag([var_r, var_b])
    x = np.array(pose, dtype=float)
    p = cov3_to_matrix(cov)
    nu = np.array([z_r - rb.range_m, wrap_angle_rad(z_b - rb.bearing_rad)])
    outcome, nis = joseph_update(x, p, hi, nu, r, 1e9, [2])
    assert outcome is Outcome.FUSED
    np.testing.assert_allclose(c.pose, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov3_to_matrix(c.cov), p, rtol=1e-10, atol=1e-15)
    assert c.nis == pytest.approx(nis, rel=1e-10)


def test_update_with_bearing_across_pi_uses_the_short_way():
    """A measured bearing just past +pi and a predicted one just past -pi
    differ by a small angle, not by 2 pi."""
    pose = Pose(0.0, 0.0, 0.0)
    cov = (0.01, 0.0, 0.0, 0.01, 0.0, 0.01)
    target = (-2.0, -0.002)  # predicted bearing is about -pi + 0.001
    z_b = math.pi - 0.001
    c = update_range_bearing(pose, cov, *target, (0.0, 0.0, 0.0), 2.0, z_b, 1e-4, 1e-4)
    assert c.outcome is Outcome.FUSED
    assert c.nis < 1.0
    assert abs(c.pose.yaw_rad) < 0.01


def test_gating_rejects_outliers_and_keeps_the_prior():
    pose = Pose(0.0, 0.0, 0.0)
    cov = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)
    good = update_range_bearing(pose, cov, 3.0, 0.0, (0.0, 0.0, 0.0), 3.005, 0.0, 1e-4, 1e-4)
    bad = update_range_bearing(pose, cov, 3.0, 0.0, (0.0, 0.0, 0.0), 3.5, 0.0, 1e-4, 1e-4)
    assert good.outcome is Outcome.FUSED and good.nis < CHI2_2DOF_99
    assert bad.outcome is Outcome.GATED and bad.nis > CHI2_2DOF_99
    assert bad.pose == pose and bad.cov == cov


def test_update_shrinks_uncertainty_and_partner_uncertainty_counts():
    pose = Pose(0.0, 0.0, 0.0)
    cov = (0.04, 0.0, 0.0, 0.04, 0.0, 0.01)
    sharp = update_range_bearing(pose, cov, 2.0, 1.0, (0.0, 0.0, 0.0), 2.236, 0.46, 1e-4, 1e-4)
    vague = update_range_bearing(pose, cov, 2.0, 1.0, (0.02, 0.0, 0.02), 2.236, 0.46, 1e-4, 1e-4)
    trace = lambda c: c[0] + c[3] + c[5]  # noqa: E731
    assert trace(sharp.cov) < trace(vague.cov) < trace(cov)


def _is_spd(c: tuple) -> bool:
    return bool(np.all(np.linalg.eigvalsh(cov3_to_matrix(c)) > 0))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_covariance_stays_spd_over_thousands_of_steps(seed):
    """2000 random predicts and updates, including tiny and huge noise,
    near-zero turn rates and extreme partner covariances."""
    rng = np.random.default_rng(seed)
    pose = Pose(0.0, 0.0, 0.0)
    cov = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)
    for _ in range(2000):
        if rng.random() < 0.6:
            w = rng.choice([0.0, 1e-12, rng.normal(0, 2)])
            pose, cov = predict(pose, cov, rng.normal(0, 0.5), w, rng.uniform(0.001, 0.5),
                                10 ** rng.uniform(-10, -1), 10 ** rng.uniform(-10, -1))
        else:
            d = rng.uniform(0.2, 10)
            a = rng.uniform(-math.pi, math.pi)
            tx, ty = pose.x_m + d * math.cos(a), pose.y_m + d * math.sin(a)
            s = 10 ** rng.uniform(-8, 0)
            pc = (s, 0.3 * s * rng.uniform(-1, 1), s * rng.uniform(0.5, 2))
            c = update_range_bearing(pose, cov, tx, ty, pc, d + rng.normal(0, 0.01),
                                     wrap_angle_rad(a - pose.yaw_rad + rng.normal(0, 0.01)),
                                     10 ** rng.uniform(-8, -2), 10 ** rng.uniform(-8, -2), 1e12)
            pose, cov = c.pose, c.cov
        assert _is_spd(cov), cov
        assert -math.pi < pose.yaw_rad <= math.pi


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_joint_covariance_stays_symmetric_and_spd(seed):
    rng = np.random.default_rng(seed)
    n = 3
    x = rng.uniform(-5, 5, 3 * n)
    p = np.eye(3 * n) * 1e-3
    for _ in range(500):
        i, j = rng.choice(n, 2, replace=False)
        pose_i = Pose(*x[3 * i : 3 * i + 3])
        predict_blocks(x, p, i, motion_step(pose_i, 0.2, rng.normal(0, 1), 0.05), 1e-4, 2.5e-3)
        if np.hypot(*(x[3 * j : 3 * j + 2] - x[3 * i : 3 * i + 2])) < 1e-3:
            continue
        rb = range_bearing(Pose(*x[3 * i : 3 * i + 3]), x[3 * j], x[3 * j + 1])
        h = np.zeros((2, 3 * n))
        h[:, 3 * i : 3 * i + 3] = observer_jacobian(rb)
        h[:, 3 * j : 3 * j + 3] = target_jacobian(rb)
        joseph_update(x, p, h, rng.normal(0, 0.01, 2), np.diag([1e-4, 1e-4]), 1e12, [2, 5, 8])
        assert np.array_equal(p, p.T)
        assert np.all(np.linalg.eigvalsh(p) > 0)
