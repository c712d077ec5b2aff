"""The relayed-inputs rule (agent.relay, and its time-stamped form in the log
replay): each robot runs the centralized filter on what it holds, and a
detection's pair exchange what the other lacks."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.filter import ControlNoise, MeasurementNoise
from agent.models import Pose
from agent import relay as relay_module
from agent.process import timed_node
from agent.relay import RelayEstimator, StepInputs, TimedInput, exchange
from agent.timed import TimedSettings
from protocol.messages import Answer, Frame, Motion, Prior, Seen, decode
from agent.models import rowmajor_of
from simhub.config import ScenarioConfig
from simhub.export import write_mrclam
from simhub.mrclam import read_log
from simhub.replay import FRAME, ODOMETRY, Input, ReplayConfig, ReplayInputs, Start, replay_inputs
from simhub.scenario import simulate
from swarmloc.eval.methods import relay_team, run_method
from swarmloc.eval.replay import run_replay
from tests.test_mrclam import DATASET6
from tests.test_timed import agent_pair, grid_estimates, run_lockstep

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


# --- the relay rule on time-stamped agents (agent.relaynode) ---------------------------------


@pytest.mark.parametrize("anchors", ["landmarks", "none"])
def test_relay_agents_in_lockstep_rounds_give_exactly_the_in_process_replay(anchors, monkeypatch):
    """Each agent keeps the team's filter on the inputs it holds; each detection's pair exchange
    what the other lacks, in parts where one message cannot hold it; deliveries are shuffled
    (each sender's messages to one receiver in order, as Zenoh keeps them). What every teammate
    holds is forgotten as soon as it may be, and that changes no estimate."""
    log = read_log(DATASET6)
    config = ReplayConfig(anchors=anchors, until_s=40.05)
    inputs = replay_inputs(log, config)
    kept = run_replay("de-relay", inputs, log.landmarks, config)
    monkeypatch.setattr(relay_module, "DROP_EVERY", 1)
    reference = run_replay("de-relay", inputs, log.landmarks, config)
    assert np.array_equal(reference.states, kept.states, equal_nan=True) and reference.counts == kept.counts
    nodes, bus = run_lockstep(log, config, inputs, random.Random(11), fusion="relay")
    assert any(n.holder.dropped[r] > 100 for n in nodes.values() for r in inputs.team)  # robot3 has met all
    got = grid_estimates(bus.grid, inputs.team, reference.stamps_s)
    assert np.array_equal(np.isnan(got), np.isnan(reference.states))
    assert np.nanmax(np.abs(got - reference.states)) <= 1e-9
    c = reference.counts
    assert sum(n.counters.fused for n in nodes.values()) == sum(c.fused.values()) > 0
    assert sum(n.counters.gated for n in nodes.values()) == sum(c.gated.values())
    assert all(n.counters.rejected == 0 and n.counters.skipped_rule == 0 for n in nodes.values())
    # Robots that first meet after half a minute: some 100 kB of inputs to give, in parts.
    assert sum(n.counters.relay_parts_out for n in nodes.values()) > 0


def _relay_pair(reply_timeout_s: float = 1.0):
    """Two live relay agents, each with one Motion taken."""
    a, b = agent_pair("relay", reply_timeout_s)
    for n in (a, b):
        n.handle(Motion(n.me, 0.05, 0.1, 0.0), 0.0)
    return a, b


def _sent(out, kind):
    return [decode(s.msg.encode()) for s in out if isinstance(s.msg, kind)]


def test_in_real_time_two_relay_agents_that_see_each_other_at_one_stamp_answer_at_once_and_end_with_one_filter():
    """Neither waits on the other: a Seen is answered at once with what is held. Each then holds
    the other's inputs up to its frame, so both run the team's filter on the same inputs."""
    a, b = _relay_pair()
    seen_by_a = _sent(a.handle(Frame("a", 0.1, (("b", 2.0, 0.0),)), 0.0), Seen)
    seen_by_b = _sent(b.handle(Frame("b", 0.1, (("a", 2.0, math.pi),)), 0.0), Seen)
    assert a.busy and b.busy and len(seen_by_a) == len(seen_by_b) == 1
    answer_of_b = _sent(b.handle(seen_by_a[0], 0.0), Answer)
    answer_of_a = _sent(a.handle(seen_by_b[0], 0.0), Answer)
    assert [m.corrects for m in answer_of_a + answer_of_b] == ["inputs", "inputs"]
    a.handle(answer_of_b[0], 0.0)
    b.handle(answer_of_a[0], 0.0)
    assert not a.busy and not b.busy
    assert a.holder.inputs == b.holder.inputs and len(a.holder.inputs["b"]) == 2
    assert np.array_equal(a.holder.filter.x, b.holder.filter.x)
    assert np.array_equal(a.holder.filter.p, b.holder.filter.p)
    # a's detection is fused; b's waits for a's inputs past b's frame, which a next exchange brings.
    assert (a.counters.fused, b.counters.fused) == (1, 0)
    assert a.filter.pose != (0.0, 0.0, 0.0) and all(n.counters.rejected == 0 for n in (a, b))


def test_relayed_inputs_that_do_not_continue_what_is_held_are_refused_answered_none_and_the_agent_goes_on():
    a, b = _relay_pair()
    seen = _sent(a.handle(Frame("a", 0.1, (("b", 2.0, 0.0),)), 0.0), Seen)[0]
    robot, bound_s, rank, first, start, items = next(sec for sec in seen.relayed if sec[0] == "a")
    gap = dataclasses.replace(seen, relayed=((robot, bound_s, rank, first + 5, start, items),))
    answer = _sent(b.handle(gap, 0.0), Answer)
    assert [m.corrects for m in answer] == ["none"] and b.counters.rejected == 1
    assert b.log[-1][0] == "inconsistent" and "from number 5" in b.log[-1][1]
    assert b.holder.inputs["a"] == [] and not b.busy
    b.handle(Motion("b", 0.2, 0.1, 0.0), 0.0)  # and it goes on
    assert b.counters.inputs == 2


def test_a_relay_message_too_large_for_one_goes_in_parts_that_each_fit_and_give_back_the_whole():
    from agent.relay import RobotStart, TimedRelay
    from agent.relaywire import held_to_wire, in_parts, room_for, sections_of_wire, sections_to_wire
    from protocol.messages import MAX_MESSAGE_BYTES

    log = read_log(DATASET6)
    config = ReplayConfig(anchors="landmarks", until_s=60.0)
    inputs = replay_inputs(log, config)
    holder = TimedRelay("robot1", inputs.team, log.landmarks, config.control_noise(), config.measurement_noise(),
                        config.gate_nis)
    for rid, s in inputs.starts.items():
        holder.start(rid, RobotStart(s.stamp_s, s.pose, config.initial_cov()))
    for item in inputs.inputs:  # as if robot1 had heard everything: a minute of five robots' inputs
        rid = inputs.team[item.robot_index]
        holder._add(rid, (TimedInput(item.stamp_s, item.kind, item.v_mps, item.omega_radps, item.sightings),),
                    len(holder.inputs[rid]))
        holder._raise(rid, holder.place(rid, item.stamp_s, item.kind))
    cov = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01)
    held = held_to_wire(holder.holdings()) * 40  # the holdings of a team of 200: what the room must leave

    def seen(part, more):
        return Seen("robot1", 60.0, "robot2", 2.0, 0.1, 0.0, 0.0, 0.0, cov, False, (), "relay", held, part, more)

    parts = in_parts(sections_to_wire(holder.missing_for({}, "robot2")), room_for(seen((), True)))
    assert len(parts) > 3
    for k, part in enumerate(parts):
        assert len(seen(part, k < len(parts) - 1).encode()) <= MAX_MESSAGE_BYTES
    joined = sections_of_wire([sec for part in parts for sec in part], len(inputs.team))
    others = [r for r in inputs.team if r != "robot2"]
    for r in others:
        assert [i for sec in joined if sec.robot == r for i in sec.inputs] == holder.inputs[r]
    assert not [sec for sec in joined if sec.robot == "robot2"]  # the receiver's own: it holds them
    receiver = TimedRelay("robot2", inputs.team, log.landmarks, config.control_noise(),
                          config.measurement_noise(), config.gate_nis)
    receiver.take(joined)
    assert all(receiver.inputs[r] == holder.inputs[r] and receiver.bound[r] == holder.bound[r] for r in others)


def _holders(team, priors, cov_diag, landmarks=None, gate_nis=1e300):
    from agent.relay import RobotStart, TimedRelay

    holders = {r: TimedRelay(r, team, landmarks or {}, ControlNoise(), MeasurementNoise(), gate_nis) for r in team}
    for r, h in holders.items():
        h.start(r, RobotStart(0.0, priors[r], cov_diag[r]))
    return holders


def _exchange(observer, target, place):
    """What the agents' Seen and Answer do, in process; then the observer runs its filter."""
    exchange(observer, target, place)
    observer.settle()


def test_two_robots_relaying_one_detection_make_the_hand_computed_joint_ekf_update():
    """a at the origin sees b 2 m ahead and a little left. The joint 6-state EKF update,
    written out here: h = (range, bearing of b from a), H = dh/d[a, b], K = P H^T S^-1."""
    from agent.relay import FRAME as RELAY_FRAME

    team = ("a", "b")
    pa, pb = Pose(0.0, 0.0, 0.0), Pose(2.0, 0.5, 0.3)
    ca, cb = (0.04, 0.0, 0.0, 0.09, 0.0, 0.01), (0.01, 0.0, 0.0, 0.04, 0.0, 0.02)
    h = _holders(team, {"a": pa, "b": pb}, {"a": ca, "b": cb})
    z_r, z_b = 2.1, 0.2
    h["a"].own(TimedInput(0.0, RELAY_FRAME, 0.0, 0.0, (("b", z_r, z_b),)))
    _exchange(h["a"], h["b"], h["a"].place("a", 0.0, RELAY_FRAME))
    dx, dy = 2.0, 0.5
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    hm = np.array([[-dx / r, -dy / r, 0.0, dx / r, dy / r, 0.0],
                   [dy / q, -dx / q, -1.0, -dy / q, dx / q, 0.0]])
    p = np.diag([0.04, 0.09, 0.01, 0.01, 0.04, 0.02])
    noise = MeasurementNoise()
    big_r = np.diag(noise.variances(z_r))
    innovation = np.array([z_r - r, math.remainder(z_b - math.atan2(dy, dx), 2 * math.pi)])
    k = p @ hm.T @ np.linalg.inv(hm @ p @ hm.T + big_r)
    x = np.array([*pa, *pb]) + k @ innovation
    p_after = (np.eye(6) - k @ hm) @ p
    for holder in h.values():  # both hold both robots' inputs: one filter
        assert np.max(np.abs(holder.filter.x - x)) <= 1e-12
        assert np.max(np.abs(holder.filter.p - p_after)) <= 1e-12
    assert h["a"].outcomes()["fused"] == 1 and h["b"].outcomes()["fused"] == 0  # counted at the observer


@st.composite
def _meetings(draw):
    n = 3
    poses = [Pose(draw(st.floats(-4, 4)), draw(st.floats(-4, 4)), draw(st.floats(-3, 3))) for _ in range(n)]
    covs = [(draw(st.floats(1e-6, 1.0)), 0.0, 0.0, draw(st.floats(1e-6, 1.0)), 0.0, draw(st.floats(1e-6, 1.0)))
            for _ in range(n)]
    events = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1), st.floats(-0.5, 0.5),
                                     st.floats(-1.0, 1.0), st.floats(0.2, 6.0), st.floats(-3.1, 3.1)),
                           min_size=1, max_size=12))
    return poses, covs, events


