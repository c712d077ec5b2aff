"""The order of corrections within one step (paper, Correction).

The stationary robot is the anchor. Every robot ranks itself by the
distance of its own predicted position to the anchor's, ties broken by id,
and an observer fuses a detection only if the target ranks before it or is
the anchor. Information therefore flows from near to far and never back, and
each robot can decide alone, with no messages: that is what lets the same
rule run across processes.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple


class RankKey(NamedTuple):
    distance_m: float
    robot_id: str


def rank_key(robot_id: str, x_m: float, y_m: float, anchor_x_m: float, anchor_y_m: float) -> RankKey:
    """A robot's place in the correction order: distance to the anchor, then id."""
    return RankKey(math.hypot(x_m - anchor_x_m, y_m - anchor_y_m), robot_id)


def may_fuse(observer: RankKey, target: RankKey, target_is_anchor: bool) -> bool:
    """Whether the observer may fuse its detection of the target in this step."""
    return target_is_anchor or target < observer


def correction_order(keys: Mapping[str, RankKey], anchor_id: str) -> list[str]:
    """Robot ids in the order they are corrected: the anchor first, then by key."""
    return [anchor_id] + sorted((r for r in keys if r != anchor_id), key=lambda r: keys[r])
