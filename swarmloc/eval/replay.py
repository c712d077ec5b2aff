"""The localization methods over a real log, in one process, by time stamp.

Every method sees the same inputs in the same order (``simhub.replay``):
each robot predicts to each of its inputs' stamps with the control it holds
(``agent.timeline``), and a robot-robot detection at stamp t uses both
robots' beliefs at t.

- ``dr``: dead reckoning, odometry only.
- ``l-ekf``: each robot alone, with the landmarks.
- ``de-ekf``: one filter per robot. Landmarks correct the robot that sees
  them (``--anchors landmarks``); a robot-robot detection corrects one of the
  two robots, chosen by the anchor policy (``agent.anchors``), with the
  other's belief taken as independent.
- ``c-ekf``: one joint EKF over every robot, with landmarks and every
  robot-robot detection, cross-correlations kept: the accuracy reference.
- ``de-relay``: each robot runs C-EKF's filter on the inputs it holds, which
  the pair of each robot-robot detection exchange (``agent.relay``).

The estimates are sampled on a regular grid of stamps (the state after every
input at or before the stamp, predicted to it), where the evaluation
compares them with truth.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from agent.anchors import Corrected, DutyRoster, DutyWatch, StillnessDetector, corrected_side
from agent.ekf import Outcome
from agent.filter import RobotFilter
from agent.fusion import PAIRWISE
from agent.pairwise import pair_fuse
from agent.models import Cov3, Pose, landmark_cov
from agent.relay import Exchange, RobotStart, TimedInput, TimedRelay, exchange
from agent.timedjoint import SKIPPED, TimedJoint
from agent.timeline import FRAME, MOTION, TimedFilter
from simhub.mrclam import Landmark
from simhub.replay import ReplayConfig, ReplayError, ReplayInputs
from swarmloc.eval.catalog import METHODS
from swarmloc.eval.methods import STATE_COLUMNS, rule_for

LOG_METHODS = ("dr", "l-ekf", "de-ekf", "de-ci", "de-split-ci", "de-pairwise", "de-relay", "c-ekf")


@dataclass
class ReplayCounts:
    """Per robot: what happened to its detections (robot-robot counted once, at the observer)."""

    fused: dict[str, int]
    gated: dict[str, int]
    degenerate: dict[str, int]
    skipped: dict[str, int]  # a detection of a robot that has not started, or no rule applied
    corrected_target: dict[str, int]  # robot-robot detections that corrected the robot seen, not the observer
    duty_broken: int = 0  # schedule: duties during which the robot on duty moved

    @classmethod
    def zero(cls, team: tuple[str, ...]) -> ReplayCounts:
        return cls(*(dict.fromkeys(team, 0) for _ in range(5)))

    def take(self, outcomes: Counter[tuple[str, str]]) -> None:
        """A joint filter's counts, by (observer, kind)."""
        for (robot, kind), n in outcomes.items():
            getattr(self, kind)[robot] += n

    def add(self, robot: str, outcome: Outcome) -> None:
        {Outcome.FUSED: self.fused, Outcome.GATED: self.gated, Outcome.DEGENERATE: self.degenerate}[outcome][robot] += 1


@dataclass
class ReplayRun:
    method: str
    team: tuple[str, ...]
    stamps_s: np.ndarray  # (samples,)
    states: np.ndarray  # (samples, robots, 9), columns STATE_COLUMNS; NaN before a robot starts
    counts: ReplayCounts
    warnings: list[str] = field(default_factory=list)


