"""The agent logic over an in-memory bus: it computes exactly what the
in-process DE-EKF computes, whatever order messages arrive in, and talks
only because of detections."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.histogram import BIN_WIDTH
from agent.node import ANCHOR, ESTIMATE, REPLY, REQUEST, AgentNode
from agent.ordering import may_fuse
from protocol.messages import Anchor, Belief, BeliefRequest, Detection, Missed, Odometry, Refusal, Sensors
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_de_ekf
from tests.fakebus import (FakeBus, RecordingTransport, detections_per_step, reference_unasked, requests_per_step,
                           run_lockstep, settings_for)


@pytest.fixture(scope="module", params=[0.2, 1.0])
def scenario(request):
    return simulate(dataclasses.replace(ScenarioConfig(), steps=250, p=request.param), seed=5)


def test_equals_the_in_process_reference(scenario):
    bus, states = run_lockstep(scenario)
    ref = run_de_ekf(scenario)
    assert np.array_equal(states, ref.states)
    for rid, node in bus.nodes.items():
        assert node.counters.fused == ref.fused[rid]
        assert node.counters.gated == ref.gated[rid]
        assert node.counters.skipped == ref.skipped[rid]


@pytest.mark.parametrize("fusion", ["ci", "split-ci"])
def test_each_fusion_rule_equals_the_in_process_reference(scenario, fusion):
    """The rule's state crosses the wire (Belief.shared) and comes out as in process."""
    sc = dataclasses.replace(scenario, config=dataclasses.replace(scenario.config, fusion=fusion))
    bus, states = run_lockstep(sc)
    ref = run_de_ekf(sc, fusion=fusion)
    assert np.max(np.abs(states - ref.states)) <= 1e-9
    assert np.max(np.abs(states - run_de_ekf(sc).states)) > 1e-4  # the rule is not the paper's
    for rid, node in bus.nodes.items():
        assert node.counters.fused == ref.fused[rid] > 0
        assert node.counters.rejected == 0
        assert node.filter.fusion.name == fusion


@pytest.mark.parametrize("odd_rule", ["split-ci", "ci"])
def test_a_teammate_on_another_rule_is_answered_counted_and_not_fused(scenario, odd_rule):
    """r1 runs another rule in a team on ekf: the beliefs it gets name the paper's
    rule (and, for split-ci, lack the shared part). It says so, counts each, fuses
    none of them and keeps stepping. ci sends what ekf sends, but names its rule."""
    nodes = {rid: AgentNode(dataclasses.replace(settings_for(scenario, rid), fusion=odd_rule if rid == "r1" else "ekf"))
             for rid in scenario.team}
    bus = FakeBus(nodes)
    bus.start(scenario)
    for k in range(len(scenario.steps)):
        bus.step(scenario, k)
    odd, c = nodes["r1"], nodes["r1"].counters
    assert odd.done_step == len(scenario.steps) - 1
    assert c.rejected > 0 and c.fused == 0 and c.skipped_rule == c.rejected
    assert c.robot_detections == c.fused + c.gated + c.degenerate + c.skipped  # every detection accounted for
    assert any("the team runs different rules" in text for _, text in odd.log)
    others = [nodes[r] for r in scenario.team if r != "r1"]
    assert all(n.counters.fused > 0 for n in others)
    assert sum(n.counters.skipped_rule for n in others) > 0  # r1's beliefs are of another rule


@pytest.mark.parametrize("shuffle_seed", [1, 2, 3])
def test_any_delivery_order_gives_the_same_result(scenario, shuffle_seed):
    _, fifo = run_lockstep(scenario)
    _, shuffled = run_lockstep(scenario, shuffle_seed=shuffle_seed)
    assert np.array_equal(fifo, shuffled)


@pytest.mark.parametrize("shuffle_seed", [None, 4])
def test_sensors_messages_give_the_same_result(scenario, shuffle_seed):
    """One Sensors message per robot and step (what the simhub sends) equals the separate messages."""
    _, separate = run_lockstep(scenario)
    bus, bundled = run_lockstep(scenario, shuffle_seed=shuffle_seed, bundled=True)
    assert np.array_equal(separate, bundled)
    assert all(node.counters.rejected == 0 for node in bus.nodes.values())


