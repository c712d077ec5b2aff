"""Time-stamped agents over an in-memory bus: the lockstep replay's rounds give
exactly the in-process replay; real-time answers come from the history."""

from __future__ import annotations

import math
import random
from collections import deque

import numpy as np
import pytest

from agent.node import ESTIMATE, READY, REPLY, REQUEST
from agent.timed import DUTY
from agent.process import timed_node
from agent.timed import LandmarkPosition, TimedAgentNode, TimedSettings
from agent.models import Pose, cov3_of, rowmajor_of
from protocol.messages import Answer, Estimate, Frame, Motion, Prior, Seen, Through, decode
from simhub.mrclam import read_log
from simhub.replay import FRAME, ReplayConfig, lockstep_rounds, replay_inputs
from swarmloc.eval.replay import run_replay
from tests.test_mrclam import DATASET6, small_log


def settings_for(rid, team, config, landmarks, **kw):
    return TimedSettings(rid, team, config.anchors, config.control_noise(), config.measurement_noise(),
                         config.gate_nis, {k: LandmarkPosition(*v) for k, v in landmarks.items()}, **kw)


def as_message(rid, item):
    return Frame(rid, item.stamp_s, item.sightings) if item.kind == FRAME else Motion(rid, item.stamp_s, item.v_mps,
                                                                                      item.omega_radps)


class Bus:
    """Delivers what nodes send, through the wire format, in an order the test picks."""

    def __init__(self, nodes, rng=None):
        self.nodes = nodes
        self.queue = deque()
        self.rng = rng
        self.estimates = {}  # (robot, step) -> the last Estimate
        self.grid = {}  # (robot, n-th estimate) -> an Estimate, in the order they came
        self.max_step = dict.fromkeys(nodes, -1)

    def take(self, sender, sends):
        for s in sends:
            msg = decode(s.msg.encode())
            if s.channel == ESTIMATE:
                self.estimates[(sender, msg.step)] = msg
                self.grid[(sender, len(self.grid))] = msg
                self.max_step[sender] = max(self.max_step[sender], msg.step)
            elif s.channel in (REQUEST, REPLY):
                self.queue.append((s.to, msg))
            else:
                assert s.channel in (READY, DUTY)

    def give(self, rid, msg):
        self.take(rid, self.nodes[rid].handle(msg, 0.0))

    def pump(self):
        """Deliver in a random order, but each sender's messages to one receiver in the order
        they were sent, as a reliable Zenoh publisher does (the parts of a message stay in order)."""
        while self.queue:
            k = self.rng.randrange(len(self.queue)) if self.rng else 0
            to, msg = self.queue[k]
            k = next(j for j, (t, m) in enumerate(self.queue) if t == to and m.sender == msg.sender)
            to, msg = self.queue[k]
            del self.queue[k]
            self.give(to, msg)


def start(log, config, inputs, **kw):
    team = tuple(inputs.starts)
    landmarks = {k: tuple(v) for k, v in log.landmarks.items()}
    nodes = {r: timed_node(settings_for(r, team, config, landmarks, **kw)) for r in team}
    bus = Bus(nodes)
    for r, s in inputs.starts.items():
        for other in team:
            bus.take(r, nodes[r].peer_alive(other, 0.0))
        bus.give(r, Prior(r, s.stamp_s, 0, *s.pose, rowmajor_of(config.initial_cov())))
    return nodes, bus


def run_lockstep(log, config, inputs, rng, **kw):
    """What the lockstep replay does, in memory; the order of deliveries within a round is shuffled."""
    nodes, bus = start(log, config, inputs, clocked_by_through=True, **kw)
    bus.rng = rng
    sent = dict.fromkeys(nodes, 0)
    for rnd in lockstep_rounds(inputs):
        order = [r for r in nodes if rnd.inputs[r]]
        rng.shuffle(order)  # the observer may well go before the robots it sees
        for r in order:
            for item in rnd.inputs[r]:
                bus.give(r, as_message(r, item))
                sent[r] += 1
                if rng.random() < 0.3:  # teammates' messages often come before the rest of the batch
                    bus.pump()
        period = config.sample_period_s
        stamp = rnd.meeting[1] if rnd.meeting else (math.floor(inputs.end_s / period + 1e-9) + 1) * period
        for r in rnd.seen:
            bus.give(r, Through("simhub", stamp, rnd.meeting[0] if rnd.meeting else inputs.team[0]))
        bus.pump()
        waiting = [rnd.meeting[0]] if rnd.meeting else list(nodes)
        for r in waiting:
            assert bus.max_step[r] >= sent[r], (rnd.meeting, r)  # the round's barrier is reached
    return nodes, bus


