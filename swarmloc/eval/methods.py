"""The localization methods of ``swarmloc.eval.catalog``, run in one process over one event stream.

- ``dr``: dead reckoning, odometry only.
- ``l-ekf``: each robot alone, with the known landmarks.
- ``de-ekf``: the paper's scheme. The stationary robot is the anchor, robots
  are corrected nearest first, and an observer fuses a detection only of a
  robot already corrected in this step (or of the anchor). This is the
  in-process reference of the distributed runtime: the same rule, the same
  kernels. Like the agents, it skips unasked the detections that place the
  target clearly after the observer (``agent.ordering.unasked_by_sight``),
  which the target is expected to refuse.
- ``c-ekf``: one joint 3N-state EKF over all robot-robot detections, with
  the cross-correlations kept: the accuracy reference.

Every robot that stands still skips its prediction in every method: its
wheels read zero, and the schedule is known to all. Only in DE-EKF does it
also fuse nothing, as the paper's anchor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterator, NamedTuple

import numpy as np

from agent.ekf import Outcome
from agent.filter import RobotFilter
from agent.fusion import PAIRWISE, FusionRule, make_rule
from agent.pairwise import PairwiseFactors, pair_fuse
from agent.relay import RelayEstimator, StepInputs, pose_block
from agent.models import COV3_FIELDS, Cov3, Pose, cov3_of, motion_step
from agent.ordering import RankKey, correction_order, may_fuse, rank_key, sight_gaps_sigma, unasked_by_sight
from protocol.messages import Detection
from simhub.scenario import Scenario
from agent import joint
from swarmloc.eval.catalog import METHODS, decentralized

# Per robot and step: x, y, yaw, then the upper triangle of the covariance.
STATE_COLUMNS = ("x_m", "y_m", "yaw_rad", *COV3_FIELDS)
# A landmark's position is known exactly.
_LANDMARK_COV_XY = (0.0, 0.0, 0.0)


class FusionEvent(NamedTuple):
    """One decision of DE-EKF on one detection, for tests of its invariants."""

    step: int
    observer: str
    target: str
    observer_key: RankKey
    target_key: RankKey
    outcome: str  # "fused", "gated", "degenerate" or "skipped"
    unasked_by_sight: bool = False  # skipped unasked: the observer's detection placed the target clearly after it
    gap_sigma: float = math.nan  # how far after the observer that detection placed the target (NaN: not judged)


@dataclass
class MethodResult:
    method: str
    # (steps, robots, 9): the estimate after each step, columns STATE_COLUMNS.
    states: np.ndarray
    fused: dict[str, int] = field(default_factory=dict)
    gated: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    # Of the skipped: not asked, because the observer's detection placed the
    # target clearly after it (DE-EKF only; zero for the other methods).
    skipped_by_sight: dict[str, int] = field(default_factory=dict)
    # Detections for which no update existed (coincident estimates, S not positive definite).
    degenerate: dict[str, int] = field(default_factory=dict)


def rule_for(fusion: str, robot_id: str, team: tuple[str, ...], prior_cov: Cov3) -> FusionRule:
    """One robot's fusion rule: one of ``agent.fusion.FUSION_RULES``, or ``pairwise``."""
    return PairwiseFactors(robot_id, team) if fusion == PAIRWISE else make_rule(fusion, prior_cov)


def _filters(scenario: Scenario, fusion: str = "ekf") -> dict[str, RobotFilter]:
    config = scenario.config
    control, measurement = config.control_noise(), config.measurement_noise()
    return {prior.sender: RobotFilter(prior.sender, Pose(prior.x_m, prior.y_m, prior.yaw_rad), cov3_of(prior.cov),
                                      control, measurement, config.gate_nis,
                                      rule_for(fusion, prior.sender, scenario.team, cov3_of(prior.cov)))
            for prior in scenario.priors}


def _record(states: np.ndarray, k: int, team: tuple[str, ...], filters: dict[str, RobotFilter]) -> None:
    for i, rid in enumerate(team):
        f = filters[rid]
        states[k, i, :3] = f.pose
        states[k, i, 3:] = f.cov


def _result(method: str, states: np.ndarray, filters: dict[str, RobotFilter],
            skipped_by_sight: dict[str, int] | None = None) -> MethodResult:
    return MethodResult(
        method,
        states,
        fused={r: f.counters.fused for r, f in filters.items()},
        gated={r: f.counters.gated for r, f in filters.items()},
        skipped={r: f.counters.skipped for r, f in filters.items()},
        skipped_by_sight=skipped_by_sight if skipped_by_sight is not None else dict.fromkeys(filters, 0),
        degenerate={r: f.counters.degenerate for r, f in filters.items()},
    )


