"""The agent's warm-up: when it rehearses a step, and that a rehearsal changes nothing."""

from __future__ import annotations

import dataclasses
import io
import time

from agent.node import AgentNode
from agent.process import AgentLoop, WarmUp, rehearse_step
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from tests.fakebus import RecordingTransport, run_lockstep, settings_for

PERIOD_S = 0.05


def planned(lead_s: float = 0.002) -> WarmUp:
    w = WarmUp(lead_s)
    w.saw_sensors(10.0, b"x")
    w.saw_sensors(10.0 + PERIOD_S, b"x")  # the next one is due at 10.1
    return w


def test_it_rehearses_lead_before_the_next_inputs_are_due():
    w = planned()
    assert abs(w.seconds_until(10.06) - (10.1 - 0.002 - 10.06)) < 1e-9
    assert w.seconds_until(10.099) == 0.0  # inside the lead: now
    w.done(10.099)
    # Rehearsed for 10.1: the next plan is one period on, without waiting for the inputs.
    assert abs(w.seconds_until(10.0995) - (10.15 - 0.002 - 10.0995)) < 1e-9
    w.saw_sensors(10.1003, b"x")  # the inputs came 0.3 ms late: the period moves by a tenth of that
    assert abs(w.period_s - 0.05003) < 1e-12
    assert abs(w.seconds_until(10.101) - (10.1003 + 0.05003 - 0.002 - 10.101)) < 1e-9


def test_it_never_delays_inputs_that_are_about_to_come():
    w = planned()
    assert w.seconds_until(10.09995) is not None
    # 0.05 ms before they are due is too late for this step: plan the next one.
    assert w.seconds_until(10.09995) > 0.04


def test_no_rehearsal_without_a_period_for_fast_steps_or_once_inputs_stop():
    assert WarmUp().seconds_until(1.0) is None  # nothing seen yet
    fast = WarmUp()
    fast.saw_sensors(1.0, b"x")
    fast.saw_sensors(1.001, b"x")  # 1 ms apart: lockstep or fast replay
    assert fast.seconds_until(1.0015) is None
    assert planned(lead_s=0.0).seconds_until(10.06) is None  # turned off
    assert planned().seconds_until(10.3) is None  # no inputs for 5 periods: the run is over


def test_a_rehearsal_sends_nothing_and_changes_no_state():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=30, p=1.0), seed=3)
    bus, _ = run_lockstep(sc)
    node = next(n for n in bus.nodes.values() if n.filter is not None)
    raw = next(m for m in sc.steps[-1].sensors() if m.sender == node.me).encode()
    before = (node.filter.pose, node.filter.cov, dataclasses.asdict(node.counters),
              dataclasses.asdict(node.filter.counters), node.done_step, list(node.log))
    rehearse_step(node, raw)
    after = (node.filter.pose, node.filter.cov, dataclasses.asdict(node.counters),
             dataclasses.asdict(node.filter.counters), node.done_step, list(node.log))
    assert after == before


def test_the_agent_loop_rehearses_on_its_main_thread_and_sends_nothing():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=3, p=1.0), seed=4)
    me = sc.team[0]

    loop = AgentLoop(AgentNode(settings_for(sc, me)), io.StringIO(), warm_up_lead_s=0.02)
    transport = RecordingTransport()
    loop.attach(transport)
    loop.process("msg", "prior", next(p for p in sc.priors if p.sender == me).encode())
    sent_before = len(transport.sent)
    raw = next(m for m in sc.steps[0].sensors() if m.sender == me).encode()
    now = time.monotonic()
    loop.warm_up.saw_sensors(now - 0.09, raw)
    loop.warm_up.saw_sensors(now - 0.04, raw)  # the next is due in 10 ms; the lead is 20 ms
    timeout = loop.tick_and_plan_sleep(None)
    assert loop.warm_up.count == 1
    assert len(transport.sent) == sent_before
    # Then it sleeps until the rehearsal after that, one period on (minus the lead), or less.
    assert 0.0 < timeout <= PERIOD_S
    bad = AgentLoop(AgentNode(settings_for(sc, me)), io.StringIO(), warm_up_lead_s=0.02)
    bad.attach(RecordingTransport())
    bad.process("msg", "prior", next(p for p in sc.priors if p.sender == me).encode())
    bad.warm_up.saw_sensors(now - 0.09, b"not msgpack")
    bad.warm_up.saw_sensors(now - 0.04, b"not msgpack")
    bad.tick_and_plan_sleep(None)  # a failed rehearsal is logged once and turns warm-up off
    assert bad.warm_up.count == 0 and bad.warm_up.lead_s == 0.0
    assert "warm-up rehearsal failed" in bad.log.getvalue()