def grid_estimates(estimates, team, stamps_s):
    """(samples, robots, 9) of the agents' estimates at the grid's stamps; NaN where none came."""
    index = {t: g for g, t in enumerate(stamps_s.tolist())}
    out = np.full((len(stamps_s), len(team), 9), np.nan)
    for (rid, _), est in sorted(estimates.items(), key=lambda kv: kv[0][1]):
        g = index.get(est.stamp_s)
        if g is not None:
            c = est.cov
            out[g, team.index(rid)] = (est.x_m, est.y_m, est.yaw_rad, c[0], c[1], c[2], c[4], c[5], c[8])
    return out


def simulated_log(folder):
    """A simulated run written as a log: every robot's frames share their stamps."""
    from simhub.config import ScenarioConfig
    from simhub.export import write_mrclam
    from simhub.scenario import simulate

    write_mrclam(simulate(ScenarioConfig(steps=400, p=0.5), 2), folder)
    return folder


@pytest.mark.parametrize("anchors, source", [("landmarks", "dataset6"), ("none", "dataset6"),
                                             ("stationary", "dataset6"), ("schedule", "dataset6"),
                                             ("landmarks", "simulated"), ("none", "simulated")])
def test_the_lockstep_rounds_give_exactly_the_in_process_replay(anchors, source, tmp_path):
    log = read_log(DATASET6 if source == "dataset6" else simulated_log(tmp_path / "log"))
    config = ReplayConfig(anchors=anchors, until_s=60.05)  # ends between two grid stamps
    inputs = replay_inputs(log, config)
    reference = run_replay("de-ekf", inputs, log.landmarks, config)
    nodes, bus = run_lockstep(log, config, inputs, random.Random(7))
    got = grid_estimates(bus.grid, inputs.team, reference.stamps_s)
    assert np.array_equal(np.isnan(got), np.isnan(reference.states))  # a sample for every robot started
    assert np.nanmax(np.abs(got - reference.states)) <= 1e-9
    c = reference.counts
    assert sum(n.counters.fused for n in nodes.values()) == sum(c.fused.values())
    assert sum(n.counters.gated for n in nodes.values()) == sum(c.gated.values())
    assert sum(n.counters.corrected_target for n in nodes.values()) == sum(c.corrected_target.values())
    assert sum(n.counters.skipped for n in nodes.values()) == sum(c.skipped.values())
    assert all(n.counters.rejected == 0 and n.counters.too_old == 0 for n in nodes.values())


@pytest.mark.parametrize("fusion, anchors, source", [
    ("pairwise", "landmarks", "dataset6"), ("pairwise", "none", "dataset6"), ("pairwise", "none", "simulated"),
    ("ci", "landmarks", "dataset6"), ("split-ci", "landmarks", "dataset6"), ("split-ci", "stationary", "dataset6"),
    ("split-ci", "none", "simulated")])