def test_messages_only_because_of_detections(scenario):
    bus, _ = run_lockstep(scenario)
    per_step = detections_per_step(scenario)
    requests = requests_per_step(scenario)
    by_step: dict[int, list] = {}
    for step, channel, _, _ in bus.inter_agent:
        by_step.setdefault(step, []).append(channel)
    K = scenario.config.period_steps
    for k in range(len(scenario.steps)):
        channels = by_step.get(k, [])
        anchors = channels.count(ANCHOR)
        assert anchors == (1 if k % K == 0 else 0)
        # One request and one reply per detection by a moving robot, but for the
        # anchor's belief, which each observer asks for once a period, and for
        # teammates its detection places clearly after it.
        assert channels.count(REQUEST) == requests[k] <= per_step[k]
        assert channels.count(REPLY) == requests[k]
        assert len(channels) == anchors + 2 * requests[k]
    quiet = [k for k in range(len(scenario.steps)) if per_step[k] == 0 and k % K]
    if scenario.config.p < 0.5:
        assert quiet, "the scenario should have steps without detections"
    for k in quiet:
        assert k not in by_step


def test_the_anchors_belief_is_asked_for_once_a_period(scenario):
    """Later detections of the anchor reuse the belief it gave: it does not change while it stands still."""
    bus, _ = run_lockstep(scenario)
    saved = (sum(detections_per_step(scenario).values()) - sum(requests_per_step(scenario).values())
             - sum(reference_unasked(scenario).values()))
    assert sum(node.counters.anchor_reused for node in bus.nodes.values()) == saved
    if scenario.config.p == 1.0:
        assert saved > 0, "at p = 1 observers should see the anchor more than once a period"


def test_teammates_seen_after_us_are_not_asked(scenario):
    """A detection that places the target clearly after the observer sends no request;
    the reference skips the same detections, and none it would have fused."""
    bus, states = run_lockstep(scenario)
    unasked = reference_unasked(scenario)
    assert sum(unasked.values()) > 0
    assert sum(node.counters.skipped_by_sight for node in bus.nodes.values()) == sum(unasked.values())
    asked = {(step, msg.sender, msg.target) for step, channel, _, msg in bus.inter_agent if channel == REQUEST}
    assert not asked & set(unasked)
    # Without the rule every one of them is asked, and refused: the estimates do not change.
    plain = dataclasses.replace(scenario, config=dataclasses.replace(scenario.config, sight_margin_sigma=0.0))
    plain_bus, plain_states = run_lockstep(plain)
    assert np.array_equal(plain_states, states)
    assert sum(node.counters.skipped_by_sight for node in plain_bus.nodes.values()) == 0
    refused = {(step, msg.target, msg.sender) for step, channel, _, msg in plain_bus.inter_agent
               if channel == REPLY and isinstance(msg, Refusal) and msg.reason == "order"}
    assert set(unasked) <= refused


def test_with_too_small_a_margin_the_reference_loses_the_same_grants(scenario):
    """The rule is a heuristic: at 0.1 standard deviations it skips detections the
    order allows. The reference must skip exactly those too, or lockstep would differ."""
    tight = dataclasses.replace(scenario, config=dataclasses.replace(scenario.config, sight_margin_sigma=0.1))
    bus, states = run_lockstep(tight)
    events = []
    ref = run_de_ekf(tight, trace=events.append)
    lost = [e for e in events if e.unasked_by_sight and may_fuse(e.observer_key, e.target_key, False)]
    assert lost, "a margin of 0.1 std should skip some detections the order allows"
    assert np.array_equal(states, ref.states)
    assert not np.array_equal(states, run_de_ekf(scenario).states)  # those grants mattered
    for rid, node in bus.nodes.items():
        assert node.counters.fused == ref.fused[rid]


