"""The agent's warm-up: when it rehearses a step, and that a rehearsal changes nothing."""

from __future__ import annotations

import dataclasses
import io
import time

from agent.ekf import Outcome
from agent.node import AgentNode
from agent.process import AgentLoop, WarmUp, rehearse_step, warm_up_lead_for
from protocol.messages import Anchor
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from tests.fakebus import RecordingTransport, run_lockstep, settings_for

PERIOD_S = 0.05


def planned(lead_s: float = 0.002) -> WarmUp:
    w = WarmUp(lead_s)
    w.saw_sensors(10.0, 0, b"x")
    w.saw_sensors(10.0 + PERIOD_S, 1, b"x")  # the next one is due at 10.1
    return w


def test_it_rehearses_lead_before_the_next_inputs_are_due():
    w = planned()
    assert abs(w.seconds_until(10.06) - (10.1 - 0.002 - 10.06)) < 1e-9
    assert w.seconds_until(10.099) == 0.0  # inside the lead: now
    w.done(10.099)
    # Rehearsed for 10.1: the next plan is one period on, without waiting for the inputs.
    assert abs(w.seconds_until(10.0991) - (10.15 - 0.002 - 10.0991)) < 1e-9
    w.saw_sensors(10.1003, 2, b"x")  # the inputs came 0.3 ms late: the period moves by a tenth of that
    assert abs(w.period_s - 0.05003) < 1e-12
    assert abs(w.seconds_until(10.101) - (10.1003 + 0.05003 - 0.002 - 10.101)) < 1e-9


def test_it_never_delays_inputs_that_are_about_to_come():
    w = planned()
    # 0.5 ms before they are due is closer than a cold rehearsal lasts: plan the next one.
    assert w.seconds_until(10.0995) > 0.04


def test_repeated_or_stale_inputs_do_not_move_the_plan():
    w = planned()
    w.saw_sensors(10.0501, 1, b"x")  # step 1 again, 0.1 ms later
    w.saw_sensors(10.0502, 0, b"x")  # an older step
    assert abs(w.period_s - PERIOD_S) < 1e-12 and w.last_arrival_s == 10.0 + PERIOD_S and w.last_step == 1


def test_no_rehearsal_without_a_period_for_fast_steps_or_once_inputs_stop():
    assert WarmUp().seconds_until(1.0) is None  # nothing seen yet
    fast = WarmUp()
    fast.saw_sensors(1.0, 0, b"x")
    fast.saw_sensors(1.001, 1, b"x")  # 1 ms apart: a fast replay
    assert fast.seconds_until(1.0015) is None
    assert planned(lead_s=0.0).seconds_until(10.06) is None  # turned off
    assert planned().seconds_until(10.3) is None  # no inputs for 5 periods: the run is over


def test_a_lead_as_long_as_the_period_plans_nothing_instead_of_spinning():
    w = planned(lead_s=0.08)  # longer than the 50 ms period
    assert w.seconds_until(10.06) is None
    w = planned(lead_s=0.0495)  # leaves less than the 1 ms margin before the inputs
    assert w.seconds_until(10.06) is None


def test_without_inputs_it_rehearses_at_most_twice_then_stops():
    w = planned()
    now = 10.06
    rehearsals = 0
    for _ in range(100):  # the main thread's loop, with a clock that follows its plan
        wait = w.seconds_until(now)
        if wait is None:
            break
        now += wait
        if w.seconds_until(now) == 0.0:
            w.done(now)
            rehearsals += 1
    assert rehearsals == 2 and w.seconds_until(now) is None


def test_a_rehearsal_sends_nothing_and_changes_no_state():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=30, p=1.0), seed=3)
    bus, _ = run_lockstep(sc)
    for node in bus.nodes.values():
        raw = next(m for m in sc.steps[-1].sensors() if m.sender == node.me).encode()
        before = (node.filter.pose, node.filter.cov, dataclasses.asdict(node.counters),
                  dataclasses.asdict(node.filter.counters), node.done_step, list(node.log))
        assert rehearse_step(node, raw) is Outcome.FUSED  # the update itself is rehearsed, not gated
        after = (node.filter.pose, node.filter.cov, dataclasses.asdict(node.counters),
                 dataclasses.asdict(node.filter.counters), node.done_step, list(node.log))
        assert after == before