def test_each_fusion_rule_in_lockstep_rounds_gives_exactly_the_in_process_replay(fusion, anchors, source, tmp_path):
    """ci and split-ci: the observer fuses the Answer's belief and shared part by its
    rule. pairwise: each detection corrects both robots, the target computing the
    pair's update from the Seen, the observer the same update from the Answer."""
    log = read_log(DATASET6 if source == "dataset6" else simulated_log(tmp_path / "log"))
    config = ReplayConfig(anchors=anchors, until_s=60.05)
    inputs = replay_inputs(log, config)
    reference = run_replay(f"de-{fusion}", inputs, log.landmarks, config)
    nodes, bus = run_lockstep(log, config, inputs, random.Random(11), fusion=fusion)
    got = grid_estimates(bus.grid, inputs.team, reference.stamps_s)
    assert np.array_equal(np.isnan(got), np.isnan(reference.states))
    assert np.nanmax(np.abs(got - reference.states)) <= 1e-9
    c = reference.counts
    fused = sum(n.counters.fused for n in nodes.values())
    assert fused == sum(c.fused.values()) > 0
    assert sum(n.counters.gated for n in nodes.values()) == sum(c.gated.values())
    assert sum(n.counters.skipped for n in nodes.values()) == sum(c.skipped.values())
    halves = sum(n.counters.corrected_by_teammates for n in nodes.values())  # the targets' halves
    if fusion == "pairwise":
        assert 0 < halves <= fused  # fused counts the landmarks too
        assert anchors != "none" or halves == fused
    else:
        assert halves == 0  # the observer only
    assert all(n.counters.rejected == 0 and n.counters.skipped_rule == 0 for n in nodes.values())
    # Not the paper's rule: the same inputs give other estimates.
    ekf = run_replay("de-ekf", inputs, log.landmarks, config)
    assert np.nanmax(np.abs(ekf.states - reference.states)) > 1e-3


def first_of_two(tmp_path, fusion):
    """robot1's agent of the two-robot log on rule ``fusion``, started."""
    log = read_log(small_log(tmp_path / "log"))
    config = ReplayConfig(anchors="none")
    nodes, _ = start(log, config, replay_inputs(log, config), fusion=fusion)
    return nodes["robot1"]


def test_a_teammate_on_another_rule_is_answered_none_and_counted_and_nothing_is_corrected(tmp_path):
    a = first_of_two(tmp_path, "pairwise")
    before = (a.filter.pose, a.filter.cov)
    seen = Seen("robot2", 0.0, "robot1", 2.0, 0.1, 3.0, 0.0, 1.0, rowmajor_of((4.0, 0, 0, 4.0, 0, 0.1)), False)
    out = a.handle(seen, 0.0)  # from a teammate on the paper's rule: no factor
    assert [s.msg.corrects for s in out] == ["none"] and a.log[-1][0] == "inconsistent"
    assert (a.filter.pose, a.filter.cov) == before
    # An observer on the pairwise rule, answered by a teammate on another rule, corrects nothing and counts it.
    out = a.handle(Frame("robot1", 0.1, (("robot2", 2.5, 0.3),)), 0.0)
    sent = out[-1].msg
    assert isinstance(sent, Seen) and len(sent.factor) == 9
    a.handle(Answer("robot2", 0.1, "robot1", "observer", "none", 0, 0, 0, (1, 0, 0, 0, 1, 0, 0, 0, 1)), 0.0)
    assert a.counters.skipped_rule == 1 and a.counters.fused == 0 and not a.busy


@pytest.mark.parametrize("ours, theirs", [("ekf", "ci"), ("ci", "ekf")])
def test_a_teammate_that_sends_what_our_rule_sends_but_names_another_is_answered_none_and_not_fused(
        tmp_path, ours, theirs):
    """ekf and ci send the same numbers: only the rule a Seen or an Answer names tells them apart."""
    a = first_of_two(tmp_path, ours)
    before = (a.filter.pose, a.filter.cov)
    seen = Seen("robot2", 0.0, "robot1", 2.0, 0.1, 3.0, 0.0, 1.0, rowmajor_of((4.0, 0, 0, 4.0, 0, 0.1)), False,
                rule=theirs)
    out = a.handle(seen, 0.0)
    assert [s.msg.corrects for s in out] == ["none"] and a.counters.rejected == 1
    assert a.log[-1] == ("inconsistent", f"'robot2' runs another fusion rule ({theirs}) than ours ({ours}): "
                                         "its Seen is answered none")
    assert (a.filter.pose, a.filter.cov) == before
    sent = a.handle(Frame("robot1", 0.1, (("robot2", 2.5, 0.3),)), 0.0)[-1].msg
    assert isinstance(sent, Seen) and sent.rule == ours
    before = (a.filter.pose, a.filter.cov)
    a.handle(Answer("robot2", 0.1, "robot1", "observer", "none", 2.0, 0.5, 0.0, (1, 0, 0, 0, 1, 0, 0, 0, 1),
                    rule=theirs), 0.0)
    assert a.counters.skipped_rule == 1 and a.counters.fused == 0 and not a.busy
    assert (a.filter.pose, a.filter.cov) == before and a.log[-1][0] == "inconsistent"
    # Its none (it refused our Seen) is counted as the other rule's, not as a teammate that had not started.
    a.handle(Frame("robot1", 0.2, (("robot2", 2.5, 0.3),)), 0.0)
    a.handle(Answer("robot2", 0.2, "robot1", "none", "none", 0, 0, 0, (1, 0, 0, 0, 1, 0, 0, 0, 1), rule=theirs), 0.0)
    assert a.counters.skipped_rule == 2 and a.counters.skipped_not_started == 0 and not a.busy


