"""The relayed-inputs rule (agent.relay, and its time-stamped form in the log
replay): each robot runs the centralized filter on what it holds, and a
detection's pair exchange what the other lacks."""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.filter import ControlNoise, MeasurementNoise
from agent.models import Pose
from agent import relay as relay_module
from agent.relay import RelayEstimator, StepInputs
from simhub.config import ScenarioConfig
from simhub.export import write_mrclam
from simhub.mrclam import read_log
from simhub.replay import FRAME, ODOMETRY, Input, ReplayConfig, ReplayInputs, Start, replay_inputs
from simhub.scenario import simulate
from swarmloc.eval.methods import relay_team, run_method
from swarmloc.eval.replay import run_replay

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


def test_each_robot_of_five_ends_with_the_centralized_filter_on_exactly_the_inputs_it_holds():
    """C-EKF on the scenario cut to what a robot holds at the end (a teammate's odometry and detections up
    to the last step it heard of, and a detection only where its target's inputs are held too): its
    estimate of itself is the relay's."""
    sc = simulate(ScenarioConfig(steps=300, p=0.1), 6)
    *_, last = relay_team(sc)
    cut_some = 0
    for i, (r, est) in enumerate(last.robots.items()):
        x, p = est.estimate(last.k)
        known = {l: est.known(l) for l in sc.team}
        cut_some += min(known.values()) < last.k
        steps = tuple(dataclasses.replace(
            step,
            odometry=tuple(o for o in step.odometry if k <= known[o.sender]),
            detections=tuple(d for d in step.detections
                             if k <= known[d.sender] and (d.target not in known or k <= known[d.target])))
            for k, step in enumerate(sc.steps))
        c = run_method("c-ekf", dataclasses.replace(sc, steps=steps)).states[-1, i]
        assert np.max(np.abs(x[3 * i:3 * i + 3] - c[:3])) <= 1e-9
        assert np.max(np.abs(p[3 * i:3 * i + 3, 3 * i:3 * i + 3].ravel()[[0, 1, 2, 4, 5, 8]] - c[3:])) <= 1e-9
    assert cut_some >= 3  # most robots lack some teammate's latest steps


def _priors(sc) -> tuple[np.ndarray, np.ndarray]:
    n = len(sc.team)
    x0, p0 = np.zeros(3 * n), np.zeros((3 * n, 3 * n))
    for prior in sc.priors:
        i = sc.team.index(prior.sender)
        x0[3 * i:3 * i + 3] = (prior.x_m, prior.y_m, prior.yaw_rad)
        p0[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.array(prior.cov).reshape(3, 3)
    return x0, p0


def _simulated_log(tmp_path, robots: int, seed: int, blind: bool, steps: int = 300):
    scenario = simulate(ScenarioConfig(robots=robots, steps=steps, p=0.2), seed)
    write_mrclam(scenario, tmp_path / f"log{seed}")
    log = read_log(tmp_path / f"log{seed}")
    config = ReplayConfig(blind=log.team if blind else ())
    return log, replay_inputs(log, config), config


def test_on_a_log_a_two_robot_team_on_the_relay_rule_is_the_centralized_filter(tmp_path):
    """By time stamp: each robot's own block moves on its own inputs alone until the pair meet, and then
    each holds all the other's. (Without landmarks: a teammate's landmark update, which it cannot know of
    until they meet, moves the robot's block through their correlation.)"""
    for seed in range(2):
        log, inputs, config = _simulated_log(tmp_path, 2, seed, blind=True)
        relay, c = (run_replay(m, inputs, log.landmarks, config) for m in ("de-relay", "c-ekf"))
        assert np.allclose(relay.states, c.states, rtol=0.0, atol=1e-9, equal_nan=True)
        assert relay.counts.fused == c.counts.fused and sum(c.counts.fused.values()) > 10


def test_on_a_log_a_robot_hears_of_its_teammates_landmarks_only_when_they_meet(tmp_path):
    log, inputs, config = _simulated_log(tmp_path, 3, 0, blind=False, steps=150)
    relay, c = (run_replay(m, inputs, log.landmarks, config) for m in ("de-relay", "c-ekf"))
    both = ~np.isnan(c.states[..., 0])
    assert np.all(np.isfinite(relay.states[both]))
    gap = np.abs(relay.states[..., :2] - c.states[..., :2])[both]
    assert gap.max() > 1e-6  # not the centralized filter, which has every input at once
    assert gap.mean() < 0.01  # but near it: the paper's arena is 10 m across, and robots meet every few seconds


def test_on_a_log_a_robot_seen_with_another_in_one_frame_takes_only_what_it_holds(tmp_path):
    """a sees b and c in one frame: the Seen to b goes out before a has heard from c, so b takes a's
    detection of itself but not of c, whose inputs it lacks; a, after both exchanges, holds every input."""
    team = ("a", "b", "c")
    starts = {"a": Start(0.0, Pose(0.0, 0.0, 0.0)), "b": Start(0.0, Pose(1.0, 0.0, 0.0)),
              "c": Start(0.0, Pose(0.0, 1.0, 0.0))}
    odo = [Input(0.0, ODOMETRY, 0, 0.1, 0.0, ()), Input(0.0, ODOMETRY, 1, 0.1, 0.1, ()),
           Input(0.0, ODOMETRY, 2, 0.0, 0.0, ()), Input(0.5, ODOMETRY, 2, 0.05, 0.0, ())]  # c sets off: only c knows
    sees_b, sees_c = ("b", 1.0, 0.02), ("c", 1.0, 1.645)  # c 2.5 cm from its start: its prior would pass the gate
    later = [Input(1.5, ODOMETRY, 1, 0.1, 0.1, ()), Input(1.5, ODOMETRY, 0, 0.1, 0.0, ())]
    config = ReplayConfig(sample_period_s=0.1)

    def run(method: str, *items: Input):
        return run_replay(method, ReplayInputs(team, starts, list(items), 1.5, {}, {}), {}, config)

    relay = run("de-relay", *odo, Input(1.0, FRAME, 0, 0.0, 0.0, (sees_b, sees_c)), *later)
    everything = run("c-ekf", *odo, Input(1.0, FRAME, 0, 0.0, 0.0, (sees_b, sees_c)), *later)
    what_b_holds = run("c-ekf", *odo[:2], Input(1.0, FRAME, 0, 0.0, 0.0, (sees_b,)), *later)
    between = (relay.stamps_s > 1.0) & (relay.stamps_s < 1.5)  # after the frame, before the next input
    assert between.sum() >= 4 and everything.counts.fused == {"a": 2, "b": 0, "c": 0}
    assert np.max(np.abs(relay.states[between, 1] - what_b_holds.states[between, 1])) <= 1e-12
    assert np.max(np.abs(relay.states[between, 0] - everything.states[between, 0])) <= 1e-12
    assert np.max(np.abs(what_b_holds.states[between, 1] - everything.states[between, 1])) > 1e-6


def test_on_a_log_where_the_filter_is_kept_does_not_change_what_it_gives(tmp_path, monkeypatch):
    """Running on from a filter kept 7 inputs back, or from the start every time: the same estimates."""
    log, inputs, config = _simulated_log(tmp_path, 3, 1, blind=False, steps=100)
    runs = []
    for every in (7, 10**9):
        monkeypatch.setattr(relay_module, "SNAPSHOT_EVERY", every)
        runs.append(run_replay("de-relay", inputs, log.landmarks, config))
    assert np.array_equal(runs[0].states, runs[1].states, equal_nan=True)
    assert runs[0].counts == runs[1].counts and sum(runs[0].counts.fused.values()) > 10
