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

import copy
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from agent.anchors import Corrected, DutyRoster, DutyWatch, StillnessDetector, corrected_side
from agent.ekf import Outcome
from agent.filter import RobotFilter
from agent.fusion import PAIRWISE
from agent.pairwise import pair_fuse
from agent.models import Cov3, Pose, cov3_of
from agent.timeline import TimedFilter
from simhub.mrclam import Landmark
from simhub.replay import FRAME, ReplayConfig, ReplayError, ReplayInputs
from agent import joint
from swarmloc.eval.catalog import METHODS
from swarmloc.eval.methods import STATE_COLUMNS, rule_for

# How often the relay rule keeps a robot's filter, in inputs (about 0.6 s of an MRCLAM log).
RELAY_SNAPSHOT_EVERY = 200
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


def _landmark_cov(lm: Landmark) -> tuple[float, float, float]:
    return lm.x_std_m * lm.x_std_m, 0.0, lm.y_std_m * lm.y_std_m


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
                    self.counts.add(robot, tf.filter.fuse_landmark(lm.x_m, lm.y_m, _landmark_cov(lm), range_m,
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


class _Joint:
    """C-EKF: one joint state; each robot's block has its own stamp and held control.

    A prediction moves only its robot's block: Sigma_ii <- G Sigma_ii G^T + V M V^T
    and Sigma_ij <- G Sigma_ij. Each G is the identity but for its yaw column,
    so a run of them multiplies to one matrix of the same form, with the
    columns summed. Each robot's pose and block are therefore predicted
    alone (the agents' kernel) and the run's G is applied to the
    cross-covariances only when an update needs the joint matrix: the same
    result as predicting the joint state at every sample, far cheaper.
    """

    def __init__(self, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
                 counts: ReplayCounts) -> None:
        self.team = inputs.team
        self.index = {r: i for i, r in enumerate(self.team)}
        self.landmarks = landmarks
        self.config = config
        self.counts = counts
        control, measurement = config.control_noise(), config.measurement_noise()
        self.measurement = measurement
        n = len(self.team)
        self.x = np.zeros(3 * n)
        self.p = np.zeros((3 * n, 3 * n))
        self.blocks: dict[str, TimedFilter] = {}
        self.pending: dict[str, tuple[float, float]] = {}  # the run's summed yaw column of G, per robot
        for rid, s in inputs.starts.items():
            k = 3 * self.index[rid]
            self.x[k : k + 3] = s.pose
            self.p[k : k + 3, k : k + 3] = joint.cov3_to_matrix(config.initial_cov())
            self.blocks[rid] = TimedFilter(RobotFilter(rid, s.pose, config.initial_cov(), control, measurement,
                                                       config.gate_nis), s.stamp_s)
            self.pending[rid] = (0.0, 0.0)

    def _predict_to(self, robot: str, stamp_s: float) -> None:
        step = self.blocks[robot].predict_to(stamp_s)
        if step is None:
            return
        gx, gy = self.pending[robot]
        self.pending[robot] = (gx + step.g_xt, gy + step.g_yt)

    def _flush(self) -> None:
        """Bring the joint state up to every block's prediction."""
        n = len(self.team)
        f = np.eye(3 * n)
        for rid, (gx, gy) in self.pending.items():
            k = 3 * self.index[rid]
            f[k, k + 2] = gx
            f[k + 1, k + 2] = gy
            self.pending[rid] = (0.0, 0.0)
        self.p = f @ self.p @ f.T
        for rid, b in self.blocks.items():
            k = 3 * self.index[rid]
            self.x[k : k + 3] = b.pose
            self.p[k : k + 3, k : k + 3] = joint.cov3_to_matrix(b.cov)

    def _absorb(self) -> None:
        """Take the updated joint state back into the blocks."""
        for rid, b in self.blocks.items():
            k = 3 * self.index[rid]
            b.filter.pose = joint.pose_of(self.x, self.index[rid])
            b.filter.cov = cov3_of(self.p[k : k + 3, k : k + 3].ravel())

    def odometry(self, robot: str, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        self._predict_to(robot, stamp_s)
        b = self.blocks[robot]
        b.v_mps, b.omega_radps = v_mps, omega_radps

    def frame(self, robot: str, stamp_s: float, sightings: tuple[tuple[str, float, float], ...]) -> None:
        self._predict_to(robot, stamp_s)
        i = self.index[robot]
        gate = self.config.gate_nis
        for target, range_m, bearing_rad in sightings:
            var_r, var_b = self.measurement.variances(range_m)
            lm = self.landmarks.get(target)
            other = self.blocks.get(target)
            if lm is None and (other is None or other.stamp_s > stamp_s):
                self.counts.skipped[robot] += 1
                continue
            if other is not None:
                self._predict_to(target, stamp_s)
            self._flush()
            if lm is not None:
                outcome = joint.update_landmark(self.x, self.p, i, lm.x_m, lm.y_m, _landmark_cov(lm), range_m,
                                                bearing_rad, var_r, var_b, gate)
            else:
                outcome = joint.update_detection(self.x, self.p, i, self.index[target], range_m, bearing_rad,
                                                 var_r, var_b, gate)
            if outcome is Outcome.FUSED:
                self._absorb()
            self.counts.add(robot, outcome)

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        b = self.blocks.get(robot)
        return None if b is None else b.belief_at(stamp_s)


class _Relay:
    """de-relay: each robot runs C-EKF's joint filter (``_Joint``) on the inputs it
    holds, and a robot-robot detection's pair exchange what the other lacks
    (``agent.relay``, by time stamp).

    A robot holds every input of its own up to the one being replayed, and of a
    teammate every input up to where it last heard of it, directly or along a
    chain of meetings: ``bound[r][l]``, an index into the replay's inputs. It
    takes a teammate's detection of another once it holds the other's inputs up
    to it, so its filter is C-EKF's on a subset of the inputs, in C-EKF's order.
    Up to its checkpoint (the least of its bounds) nothing can change any more;
    when an exchange brings anything, it runs its filter on from before the
    first input it brought.
    """

    def __init__(self, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
                 counts: ReplayCounts) -> None:
        self.team = inputs.team
        self.items = inputs.inputs
        self.counts = counts
        self.n = -1  # the input being replayed
        self.starts = inputs.starts  # a robot that never starts has no inputs and no agent: no one holds it
        self.bound = {r: dict.fromkeys(self.starts, -1) for r in self.starts}
        self.filters = {r: _Joint(inputs, landmarks, config, ReplayCounts.zero(self.team)) for r in self.starts}
        # Each robot's filter after every RELAY_SNAPSHOT_EVERY-th input, from the last at or before its
        # checkpoint on: an exchange runs the filter on from the last before what it brought.
        self.snapshots = {r: [(-1, copy.deepcopy(f))] for r, f in self.filters.items()}

    def _apply(self, holder: str, index: int) -> None:
        """Input ``index`` into the holder's filter, with the detections it may take."""
        item, f, bound = self.items[index], self.filters[holder], self.bound[holder]
        rid = self.team[item.robot_index]
        if item.kind != FRAME:
            f.odometry(rid, item.stamp_s, item.v_mps, item.omega_radps)
        else:
            f.frame(rid, item.stamp_s, tuple(s for s in item.sightings if s[0] not in bound or bound[s[0]] >= index))
        if index % RELAY_SNAPSHOT_EVERY == RELAY_SNAPSHOT_EVERY - 1:
            self.snapshots[holder].append((index, copy.deepcopy(f)))

    def _rerun(self, holder: str, start: int) -> None:
        """The holder's filter from before input ``start``, the first that an exchange changed, over every
        input it holds; what its checkpoint makes final is forgotten."""
        snapshots, bound = self.snapshots[holder], self.bound[holder]
        while snapshots[-1][0] >= start:
            snapshots.pop()
        base, saved = snapshots[-1]
        self.filters[holder] = copy.deepcopy(saved)
        for index in range(base + 1, self.n + 1):
            if index <= bound[self.team[self.items[index].robot_index]]:
                self._apply(holder, index)
        final = min(bound.values())
        while len(snapshots) > 1 and snapshots[1][0] <= final:
            snapshots.pop(0)

    def _next(self, robot: str) -> None:
        """Input ``n + 1`` is the robot's: every robot holds its own inputs up to it."""
        self.n += 1
        for r, bound in self.bound.items():
            bound[r] = self.n
        if self.team[self.items[self.n].robot_index] != robot:
            raise ReplayError(f"the relay replay lost its place at input {self.n}")

    def odometry(self, robot: str, stamp_s: float, v_mps: float, omega_radps: float) -> None:
        self._next(robot)
        self._apply(robot, self.n)

    def frame(self, robot: str, stamp_s: float, sightings: tuple[tuple[str, float, float], ...]) -> None:
        self._next(robot)
        changed: dict[str, int] = {}  # holder: the first input its exchanges changed
        for target, _, _ in sightings:
            if target not in self.bound or target == robot or self.starts[target].stamp_s > stamp_s:
                continue  # a landmark, or a robot whose agent has not started: nothing to exchange
            mine, theirs = self.bound[robot], self.bound[target]
            for l in self.bound:  # the Seen and the Answer: each side's inputs past the other's
                if mine[l] != theirs[l]:
                    behind = mine if mine[l] < theirs[l] else theirs
                    holder = robot if behind is mine else target
                    changed[holder] = min(changed.get(holder, self.n), behind[l] + 1)
                    mine[l] = theirs[l] = max(mine[l], theirs[l])
        if robot not in changed:
            self._apply(robot, self.n)
        for holder, start in changed.items():
            self._rerun(holder, start)

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        return self.filters[robot].belief_at(robot, stamp_s)

    def own_counts(self) -> None:
        """Each robot's own detections, as its filter last took them, into the run's counts."""
        for r, f in self.filters.items():
            for kind in ("fused", "gated", "degenerate", "skipped"):
                getattr(self.counts, kind)[r] = getattr(f.counts, kind)[r]


def sample_stamps_s(inputs: ReplayInputs, period_s: float) -> np.ndarray:
    """The evaluation grid: every ``period_s`` from the first start to the last input."""
    if not inputs.starts:
        return np.empty(0)
    first = min(s.stamp_s for s in inputs.starts.values())
    k0 = math.ceil(first / period_s - 1e-9)
    k1 = math.floor(inputs.end_s / period_s + 1e-9)
    return np.arange(k0, k1 + 1) * period_s


def run_replay(method: str, inputs: ReplayInputs, landmarks: dict[str, Landmark], config: ReplayConfig,
               on_progress: Callable[[float], None] | None = None) -> ReplayRun:
    """Run one method over the inputs; sample every robot on the grid."""
    if method not in LOG_METHODS:
        raise ReplayError(f"method {method!r} does not run on a log; choose from {', '.join(LOG_METHODS)}")
    team = inputs.team
    counts = ReplayCounts.zero(team)
    if method == "c-ekf":
        estimator: _Joint | _Relay | _PerRobot = _Joint(inputs, landmarks, config, counts)
    elif method == "de-relay":
        estimator = _Relay(inputs, landmarks, config, counts)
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
        estimator.own_counts()
    warnings = []
    if counts.duty_broken:
        warnings.append(f"{counts.duty_broken} duties of the schedule were broken: the robot on duty moved, "
                        "so it was no anchor for that duty")
    return ReplayRun(method, team, stamps, states, counts, warnings)