def test_a_split_ci_observer_skips_and_counts_an_answer_without_the_independent_part(tmp_path):
    a = first_of_two(tmp_path, "split-ci")
    seen = a.handle(Frame("robot1", 0.1, (("robot2", 2.5, 0.3),)), 0.0)[-1].msg
    assert isinstance(seen, Seen) and seen.factor == ()
    before = (a.filter.pose, a.filter.cov)
    a.handle(Answer("robot2", 0.1, "robot1", "observer", "none", 2.0, 0.5, 0.0, (1, 0, 0, 0, 1, 0, 0, 0, 1)), 0.0)
    assert a.counters.skipped_rule == 1 and a.counters.fused == 0 and not a.busy
    assert (a.filter.pose, a.filter.cov) == before and a.log[-1][0] == "inconsistent"


def test_in_real_time_a_pairwise_agent_keeps_its_belief_while_its_own_seen_is_out():
    """The target computed the pair's update from our Seen: until its Answer, a
    teammate's Seen is held (one after us in the team's order) or answered none
    (one before us, which could be waiting on us), and both halves are of one update."""
    from agent.pairwise import factor_matrix, pair_update

    team = ("a", "b", "c")
    nodes = {r: TimedAgentNode(TimedSettings(r, team, "none", reply_timeout_s=1.0, fusion="pairwise")) for r in team}
    cov = rowmajor_of((0.04, 0.0, 0.0, 0.04, 0.0, 0.01))
    for r, (x, y) in zip(team, ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0))):
        nodes[r].handle(Prior(r, 0.0, 0, x, y, 0.0, cov), 0.0)
    b, c = nodes["b"], nodes["c"]
    out = b.handle(Frame("b", 0.1, (("c", 2.1, 1.5),)), 0.0)
    seen = out[-1].msg
    assert isinstance(seen, Seen) and seen.target == "c" and b.busy
    before = (b.filter.pose, b.filter.cov)
    from_a = Seen("a", 0.05, "b", 2.0, 0.0, 0.0, 0.0, 0.0, cov, False, (0.0,) * 9)
    from_c = Seen("c", 0.05, "b", 2.0, -1.6, 2.0, 2.0, 0.0, cov, False, (0.0,) * 9)
    assert [s.msg.corrects for s in b.handle(from_a, 0.0)] == ["none"] and b.counters.refused_exchanging == 1
    assert b.handle(from_c, 0.0) == []  # held until our exchange is done
    assert (b.filter.pose, b.filter.cov) == before
    c.handle(Motion("c", 0.1, 0.0, 0.0), 0.0)  # c's inputs reach the stamp: it may answer
    answer = next(s.msg for s in c.handle(decode(seen.encode()), 0.0) if isinstance(s.msg, Answer))
    assert answer.corrects == "both" and answer.outcome == "fused"
    u = pair_update(Pose(seen.x_m, seen.y_m, seen.yaw_rad), cov3_of(seen.cov), factor_matrix(seen.factor),
                    Pose(answer.x_m, answer.y_m, answer.yaw_rad), cov3_of(answer.cov), factor_matrix(answer.factor),
                    seen.range_m, seen.bearing_rad, *b.settings.measurement_noise.variances(seen.range_m),
                    b.settings.gate_nis)
    assert (c.filter.pose, c.filter.cov) == u.target  # the target's half
    out = b.handle(decode(answer.encode()), 0.0)
    assert b.counters.fused == 1 and not b.busy
    held = [s.msg for s in out if isinstance(s.msg, Answer)]
    assert [m.target for m in held] == ["c"] and held[0].corrects == "both"  # answered once ours was done
    # Our half is of the same update, and the held Seen was answered from the state after it.
    assert (held[0].x_m, held[0].y_m, held[0].yaw_rad) == tuple(u.observer[0])
    assert held[0].factor == tuple(u.cross.ravel().tolist())  # s_bc = S_bc+ of the first update


