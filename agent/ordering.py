"""The order of corrections within one step (paper, Correction).

The stationary robot is the anchor. Every robot ranks itself by the
distance of its own predicted position to the anchor's, ties broken by id,
and an observer fuses a detection only if the target ranks before it or is
the anchor. Information therefore flows from near to far and never back, and
each robot can decide alone, with no messages: that is what lets the same
rule run across processes.

An observer also knows, from its own detection, roughly where the target
is. When that places the target clearly farther from the anchor than the
observer, the target would refuse ("not before you"), so the observer does
not ask (``sight_gap_sigma``, ``seen_ranking_after``). Half of all requests were such refusals.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, NamedTuple


class RankKey(NamedTuple):
    distance_m: float
    robot_id: str


def rank_key(robot_id: str, x_m: float, y_m: float, anchor_x_m: float, anchor_y_m: float) -> RankKey:
    """A robot's place in the correction order: distance to the anchor, then id."""
    return RankKey(math.hypot(x_m - anchor_x_m, y_m - anchor_y_m), robot_id)


def may_fuse(observer: RankKey, target: RankKey, target_is_anchor: bool) -> bool:
    """Whether the observer may fuse its detection of the target in this step."""
    return target_is_anchor or target < observer


def sight_gap_sigma(
    observer: RankKey,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    cov: tuple[float, float, float, float, float, float],
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    anchor_x_m: float,
    anchor_y_m: float,
) -> float:
    """How far beyond the observer, from the anchor, its own detection places
    the target: in standard deviations of that gap (negative: nearer).

    (x_m, y_m, yaw_rad) and ``cov`` (xx, xy, xyaw, yy, yyaw, yawyaw) are the
    observer's predicted belief; the detection puts the target at
    p + range (cos(yaw + bearing), sin(yaw + bearing)). The gap between the
    two distances to the anchor is uncertain through:
    - the observer's position, which enters both distances (variance at most
      4 (xx + yy));
    - the target's own estimate, whose covariance the observer does not
      know: taken as the observer's (xx + yy);
    - its yaw and the bearing noise, times the range; the range noise.
    NaN if the belief is not finite.
    """
    heading = yaw_rad + bearing_rad
    target_x_m = x_m + range_m * math.cos(heading)
    target_y_m = y_m + range_m * math.sin(heading)
    gap_m = math.hypot(target_x_m - anchor_x_m, target_y_m - anchor_y_m) - observer.distance_m
    var_m2 = 5.0 * (cov[0] + cov[3]) + range_m * range_m * (cov[5] + var_bearing_rad2) + var_range_m2
    if not var_m2 > 0.0:
        return math.nan if var_m2 != var_m2 else math.copysign(math.inf, gap_m)
    return gap_m / math.sqrt(var_m2)


def seen_ranking_after(gaps_sigma: Iterable[float], margin_sigma: float) -> bool:
    """Whether the observer need not ask: every detection of the target this
    step (their ``sight_gap_sigma``) places it beyond the margin. A margin
    of 0 always asks; so does a gap that is NaN."""
    return margin_sigma > 0.0 and all(g > margin_sigma for g in gaps_sigma)


def correction_order(keys: Mapping[str, RankKey], anchor_id: str) -> list[str]:
    """Robot ids in the order they are corrected: the anchor first, then by key."""
    return [anchor_id] + sorted((r for r in keys if r != anchor_id), key=lambda r: keys[r])