def _start_step(filters: dict[str, RobotFilter]) -> None:
    for f in filters.values():
        f.fusion.step_started()


def _predict_moving(filters: dict[str, RobotFilter], scenario_step, stationary: str) -> None:
    for odo in scenario_step.odometry:
        if odo.sender != stationary:
            filters[odo.sender].predict(odo.v_mps, odo.omega_radps, odo.dt_s)


def run_dr(scenario: Scenario) -> MethodResult:
    filters = _filters(scenario)
    states = np.empty((len(scenario.steps), len(scenario.team), len(STATE_COLUMNS)))
    for k, step in enumerate(scenario.steps):
        _predict_moving(filters, step, step.tick.stationary)
        _record(states, k, scenario.team, filters)
    return _result("dr", states, filters)


def run_l_ekf(scenario: Scenario) -> MethodResult:
    filters = _filters(scenario)
    states = np.empty((len(scenario.steps), len(scenario.team), len(STATE_COLUMNS)))
    for k, step in enumerate(scenario.steps):
        still = step.tick.stationary
        _predict_moving(filters, step, still)
        for det in step.detections:
            xy = scenario.landmarks.get(det.target)
            if xy is None:
                continue
            filters[det.sender].fuse_landmark(xy[0], xy[1], _LANDMARK_COV_XY, det.range_m, det.bearing_rad)
        _record(states, k, scenario.team, filters)
    return _result("l-ekf", states, filters)


def robot_detections_by_observer(
    detections: tuple[Detection, ...], team: tuple[str, ...]
) -> dict[str, list[Detection]]:
    members = set(team)
    out: dict[str, list[Detection]] = {r: [] for r in team}
    for det in detections:
        if det.target in members:
            out[det.sender].append(det)
    return out


def _smallest(gaps_sigma: list[float]) -> float:
    """The smallest gap that is a number (NaN: none was)."""
    return min((g for g in gaps_sigma if not math.isnan(g)), default=math.nan)


def run_de_ekf(scenario: Scenario, trace: Callable[[FusionEvent], None] | None = None,
               fusion: str = "ekf", ordered: bool = True) -> MethodResult:
    """The decentralized scheme, each observer fusing by the rule ``fusion``.

    ``ordered``: the paper's near-to-far order, each target giving its final
    belief of the step. Otherwise every moving observer fuses every detection
    with the target's predicted belief of the step (nothing waits for
    anything, so no order is needed to avoid a deadlock).
    """
    if not ordered:
        return _run_unordered(scenario, fusion)
    filters = _filters(scenario, fusion)
    margin = scenario.config.sight_margin_sigma
    states = np.empty((len(scenario.steps), len(scenario.team), len(STATE_COLUMNS)))
    by_sight = dict.fromkeys(scenario.team, 0)
    for k, step in enumerate(scenario.steps):
        still = step.tick.stationary
        _start_step(filters)
        _predict_moving(filters, step, still)
        anchor = filters[still].pose
        keys = {r: rank_key(r, f.pose.x_m, f.pose.y_m, anchor.x_m, anchor.y_m) for r, f in filters.items()}
        by_observer = robot_detections_by_observer(step.detections, scenario.team)
        for rid in correction_order(keys, still):
            f = filters[rid]
            # Judged on the predicted belief, as the agent does before it fuses anything.
            gaps: dict[str, list[float]] = {}
            if rid != still:
                sightings: dict[str, list[tuple[float, float]]] = {}
                for d in by_observer[rid]:
                    sightings.setdefault(d.target, []).append((d.range_m, d.bearing_rad))
                gaps = sight_gaps_sigma(keys[rid].distance_m, f.pose, f.cov, f.measurement_noise, sightings,
                                        still, anchor.x_m, anchor.y_m)
            unasked = set(unasked_by_sight(gaps, margin))
            for det in sorted(by_observer[rid], key=lambda d: keys[d.target]):
                not_asked = det.target in unasked
                if rid != still and not not_asked and may_fuse(keys[rid], keys[det.target], det.target == still):
                    partner = filters[det.target]
                    outcome = f.fuse_robot(partner.pose, partner.cov, det.range_m, det.bearing_rad,
                                           partner.fusion.shared()).value
                    partner.fusion.given()
                else:
                    f.skip()
                    outcome = "skipped"
                    by_sight[rid] += not_asked
                if trace is not None:
                    trace(FusionEvent(k, rid, det.target, keys[rid], keys[det.target], outcome,
                                      not_asked, _smallest(gaps.get(det.target, []))))
        _record(states, k, scenario.team, filters)
    return _result(decentralized(fusion), states, filters, by_sight)