def agent_pair(fusion: str, reply_timeout_s: float = 1.0) -> tuple[TimedAgentNode, TimedAgentNode]:
    """Two live agents on ``fusion``, a at the origin, b 2 m ahead, from their priors at 0 s."""
    team = ("a", "b")
    nodes = [timed_node(TimedSettings(r, team, "none", reply_timeout_s=reply_timeout_s, fusion=fusion))
             for r in team]
    cov = rowmajor_of((0.04, 0.0, 0.0, 0.04, 0.0, 0.01))
    for n, x in zip(nodes, (0.0, 2.0)):
        n.handle(Prior(n.me, 0.0, 0, x, 0.0, 0.0, cov), 0.0)
    return nodes[0], nodes[1]


def _answer_in(out: list) -> Answer:
    return next(s.msg for s in out if isinstance(s.msg, Answer))


def _exchange(out: list) -> list:
    """The Seens and Answers among an agent's outputs (not its estimates)."""
    return [s for s in out if isinstance(s.msg, (Seen, Answer))]


def test_in_real_time_two_pairwise_agents_that_see_each_other_at_one_stamp_both_fuse():
    """b holds a's Seen (its inputs had not reached the stamp), then sees a at
    that stamp: it answers a before its own Seen goes out. Otherwise each would
    hold the other's Seen until their deadlines, and both halves be lost."""
    a, b = agent_pair("pairwise")
    seen_by_a = a.handle(Frame("a", 0.1, (("b", 2.02, 0.01),)), 0.0)[-1].msg
    assert b.handle(seen_by_a, 0.0) == []  # held: b's inputs have not reached 0.1
    out = _exchange(b.handle(Frame("b", 0.1, (("a", 1.98, math.pi - 0.01),)), 0.0))
    assert [type(s.msg) for s in out] == [Answer, Seen]  # a's detection first, as in the replay's order
    assert out[0].msg.corrects == "both" and out[0].msg.outcome == "fused"
    a.handle(out[0].msg, 0.0)
    assert not a.busy
    b.handle(_answer_in(a.handle(out[1].msg, 0.0)), 0.0)
    assert not b.busy
    for n in (a, b):
        assert n.counters.fused == n.counters.corrected_by_teammates == 1
        assert n.counters.refused_exchanging == n.counters.skipped_timeout == n.counters.stale == 0


def test_in_real_time_a_held_seen_from_a_teammate_before_us_and_ahead_of_our_inputs_gets_none():
    """Its sender may be waiting on us while our Seen waits on it: answered none
    as our Seen goes out, and counted."""
    a, b = agent_pair("pairwise")
    cov = rowmajor_of((0.04, 0.0, 0.0, 0.04, 0.0, 0.01))
    assert b.handle(Seen("a", 0.2, "b", 2.0, 0.0, 0.0, 0.0, 0.0, cov, False, (0.0,) * 9), 0.0) == []
    out = _exchange(b.handle(Frame("b", 0.1, (("a", 1.98, math.pi - 0.01),)), 0.0))
    assert [type(s.msg) for s in out] == [Answer, Seen] and out[0].msg.corrects == "none"
    assert b.counters.refused_exchanging == 1


