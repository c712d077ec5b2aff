"""The order of corrections, and the sight rule that spares a request the target is expected to refuse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.models import Pose
from agent.ordering import RankKey, may_fuse, rank_key, sight_gap_sigma, unasked_by_sight

VAR_R, VAR_B = 1e-4, 1e-4
COV = (1e-4, 3e-5, -2e-5, 2e-4, 4e-5, 3e-4)  # xx, xy, xyaw, yy, yyaw, yawyaw: with cross terms


def gap_sigma(pose: Pose, range_m: float, bearing_rad: float, anchor=(0.0, 0.0), cov=COV, var_r=VAR_R, var_b=VAR_B):
    key = rank_key("r1", pose.x_m, pose.y_m, *anchor)
    return sight_gap_sigma(key.distance_m, pose, cov, range_m, bearing_rad, var_r, var_b, *anchor)


def gap_m(v: np.ndarray, observer_distance_m: float, anchor=(0.0, 0.0)) -> float:
    """The gap from (x, y, yaw, range, bearing), written out independently."""
    x, y, yaw, r, b = v
    return math.hypot(x + r * math.cos(yaw + b) - anchor[0], y + r * math.sin(yaw + b) - anchor[1]) - observer_distance_m


def linearised_variance(pose: Pose, range_m: float, bearing_rad: float, cov=COV) -> float:
    """Central differences of ``gap_m``: the observer's pose, the sensor noise, and the
    target's own position error taken as the observer's (the rule's stated assumption)."""
    v0 = np.array([pose.x_m, pose.y_m, pose.yaw_rad, range_m, bearing_rad])
    d0 = math.hypot(pose.x_m, pose.y_m)
    h = 1e-6
    j = np.array([(gap_m(v0 + h * e, d0) - gap_m(v0 - h * e, d0)) / (2 * h) for e in np.eye(5)])
    xx, xy, xt, yy, yt, tt = cov
    pose_cov = np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
    observer = j[:3] @ pose_cov @ j[:3]
    target = j[:2] @ pose_cov[:2, :2] @ j[:2]
    return observer + target + j[3] ** 2 * VAR_R + j[4] ** 2 * VAR_B


@pytest.mark.parametrize("pose, range_m, bearing_rad", [
    (Pose(1.0, 0.0, 0.0), 3.0, 0.0),  # straight away from the anchor: 3 m beyond
    (Pose(1.0, 0.0, math.pi), 1.5, 0.0),  # toward it: the target at (-0.5, 0), nearer
    (Pose(2.0, -1.0, 0.7), 4.0, 1.2),  # oblique: the yaw and bearing terms matter
    (Pose(-3.0, 2.0, -2.0), 6.0, -0.4),
])
def test_the_gap_is_in_standard_deviations_of_its_linearised_variance(pose, range_m, bearing_rad):
    v = np.array([pose.x_m, pose.y_m, pose.yaw_rad, range_m, bearing_rad])
    expected = gap_m(v, math.hypot(pose.x_m, pose.y_m)) / math.sqrt(linearised_variance(pose, range_m, bearing_rad))
    assert math.isclose(gap_sigma(pose, range_m, bearing_rad), expected, rel_tol=1e-6)


def test_the_sign_says_beyond_or_nearer():
    assert gap_sigma(Pose(1.0, 0.0, 0.0), 3.0, 0.0) > 0
    assert gap_sigma(Pose(1.0, 0.0, math.pi), 1.5, 0.0) < 0
    # Facing +y at (0, 1): a target behind is at (0, 0.5), one ahead at (0, 1.5).
    assert gap_sigma(Pose(0.0, 1.0, math.pi / 2), 0.5, math.pi) < 0 < gap_sigma(Pose(0.0, 1.0, math.pi / 2), 0.5, 0.0)


def test_the_gap_shrinks_with_the_observers_uncertainty():
    sure = gap_sigma(Pose(1.0, 0.0, 0.0), 3.0, 0.0)
    unsure = gap_sigma(Pose(1.0, 0.0, 0.0), 3.0, 0.0, cov=(1e-2, 0.0, 0.0, 1e-2, 0.0, 1e-2))
    assert 0 < unsure < sure


@pytest.mark.parametrize("cov, var_r, var_b", [
    ((math.nan, 0.0, 0.0, 1e-4, 0.0, 1e-4), VAR_R, VAR_B),  # not finite
    ((math.inf, 0.0, 0.0, 1e-4, 0.0, 1e-4), VAR_R, VAR_B),  # infinite: no information
    ((0.0,) * 6, 0.0, 0.0),  # no uncertainty at all: nothing to scale the gap by
])
def test_a_belief_without_a_usable_variance_always_asks(cov, var_r, var_b):
    g = gap_sigma(Pose(1.0, 0.0, 0.0), 3.0, 0.0, cov=cov, var_r=var_r, var_b=var_b)
    assert math.isnan(g) or g == 0.0
    assert unasked_by_sight({"r2": [g]}, 5.0) == []


def test_a_target_placed_on_the_anchor_is_asked():
    on_it = gap_sigma(Pose(1.0, 0.0, 0.0), 0.0, 0.0, anchor=(1.0, 0.0))  # exactly: no direction to the anchor
    assert math.isnan(on_it)
    near_it = gap_sigma(Pose(1.0, 0.0, math.pi), 1.0, 0.0)  # within rounding of it
    assert not near_it > 0
    assert unasked_by_sight({"r2": [on_it], "r3": [near_it]}, 5.0) == []


def test_skipping_needs_every_sighting_beyond_the_margin_and_a_positive_margin():
    assert unasked_by_sight({"r2": [6.0, 7.5], "r3": [6.0, 4.9], "r4": [5.0]}, 5.0) == ["r2"]  # beyond, not at
    assert unasked_by_sight({"r2": [100.0]}, 0.0) == []  # 0: always ask
    assert unasked_by_sight({"r2": []}, 5.0) == []  # no sighting, no verdict


def test_the_order_fuses_nearer_robots_and_the_anchor_only():
    near, far = RankKey(1.0, "r2"), RankKey(2.0, "r1")
    assert may_fuse(far, near, False) and not may_fuse(near, far, False)
    assert may_fuse(near, far, True)
    assert may_fuse(RankKey(1.0, "r2"), RankKey(1.0, "r1"), False)  # a tie goes by id