def _run_unordered(scenario: Scenario, fusion: str) -> MethodResult:
    filters = _filters(scenario, fusion)
    states = np.empty((len(scenario.steps), len(scenario.team), len(STATE_COLUMNS)))
    for k, step in enumerate(scenario.steps):
        still = step.tick.stationary
        _start_step(filters)
        _predict_moving(filters, step, still)
        predicted = {r: (f.pose, f.cov, f.fusion.shared()) for r, f in filters.items()}
        for rid, dets in robot_detections_by_observer(step.detections, scenario.team).items():
            if rid == still:
                continue
            f = filters[rid]
            for det in dets:
                pose, cov, shared = predicted[det.target]
                f.fuse_robot(pose, cov, det.range_m, det.bearing_rad, shared)
                filters[det.target].fusion.given()
        _record(states, k, scenario.team, filters)
    return _result(decentralized(fusion, ordered=False), states, filters, dict.fromkeys(scenario.team, 0))


def run_de_pairwise(scenario: Scenario, ordered: bool = False) -> MethodResult:
    """Every detection fused into both robots of the pair, with the pair's
    cross-covariance rebuilt from the factors they keep (``agent.pairwise``),
    in the order the detections come, as C-EKF takes them. ``ordered``: only
    the detections the near-to-far order lets a moving observer fuse."""
    config = scenario.config
    measurement = config.measurement_noise()
    team = scenario.team
    filters = _filters(scenario, PAIRWISE)
    counts = {o: dict.fromkeys(team, 0) for o in Outcome}
    states = np.empty((len(scenario.steps), len(team), len(STATE_COLUMNS)))
    for k, step in enumerate(scenario.steps):
        still = step.tick.stationary
        _predict_moving(filters, step, still)
        if ordered:
            anchor = filters[still].pose
            keys = {r: rank_key(r, f.pose.x_m, f.pose.y_m, anchor.x_m, anchor.y_m) for r, f in filters.items()}
        for det in step.detections:
            if det.target not in filters or (ordered and (
                    det.sender == still or not may_fuse(keys[det.sender], keys[det.target], det.target == still))):
                continue
            var_r, var_b = measurement.variances(det.range_m)
            outcome = pair_fuse(filters[det.sender], filters[det.target], det.range_m, det.bearing_rad,
                                var_r, var_b, config.gate_nis)
            counts[outcome][det.sender] += 1
        _record(states, k, team, filters)
    zeros = dict.fromkeys(team, 0)
    return MethodResult("de-pairwise" + ("-ordered" if ordered else ""), states, counts[Outcome.FUSED],
                        counts[Outcome.GATED], dict(zeros), dict(zeros), counts[Outcome.DEGENERATE])


def run_de_pairwise_ordered(scenario: Scenario) -> MethodResult:
    return run_de_pairwise(scenario, ordered=True)