@pytest.mark.parametrize("prior", [(0.0,) * 6, (0.01, 0.0, 0.0, 0.01, 0.0, 0.0)])
def test_a_pairwise_agent_with_a_singular_covariance_answers_and_carries_on(prior):
    """A Prior may be only semi-definite (a yaw known exactly): the factors are still
    carried through the update (by the pseudo-inverse), and nothing stops."""
    team = ("a", "b")
    nodes = {r: TimedAgentNode(TimedSettings(r, team, "none", reply_timeout_s=1.0, fusion="pairwise")) for r in team}
    for r, x in zip(team, (0.0, 2.0)):
        nodes[r].handle(Prior(r, 0.0, 0, x, 0.0, 0.0, rowmajor_of(prior)), 0.0)
    seen = nodes["a"].handle(Frame("a", 0.0, (("b", 2.05, 0.02),)), 0.0)[-1].msg
    answer = next(s.msg for s in nodes["b"].handle(seen, 0.0) if isinstance(s.msg, Answer))
    assert answer.corrects == "both" and answer.outcome in ("fused", "gated", "degenerate")
    nodes["a"].handle(answer, 0.0)
    assert not nodes["a"].busy and nodes["a"].counters.rejected == 0
    for n in nodes.values():
        assert all(np.isfinite(f).all() for f in n.filter.filter.fusion.factors.values())


def test_a_seen_from_the_past_is_answered_from_the_history_and_beyond_it_with_none(tmp_path):
    log = read_log(small_log(tmp_path / "log"))
    config = ReplayConfig(anchors="none")
    inputs = replay_inputs(log, config)
    nodes, bus = start(log, config, inputs, history_s=0.5)
    a = nodes["robot1"]
    for item in inputs.inputs:
        if inputs.team[item.robot_index] == "robot1" and item.kind != FRAME:
            bus.give("robot1", as_message("robot1", item))
    assert a.filter.stamp_s == pytest.approx(1.485)
    wide = rowmajor_of((4.0, 0.0, 0.0, 4.0, 0.0, 0.1))
    out = a.handle(Seen("robot2", 1.2, "robot1", 2.0, 0.1, 3.0, 0.0, 1.0, wide, False), 0.0)
    answer = out[0].msg
    assert isinstance(answer, Answer) and answer.corrects == "observer"  # robot2 is far less certain
    past = a.filter.belief_at(1.2)
    assert (answer.x_m, answer.y_m) == (past[0].x_m, past[0].y_m) and a.filter.stamp_s == pytest.approx(1.485)
    out = a.handle(Seen("robot2", 0.5, "robot1", 2.0, 0.1, 3.0, 0.0, 1.0, wide, False), 0.0)
    assert out[0].msg.corrects == "none"  # 1 s back, beyond a 0.5 s history
    # A certain observer corrects us, late: applied to our belief now, and counted.
    sure = rowmajor_of((1e-6, 0.0, 0.0, 1e-6, 0.0, 1e-6))
    before = a.filter.cov
    there = a.filter.belief_at(1.3)[0]
    out = a.handle(Seen("robot2", 1.3, "robot1", 1.5 - there.x_m, 0.0, 1.5, there.y_m, math.pi, sure, False), 0.0)
    assert out[0].msg.corrects == "target" and a.counters.corrected_late == 1
    assert a.filter.cov[0] < before[0]
    assert isinstance(out[1].msg, Estimate)


def test_a_live_robot_answers_once_its_own_inputs_reach_the_stamp_and_times_out_on_a_silent_teammate(tmp_path):
    log = read_log(small_log(tmp_path / "log"))
    config = ReplayConfig(anchors="none")
    inputs = replay_inputs(log, config)
    nodes, bus = start(log, config, inputs, reply_timeout_s=0.2)
    a = nodes["robot1"]
    seen = Seen("robot2", 0.6, "robot1", 2.0, 0.1, 3.0, 0.0, 1.0, rowmajor_of((4.0, 0, 0, 4.0, 0, 0.1)), False)
    assert a.handle(seen, 0.0) == []  # robot1 is at 0.0 s: it waits for its inputs
    out = a.handle(Motion("robot1", 0.7, 0.1, 0.0), 0.0)
    assert any(isinstance(s.msg, Answer) for s in out)
    # robot1 sees robot2, which never answers: the frame is given up at its deadline.
    out = a.handle(Frame("robot1", 0.8, (("robot2", 2.5, 0.3),)), 10.0)
    assert isinstance(out[-1].msg, Seen) and a.busy and a.next_deadline_s() == pytest.approx(10.2)
    assert a.handle(Motion("robot1", 0.9, 0.1, 0.0), 10.1) == []  # held behind the frame
    out = a.tick(10.25)
    assert a.counters.skipped_timeout == 1 and not a.busy and a.filter.stamp_s == pytest.approx(0.9)
    assert any(isinstance(s.msg, Estimate) for s in out)
    assert a.handle(Answer("robot2", 0.8, "robot1", "observer", "none", 0, 0, 0, (1, 0, 0, 0, 1, 0, 0, 0, 1)),
                    10.3) == [] and a.counters.stale == 1