class _PerRobot:
    """DR, L-EKF and DE-EKF: one timed filter per robot."""

    def __init__(self, method: str, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
                 counts: ReplayCounts) -> None:
        self.method = method
        self.team = inputs.team
        self.landmarks = landmarks
        self.config = config
        self.counts = counts
        # A decentralized method's fusion rule; only the paper's also corrects the
        # robot seen (agent.anchors.corrected_side), an EKF update of the target.
        # de-pairwise: each detection corrects both robots (agent.pairwise).
        self.fusion = PAIRWISE if method == "de-pairwise" else METHODS[method].fusion
        self.use_robots = bool(self.fusion)
        self.use_landmarks = method == "l-ekf" or (self.use_robots and config.anchors == "landmarks")
        control, measurement = config.control_noise(), config.measurement_noise()
        self.filters: dict[str, TimedFilter] = {
            rid: TimedFilter(RobotFilter(rid, s.pose, config.initial_cov(), control, measurement, config.gate_nis,
                                         rule_for(self.fusion or "ekf", rid, inputs.team, config.initial_cov())),
                             s.stamp_s)
            for rid, s in inputs.starts.items()}
        self.still = {rid: StillnessDetector() for rid in self.filters}
        # The agents' team: the robots that start (one that never does has no agent).
        roster = DutyRoster(tuple(inputs.starts)) if config.anchors == "schedule" else None
        self.duties = {rid: DutyWatch(roster, rid) for rid in self.filters} if roster is not None else {}

    def odometry(self, robot: str, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        self.filters[robot].odometry(stamp_s, v_mps, omega_radps)
        if self.config.anchors == "stationary":
            self.still[robot].odometry(stamp_s, v_mps, omega_radps)
        if self.duties and self.duties[robot].odometry(stamp_s, v_mps, omega_radps) is not None:
            self.counts.duty_broken += 1

    def _standing(self, robot: str, stamp_s: float) -> bool:
        """Whether the robot serves as an anchor at the stamp, under the policy."""
        if self.config.anchors == "stationary":
            return self.still[robot].still_at(stamp_s)
        if self.duties:
            return self.duties[robot].standing(stamp_s)
        return False

    def frame(self, robot: str, stamp_s: float, sightings: tuple[tuple[str, float, float], ...]) -> None:
        tf = self.filters[robot]
        tf.predict_to(stamp_s)
        for target, range_m, bearing_rad in sightings:
            lm = self.landmarks.get(target)
            if lm is not None:
                if self.use_landmarks:
                    self.counts.add(robot, tf.filter.fuse_landmark(lm.x_m, lm.y_m, landmark_cov(lm), range_m,
                                                                   bearing_rad))
                continue
            if not self.use_robots:
                continue
            other = self.filters.get(target)
            if other is None or other.stamp_s > stamp_s:  # the target has not started yet
                self.counts.skipped[robot] += 1
                continue
            if self.fusion not in ("ekf", PAIRWISE) and self._standing(robot, stamp_s):
                self.counts.skipped[robot] += 1  # ci and split-ci correct the observer only, and an anchor stays
                continue  # (asking nothing of the target, as an agent does)
            other.predict_to(stamp_s)
            if self.fusion == PAIRWISE:
                var_r, var_b = tf.filter.measurement_noise.variances(range_m)
                self.counts.add(robot, pair_fuse(tf.filter, other.filter, range_m, bearing_rad, var_r, var_b,
                                                 self.config.gate_nis))
                other.corrected()
                continue
            side = corrected_side(tf.cov, other.cov, self._standing(robot, stamp_s), self._standing(target, stamp_s))
            if side is Corrected.OBSERVER or self.fusion != "ekf":
                outcome = tf.filter.fuse_robot(other.pose, other.cov, range_m, bearing_rad, other.filter.fusion.shared())
                other.filter.fusion.given()  # no steps on a log: from the next input on
                other.filter.fusion.step_started()
            else:
                outcome = other.filter.fuse_seen_by(tf.pose, tf.cov, range_m, bearing_rad)
                self.counts.corrected_target[robot] += 1
            self.counts.add(robot, outcome)

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        tf = self.filters.get(robot)
        return None if tf is None else tf.belief_at(stamp_s)


def _joint(inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig) -> TimedJoint:
    """C-EKF: one joint filter over every robot, from each one's start."""
    f = TimedJoint(inputs.team, landmarks, config.control_noise(), config.measurement_noise(), config.gate_nis)
    for rid, s in inputs.starts.items():
        f.start(rid, s.stamp_s, s.pose, config.initial_cov())
    return f


class _Relay:
    """de-relay: each robot runs C-EKF's filter on the inputs it holds (``agent.relay.TimedRelay``),
    and a robot-robot detection's pair exchange what the other lacks, as the agents do: the
    observer's Seen carries its holdings and what it holds past what it last learned the target
    holds; the target answers with what the observer lacks.

    A robot has every input of its own up to the one being replayed; at an exchange the target
    has every input of its own before the detection (``reach``). An exchange is skipped with a
    robot whose agent has not started by the detection's stamp.
    """

    def __init__(self, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
                 on_exchange: Callable[[Exchange], None] | None = None) -> None:
        self.team = inputs.team
        self.on_exchange = on_exchange
        self.starts = inputs.starts  # a robot that never starts has no inputs and no agent: no one holds it
        landmarks = landmarks if config.anchors == "landmarks" else {}  # as the agents take them
        self.holders = {r: TimedRelay(r, self.team, landmarks, config.control_noise(), config.measurement_noise(),
                                      config.gate_nis) for r in self.starts}
        for r, h in self.holders.items():
            s = self.starts[r]
            h.start(r, RobotStart(s.stamp_s, s.pose, config.initial_cov()))

    def odometry(self, robot: str, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        h = self.holders[robot]
        h.own(TimedInput(stamp_s, MOTION, v_mps, omega_radps, ()))
        h.settle()

    def frame(self, robot: str, stamp_s: float, sightings: tuple[tuple[str, float, float], ...]) -> None:
        h = self.holders[robot]
        h.own(TimedInput(stamp_s, FRAME, 0.0, 0.0, sightings))
        place = h.place(robot, stamp_s, FRAME)
        for target in dict.fromkeys(s[0] for s in sightings):
            if target not in self.holders or target == robot or self.starts[target].stamp_s > stamp_s:
                continue  # a landmark, or a robot whose agent has not started: nothing to exchange
            sent = exchange(h, self.holders[target], place)
            if self.on_exchange is not None:
                self.on_exchange(sent)
        h.settle()

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        return self.holders[robot].belief_at(robot, stamp_s)

    def own_counts(self, counts: ReplayCounts) -> None:
        """Each robot's own detections, as its filter last took them, into the run's counts."""
        for r, h in self.holders.items():
            outcomes = h.outcomes()
            for kind in ("fused", "gated", "degenerate", SKIPPED):
                getattr(counts, kind)[r] = outcomes[kind]


def sample_stamps_s(inputs: ReplayInputs, period_s: float) -> np.ndarray:
    """The evaluation grid: every ``period_s`` from the first start to the last input."""
    if not inputs.starts:
        return np.empty(0)
    first = min(s.stamp_s for s in inputs.starts.values())
    k0 = math.ceil(first / period_s - 1e-9)
    k1 = math.floor(inputs.end_s / period_s + 1e-9)
    return np.arange(k0, k1 + 1) * period_s


def run_replay(method: str, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
               on_progress: Callable[[float], None] | None = None,
               on_exchange: Callable[[Exchange], None] | None = None) -> ReplayRun:
    """Run one method over the inputs; sample every robot on the grid. ``on_exchange``: under
    de-relay, told what each detection's pair sent."""
    if method not in LOG_METHODS:
        raise ReplayError(f"method {method!r} does not run on a log; choose from {', '.join(LOG_METHODS)}")
    team = inputs.team
    counts = ReplayCounts.zero(team)
    if method == "c-ekf":
        estimator: TimedJoint | _Relay | _PerRobot = _joint(inputs, landmarks, config)
    elif method == "de-relay":
        estimator = _Relay(inputs, landmarks, config, on_exchange)
    else:
        estimator = _PerRobot(method, inputs, landmarks, config, counts)
    stamps = sample_stamps_s(inputs, config.sample_period_s)
    states = np.full((len(stamps), len(team), len(STATE_COLUMNS)), np.nan)
    g = 0
    n_grid = len(stamps)
    grid = stamps.tolist()
    every = max(1, len(inputs.inputs) // 100)

    def record(upto_s: float) -> None:
        nonlocal g
        while g < n_grid and grid[g] < upto_s:
            t = grid[g]
            for r, rid in enumerate(team):
                belief = estimator.belief_at(rid, t) if rid in inputs.starts and inputs.starts[rid].stamp_s <= t else None
                if belief is not None:
                    states[g, r, :3] = belief[0]
                    states[g, r, 3:] = belief[1]
            g += 1

    for n, item in enumerate(inputs.inputs):
        if g < n_grid and grid[g] < item.stamp_s:
            record(item.stamp_s)
        rid = team[item.robot_index]
        if item.kind == FRAME:
            estimator.frame(rid, item.stamp_s, item.sightings)
        else:
            estimator.odometry(rid, item.stamp_s, item.v_mps, item.omega_radps)
        if on_progress is not None and n % every == 0:
            on_progress(n / len(inputs.inputs))
    record(math.inf)
    if isinstance(estimator, _Relay):
        estimator.own_counts(counts)
    elif isinstance(estimator, TimedJoint):
        counts.take(estimator.outcomes)
    warnings = []
    if counts.duty_broken:
        warnings.append(f"{counts.duty_broken} duties of the schedule were broken: the robot on duty moved, "
                        "so it was no anchor for that duty")
    return ReplayRun(method, team, stamps, states, counts, warnings)