def test_a_target_is_asked_unless_every_detection_of_it_is_beyond_the_margin():
    """Two detections of one teammate in one step: one far beyond, one nearer. The observer asks."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=1, p=0.0), seed=2)
    still = sc.steps[0].tick.stationary
    me, target = [r for r in sc.team if r != still][:2]
    node = AgentNode(settings_for(sc, me))
    for other in sc.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in sc.priors if p.sender == me), 0.0)
    prior = next(p for p in sc.priors if p.sender == me)
    ax, ay = prior.x_m + 1.0, prior.y_m  # the anchor 1 m east of the observer, whatever way it faces
    node.handle(Anchor(still, 0.0, 0, 0, ax, ay), 0.0)
    odo = next(o for o in sc.steps[0].odometry if o.sender == me)
    away = math.pi - prior.yaw_rad  # a bearing that looks west, away from the anchor
    far = (target, 8.0, math.atan2(math.sin(away), math.cos(away)))  # 9 m from the anchor, 8 m beyond
    near = (target, 1.0, math.atan2(math.sin(-prior.yaw_rad), math.cos(-prior.yaw_rad)))  # on the anchor's side
    out = node.handle(Sensors(me, odo.stamp_s, 0, 0.0, 0.0, odo.dt_s, (far, near), 1.0), 0.0)
    assert [s.to for s in out if s.channel == REQUEST] == [target]
    assert node.counters.skipped_by_sight == 0
    node2 = AgentNode(settings_for(sc, me))
    for other in sc.team:
        node2.peer_alive(other, 0.0)
    node2.handle(prior, 0.0)
    node2.handle(Anchor(still, 0.0, 0, 0, ax, ay), 0.0)
    out = node2.handle(Sensors(me, odo.stamp_s, 0, 0.0, 0.0, odo.dt_s, (far, far), 1.0), 0.0)
    assert [s for s in out if s.channel == REQUEST] == []
    assert node2.counters.skipped_by_sight == 2 and node2.done_step == 0  # nothing to wait for: final at once


def test_bad_inputs_are_counted_and_change_nothing(scenario):
    node = AgentNode(settings_for(scenario, "r1"))
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(scenario.priors[0], 0.0)
    before = (node.filter.pose, node.filter.cov)
    out = []
    out += node.handle(Odometry("r2", 0.05, 0, 0.2, 0.0, 0.05, 0), 0.0)  # someone else's odometry
    out += node.handle(Detection("r3", 0.05, 0, "r1", 1.0, 0.0), 0.0)  # someone else's detection
    out += node.handle(BeliefRequest("r2", 0.05, 0, "r4", 1.0), 0.0)  # misaddressed
    out += node.handle(BeliefRequest("x9", 0.05, 0, "r1", 1.0), 0.0)  # unknown robot
    out += node.handle(Refusal("r2", 0.05, 0, "r3", "order"), 0.0)  # misaddressed reply
    assert out == []
    assert node.counters.rejected == 5 and len(node.log) == 5
    assert (node.filter.pose, node.filter.cov) == before
    # A reply nobody asked for is stale, not fatal.
    node.handle(Belief("r2", 0.05, 0, "r1", 0.5, 0.0, 0.0, 0.0, (1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4)), 0.0)
    assert node.counters.stale == 1


def test_bad_sensors_are_counted_and_change_nothing(scenario):
    me = scenario.steps[0].tick.stationary  # final at once at step 0: it needs no anchor
    node = AgentNode(settings_for(scenario, me))
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in scenario.priors if p.sender == me), 0.0)
    by_robot = {m.sender: m for m in scenario.steps[0].sensors()}
    theirs = next(m for r, m in by_robot.items() if r != me)
    assert node.handle(theirs, 0.0) == []  # someone else's inputs
    assert node.counters.rejected == 1 and node.done_step == -1
    node.handle(by_robot[me], 0.0)
    assert node.done_step == 0
    node.handle(by_robot[me], 0.0)  # step 0 again: stale
    assert node.counters.stale == 1
    future = next(m for m in scenario.steps[5].sensors() if m.sender == me)
    node.handle(future, 0.0)
    node.handle(future, 0.0)  # a second set of inputs for a buffered step
    assert node.counters.rejected == 2 and node.done_step == 0


def test_extra_detections_are_rejected_not_fused(scenario):
    me = scenario.steps[0].tick.stationary
    node = AgentNode(settings_for(scenario, me))
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in scenario.priors if p.sender == me), 0.0)
    k = 7  # buffered: the node is still before step 0
    odom = Odometry(me, 0.4, k, 0.2, 0.0, 0.05, 1)
    det = Detection(me, 0.4, k, next(r for r in scenario.team if r != me), 1.0, 0.0)
    node.handle(odom, 0.0)
    node.handle(det, 0.0)
    node.handle(det, 0.0)  # one more than the odometry announced
    assert node.counters.rejected == 1
    # Detections first, then an odometry that announces fewer of them.
    k2 = 8
    for _ in range(2):
        node.handle(dataclasses.replace(det, step=k2), 0.0)
    node.handle(dataclasses.replace(odom, step=k2), 0.0)
    assert node.counters.rejected == 2


def _stationary_node(scenario) -> tuple[AgentNode, str]:
    """The agent of the robot that stands still at step 0 (it takes the step at once), started."""
    me = scenario.steps[0].tick.stationary
    node = AgentNode(settings_for(scenario, me))
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in scenario.priors if p.sender == me), 0.0)
    return node, me


def test_a_detection_delivered_twice_before_its_odometry_is_refused_and_the_step_goes_on(scenario):
    node, me = _stationary_node(scenario)
    det = Detection(me, 0.05, 0, next(r for r in scenario.team if r != me), 1.0, 0.0)
    node.handle(det, 0.0)
    node.handle(det, 0.0)
    node.handle(Odometry(me, 0.05, 0, 0.2, 0.0, 0.05, 1), 0.0)
    assert node.done_step == 0 and node.counters.rejected == 1 and node.log[-1][0] == "duplicate"
    # Two distinct detections where the odometry announces one: the first is kept, the step goes on.
    other = next(r for r in scenario.team if r not in (me, det.target))
    node.handle(dataclasses.replace(det, stamp_s=0.1, step=1), 0.0)
    node.handle(dataclasses.replace(det, stamp_s=0.1, step=1, target=other), 0.0)
    node.handle(Odometry(me, 0.1, 1, 0.2, 0.0, 0.05, 1), 0.0)
    assert node.done_step == 1
    assert node.counters.rejected == 2 and "the last 1 refused" in node.log[-1][1]


@pytest.mark.parametrize("reply_timeout_s", [0.5, None], ids=["real-time", "lockstep"])
def test_in_real_time_a_step_whose_inputs_never_all_come_goes_on_without_them(reply_timeout_s):
    """A bridge that announced a detection it never sent, or lost one step's
    odometry, held the agent at that step for the rest of the run. In real time
    it now waits the reply timeout, then goes on without what is missing; in
    lockstep it waits, as every input comes there."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=5, p=0.0), seed=5)
    me = sc.steps[0].tick.stationary  # final at once: no partner needed
    assert all(step.tick.stationary == me for step in sc.steps)
    node = AgentNode(settings_for(sc, me, reply_timeout_s=reply_timeout_s))
    for other in sc.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in sc.priors if p.sender == me), 0.0)
    estimates = lambda out: [s.msg.step for s in out if s.channel == ESTIMATE]  # noqa: E731

    out = node.handle(Odometry(me, 0.05, 0, 0.2, 0.0, 0.05, 1), 0.0)  # its detection never comes
    out += node.tick(0.4)
    assert estimates(out) == [] and node.done_step == -1
    out = node.tick(0.6)
    if reply_timeout_s is None:
        assert estimates(out) == [] and node.done_step == -1 and node.next_deadline_s() is None
        return
    assert estimates(out) == [0] and node.counters.lost_detections == 1
    assert node.log[-1][0] == "incomplete" and "did not come within 0.5 s" in node.log[-1][1]

    # Step 1's inputs are lost; step 2's come. Still a wait first: they may be on their way.
    out = node.handle(Sensors(me, 0.15, 2, 0.2, 0.0, 0.05, (), 0.0), 1.0)
    assert estimates(out) == [] and node.next_deadline_s() == 1.5
    out = node.tick(1.5)
    assert estimates(out) == [2] and node.counters.lost_steps == 1 and node.next_deadline_s() is None
    assert node.log[-1] == ("incomplete", "no odometry of steps 1 to 1 came within 0.5 s: dead-reckoned through "
                                          "them with the last control") and node.warnings == []
    # Inputs that are only not here yet are no loss.
    out = node.tick(10.0) + node.handle(Sensors(me, 0.2, 3, 0.2, 0.0, 0.05, (), 0.0), 10.0)
    assert estimates(out) == [3] and node.counters.lost_steps == 1 and node.counters.lost_detections == 1
    # Step 4 lost; step 5's odometry here, its detection still on its way; step 6 whole. Only step 4 is lost,
    # and step 5 goes on with its own odometry once its detection is overdue too.
    node.handle(Odometry(me, 0.3, 5, 0.2, 0.0, 0.05, 1), 11.0)
    out = node.handle(Sensors(me, 0.35, 6, 0.2, 0.0, 0.05, (), 0.0), 11.0) + node.tick(11.5)
    assert estimates(out) == [] and node.counters.lost_steps == 2 and node.done_step == 4
    out = node.tick(12.0)
    assert estimates(out) == [5, 6] and node.counters.lost_detections == 2 and node.counters.lost_steps == 2