def _agent_loop(sc, me: str, lead_s: float = 0.002, reply_timeout_s: float | None = None,
                arrivals: tuple[float, float] | None = (100.0, 100.05), raw: bytes | None = None):
    """The AgentLoop of robot ``me`` after its prior, on a recording transport;
    with ``arrivals``, two Sensors seen one period apart (steps 0 and 1, of
    ``raw``, by default ``me``'s first Sensors)."""
    loop = AgentLoop(AgentNode(settings_for(sc, me, reply_timeout_s=reply_timeout_s)), io.StringIO(),
                     warm_up_lead_s=lead_s)
    transport = RecordingTransport()
    loop.attach(transport)
    loop.process("msg", "prior", next(p for p in sc.priors if p.sender == me).encode())
    if raw is None:
        raw = next(m for m in sc.steps[0].sensors() if m.sender == me).encode()
    if arrivals is not None:
        for step, arrival_s in enumerate(arrivals):
            loop.warm_up.saw_sensors(arrival_s, step, raw)
    return loop, transport, raw


def test_the_agent_loop_rehearses_on_its_main_thread_and_sends_nothing():
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=3, p=1.0), seed=4)
    me = sc.team[0]
    loop, transport, _ = _agent_loop(sc, me)  # the next Sensors is due at 100.1
    sent_before = len(transport.sent)
    assert abs(loop.tick_and_plan_sleep(None, now_s=100.07) - 0.028) < 1e-9  # sleep until the rehearsal
    assert loop.warm_up.count == 0
    timeout = loop.tick_and_plan_sleep(None, now_s=100.098)
    assert loop.warm_up.count == 1
    assert len(transport.sent) == sent_before
    assert abs(timeout - (100.15 - 0.002 - 100.098)) < 1e-9  # then until the one after, a period on
    bad, _, _ = _agent_loop(sc, me, raw=b"not msgpack")
    bad.tick_and_plan_sleep(None, now_s=100.098)  # a failed rehearsal is logged once and turns warm-up off
    assert bad.warm_up.count == 0 and bad.warm_up.lead_s == 0.0
    assert "warm-up rehearsal failed" in bad.log.getvalue()


def test_lockstep_agents_never_rehearse_however_slow_their_steps():
    """Lockstep (no reply deadline): the next step comes when the team is done, not on a clock."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=1), seed=1)
    assert warm_up_lead_for(settings_for(sc, "r1"), 0.002) == 0.0
    assert warm_up_lead_for(settings_for(sc, "r1", reply_timeout_s=0.025), 0.002) == 0.002


class _Poke:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _poking_loop():
    """An agent loop with a poke, whose next Sensors is due at 100.1."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=3, p=1.0), seed=4)
    loop, transport, raw = _agent_loop(sc, sc.team[0])
    loop.poke = poke = _Poke()
    return loop, poke, transport, raw


def test_with_a_poke_the_main_thread_only_pokes_and_zenohs_thread_rehearses():
    loop, poke, transport, _ = _poking_loop()
    loop.tick_and_plan_sleep(None, now_s=100.07)
    assert poke.sent == []  # not yet
    timeout = loop.tick_and_plan_sleep(None, now_s=100.098)
    assert len(poke.sent) == 1 and loop.warm_up.count == 0  # poked, not rehearsed here
    assert abs(timeout - (100.15 - 0.002 - 100.098)) < 1e-9  # the next plan, a period on
    sent_before = len(transport.sent)
    loop.on_poke(poke.sent[0])  # the poke arrives on Zenoh's thread
    assert loop.warm_up.count == 1 and len(transport.sent) == sent_before
    loop.on_poke(poke.sent[0])  # the same poke again: once only
    assert loop.warm_up.count == 1 and loop.pokes_overtaken == 1
    loop.tick_and_plan_sleep(None, now_s=100.0985)
    assert len(poke.sent) == 1  # once per arrival
    assert loop.node.counters.rejected == 0


