"""The relayed-inputs rule (agent.relay): each robot runs the centralized filter
on what it holds, and a detection's pair exchange what the other lacks."""

from __future__ import annotations

import numpy as np

from agent.filter import ControlNoise, MeasurementNoise
from agent.relay import RelayEstimator, StepInputs
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import relay_team, run_method

TEAM = ("a", "b", "c")


def _estimators() -> dict[str, RelayEstimator]:
    x0, p0 = np.arange(9.0), np.eye(9) * 0.01
    return {r: RelayEstimator(r, TEAM, x0, p0, ControlNoise(), MeasurementNoise(), 1e300)
            for r in TEAM}


def _meet(observer: RelayEstimator, target: RelayEstimator) -> None:
    """The Seen, then the Answer."""
    target.take(observer.missing(target))
    observer.take(target.missing(observer))


def test_what_a_robot_sensed_reaches_a_third_along_the_chain_of_meetings_and_nothing_else_does():
    robots = _estimators()
    still = StepInputs(None, ())
    for r in TEAM:
        robots[r].sensed(still)
    _meet(robots["a"], robots["b"])  # step 0: a sees b
    for r in TEAM:
        robots[r].sensed(still)
    _meet(robots["b"], robots["c"])  # step 1: b sees c
    known = {r: {l: robots[r].known(l) for l in TEAM} for r in TEAM}
    assert known["c"] == {"a": 0, "b": 1, "c": 1}  # a's step 0, through b
    assert known["a"] == {"a": 1, "b": 0, "c": -1}  # nothing of c's: a has met no one since
    assert known["b"] == known["c"]
    assert robots["a"].missing(robots["c"]) == {"a": [still]}  # a's step 1, which c lacks
    # Every input up to a step held: the filter there is final. c holds everyone's step 0; a lacks c's.
    robots["a"].estimate(1)
    robots["c"].estimate(1)
    assert robots["a"].checkpoint_step == -1 and robots["c"].checkpoint_step == 0


def test_the_centralized_filter_when_every_robot_sees_every_other_at_every_step():
    sc = simulate(ScenarioConfig(robots=4, steps=300, p=1.0), 2)
    relay, c = run_method("de-relay", sc), run_method("c-ekf", sc)
    assert np.max(np.abs(relay.states - c.states)) <= 1e-12
    assert relay.fused == c.fused and relay.gated == c.gated and sum(c.gated.values()) > 0


def test_in_a_two_robot_team_the_relay_rule_is_the_centralized_filter_at_every_step():
    """Between meetings a robot lacks its teammate's odometry, which moves only the
    teammate's block of the centralized filter: its own estimate is the same."""
    for seed in range(3):
        sc = simulate(ScenarioConfig(robots=2, steps=600, p=0.1), seed)
        relay, c = run_method("de-relay", sc), run_method("c-ekf", sc)
        assert np.max(np.abs(relay.states - c.states)) <= 1e-9
        assert sum(relay.fused.values()) > 20  # meetings


def test_with_sparse_meetings_in_a_team_of_five_each_robot_runs_the_filter_on_what_it_holds():
    """Not the centralized filter, which has every input at once; and the filter
    from its checkpoint is the filter from the start on the same inputs."""
    sc = simulate(ScenarioConfig(steps=200, p=0.1), 4)
    relay, c = run_method("de-relay", sc), run_method("c-ekf", sc)
    assert np.max(np.abs(relay.states[..., :2] - c.states[..., :2])) > 1e-5
    config = sc.config
    checked = 0
    for step in relay_team(sc):
        for r, est in step.robots.items():
            x, p = est.estimate(step.k)
            if step.k % 20 == 19:
                fresh = RelayEstimator(r, sc.team, *_priors(sc), config.control_noise(), config.measurement_noise(),
                                       config.gate_nis)
                fresh.take({l: list(held) for l, held in est.inputs.items()})
                x_fresh, p_fresh = fresh.estimate(step.k)
                assert np.max(np.abs(x - x_fresh)) <= 1e-12 and np.max(np.abs(p - p_fresh)) <= 1e-12
                checked += est.checkpoint_step > 0
    assert checked > 20  # the checkpoints moved on


def _priors(sc) -> tuple[np.ndarray, np.ndarray]:
    n = len(sc.team)
    x0, p0 = np.zeros(3 * n), np.zeros((3 * n, 3 * n))
    for prior in sc.priors:
        i = sc.team.index(prior.sender)
        x0[3 * i:3 * i + 3] = (prior.x_m, prior.y_m, prior.yaw_rad)
        p0[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.array(prior.cov).reshape(3, 3)
    return x0, p0
