"""``swarmloc calibrate`` without its parser: measure, against a log's ground
truth, how much later than its stamp each robot moves as its odometry says.

MRCLAM's odometry is a commanded velocity: the robot answers it a fraction
of a second later. A filter that applies each sample at its own stamp turns
too early at every turn. The delay is found where the odometry, held as the
motion model holds it, best matches the motion truth shows: the sum of the
correlations of forward speed and of yaw rate, over delays from 0 to
``max_delay_s``. The team's delay is the one that matches best over all of
its robots together; each robot's own is reported beside it.

Calibrate on a span the evaluation does not score (``--from-s``), so that
the figures it gives stay out of sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent.models import wrap_angles_rad
from simhub.mrclam import MrclamLog, OdometrySample, TruthTrack

GRID_PERIOD_S = 0.05  # where truth and odometry are compared
HALF_WINDOW_S = 0.1  # truth's rates are central differences over twice this
DELAY_STEP_S = 0.01
MAX_DELAY_S = 1.0
MIN_SAMPLES = 200  # compared stamps a robot needs for its correlation to count


class CalibrationError(ValueError):
    """A span or a log that no delay can be measured on."""


def truth_rates(track: TruthTrack, stamps_s: np.ndarray, half_window_s: float = HALF_WINDOW_S) -> np.ndarray:
    """(n, 2): forward speed [m/s] and yaw rate [rad/s] that truth shows at each
    stamp, by central difference; NaN where truth is unknown at either end."""
    before = track.at_many(stamps_s - half_window_s)
    after = track.at_many(stamps_s + half_window_s)
    dx, dy = after[:, 0] - before[:, 0], after[:, 1] - before[:, 1]
    dyaw = wrap_angles_rad(after[:, 2] - before[:, 2])
    heading = before[:, 2] + 0.5 * dyaw
    span_s = 2.0 * half_window_s
    forward_mps = (dx * np.cos(heading) + dy * np.sin(heading)) / span_s
    return np.stack([forward_mps, dyaw / span_s], axis=1)


def odometry_table(samples: Sequence[OdometrySample]) -> np.ndarray:
    """(samples, 3): stamp [s], v [m/s], omega [rad/s]."""
    return np.array([(s.stamp_s, s.v_mps, s.omega_radps) for s in samples], dtype=float).reshape(-1, 3)


def held_controls(table: np.ndarray, stamps_s: np.ndarray) -> np.ndarray:
    """(n, 2): the odometry (v [m/s], omega [rad/s]) of an ``odometry_table`` in force at
    each stamp, held from its sample to the next as the motion model holds it; NaN before the first."""
    index = np.searchsorted(table[:, 0], stamps_s, side="right") - 1
    out = np.full((len(stamps_s), 2), np.nan)
    known = index >= 0
    out[known] = table[index[known], 1:]
    return out


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson's correlation of two series over the stamps where both are known; NaN if either is flat."""
    both = np.isfinite(a) & np.isfinite(b)
    if both.sum() < MIN_SAMPLES:
        return math.nan
    a, b = a[both] - a[both].mean(), b[both] - b[both].mean()
    norm = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / norm if norm > 0 else math.nan


def match_by_delay(truth_mps_radps: np.ndarray, odometry: np.ndarray, stamps_s: np.ndarray,
                   delays_s: np.ndarray) -> np.ndarray:
    """(delays, 2): the correlation of truth's forward speed and yaw rate with the
    odometry stamped each delay earlier (the odometry that moves the robot then)."""
    out = np.full((len(delays_s), 2), np.nan)
    for k, delay_s in enumerate(delays_s.tolist()):
        held = held_controls(odometry, stamps_s - delay_s)
        out[k] = (_correlation(truth_mps_radps[:, 0], held[:, 0]), _correlation(truth_mps_radps[:, 1], held[:, 1]))
    return out


@dataclass(frozen=True)
class RobotDelay:
    robot: str
    n_samples: int  # stamps where truth and odometry were both known
    delay_s: float | None  # this robot's own best delay; None if its motion shows none
    match_at_zero: float  # the summed correlation (of 2) with no delay
    match_at_delay: float  # ... at its own best delay
    match_at_team_delay: float  # ... at the team's


@dataclass(frozen=True)
class DelayCalibration:
    from_s: float
    until_s: float
    delay_s: float  # the team's: the best summed match over its robots
    robots: tuple[RobotDelay, ...]
    delays_s: np.ndarray  # the delays tried
    match: dict[str, np.ndarray]  # robot -> (delays,) summed correlation at each


def calibrate_delay(log: MrclamLog, from_s: float = 0.0, until_s: float | None = None,
                    max_delay_s: float = MAX_DELAY_S, step_s: float = DELAY_STEP_S) -> DelayCalibration:
    """The odometry delay of the log's robots, measured over [from_s, until_s] of log time."""
    last_s = max((s[-1].stamp_s for s in log.odometry.values() if s), default=0.0)
    end_s = last_s if until_s is None else min(until_s, last_s)
    if not end_s - from_s > max_delay_s:
        raise CalibrationError(f"the span from {from_s:g} s to {end_s:g} s of log time is too short to measure a "
                               f"delay of up to {max_delay_s:g} s on (the log's odometry ends at {last_s:.0f} s)")
    stamps_s = np.arange(from_s + max_delay_s, end_s, GRID_PERIOD_S)
    delays_s = np.round(np.arange(0.0, max_delay_s + step_s / 2, step_s), 9)
    match: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for rid in log.team:
        rates = truth_rates(log.truth[rid], stamps_s)
        odometry = odometry_table(log.odometry[rid])
        both = np.isfinite(rates).all(axis=1) & np.isfinite(held_controls(odometry, stamps_s)).all(axis=1)
        counts[rid] = int(both.sum())
        if counts[rid] >= MIN_SAMPLES:
            match[rid] = match_by_delay(rates, odometry, stamps_s, delays_s).sum(axis=1)
    usable = {rid: m for rid, m in match.items() if np.isfinite(m).all()}
    if not usable:
        raise CalibrationError(f"no robot both moves and has truth for {MIN_SAMPLES} stamps "
                               f"from {from_s:g} s to {end_s:g} s: no delay can be measured there")
    team = int(np.argmax(sum(usable.values())))
    robots = []
    for rid in log.team:
        m = usable.get(rid)
        if m is None:
            robots.append(RobotDelay(rid, counts[rid], None, math.nan, math.nan, math.nan))
            continue
        best = int(np.argmax(m))
        robots.append(RobotDelay(rid, counts[rid], float(delays_s[best]), float(m[0]), float(m[best]), float(m[team])))
    return DelayCalibration(from_s, end_s, float(delays_s[team]), tuple(robots), delays_s, usable)


def calibration_table(cal: DelayCalibration) -> str:
    """The calibration as a Markdown table, with the team's delay below it."""
    lines = [f"Odometry delay, log time {cal.from_s:g} s to {cal.until_s:.0f} s "
             "(match: correlation of speed plus that of yaw rate, at most 2)", "",
             "| robot | stamps | own delay [s] | match at 0 s | at own delay | at the team's |",
             "|---|---|---|---|---|---|"]
    for r in cal.robots:
        own = f"{r.delay_s:.2f}" if r.delay_s is not None else "none"
        lines.append(f"| {r.robot} | {r.n_samples} | {own} | {r.match_at_zero:.3f} | {r.match_at_delay:.3f} | "
                     f"{r.match_at_team_delay:.3f} |")
    lines += ["", f"team: odometry_delay_s = {cal.delay_s:.2f}"]
    return "\n".join(lines)