def test_end_to_end_latency_runs_from_the_sensors_publication():
    """The agent times a step from its Sensors' sent_s (a wall clock) to its estimate."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=3, p=1.0), seed=4)
    nodes = {rid: AgentNode(settings_for(sc, rid)) for rid in sc.team}
    bus = FakeBus(nodes, wall_minus_now_s=1000.0)  # wall clock = now_s + 1000 s
    bus.start(sc)
    for m in sc.steps[0].sensors(sent_s=1000.0 - 0.004):  # published 4 ms before now_s = 0
        bus.deliver(m.sender, m)
    bus.run_until_quiet(0.0)
    # p = 1: every robot detected a teammate, so every step is timed, the anchor's too.
    assert all(n.e2e_latency.n == 1 and n.latency.n == 1 for n in nodes.values())
    for n in nodes.values():
        assert 0.004 <= n.e2e_latency.percentile_s(50) <= 0.004 * (1 + BIN_WIDTH)
    # Detection -> corrected estimate: only the steps a teammate's belief corrected.
    anchor = sc.steps[0].tick.stationary
    assert nodes[anchor].e2e_corrected_latency.n == 0
    for n in nodes.values():
        assert n.e2e_corrected_latency.n == (1 if n.counters.fused else 0)
    assert any(n.counters.fused for n in nodes.values())
    # Without a wall clock (or without sent_s) nothing is timed end to end.
    plain = {rid: AgentNode(settings_for(sc, rid)) for rid in sc.team}
    bus = FakeBus(plain)
    bus.start(sc)
    bus.step(sc, 0, bundled=True)
    assert all(n.e2e_latency.n == 0 for n in plain.values())
    assert sum(n.latency.n for n in plain.values()) == len(plain)


def test_lost_partner_is_skipped_not_waited_for():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=60, p=1.0), seed=2)
    nodes = {rid: AgentNode(settings_for(sc, rid)) for rid in sc.team}
    bus = FakeBus(nodes)
    bus.start(sc)
    dead = next(r for r in sc.team if r != sc.steps[0].tick.stationary)
    bus.drop.add(dead)
    for rid, node in nodes.items():
        if rid != dead:
            bus._route(rid, node.peer_lost(dead, 0.0))
    for k in range(len(sc.steps)):
        bus.step(sc, k)
        for rid in sc.team:
            if rid != dead:
                assert (k, rid) in bus.estimates, (k, rid)
    assert sum(n.counters.skipped_lost for r, n in nodes.items() if r != dead) > 0


def test_realtime_deadline_skips_a_silent_partner():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=5, p=1.0), seed=4)
    nodes = {rid: AgentNode(settings_for(sc, rid, reply_timeout_s=0.01)) for rid in sc.team}
    bus = FakeBus(nodes)
    bus.start(sc)
    # A partner that is alive but never answers: its messages are dropped.
    silent = next(r for r in sc.team if r != sc.steps[0].tick.stationary)
    bus.drop.add(silent)
    bus.step(sc, 0)
    waiting = [r for r, n in nodes.items() if r != silent and (0, r) not in bus.estimates]
    for rid in waiting:
        bus._route(rid, nodes[rid].tick(1.0))
    bus.run_until_quiet(1.0)
    for rid in sc.team:
        if rid != silent:
            assert (0, rid) in bus.estimates
    assert sum(n.counters.skipped_timeout for n in nodes.values()) > 0


def test_a_dead_anchor_does_not_stall_its_period():
    """The robot scheduled to stand still dies before its period begins."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=150, p=1.0), seed=3)
    anchor_next = sc.steps[100].tick.stationary
    assert anchor_next != sc.steps[99].tick.stationary
    nodes = {rid: AgentNode(settings_for(sc, rid)) for rid in sc.team}
    bus = FakeBus(nodes)
    bus.start(sc)
    for k in range(100):
        bus.step(sc, k)
    # Its death is seen only after the next step's inputs are in: agents wait for its anchor.
    bus.drop.add(anchor_next)
    for m in (*sc.steps[100].odometry, *sc.steps[100].detections):
        bus.deliver(m.sender, m)
    bus.run_until_quiet()
    alive = [r for r in sc.team if r != anchor_next]
    assert all((100, r) not in bus.estimates for r in alive)
    for r in alive:
        bus._route(r, nodes[r].peer_lost(anchor_next, 0.0))
    bus.run_until_quiet()
    for k in range(101, 150):
        bus.step(sc, k)
    for k in range(100, 150):
        for r in alive:
            assert (k, r) in bus.estimates, (k, r)
    assert sum(nodes[r].counters.skipped_no_anchor for r in alive) > 0