@settings(max_examples=60, deadline=None)
@given(_meetings())
def test_the_relay_rules_joint_covariance_stays_symmetric_positive_definite(case):
    """Any priors, controls and detections (consistent or not), any order of meetings:
    every robot's joint covariance stays a covariance."""
    from agent.relay import FRAME as RELAY_FRAME, MOTION as RELAY_MOTION

    poses, covs, events = case
    team = ("a", "b", "c")
    h = _holders(team, dict(zip(team, poses)), dict(zip(team, covs)))
    for k, (i, j, v, w, z_r, z_b) in enumerate(events):
        t = 0.1 * (k + 1)
        for r in team:
            h[r].own(TimedInput(t, RELAY_MOTION, v, w, ()))
            h[r].settle()
        if i != j:
            observer, target = h[team[i]], h[team[j]]
            observer.own(TimedInput(t, RELAY_FRAME, 0.0, 0.0, ((team[j], z_r, z_b),)))
            _exchange(observer, target, observer.place(team[i], t, RELAY_FRAME))
        for holder in h.values():  # over the robots it has heard of (the rest are zero, unstarted)
            held = [3 * team.index(r) + c for r in holder.filter.blocks for c in range(3)]
            p = holder.filter.p[np.ix_(held, held)]
            assert np.allclose(p, p.T, rtol=0.0, atol=1e-12)
            assert np.min(np.linalg.eigvalsh(0.5 * (p + p.T))) > 0.0


