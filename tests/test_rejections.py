"""Refusals: counted per kind, said once per kind per interval; a nonsense
belief is skipped and counted, never raised."""

from __future__ import annotations

import io

from agent.node import AgentNode
from agent.process import MAX_FAILURES, AgentLoop
from protocol.messages import Belief, BeliefRequest
from protocol.rejections import Rejections
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from tests.fakebus import FakeBus, RecordingTransport, settings_for


def test_one_line_per_kind_per_interval_and_every_refusal_counted():
    said: list[str] = []
    r = Rejections(said.append, interval_s=10.0)
    for i in range(1000):  # a flood over 5 s
        r.note("undecodable", f"bad bytes #{i}", 100.0 + i * 0.005)
    r.note("wrong-sender", "a belief from 'r3' on a key of 'r2'", 101.0)
    assert said == ["refused (undecodable): bad bytes #0", "refused (wrong-sender): a belief from 'r3' on a key of 'r2'"]
    r.note("undecodable", "bad bytes #1000", 110.5)  # the next interval: said, with what went unsaid
    assert said[-1] == "refused (undecodable): bad bytes #1000 (and 999 more of this kind unsaid; 1001 in all)"
    assert r.counts == {"undecodable": 1001, "wrong-sender": 1} and r.total == 1002
    assert r.summary() == "undecodable 1001, wrong-sender 1"


def test_a_flood_of_bad_messages_is_one_log_line_and_every_one_counted():
    """0.15 MB of log per agent per second under a flood, before: now one line."""
    sc = simulate(ScenarioConfig(steps=3, p=0.0), seed=4)
    log = io.StringIO()
    loop = AgentLoop(AgentNode(ScenarioConfig(steps=3, p=0.0).agent_settings("r2", 4)), log)
    loop.attach(RecordingTransport())
    for _ in range(5000):
        loop.process("msg", "odom", b"\xc1 not msgpack")
    for _ in range(5000):  # valid, misaddressed
        loop.process("msg", "belief/request", BeliefRequest("r1", 0.05, 0, "r3", 1.0).encode())
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and "refused (undecodable)" in lines[0] and "refused (misaddressed)" in lines[1]
    assert loop.rejections.counts == {"undecodable": 5000, "misaddressed": 5000}
    assert loop.node.counters.rejected == 10000
    assert sc.team  # the scenario the settings came from


def test_a_belief_at_the_largest_variance_the_protocol_takes_leaves_every_step_finished_and_finite():
    """A valid-looking Belief whose variances were 1.797e308 once raised in the
    agent's callback and silenced the team; such a one is now refused on decode
    (tests/test_protocol.py). Every belief of this run is at the largest
    variance the protocol takes: no agent raises, every step is finished, and
    every estimate is finite."""
    import dataclasses

    import numpy as np

    from agent.node import Send
    from protocol.messages import MAX_VARIANCE

    huge = (MAX_VARIANCE, 0.0, 0.0, 0.0, MAX_VARIANCE, 0.0, 0.0, 0.0, MAX_VARIANCE)

    class Tampering(FakeBus):
        def _route(self, sender, out, now_s=0.0):
            out = [Send(s.channel, s.to, dataclasses.replace(s.msg, cov=huge)) if isinstance(s.msg, Belief) else s
                   for s in out]
            super()._route(sender, out, now_s)

    sc = simulate(ScenarioConfig(steps=300, p=1.0), seed=3)
    bus = Tampering({r: AgentNode(settings_for(sc, r)) for r in sc.team})
    bus.start(sc)
    for k in range(len(sc.steps)):
        bus.step(sc, k)
    counters = [n.counters for n in bus.nodes.values()]
    assert sum(c.robot_detections for c in counters) > 0
    assert all(n.done_step == len(sc.steps) - 1 for n in bus.nodes.values())
    assert all(np.isfinite([e.x_m, e.y_m, *e.cov]).all() for e in bus.estimates.values())


def test_far_future_stamps_never_take_a_place_in_a_timed_agents_buffer():
    from agent.models import rowmajor_of
    from agent.timed import TimedAgentNode, TimedSettings
    from protocol.messages import Motion, Prior, Seen

    node = TimedAgentNode(TimedSettings("a", ("a", "b"), "none"))
    node.peer_alive("b", 0.0)
    node.handle(Prior("a", 0.0, 0, 0.0, 0.0, 0.0, rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))), 0.0)
    cov = rowmajor_of((0.01, 0, 0, 0.01, 0, 0.01))
    for k in range(node.settings.max_buffered_inputs + 10):
        node.handle(Motion("a", 1e6 + k, 0.1, 0.0), 0.0)
        node.handle(Seen("b", 1e6 + k, "a", 1.0, 0.0, 1.0, 0.0, 0.0, cov, False), 0.0)
    assert node.counters.too_far == 2 * (node.settings.max_buffered_inputs + 10)
    assert node.counters.dropped_inputs == 0 and {kind for kind, _ in node.log} == {"too-far"}
    node.handle(Motion("a", 0.5, 0.1, 0.0), 0.0)  # the real input still has its place
    assert node.counters.inputs == 1 and node.filter.stamp_s == 0.5


