"""The order of corrections, and the sight rule that spares a request the target would refuse."""

from __future__ import annotations

import math

from agent.ordering import RankKey, may_fuse, rank_key, seen_ranking_after, sight_gap_sigma

COV = (1e-4, 0.0, 0.0, 2e-4, 0.0, 3e-4)  # xx, xy, xyaw, yy, yyaw, yawyaw
VAR_R, VAR_B = 1e-4, 1e-4


def gap(observer_xy_yaw, range_m, bearing_rad, anchor_xy=(0.0, 0.0), cov=COV):
    x, y, yaw = observer_xy_yaw
    key = rank_key("r1", x, y, *anchor_xy)
    return sight_gap_sigma(key, x, y, yaw, cov, range_m, bearing_rad, VAR_R, VAR_B, *anchor_xy)


def test_the_gap_is_the_distance_beyond_the_observer_in_standard_deviations():
    # Observer at (1, 0) facing away from the anchor at the origin; the target 3 m ahead, at (4, 0).
    var = 5 * (1e-4 + 2e-4) + 3.0**2 * (3e-4 + VAR_B) + VAR_R
    assert math.isclose(gap((1.0, 0.0, 0.0), 3.0, 0.0), 3.0 / math.sqrt(var), rel_tol=1e-12)
    # Facing the anchor, a target 1.5 m ahead is at (-0.5, 0): 0.5 m nearer than the observer.
    var = 5 * (1e-4 + 2e-4) + 1.5**2 * (3e-4 + VAR_B) + VAR_R
    assert math.isclose(gap((1.0, 0.0, math.pi), 1.5, 0.0), -0.5 / math.sqrt(var), rel_tol=1e-9)
    # The bearing turns the line of sight: facing +y at (0, 1), a target behind is at (0, 0.5).
    assert gap((0.0, 1.0, math.pi / 2), 0.5, math.pi) < 0 < gap((0.0, 1.0, math.pi / 2), 0.5, 0.0)


def test_the_gap_shrinks_with_the_observers_uncertainty():
    sure = gap((1.0, 0.0, 0.0), 3.0, 0.0)
    unsure = gap((1.0, 0.0, 0.0), 3.0, 0.0, cov=(1e-2, 0.0, 0.0, 1e-2, 0.0, 1e-2))
    assert 0 < unsure < sure


def test_a_belief_that_is_not_finite_gives_no_gap_and_always_asks():
    g = gap((1.0, 0.0, 0.0), 3.0, 0.0, cov=(math.nan, 0.0, 0.0, 1e-4, 0.0, 1e-4))
    assert math.isnan(g)
    assert not seen_ranking_after([g], 5.0)


def test_skipping_needs_every_detection_beyond_the_margin_and_a_positive_margin():
    assert seen_ranking_after([6.0, 7.5], 5.0)
    assert not seen_ranking_after([6.0, 4.9], 5.0)
    assert not seen_ranking_after([100.0], 0.0)  # 0: always ask
    assert not seen_ranking_after([5.0], 5.0)  # beyond, not at


def test_the_order_fuses_nearer_robots_and_the_anchor_only():
    near, far = RankKey(1.0, "r2"), RankKey(2.0, "r1")
    assert may_fuse(far, near, False) and not may_fuse(near, far, False)
    assert may_fuse(near, far, True)
    assert may_fuse(RankKey(1.0, "r2"), RankKey(1.0, "r1"), False)  # a tie goes by id