def test_under_the_schedule_a_prior_on_a_unix_time_clock_is_refused_in_one_line_and_a_good_one_taken():
    """A Prior stamped 1.7e9 s (Unix time) made the agent hash the schedule's
    1.7e8 duties before its first one: minutes and gigabytes, then once more at
    each duty. The schedule counts stamps from the team's start."""
    cov = rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))
    node = TimedAgentNode(TimedSettings("a", ("a", "b", "c"), "schedule"))
    assert node.handle(Prior("a", 1.7e9, 0, 0.0, 0.0, 0.0, cov), 0.0) == []
    assert node.filter is None and node.counters.rejected == 1
    assert node.log == [("too-far", "prior stamped 1.7e+09 s: --anchors schedule counts stamps from the team's "
                                    "start, and its duties end at 1e+07 s (a Unix-time clock?)")]
    out = node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, cov), 0.0)
    assert node.filter is not None and [s.channel for s in out].count(DUTY) == 1


def test_under_the_schedule_an_agent_announces_its_duties_and_warns_once_when_it_breaks_one():
    from agent.anchors import DutyRoster

    team = ("a", "b", "c")
    roster = DutyRoster(team, seed=0, duty_s=10.0)
    mine = roster.next_of("a", 0.0)
    node = TimedAgentNode(TimedSettings("a", team, "schedule"))
    out = node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))), 0.0)
    duties = [s.msg for s in out if s.channel == DUTY]
    assert [(d.stamp_s, d.end_s) for d in duties] == [(mine.start_s, mine.end_s)]
    # Standing still through the duty: an anchor all along, and then told of the next duty.
    t = 0.0
    while t < mine.start_s + 5.0:
        t += 0.1
        out = node.handle(Motion("a", t, 0.0, 0.0), 0.0)
        if t >= mine.start_s:
            assert node._standing(t) == (t < mine.end_s)
    announced = node._announced
    assert announced is not None and announced.stamp_s > mine.start_s
    # It moves in its next duty: no anchor from then, one warning, one count.
    t = announced.stamp_s + 1.0
    node.handle(Motion("a", t, 0.0, 0.0), 0.0)
    assert node._standing(t)
    for k in range(5):
        node.handle(Motion("a", t + 0.1 * (k + 1), 0.2, 0.0), 0.0)
    assert not node._standing(t + 0.6)
    assert node.counters.duties_broken == 1 and len(node.warnings) == 1 and "moved during" in node.warnings[0]


def test_a_jump_in_the_clock_is_refused_or_bounded_not_a_flood():
    from agent.timed import MAX_SAMPLES_AT_ONCE
    from protocol.messages import MAX_INPUT_GAP_S, Through

    node = TimedAgentNode(TimedSettings("a", ("a",), "none"))
    node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))), 0.0)
    node.handle(Motion("a", 0.05, 0.1, 0.0), 0.0)
    out = node.handle(Motion("a", 1e10, 0.1, 0.0), 0.0)  # a clock gone wrong
    assert out == [] and node.counters.too_far == 1 and node.filter.stamp_s == 0.05 and len(node.log) == 1
    out = node.handle(Motion("a", MAX_INPUT_GAP_S - 1.0, 0.1, 0.0), 0.0)  # a long gap, still taken
    assert node.filter.stamp_s == MAX_INPUT_GAP_S - 1.0
    assert 1 <= len(out) <= MAX_SAMPLES_AT_ONCE + 1  # the latest beliefs of the gap, not thousands
    # A replay's last Through lies past the log's end, however long before it our inputs ended: taken.
    stamp = node.filter.stamp_s
    out = node.handle(Through("simhub", stamp + 2 * MAX_INPUT_GAP_S, "a"), 0.0)
    assert node.counters.too_far == 1 and 1 <= len(out) <= MAX_SAMPLES_AT_ONCE + 1