def test_an_answer_after_the_deadline_still_brings_its_inputs_and_each_side_learns_only_what_it_knows():
    a, b = _relay_pair(reply_timeout_s=1.0)
    seen = _sent(a.handle(Frame("a", 0.1, (("b", 2.0, 0.0),)), 0.0), Seen)[0]
    a.tick(1.5)  # the deadline passes: a goes on without b
    assert not a.busy and a.counters.skipped_timeout == 1 and a.holder.inputs["b"] == []
    answer = _sent(b.handle(seen, 1.6), Answer)[0]
    assert dict((r, n) for r, _, _, n in answer.held) == {"a": 2, "b": 1}  # b holds a's prior motion and frame
    a.handle(answer, 1.7)
    assert a.counters.stale == 1 and a.counters.rejected == 0 and a.log == []
    assert a.holder.inputs["b"] == b.holder.inputs["b"] and a.holder.known["b"]["b"].count == 1
    # b cannot know its Answer arrived: it holds a's inputs, and knows a holds nothing of its own.
    assert b.holder.known["a"]["b"].count == 0 and b.holder.known["a"]["a"].count == 2


def _live_team(rng, team, loss, monkeypatch):
    """Relay agents in real time on a clock of their own each, messages delayed at random (in order per
    sender and receiver, as Zenoh keeps them) and a share of the Answers lost."""
    import heapq

    from agent.node import REPLY, REQUEST

    monkeypatch.setattr(relay_module, "SNAPSHOT_EVERY", 3)  # reruns from close by and far back alike
    nodes = {r: timed_node(TimedSettings(r, team, "none", gate_nis=1e300, reply_timeout_s=0.3, fusion="relay"))
             for r in team}
    cov = rowmajor_of((0.04, 0.0, 0.0, 0.04, 0.0, 0.01))
    for k, r in enumerate(team):
        nodes[r].handle(Prior(r, 0.0, 0, float(k), 0.0, 0.0, cov), 0.0)
    events: list = []
    order = iter(range(10**9))
    for r in team:
        lag_s, t = rng.uniform(0.0, 0.5), 0.0
        while t < 5.0:
            t = round(t + rng.choice([0.05, 0.07, 0.1]), 3)
            if rng.random() < 0.3:
                seen = rng.sample([o for o in team if o != r], rng.randint(1, len(team) - 1))
                msg = Frame(r, t, tuple((o, rng.uniform(0.5, 3.0), rng.uniform(-3.0, 3.0)) for o in seen))
            else:
                msg = Motion(r, t, rng.uniform(0.0, 0.3), rng.uniform(-0.3, 0.3))
            heapq.heappush(events, (t + lag_s, next(order), r, msg))
        for k in range(140):
            heapq.heappush(events, (0.05 * k, next(order), r, None))  # the agent's clock ticks
    last_s: dict = {}
    while events:
        now_s, _, to, msg = heapq.heappop(events)
        node = nodes[to]
        for s in (node.tick(now_s) if msg is None else node.handle(decode(msg.encode()), now_s)):
            if s.channel in (REQUEST, REPLY) and not (s.channel == REPLY and rng.random() < loss):
                at_s = last_s[(to, s.to)] = max(now_s + rng.uniform(0.0, 0.4), last_s.get((to, s.to), 0.0))
                heapq.heappush(events, (at_s, next(order), s.to, s.msg))
        for r, n in nodes.items():  # what a robot knows a teammate holds, the teammate holds
            for t, known in n.holder.known.items():
                theirs = nodes[t].holder.holdings()
                assert all(k.count <= theirs[l].count and k.bound <= theirs[l].bound for l, k in known.items())
    return nodes


