"""The order of corrections within one step (paper, Correction).

The stationary robot is the anchor. Every robot ranks itself by the
distance of its own predicted position to the anchor's, ties broken by id,
and an observer fuses a detection only if the target ranks before it or is
the anchor. Information therefore flows from near to far and never back, and
each robot can decide alone, with no messages: that is what lets the same
rule run across processes.

An observer also knows, from its own detection, roughly where the target
is. When that places the target clearly farther from the anchor than the
observer, the target is expected to refuse ("not before you"), so the
observer does not ask (``unasked_by_sight``). This is a heuristic, not part
of the order: with too small a margin it can skip a detection the order
allows. ``scripts/bench_sight.py`` measures both sides of that trade.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

from agent.filter import MeasurementNoise
from agent.models import Cov3, Pose

# The default margin of the sight rule, in standard deviations of the gap.
DEFAULT_SIGHT_MARGIN_SIGMA = 5.0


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
    observer_distance_m: float,
    pose: Pose,
    cov: Cov3,
    range_m: float,
    bearing_rad: float,
    var_range_m2: float,
    var_bearing_rad2: float,
    anchor_x_m: float,
    anchor_y_m: float,
) -> float:
    """How far beyond the observer, from the anchor, one detection places the
    target, in standard deviations of that gap (negative: nearer).

    ``pose`` and ``cov`` are the observer's predicted belief, and
    ``observer_distance_m`` is its rank key: the exact number it would send.
    The detection puts the target at T = p + range (cos h, sin h), with
    h = yaw + bearing; the gap is |T - anchor| - observer_distance_m. Its
    variance, linearised, with a the unit vector from the anchor to T:
    - the observer's pose through T (x, y and yaw, with their cross terms);
    - the target's own estimate, which the target ranks itself by, and
      whose covariance the observer does not know: taken as the observer's
      position covariance along a (an assumption, not a bound);
    - the range and bearing noise.
    NaN (the observer then asks) if that variance is not positive, or T is
    on the anchor; 0.0 if the covariance is infinite.
    """
    heading = pose.yaw_rad + bearing_rad
    ux, uy = math.cos(heading), math.sin(heading)
    dx = pose.x_m + range_m * ux - anchor_x_m
    dy = pose.y_m + range_m * uy - anchor_y_m
    target_distance_m = math.hypot(dx, dy)
    if not target_distance_m > 0.0:
        return math.nan
    ax, ay = dx / target_distance_m, dy / target_distance_m
    c = range_m * (ay * ux - ax * uy)  # d gap / d yaw = d gap / d bearing = range (a . n), n = (-uy, ux)
    xx, xy, xt, yy, yt, tt = cov
    position_var_m2 = ax * ax * xx + 2.0 * ax * ay * xy + ay * ay * yy
    au = ax * ux + ay * uy
    var_m2 = (2.0 * position_var_m2 + 2.0 * c * (ax * xt + ay * yt) + c * c * (tt + var_bearing_rad2)
              + au * au * var_range_m2)
    if not var_m2 > 0.0:
        return math.nan
    return (target_distance_m - observer_distance_m) / math.sqrt(var_m2)


def sight_gaps_sigma(
    observer_distance_m: float,
    pose: Pose,
    cov: Cov3,
    noise: MeasurementNoise,
    sightings: Mapping[str, Sequence[tuple[float, float]]],
    anchor_id: str,
    anchor_x_m: float,
    anchor_y_m: float,
) -> dict[str, list[float]]:
    """Per target other than the anchor: the ``sight_gap_sigma`` of each of
    its sightings (range_m, bearing_rad) in this step, given by target."""
    return {target: [sight_gap_sigma(observer_distance_m, pose, cov, range_m, bearing_rad,
                                     *noise.variances(range_m), anchor_x_m, anchor_y_m)
                     for range_m, bearing_rad in seen]
            for target, seen in sightings.items() if target != anchor_id}


def unasked_by_sight(gaps_sigma: Mapping[str, list[float]], margin_sigma: float) -> list[str]:
    """The targets not to ask: every sighting of each places it beyond the
    margin. A margin of 0 asks every target; so does a NaN gap."""
    if not margin_sigma > 0.0:
        return []
    return [target for target, gaps in gaps_sigma.items() if gaps and all(g > margin_sigma for g in gaps)]


def correction_order(keys: Mapping[str, RankKey], anchor_id: str) -> list[str]:
    """Robot ids in the order they are corrected: the anchor first, then by key."""
    return [anchor_id] + sorted((r for r in keys if r != anchor_id), key=lambda r: keys[r])