def test_an_input_whose_handling_raises_is_said_once_counted_and_the_agent_takes_its_next_inputs():
    """In the process, an exception from the node went up into Zenoh's callback
    thread: a traceback per message, and nothing said in the agent's report.
    A defect reached by one kind of input now costs that input alone."""
    import dataclasses

    class Defective(AgentNode):
        def _on_request(self, req, now_s):
            raise ZeroDivisionError("float division by zero")

    config = ScenarioConfig(steps=5, p=0.0)
    sc = simulate(config, 4)
    me = sc.steps[0].tick.stationary  # final at once, every step of the period: no partner needed
    assert all(step.tick.stationary == me for step in sc.steps)
    log = io.StringIO()
    loop = AgentLoop(Defective(config.agent_settings(me, 4)), log)
    transport = RecordingTransport()
    loop.attach(transport)
    for other in sc.team:
        loop.process("alive", other, b"")
    loop.process("msg", "prior", next(p for p in sc.priors if p.sender == me).encode())
    asker = next(r for r in sc.team if r != me)
    for _ in range(50):
        loop.process("msg", "belief/request", BeliefRequest(asker, 0.05, 0, me, 1.0).encode())
    for step in sc.steps:
        mine = next(m for m in step.sensors() if m.sender == me)
        loop.process("msg", "sensors", dataclasses.replace(mine, sent_s=0.0).encode())
    lines = log.getvalue().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"agent {me}: refused (failed): a belief_request from {asker!r} raised ZeroDivisionError")
    assert "(at test_rejections.py:" in lines[0]
    assert loop.rejections.counts == {"failed": 50} and loop.node.counters.failed == 50
    assert [s.msg.step for s in transport.sent if s.channel == "estimate"] == list(range(len(sc.steps)))
    assert not loop.gave_up and loop.exit_at_s is None
    # So many, and its state is not to be trusted: it exits, with code 1, for a supervisor to start it again.
    for _ in range(MAX_FAILURES - 50):
        loop.process("msg", "belief/request", BeliefRequest(asker, 0.05, 0, me, 1.0).encode())
    assert loop.gave_up and loop.exit_at_s is not None
    assert log.getvalue().splitlines()[-1].endswith(f"{MAX_FAILURES} inputs failed (a defect of the agent's, said "
                                                    "above): its state is not to be trusted, so it exits")


def test_a_deadline_whose_handling_raises_is_not_run_again_at_once():
    """Its step stayed due, and the agent's main thread slept 0 s between tries: a core at 100 %."""
    from agent.process import _MAX_SLEEP_S

    class Defective(AgentNode):
        def tick(self, now_s):
            raise RuntimeError("a defect")

        def next_deadline_s(self):
            return 0.0  # long past

    loop = AgentLoop(Defective(ScenarioConfig(steps=3, p=0.0).agent_settings("r2", 4)), io.StringIO())
    loop.attach(RecordingTransport())
    assert [loop.tick_and_plan_sleep(None, now_s=100.0 + k) for k in range(3)] == [_MAX_SLEEP_S] * 3
    assert loop.node.counters.failed == 3


def test_a_simhub_whose_token_goes_just_before_its_end_is_not_said_to_be_gone():
    """Through a router the simhub's token often went before its End came, and
    every agent said, at the end of every run, that the simhub was gone without
    ending it. That is said only once it has been so for a second."""
    import time

    from agent.process import _SIMHUB_GONE, _SIMHUB_UP
    from protocol.ids import SIMHUB
    from protocol.messages import End

    config = ScenarioConfig(steps=3, p=0.0)
    for end_comes in (True, False):
        log = io.StringIO()
        loop = AgentLoop(AgentNode(config.agent_settings("r2", 4)), log)
        loop.attach(RecordingTransport())
        loop.process(_SIMHUB_UP, SIMHUB, b"")
        loop.process(_SIMHUB_GONE, SIMHUB, b"")
        if end_comes:
            loop.process("msg", "sensors", End(SIMHUB, 0.15, 3).encode())
        loop.tick_and_plan_sleep(loop.exit_at_s, now_s=time.monotonic() + 1.5)
        said = log.getvalue()
        assert ("gone without ending the run" in said) is not end_comes, said
        assert ("ended the run after 3 inputs" in said) is end_comes