def test_a_late_request_gets_the_belief_of_its_own_step():
    """In real time a partner may already be predicting the next step when a
    request for the last one arrives: it answers from that step's belief."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=20, p=1.0), seed=1)
    nodes = {rid: AgentNode(settings_for(sc, rid, reply_timeout_s=10.0)) for rid in sc.team}
    bus = FakeBus(nodes)
    bus.start(sc)
    for k in range(10):
        bus.step(sc, k)
    movers = [r for r in sc.team if r not in (sc.steps[9].tick.stationary, sc.steps[10].tick.stationary)]
    for mover in movers:  # one that asks a partner (the others may see that all rank after them)
        node = nodes[mover]
        for m in (*sc.steps[10].odometry, *sc.steps[10].detections):
            if m.sender == mover:
                node.handle(m, 0.0)  # it predicts step 10 and asks its partners; nobody answers yet
        if node.busy:
            break
    assert node.busy and node.done_step == 9
    asker = next(r for r in sc.team if r != mover)
    out = node.handle(BeliefRequest(asker, 0.5, 9, mover, 1e9), 0.0)
    assert len(out) == 1 and isinstance(out[0].msg, Belief)
    final9 = bus.estimates[(9, mover)]
    assert (out[0].msg.x_m, out[0].msg.y_m, out[0].msg.yaw_rad, out[0].msg.cov) == (
        final9.x_m, final9.y_m, final9.yaw_rad, final9.cov)
    assert (node.filter.pose.x_m, node.filter.pose.y_m) != (final9.x_m, final9.y_m)
    # A request for a step older than the last final one is stale.
    out = node.handle(BeliefRequest(asker, 0.45, 8, mover, 1e9), 0.0)
    assert [s.msg.reason for s in out] == ["stale"]


def test_agent_loop_times_the_estimate_when_it_is_published():
    """The Zenoh edge (with a fake transport) stamps the wall clock and reports each estimate's publication."""
    import io
    import time

    from agent.process import AgentLoop

    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=3, p=1.0), seed=4)
    me = sc.steps[0].tick.stationary  # final at once: no partner needed

    loop = AgentLoop(AgentNode(settings_for(sc, me)), io.StringIO())
    transport = RecordingTransport()
    loop.attach(transport)
    for other in sc.team:
        loop.process("alive", other, b"")
    loop.process("msg", "prior", next(p for p in sc.priors if p.sender == me).encode())
    mine = next(m for m in sc.steps[0].sensors() if m.sender == me)
    assert mine.detections, "the scenario should give the anchor a detection at p = 1"
    sent = dataclasses.replace(mine, sent_s=time.time() - 0.003)  # published 3 ms ago
    loop.process("msg", "sensors", sent.encode())
    assert [s.channel for s in transport.sent][-1] == "estimate"
    node = loop.node
    assert node.e2e_latency.n == 1 and node.latency.n == 1
    assert 0.003 <= node.e2e_latency.percentile_s(50) < 0.1