@pytest.mark.parametrize("seed", range(3))
def test_live_relay_agents_with_late_and_lost_answers_never_overreach_and_each_runs_the_filter_on_what_it_holds(
        seed, monkeypatch):
    from agent.relay import TimedRelay

    nodes = _live_team(random.Random(seed), ("a", "b", "c", "d"), 0.2, monkeypatch)
    assert sum(n.counters.skipped_timeout for n in nodes.values()) > 0  # answers were late or lost
    for r, n in nodes.items():
        assert n.counters.rejected == 0 and not any(kind == "inconsistent" for kind, _ in n.log)
        h = n.holder
        h.settle()
        fresh = TimedRelay(r, h.team, {}, h.filter.control, h.filter.measurement, h.filter.gate_nis)
        fresh.start(r, h.starts[r])
        fresh.take(h.missing_for({}))
        for item in h.inputs[r]:
            fresh.own(item)
        fresh.reach(h.bound[r])
        fresh.settle()
        assert fresh.inputs == h.inputs and fresh.bound == h.bound
        assert np.max(np.abs(fresh.filter.x - h.filter.x)) <= 1e-9
        assert np.max(np.abs(fresh.filter.p - h.filter.p)) <= 1e-9


def test_relayed_sections_that_break_the_order_are_refused_whole_and_a_robots_own_are_left():
    from agent.relay import RelayError, RobotStart, Section

    team = ("a", "b", "c")
    h = _holders(team, {r: Pose(float(k), 0.0, 0.0) for k, r in enumerate(team)},
                 dict.fromkeys(team, (0.01, 0.0, 0.0, 0.01, 0.0, 0.01)))
    a, b = h["a"], h["b"]
    start_b = b.starts["b"]
    for t in (0.1, 0.2):
        b.own(TimedInput(t, 0, 0.1, 0.0, ()))
    good = b.missing_for({}, "a")
    moved = Section("b", b.bound["b"], 0, start_b, (TimedInput(0.2, 0, 0.1, 0.0, ()), TimedInput(0.1, 0, 0.1, 0.0, ())))
    early = Section("b", b.bound["b"], 0, RobotStart(0.15, *start_b[1:]), good[0].inputs)
    unknown = Section("c", (0.1, 2.0), 0, None, (TimedInput(0.1, 0, 0.1, 0.0, ()),))
    beyond = Section("b", (0.1, 1.0), 0, start_b, good[0].inputs)
    for bad in ((moved,), (early,), (beyond,), (*good, unknown)):  # the last: all or nothing
        with pytest.raises(RelayError):
            a.take(bad)
        assert a.inputs["b"] == [] and "b" not in a.starts
    a.take((*good, Section("a", (9.0, 0.0), 0, None, (TimedInput(9.0, 0, 1.0, 0.0, ()),))))
    assert a.inputs["b"] == b.inputs["b"] and a.inputs["a"] == []  # its own, relayed back, are left


def test_a_relay_agent_refuses_a_motion_at_its_last_frames_stamp_and_an_answer_from_outside_the_team():
    a, b = _relay_pair()
    seen = _sent(a.handle(Frame("a", 0.1, (("b", 2.0, 0.0),)), 0.0), Seen)[0]
    a.handle(_sent(b.handle(seen, 0.0), Answer)[0], 0.0)
    a.handle(Motion("a", 0.1, 0.2, 0.0), 0.0)  # before the frame in the team's order
    assert a.counters.too_old == 1 and a.log[-1][0] == "too-old" and a.counters.failed == 0
    stranger = Answer("z", 0.1, "a", "inputs", "none", 0.0, 0.0, 0.0, rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01)),
                      rule="relay", held=(("z", 0.1, 2, 1),))
    assert a.handle(stranger, 0.0) == [] and a.counters.rejected == 1 and a.log[-1][0] == "unknown-sender"
    a.handle(Motion("a", 0.2, 0.2, 0.0), 0.0)
    assert a.counters.inputs == 3 and not a.busy  # it goes on