def joint_prior(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The team's prior as one joint state and covariance, robots in team order."""
    n = len(scenario.team)
    x, p = np.zeros(3 * n), np.zeros((3 * n, 3 * n))
    for prior in scenario.priors:
        i = scenario.team.index(prior.sender)
        x[3 * i : 3 * i + 3] = (prior.x_m, prior.y_m, prior.yaw_rad)
        p[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = np.array(prior.cov).reshape(3, 3)
    return x, p


def run_c_ekf(scenario: Scenario) -> MethodResult:
    config = scenario.config
    control, measurement = config.control_noise(), config.measurement_noise()
    team = scenario.team
    index = {r: i for i, r in enumerate(team)}
    n = len(team)
    x, p = joint_prior(scenario)
    counts = {o: dict.fromkeys(team, 0) for o in Outcome}
    states = np.empty((len(scenario.steps), n, len(STATE_COLUMNS)))
    for k, step in enumerate(scenario.steps):
        still = step.tick.stationary
        for odo in step.odometry:
            if odo.sender == still:
                continue
            i = index[odo.sender]
            m_v, m_w = control.covariance(odo.v_mps, odo.omega_radps, odo.dt_s)
            joint.predict_blocks(x, p, i, motion_step(joint.pose_of(x, i), odo.v_mps, odo.omega_radps, odo.dt_s),
                                 m_v, m_w)
        for det in step.detections:
            if det.target not in index:
                continue
            var_r, var_b = measurement.variances(det.range_m)
            outcome = joint.update_detection(x, p, index[det.sender], index[det.target], det.range_m,
                                             det.bearing_rad, var_r, var_b, config.gate_nis)
            counts[outcome][det.sender] += 1
        for i in range(n):
            states[k, i, :3] = x[3 * i : 3 * i + 3]
            states[k, i, 3:] = cov3_of(p[3 * i : 3 * i + 3, 3 * i : 3 * i + 3].ravel())
    zeros = dict.fromkeys(team, 0)
    return MethodResult("c-ekf", states, counts[Outcome.FUSED], counts[Outcome.GATED], dict(zeros), dict(zeros),
                        counts[Outcome.DEGENERATE])


class Relayed(NamedTuple):
    """One message of an exchange: who sent it to whom, each robot's first step in it, and the inputs."""

    sender: str
    receiver: str
    first_step: dict[str, int]
    inputs: dict[str, list[StepInputs]]


@dataclass(frozen=True)
class RelayStep:
    """One step of the relay team: the step's index, the robots' estimators (the
    live ones, which the next step moves on: read them before asking for it), and
    the step's messages, in the order they went."""

    k: int
    robots: dict[str, RelayEstimator]
    sent: tuple[Relayed, ...]


def relay_team(scenario: Scenario) -> Iterator[RelayStep]:
    """The relay rule's team on ``scenario``, step by step: each robot senses its
    odometry and detections, then each detection's pair exchange what the other
    lacks, the Seen's side first (``agent.relay``)."""
    config = scenario.config
    control, measurement = config.control_noise(), config.measurement_noise()
    team = scenario.team
    x0, p0 = joint_prior(scenario)
    robots = {r: RelayEstimator(r, team, x0, p0, control, measurement, config.gate_nis) for r in team}
    for k, step in enumerate(scenario.steps):
        mine: dict[str, list[tuple[str, float, float]]] = {r: [] for r in team}
        for det in step.detections:
            if det.target in robots:
                mine[det.sender].append((det.target, det.range_m, det.bearing_rad))
        for odo in step.odometry:
            moved = None if odo.sender == step.tick.stationary else (odo.v_mps, odo.omega_radps, odo.dt_s)
            robots[odo.sender].sensed(StepInputs(moved, tuple(mine[odo.sender])))
        sent: list[Relayed] = []
        for det in step.detections:  # in the order they come: the Seen, then the Answer
            if det.target in robots:
                for sender, receiver in ((det.sender, det.target), (det.target, det.sender)):
                    to = robots[receiver]
                    inputs = robots[sender].missing(to)
                    sent.append(Relayed(sender, receiver, {r: to.known(r) + 1 for r in inputs}, inputs))
                    to.take(inputs)
        yield RelayStep(k, robots, tuple(sent))


def run_de_relay(scenario: Scenario) -> MethodResult:
    """Every robot runs the centralized filter on the inputs it holds, and a
    detection's pair exchange what the other lacks (``agent.relay``)."""
    team = scenario.team
    states = np.empty((len(scenario.steps), len(team), len(STATE_COLUMNS)))
    robots: dict[str, RelayEstimator] = {}
    for step in relay_team(scenario):
        robots = step.robots
        for i, r in enumerate(team):
            pose, cov = pose_block(*robots[r].estimate(step.k), i)
            states[step.k, i, :3] = pose
            states[step.k, i, 3:] = cov3_of(cov.ravel())
    counts = {o: {r: robots[r].outcomes()[o] if robots else 0 for r in team} for o in Outcome}
    zeros = dict.fromkeys(team, 0)
    return MethodResult("de-relay", states, counts[Outcome.FUSED], counts[Outcome.GATED], dict(zeros), dict(zeros),
                        counts[Outcome.DEGENERATE])


def run_method(name: str, scenario: Scenario) -> MethodResult:
    """Run the method called ``name`` in ``swarmloc.eval.catalog``."""
    method = METHODS[name]
    runner = globals()[method.runner]
    return runner(scenario, fusion=method.fusion, ordered=method.ordered) if method.fusion else runner(scenario)


def truth_array(scenario: Scenario) -> np.ndarray:
    """(steps, robots, 3): true x, y, yaw after each step."""
    return np.array([[(t.x_m, t.y_m, t.yaw_rad) for t in step.truth] for step in scenario.steps])