def test_far_future_inputs_are_refused_and_cannot_crowd_out_the_real_ones():
    """1200 forged Sensors for far steps once filled a 1000-step buffer, and the
    robot's real inputs were then dropped. Now they are refused and counted."""
    config = ScenarioConfig(steps=40, p=0.0)
    scenario = simulate(config, 1)
    node = AgentNode(config.agent_settings("r2", 1))
    prior = next(p for p in scenario.priors if p.sender == "r2")
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(prior, 0.0)
    for k in range(1200):
        node.handle(Sensors("r2", 0.05 * (5000 + k), 5000 + k, 0.2, 0.0, 0.05, (), 0.0), 0.0)
    assert node.counters.too_far == 1200 and node.counters.dropped_inputs == 0
    assert len(node.log) == 1200 and {kind for kind, _ in node.log} == {"too-far"}  # said by the transport, rate-limited
    for step in scenario.steps:
        for m in step.sensors():
            if m.sender == "r2":
                node.handle(m, 0.0)
        for anchor in [Anchor(step.tick.stationary, step.tick.stamp_s, step.tick.step,
                              step.tick.step // config.period_steps, 0.0, 0.0)]:
            if anchor.sender != "r2" and step.tick.step % config.period_steps == 0:
                node.handle(anchor, 0.0)
    assert node.done_step == config.steps - 1  # every real step was taken


def test_an_anchor_or_missed_steps_far_ahead_are_refused_before_they_cost_anything():
    """An Anchor for step 1e15 made the schedule hash every period up to it, and a
    Missed from step 1e15 made the agent predict through every step up to it:
    either held the agent for ever. Back from a cut, a jump is taken up to
    max_jump_steps, and no further."""
    config = ScenarioConfig(steps=5, p=0.0)
    sc = simulate(config, 1)
    node = AgentNode(config.agent_settings("r2", 1))
    for other in sc.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in sc.priors if p.sender == "r2"), 0.0)
    far = 10**15
    node.handle(Anchor("r1", 0.0, far, far // config.period_steps, 0.0, 0.0), 0.0)
    node.handle(Missed("r2", 0.0, far, ((0.0, 0.2, 0.0, 0.05),)), 0.0)
    node.rejoin()
    node.handle(Sensors("r2", 0.0, far, 0.2, 0.0, 0.05, (), 0.0), 0.0)
    assert node.counters.too_far == 3 and [kind for kind, _ in node.log] == ["too-far"] * 3
    jump = node.settings.max_jump_steps
    assert "more than 100000 steps ahead" in node.log[-1][1] and jump == 100_000
    node.handle(Sensors("r2", 0.0, jump - 1, 0.2, 0.0, 0.05, (), 0.0), 0.0)  # within the jump: taken
    assert node.counters.lost_steps == jump - 1 and node.done_step == jump - 2  # the step waits for its anchor


def test_a_belief_nobody_asked_for_is_dropped_counted_and_said():
    config = ScenarioConfig(steps=10, p=0.0)
    scenario = simulate(config, 1)
    node = AgentNode(config.agent_settings("r2", 1))
    cov = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01)
    for k in range(12):  # an outside peer answering requests nobody made
        assert node.handle(Belief("r3", 0.05, 3, "r2", 0.5, 1.0, 2.0, 0.0, cov), 0.0) == []
    assert node.counters.stale == 12 and node.counters.fused == 0
    assert len(node.log) == 12 and node.log[0][0] == "unsolicited" and "answers no request" in node.log[0][1]


def _lone_node(config: ScenarioConfig, scenario, robot: str) -> AgentNode:
    node = AgentNode(config.agent_settings(robot, 1))
    for other in scenario.team:
        node.peer_alive(other, 0.0)
    node.handle(next(p for p in scenario.priors if p.sender == robot), 0.0)
    return node


def _feed(node: AgentNode, config: ScenarioConfig, steps) -> list:
    """Each step's Sensors of the node's robot, and its period's anchor; the estimates published."""
    out = []
    for step in steps:
        k = step.tick.step
        if k % config.period_steps == 0 and step.tick.stationary != node.me:
            out += node.handle(Anchor(step.tick.stationary, step.tick.stamp_s, k, k // config.period_steps, 0.0, 0.0), 0.0)
        out += node.handle(next(m for m in step.sensors() if m.sender == node.me), 0.0)
    return out


def _missed(scenario, robot: str, first: int, last: int) -> Missed:
    odo = [next(o for o in scenario.steps[k].odometry if o.sender == robot) for k in range(first, last + 1)]
    return Missed(robot, odo[-1].stamp_s, first, tuple((o.stamp_s, o.v_mps, o.omega_radps, o.dt_s) for o in odo))


@pytest.mark.parametrize("held, first_missed", [(0, 100), (15, 100), (0, 150)])
def test_steps_missed_while_cut_off_are_dead_reckoned_from_their_odometry(held, first_missed):
    """Back from a cut, an agent gets the odometry of the steps it missed
    (Missed) before any newer input. It keeps the inputs that did reach it
    (``held``) and dead-reckons the others from it, publishing no estimate
    for them; steps older than the Missed's first are lost, with the last
    control held. With no detections at all, the result is the uncut run's."""
    config = ScenarioConfig(steps=400, p=0.0)
    scenario = simulate(config, 1)
    still = {scenario.steps[k].tick.stationary for k in range(0, 400, config.period_steps)}
    robot = next(r for r in scenario.team if r not in still)  # it moves all along
    uncut = _lone_node(config, scenario, robot)
    _feed(uncut, config, scenario.steps)
    node = _lone_node(config, scenario, robot)
    _feed(node, config, scenario.steps[:100 + held])
    out = node.handle(_missed(scenario, robot, first_missed, 299), 0.0)
    assert out == [] and node.done_step == 299  # the team passed those steps: nothing to say of them
    _feed(node, config, scenario.steps[300:])
    assert node.done_step == config.steps - 1
    assert node.counters.missed_steps == 300 - max(100 + held, first_missed)
    assert node.counters.lost_steps == first_missed - 100 - held if first_missed > 100 + held else node.counters.lost_steps == 0
    pose, ref = node.filter.pose, uncut.filter.pose
    if first_missed == 100:
        assert np.allclose(tuple(pose), tuple(ref), atol=1e-12) and np.allclose(node.filter.cov, uncut.filter.cov, atol=1e-12)
    else:  # 50 steps on the last control held: off, but only so far
        assert 0.0 < math.dist(pose[:2], ref[:2]) < 1.0


def test_a_missed_for_another_robot_is_refused():
    config = ScenarioConfig(steps=20, p=0.0)
    scenario = simulate(config, 1)
    node = _lone_node(config, scenario, "r2")
    assert node.handle(_missed(scenario, "r3", 0, 9), 0.0) == []
    assert node.done_step == -1 and node.log[-1][0] == "misaddressed"