def test_a_poke_that_comes_after_the_inputs_it_was_for_rehearses_nothing():
    loop, poke, _, raw = _poking_loop()
    loop.tick_and_plan_sleep(None, now_s=100.098)
    loop.warm_up.saw_sensors(100.1, 2, raw)  # the inputs overtook the poke
    loop.on_poke(poke.sent[0])
    assert loop.warm_up.count == 0 and loop.pokes_overtaken == 1


def test_a_poke_this_agent_did_not_send_is_rejected_and_logged():
    loop, poke, _, _ = _poking_loop()
    loop.tick_and_plan_sleep(None, now_s=100.098)
    for foreign in (b"", b"x" * 16, bytes(8) + poke.sent[0][8:]):
        loop.on_poke(foreign)
    assert loop.warm_up.count == 0 and loop.node.counters.rejected == 3
    assert loop.log.getvalue().count("a warm-up poke this agent did not send") == 3
    loop.on_poke(poke.sent[0])  # ours still works
    assert loop.warm_up.count == 1


def test_the_deadline_watch_lies_just_before_the_deadline_of_a_step_on_the_grid():
    w = planned()  # arrivals at 10.0 and 10.05, one period apart
    assert abs(w.deadline_watch_s(10.06, 0.025) - (10.05 + 0.025 - 0.002)) < 1e-9
    assert abs(w.deadline_watch_s(10.074, 0.025) - (10.10 + 0.025 - 0.002)) < 1e-9  # that one passed: the next
    assert abs(w.deadline_watch_s(10.17, 0.025) - (10.15 + 0.025 - 0.002)) < 1e-9
    assert w.deadline_watch_s(10.2, 0.025) is None  # no inputs for two periods: nothing to watch
    assert WarmUp().deadline_watch_s(1.0, 0.025) is None  # no period yet
    fast = WarmUp()
    fast.saw_sensors(1.0, 0, b"x")
    fast.saw_sensors(1.001, 1, b"x")
    assert fast.deadline_watch_s(1.0015, 0.025) is None  # a fast replay


def _loop_waiting_for_inputs(early_s: float):
    """An agent whose last inputs came a period ago (by the real clock), whose
    next step's Sensors is ``early_s`` ahead of the grid, and whose main
    thread has planned its sleep."""
    sc = simulate(dataclasses.replace(ScenarioConfig(), steps=2, p=1.0), seed=4)
    still = sc.steps[0].tick.stationary
    me = next(r for r in sc.team if r != still)
    loop, _, _ = _agent_loop(sc, me, lead_s=0.0, reply_timeout_s=0.025, arrivals=None)
    pose = next(p for p in sc.priors if p.sender == still)
    loop.process("msg", "anchor", Anchor(still, 0.0, 0, 0, pose.x_m, pose.y_m).encode())
    now = time.monotonic()
    loop.warm_up.saw_sensors(now - 0.1 + early_s, 100, b"x")
    loop.warm_up.saw_sensors(now - 0.05 + early_s, 101, b"x")  # the next is due about now + early_s
    loop.tick_and_plan_sleep(None)
    loop.wake.clear()
    loop.process("msg", "sensors", next(m for m in sc.steps[0].sensors() if m.sender == me).encode())
    assert loop.node.next_deadline_s() is not None  # it asked a teammate and waits
    return loop


def test_a_step_on_the_grid_of_arrivals_does_not_wake_the_main_thread_for_its_deadline():
    loop = _loop_waiting_for_inputs(early_s=0.0)
    assert not loop.wake.is_set()  # the main thread wakes before the deadline anyway
    assert loop.sleeping_until_s < loop.node.next_deadline_s()
    loop = _loop_waiting_for_inputs(early_s=0.025)  # 25 ms ahead of the grid: its deadline comes first
    assert loop.wake.is_set()
