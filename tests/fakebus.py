"""An in-memory transport for unit tests of the agent logic.

It delivers every ``Send`` of a set of ``AgentNode``s, in FIFO order or in
a seeded random order, and drives them step by step in lockstep, like the
simhub and Zenoh do for real. It records every inter-agent message.
"""

from __future__ import annotations

import random
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from agent.node import ANCHOR, ESTIMATE, READY, REPLY, REQUEST, AgentNode, AgentSettings, Send
from protocol.messages import Estimate, Message, decode
from simhub.scenario import Scenario
from swarmloc.eval.methods import FusionEvent, run_de_ekf

INTER_AGENT = (ANCHOR, REQUEST, REPLY)


def settings_for(scenario: Scenario, robot_id: str, reply_timeout_s: float | None = None) -> AgentSettings:
    """The settings the launcher gives the agent of ``robot_id`` in this scenario."""
    return scenario.config.agent_settings(robot_id, scenario.seed, reply_timeout_s)


@dataclass
class FakeBus:
    nodes: dict[str, AgentNode]
    shuffle_seed: int | None = None
    estimates: dict[tuple[int, str], Estimate] = field(default_factory=dict)
    inter_agent: list[tuple[int, str, str | None, Message]] = field(default_factory=list)  # (step, channel, to, msg)
    ready: set[str] = field(default_factory=set)
    drop: set[str] = field(default_factory=set)  # robots whose agents are dead
    wall_minus_now_s: float | None = None  # a wall clock for the nodes, or none

    def __post_init__(self) -> None:
        self._rng = random.Random(self.shuffle_seed)
        self._queue: list[tuple[str | None, str, Message]] = []  # (destination robot, kind, msg)

    def _route(self, sender: str, out: list[Send], now_s: float = 0.0) -> None:
        for s in out:
            if s.channel in INTER_AGENT:
                self.inter_agent.append((getattr(s.msg, "step", -1), s.channel, s.to, s.msg))
            if s.channel == ESTIMATE:
                assert isinstance(s.msg, Estimate)
                self.estimates[(s.msg.step, s.msg.sender)] = s.msg
                wall_s = None if self.wall_minus_now_s is None else now_s + self.wall_minus_now_s
                self.nodes[sender].estimate_sent(s.msg.step, now_s, wall_s)  # published at once
            elif s.channel == READY:
                self.ready.add(s.msg.sender)
            elif s.channel == ANCHOR:
                for rid in self.nodes:
                    if rid != sender:
                        self._queue.append((rid, "msg", s.msg))
            else:
                self._queue.append((s.to, "msg", s.msg))

    def deliver(self, robot_id: str, msg: Message) -> None:
        self._queue.append((robot_id, "msg", msg))

    def run_until_quiet(self, now_s: float = 0.0) -> None:
        while self._queue:
            i = self._rng.randrange(len(self._queue)) if self.shuffle_seed is not None else 0
            to, _, msg = self._queue.pop(i)
            if to in self.drop or to not in self.nodes:
                continue
            self._route(to, self.nodes[to].handle(msg, now_s), now_s)

    def start(self, scenario: Scenario) -> None:
        for rid, node in self.nodes.items():
            for other in self.nodes:
                self._route(rid, node.peer_alive(other, 0.0))
        for prior in scenario.priors:
            self.deliver(prior.sender, prior)
        self.run_until_quiet()

    def step(self, scenario: Scenario, k: int, bundled: bool = False) -> None:
        """Deliver step k's inputs: Odometry and Detection messages, or one Sensors per robot."""
        step = scenario.steps[k]
        msgs: list[Message] = step.sensors() if bundled else [*step.odometry, *step.detections]
        if self.shuffle_seed is not None:
            self._rng.shuffle(msgs)
        for m in msgs:
            self.deliver(m.sender, m)
        self.run_until_quiet()


def run_lockstep(scenario: Scenario, shuffle_seed: int | None = None,
                 bundled: bool = False) -> tuple[FakeBus, np.ndarray]:
    """Drive one agent per robot through the whole scenario; return the states."""
    nodes = {rid: AgentNode(settings_for(scenario, rid)) for rid in scenario.team}
    bus = FakeBus(nodes, shuffle_seed)
    bus.start(scenario)
    states = np.full((len(scenario.steps), len(scenario.team), 9), np.nan)
    for k in range(len(scenario.steps)):
        bus.step(scenario, k, bundled)
        for i, rid in enumerate(scenario.team):
            e = bus.estimates.get((k, rid))
            if e is not None:
                c = e.cov
                states[k, i] = (e.x_m, e.y_m, e.yaw_rad, c[0], c[1], c[2], c[4], c[5], c[8])
    return bus, states


def reference_unasked(scenario: Scenario) -> Counter[tuple[int, str, str]]:
    """(step, observer, target) of the detections the in-process reference skips
    unasked, as a multiset (one count per detection): the observer's own
    detection placed the target clearly after it (``agent.ordering.unasked_by_sight``)."""
    events: list[FusionEvent] = []
    run_de_ekf(scenario, trace=events.append)
    return Counter((e.step, e.observer, e.target) for e in events if e.unasked_by_sight)


def requests_per_step(scenario: Scenario) -> dict[int, int]:
    """Belief requests the protocol sends at each step, from the scenario and
    the reference's sight decisions.

    One per detection of a teammate by a moving robot, except:
    - detections of the anchor after an observer's first of the period: it
      keeps the anchor's belief, which does not change while it stands still;
    - detections that place the target clearly after the observer
      (``reference_unasked``).
    """
    period_steps = scenario.config.period_steps
    unasked = reference_unasked(scenario)
    asked_anchor: set[tuple[str, int]] = set()  # (observer, period)
    counts: dict[int, int] = defaultdict(int)
    for s in scenario.steps:
        k, still = s.tick.step, s.tick.stationary
        for d in s.detections:
            if d.target not in scenario.team or d.sender == still or (k, d.sender, d.target) in unasked:
                continue
            if d.target == still:
                if (d.sender, k // period_steps) in asked_anchor:
                    continue
                asked_anchor.add((d.sender, k // period_steps))
            counts[k] += 1
    return counts


def detections_per_step(scenario: Scenario) -> dict[int, int]:
    counts: dict[int, int] = defaultdict(int)
    for s in scenario.steps:
        counts[s.tick.step] = sum(1 for d in s.detections if d.target in scenario.team and d.sender != s.tick.stationary)
    return counts


class RecordingTransport:
    """What ``agent.process.AgentLoop`` needs of a transport: decode and record every send."""

    def __init__(self) -> None:
        self.sent: list[Send] = []

    def decode(self, leaf: str, raw: bytes, key: str | None = None) -> Message:
        return decode(raw)

    def send_due(self, now_s: float) -> None:
        pass

    def next_due_s(self) -> float | None:
        return None

    def send(self, s: Send, now_s: float = 0.0) -> None:
        self.sent.append(s)