def test_a_frame_or_a_seen_delivered_twice_is_refused_not_fused_twice():
    cov = rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))
    landmarks = {"lm1": LandmarkPosition(5.0, 0.0, 0.01, 0.01)}
    a = TimedAgentNode(TimedSettings("a", ("a", "b"), "landmarks", landmarks=landmarks))
    a.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, cov), 0.0)
    a.peer_alive("b", 0.0)
    a.handle(Motion("a", 0.1, 0.0, 0.0), 0.0)
    frame = Frame("a", 0.2, (("lm1", 5.0, 0.0),))
    a.handle(frame, 0.0)
    after_one = a.filter.cov
    a.handle(frame, 0.0)
    assert a.counters.fused == 1 and a.counters.frames == 1 and a.filter.cov == after_one
    assert a.counters.rejected == 1 and a.log[-1][0] == "duplicate"
    a.handle(Motion("a", 0.3, 0.0, 0.0), 0.0)  # our inputs reach the Seen's stamp
    # b, far more certain, sees a: a is corrected once, however often the Seen comes.
    seen = Seen("b", 0.3, "a", 8.0, math.pi, 8.0, 0.0, 0.0, rowmajor_of((1e-6, 0, 0, 1e-6, 0, 1e-6)), False)
    first = a.handle(seen, 0.0)
    assert [s.msg.corrects for s in first if isinstance(s.msg, Answer)] == ["target"]
    after_one = a.filter.cov
    again = a.handle(seen, 0.0)  # answered none, so that b does not wait for ever
    assert [s.msg.corrects for s in again] == ["none"] and a.filter.cov == after_one
    assert a.counters.corrected_by_teammates == 1 and a.counters.rejected == 2 and a.log[-1][0] == "duplicate"
    # Two detections of us in one frame of b's are two Seens at one stamp: both answered.
    other = Seen("b", 0.3, "a", 8.01, math.pi, 8.0, 0.0, 0.0, rowmajor_of((1e-6, 0, 0, 1e-6, 0, 1e-6)), False)
    assert [s.msg.corrects for s in a.handle(other, 0.0) if isinstance(s.msg, Answer)] == ["target"]


def test_a_through_that_comes_while_a_frame_waits_is_acted_on_after_it():
    from protocol.messages import Through

    team = ("a", "b")
    node = TimedAgentNode(TimedSettings("a", team, "none", reply_timeout_s=1.0))
    cov = rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))
    node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, cov), 0.0)
    node.peer_alive("b", 0.0)
    node.handle(Motion("a", 0.01, 0.1, 0.0), 0.0)
    out = node.handle(Frame("a", 0.32, (("b", 2.0, 0.1),)), 0.0)
    assert node.busy and isinstance(out[-1].msg, Seen)
    assert node.handle(Through("simhub", 0.55, "a"), 0.0) == []  # busy: nothing yet
    out = node.handle(Answer("b", 0.32, "a", "none", "none", 0.0, 0.0, 0.0, cov), 0.0)
    stamps = [round(s.msg.stamp_s, 6) for s in out if isinstance(s.msg, Estimate)]
    assert stamps == [0.32, 0.4, 0.5]  # the frame's, then the grid's up to the Through


def test_an_answer_whose_outcome_does_not_fit_what_it_corrects_is_refused():
    from protocol.messages import ProtocolError

    cov = rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))
    with pytest.raises(ProtocolError, match="does not go with"):
        Answer("b", 1.0, "a", "target", "none", 0.0, 0.0, 0.0, cov)
    with pytest.raises(ProtocolError, match="does not go with"):
        Answer("b", 1.0, "a", "observer", "fused", 0.0, 0.0, 0.0, cov)
