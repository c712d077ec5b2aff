"""Metrics: names say what they compute; chi-square quantiles without scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmloc.eval.metrics import anees_bounds, chi2_cdf, chi2_ppf, errors, summarize, wrap_angles_rad


@pytest.mark.parametrize("q", [0.01, 0.025, 0.5, 0.95, 0.975, 0.99])
def test_chi2_ppf_two_dof_closed_form(q):
    assert chi2_ppf(q, 2) == pytest.approx(-2 * math.log(1 - q), rel=1e-9)


@pytest.mark.parametrize(
    "q, dof, expected",
    [(0.975, 3, 9.348403604496), (0.025, 3, 0.215795282623), (0.95, 1, 3.841458820694),
     (0.99, 10, 23.209251158954), (0.025, 300, 253.912), (0.975, 300, 349.874)],
)
def test_chi2_ppf_table_values(q, dof, expected):
    assert chi2_ppf(q, dof) == pytest.approx(expected, rel=1e-5)
    assert chi2_cdf(chi2_ppf(q, dof), dof) == pytest.approx(q, abs=1e-9)


def test_anees_bounds_shrink_toward_3():
    lo1, hi1 = anees_bounds(1)
    lo100, hi100 = anees_bounds(100)
    assert lo1 < lo100 < 3 < hi100 < hi1
    assert anees_bounds(100) == pytest.approx((chi2_ppf(0.025, 300) / 100, chi2_ppf(0.975, 300) / 100))


def test_errors_and_summary_by_hand():
    states = np.zeros((2, 1, 9))
    states[..., 3] = states[..., 6] = 1e-2  # var x, var y
    states[..., 8] = 1e-4  # var yaw
    truth = np.zeros((2, 1, 3))
    truth[0, 0] = (0.3, 0.4, 0.0)  # 0.5 m off
    truth[1, 0] = (0.0, 0.0, 2 * math.pi - 0.01)  # 0.01 rad off, across the wrap
    e = errors(states, truth)
    assert e.pos_err_m[:, 0] == pytest.approx([0.5, 0.0])
    assert e.yaw_err_rad[:, 0] == pytest.approx([0.0, -0.01])
    assert e.nees[:, 0] == pytest.approx([0.25 / 1e-2, 1e-4 / 1e-4])
    s = summarize(e)
    assert s["pos_mean_err_m"] == pytest.approx(0.25)
    assert s["pos_rmse_m"] == pytest.approx(math.sqrt(0.125))
    assert s["yaw_rmse_rad"] == pytest.approx(math.sqrt(0.5e-4))
    assert s["anees"] == pytest.approx(13.0)


def test_nees_uses_the_cross_covariance():
    states = np.zeros((1, 1, 9))
    states[0, 0, 3:] = (1.0, 0.9, 0.0, 1.0, 0.0, 1.0)
    truth = np.array([[[1.0, -1.0, 0.0]]])
    # e along the weak eigen-direction (1, -1) with eigenvalue 0.1: NEES = 2 / 0.1.
    assert errors(states, truth).nees[0, 0] == pytest.approx(20.0)


def test_wrap_angles_vectorized():
    a = np.array([math.pi, -math.pi, 3 * math.pi, 0.1])
    np.testing.assert_allclose(wrap_angles_rad(a), [math.pi, math.pi, math.pi, 0.1])
