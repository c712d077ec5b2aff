"""The agent process: one AgentNode behind a Zenoh transport.

Zenoh runs subscriber callbacks on its one thread (``swarmloc.net.
ONE_THREAD_RUNTIME``); each handles its message under one lock, which the
main thread also takes for real-time deadlines, so the agent logic stays
single-threaded and deterministic. Publishers are declared once.

Bad input (undecodable bytes, an invalid message, a misaddressed one) is
logged in one line, counted, and dropped; the agent carries on.
"""

from __future__ import annotations

import json
import math
import os
import resource
import signal
import sys
import threading
import time
import dataclasses
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from agent.ekf import Outcome
from agent.filter import FilterCounters
from agent.models import Pose
from agent.node import ANCHOR, ESTIMATE, READY, REPLY, REQUEST, AgentNode, AgentSettings, Send, cov9
from protocol.keys import Keys
from protocol.messages import Belief, BeliefRequest, Estimate, ProtocolError, Sensors, decode
from swarmloc.net import NetError, ZenohOptions, declare_publisher, direct, open_session

# Subscriber kinds the agent accepts on each of its keys.
_MSG, _ALIVE, _LOST, _SIMHUB_UP, _SIMHUB_GONE, _OBSERVER = "msg", "alive", "lost", "simhub-up", "simhub-gone", "observer"
# After the simhub leaves, finish the step in hand, then exit.
_LINGER_S = 0.5

# Real time: an agent sleeps for most of a step, and the next step's messages
# then find its code and data cold (scripts/bench_decode.py: 20 to 25 times
# slower than warm). So shortly before the next step's inputs are due, the
# agent rehearses a step on throwaway copies (``rehearse_step``).
# In 3 alternating pairs of real-time runs (N = 5, p = 0.5, 600 steps), a
# lead of 2 ms took 0.14 to 0.2 ms off the p50 latency; 0.7 ms was worse.
#
# The rehearsal runs where the inputs will be handled: on Zenoh's thread. The
# main thread pokes it with an empty message from a second session of this
# process, a client of our own listening endpoint, so the poke also takes
# the path a real input takes (the socket, Zenoh's receive code, the
# callback). Against the rehearsal on the main thread: -0.15 ms p50 in 6
# alternating pairs (400 steps each); the poke without the rehearsal was
# 0.08 ms worse than both together (5 pairs). A client agent (``--router``)
# listens nowhere, so its main thread rehearses.
DEFAULT_WARM_UP_LEAD_S = 0.002
_WARM_UP_MIN_PERIOD_S = 0.005  # faster steps (a fast replay) come warm anyway
_WARM_UP_MIN_BEFORE_S = 0.001  # closer to the inputs than a cold rehearsal lasts: it would only delay them
_PERIOD_SMOOTHING = 0.1
# The main thread wakes this long before a reply deadline on the arrivals' grid (WarmUp.deadline_watch_s).
_DEADLINE_WATCH_EARLY_S = 0.002


@dataclass
class WarmUp:
    """When to rehearse: ``lead_s`` before each Sensors is due. The due times
    come from the agent's own clock of arrivals (no other host's clock), one
    period apart, so the main thread can plan its sleep without being woken
    on the critical path of a step. Only the combined Sensors message arms
    it (not separate Odometry and Detection messages)."""

    lead_s: float = DEFAULT_WARM_UP_LEAD_S
    last_arrival_s: float = 0.0
    last_step: int = -1
    period_s: float = 0.0
    sensors_raw: bytes | None = None  # the last Sensors, to rehearse on
    done_for_n: int = 0  # the last rehearsal was for the arrival this many periods after the last one
    count: int = 0  # rehearsals run

    def saw_sensors(self, arrival_s: float, step: int, raw: bytes) -> None:
        """A new step's Sensors arrived (stale or repeated ones are ignored)."""
        if step <= self.last_step:
            return
        if self.last_arrival_s > 0.0 and arrival_s > self.last_arrival_s:
            gap_s = arrival_s - self.last_arrival_s
            # Smoothed: an arrival's own jitter (up to a millisecond, while the team
            # shares the cores) must not move the next plan by as much.
            self.period_s = gap_s if self.period_s == 0.0 else self.period_s + _PERIOD_SMOOTHING * (gap_s - self.period_s)
        self.last_arrival_s = arrival_s
        self.last_step = step
        self.sensors_raw = raw
        self.done_for_n = 0

    def _next(self, now_s: float) -> int | None:
        """The next arrival to rehearse for, in periods after the last one; None if
        there is none: no period known, steps too fast for the lead, the one due
        too close, or no inputs for two periods (the run is over or stalled)."""
        p = self.period_s
        if (not self.lead_s > 0.0 or self.sensors_raw is None or p < _WARM_UP_MIN_PERIOD_S
                or self.lead_s >= p - _WARM_UP_MIN_BEFORE_S):
            return None
        n = max(1, self.done_for_n + 1, math.ceil((now_s + _WARM_UP_MIN_BEFORE_S - self.last_arrival_s) / p))
        return n if n <= 2 else None

    def seconds_until(self, now_s: float) -> float | None:
        """How long until the next rehearsal (0.0: now), or None if none is planned."""
        n = self._next(now_s)
        return None if n is None else max(0.0, self.last_arrival_s + n * self.period_s - self.lead_s - now_s)

    def deadline_watch_s(self, now_s: float, reply_timeout_s: float) -> float | None:
        """When the main thread should next be awake for a reply deadline, or None
        (no period known, or steps too fast): a little before the deadline of a
        step whose inputs come on the grid of arrivals (the last one, then one
        period apart). A step that starts on the grid then sets its deadline
        after the main thread's planned wake-up, and need not wake it in the
        middle of the step's burst of traffic.

        Against a wake-up for each step's deadline, in two batches of 6
        alternating pairs of real-time runs (N = 5, p = 0.5, 400 steps): -0.10
        and -0.06 ms p50 latency (medians), and late steps in 0 of 12 runs,
        against 3 of 12."""
        p = self.period_s
        if p < _WARM_UP_MIN_PERIOD_S or self.last_arrival_s <= 0.0 or now_s > self.last_arrival_s + 2 * p + reply_timeout_s:
            return None  # or no inputs for two periods: the run is over or stalled
        t = self.last_arrival_s + reply_timeout_s - _DEADLINE_WATCH_EARLY_S
        if t <= now_s:
            t += math.floor((now_s - t) / p + 1.0) * p
        return t

    def done(self, now_s: float) -> None:
        """The rehearsal planned for now is under way: plan the next one."""
        n = self._next(now_s)
        if n is not None:
            self.done_for_n = n


def warm_up_lead_for(settings: AgentSettings, lead_s: float) -> float:
    """The warm-up lead an agent uses: none in lockstep (no reply deadline),
    where the next step comes when the team is done, not on a clock."""
    return lead_s if settings.reply_timeout_s is not None else 0.0


def rehearse_step(node: AgentNode, sensors_raw: bytes) -> Outcome | None:
    """Run the costly parts of a step on throwaway copies, so that their code
    and data are in the caches when the real one comes: decode its Sensors,
    predict a copy of the filter and fuse a detection consistent with it,
    build, encode and decode the messages a step sends. Sends nothing and
    changes no state of ``node``. Returns the fusion's outcome (None: no
    filter yet, nothing rehearsed)."""
    f = node.filter
    if f is None:
        return None
    msg = decode(sensors_raw)
    assert isinstance(msg, Sensors)  # WarmUp keeps Sensors only
    scratch = dataclasses.replace(f, counters=FilterCounters())  # the same models and fusion rule
    scratch.predict(msg.v_mps, msg.omega_radps, msg.dt_s)
    p = scratch.pose
    # A partner 1 m straight ahead, seen there: the update is computed, not gated.
    ahead = Pose(p.x_m + math.cos(p.yaw_rad), p.y_m + math.sin(p.yaw_rad), p.yaw_rad)
    outcome = scratch.fuse_robot(ahead, scratch.cov, 1.0, 0.0)
    p, c = scratch.pose, cov9(scratch.cov)
    for m in (BeliefRequest(node.me, 0.0, 0, node.me, 1.0),
              Belief(node.me, 0.0, 0, node.me, 1.0, p.x_m, p.y_m, p.yaw_rad, c),
              Estimate(node.me, 0.0, 0, p.x_m, p.y_m, p.yaw_rad, c)):
        decode(m.encode())
    return outcome


def rss_mb() -> float:
    """Current resident set size of this process, in MB."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


@dataclass
class TransportCounters:
    msgs_in: Counter = field(default_factory=Counter)
    bytes_in: Counter = field(default_factory=Counter)
    msgs_out: Counter = field(default_factory=Counter)
    bytes_out: Counter = field(default_factory=Counter)
    undecodable: int = 0


class ZenohAgentTransport:
    """This robot's keys on a Zenoh session."""

    def __init__(self, session: Any, keys: Keys, settings: AgentSettings, sink: Any,
                 on_poke: Any | None = None) -> None:
        """``on_poke(raw)``: also take our own warm-up pokes (``open_poke``), on Zenoh's thread."""
        import zenoh

        self.counters = TransportCounters()
        me = settings.robot_id
        self._sink = sink  # sink(kind, key, raw), called on Zenoh's thread
        pub = lambda key, **kw: declare_publisher(session, key, **kw)  # noqa: E731
        others = [r for r in settings.team if r != me]
        self._pubs: dict[tuple[str, str | None], Any] = {
            (ESTIMATE, None): pub(keys.estimate(me)),
            (READY, None): pub(keys.ready(me)),
            # Our own anchor needs no loopback delivery.
            (ANCHOR, None): pub(keys.anchor, allowed_destination=zenoh.Locality.REMOTE),
        }
        for other in others:
            self._pubs[(REQUEST, other)] = pub(keys.belief_request(other))
            self._pubs[(REPLY, other)] = pub(keys.belief_reply(other))
        # One subscriber per input; each callback knows its own key, so none parses one.
        inputs = {"prior": keys.prior(me), "sensors": keys.sensors(me), "odom": keys.odom(me),
                  "detection": keys.detection(me), "request": keys.belief_request(me),
                  "reply": keys.belief_reply(me), "anchor": keys.anchor}
        self._subs = [session.declare_subscriber(key, direct(self._on_sample_of(leaf)))
                      for leaf, key in inputs.items()]
        if on_poke is not None:
            self._subs.append(session.declare_subscriber(
                keys.warm_up(me), direct(lambda sample: on_poke(sample.payload.to_bytes()))))
        self._keys = keys
        self._alive_sub = session.liveliness().declare_subscriber(keys.all_alive_agents, direct(self._on_alive), history=True)
        self._simhub_sub = session.liveliness().declare_subscriber(keys.alive_simhub, direct(self._on_simhub), history=True)
        self._observer_sub = session.liveliness().declare_subscriber(
            keys.all_alive_observers, direct(self._on_observer), history=True)
        # Declared last: whoever sees this token also sees our subscribers.
        self._token = session.liveliness().declare_token(keys.alive_agent(me))

    def _on_sample_of(self, leaf: str) -> Any:
        sink = self._sink

        def on_sample(sample: Any) -> None:
            sink(_MSG, leaf, sample.payload.to_bytes())
        return on_sample

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            robot = self._keys.robot_of(str(sample.key_expr))
        except ValueError:
            return
        self._sink(_LOST if sample.kind == zenoh.SampleKind.DELETE else _ALIVE, robot, b"")

    def _on_observer(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            self._sink(_OBSERVER, str(sample.key_expr).rsplit("/", 1)[-1], b"")

    def _on_simhub(self, sample: Any) -> None:
        import zenoh

        self._sink(_SIMHUB_GONE if sample.kind == zenoh.SampleKind.DELETE else _SIMHUB_UP, "", b"")

    def decode(self, leaf: str, raw: bytes):
        """Count and decode a message that came on our input ``leaf`` (e.g. ``sensors``)."""
        self.counters.msgs_in[leaf] += 1
        self.counters.bytes_in[leaf] += len(raw)
        try:
            return decode(raw)
        except ProtocolError as exc:
            self.counters.undecodable += 1
            raise ProtocolError(f"on {leaf}: {exc}") from None

    def send(self, s: Send) -> None:
        raw = s.msg.encode()
        self._pubs[(s.channel, s.to)].put(raw)
        self.counters.msgs_out[s.channel] += 1
        self.counters.bytes_out[s.channel] += len(raw)

    def close(self) -> None:
        self._token.undeclare()


class AgentLoop:
    """Feeds one node from Zenoh callbacks, under a lock, and sends what it returns.

    Messages are handled on Zenoh's thread as they arrive (no hand-off to
    another thread: each hand-off costs a wake-up on the critical path of a
    step). The main thread only wakes for real-time deadlines (planned
    ahead on the grid of arrivals: ``WarmUp.deadline_watch_s``), for the
    warm-up's rehearsals (``WarmUp``) and for stop.
    """

    def __init__(self, node: AgentNode, log: TextIO, warm_up_lead_s: float = DEFAULT_WARM_UP_LEAD_S) -> None:
        self.node = node
        self.log = log
        self.warm_up = WarmUp(warm_up_lead_s)
        # Re-entrant: Zenoh may call back on the declaring thread itself.
        self.lock = threading.RLock()
        self.wake = threading.Event()
        self.transport: ZenohAgentTransport | None = None
        self._early: list[tuple[str, str, bytes]] = []  # events before the transport was set up
        self.rss_samples: list[tuple[int, float]] = []
        self._next_rss_step = 0
        self.sleeping_until_s = float("inf")  # when the main thread wakes next
        # Publishes our warm-up pokes (``open_poke``); None: the main thread rehearses.
        self.poke: Any | None = None
        # Each poke carries this process's random tag and the last step seen when
        # it left. Only the one in flight, with no new Sensors since, rehearses.
        self._poke_tag = os.urandom(8)
        self._poke_pending: bytes | None = None
        self.pokes_overtaken = 0  # our pokes that came after the inputs they were for, or twice
        self.simhub_seen = False
        self.exit_at_s: float | None = None  # set when the simhub is gone

    def process(self, kind: str, key: str, raw: bytes) -> None:
        """One event from Zenoh: ``key`` is the input leaf of a message, or the robot or observer of a token."""
        node = self.node
        with self.lock:
            transport = self.transport
            if transport is None:
                self._early.append((kind, key, raw))
                return
            now = time.monotonic()
            if kind in (_SIMHUB_UP, _SIMHUB_GONE):
                if kind == _SIMHUB_UP:
                    self.simhub_seen = True
                elif self.simhub_seen and self.exit_at_s is None:
                    self._say("the simhub is gone: finishing and exiting")
                    self.exit_at_s = now + (_LINGER_S if node.busy else 0.0)
                    self.wake.set()
                return
            if kind == _OBSERVER:
                out = node.observer_alive(key, now)
            elif kind == _ALIVE:
                out = node.peer_alive(key, now)
            elif kind == _LOST:
                out = node.peer_lost(key, now)
                if key != node.me and key in node.team_set:
                    self._say(f"teammate {key} is gone; skipping its detections")
            else:
                try:
                    msg = transport.decode(key, raw)
                except ProtocolError as exc:
                    node.counters.rejected += 1
                    self._say(f"dropped a bad message {exc}")
                    return
                if isinstance(msg, Sensors):
                    self.warm_up.saw_sensors(now, msg.step, raw)
                out = node.handle(msg, now)
            self._send(out)
            deadline = node.next_deadline_s()
            if deadline is not None and deadline < self.sleeping_until_s:
                self.wake.set()  # only when the main thread would sleep past it

    def attach(self, transport: "ZenohAgentTransport") -> None:
        with self.lock:
            self.transport = transport
            early, self._early = self._early, []
            for event in early:
                self.process(*event)

    def tick_and_plan_sleep(self, exit_at_s: float | None, now_s: float | None = None) -> float:
        """Run due deadlines; return how long the main thread may sleep.

        Done under the lock together, so a callback that sets an earlier
        deadline afterwards sees the planned wake-up time and wakes us.
        """
        clock = time.monotonic if now_s is None else (lambda: now_s)
        payload = publisher = None
        with self.lock:
            now = clock()
            if self.transport is not None:
                self._send(self.node.tick(now))
            warm_in_s = self.warm_up.seconds_until(now)
            if warm_in_s == 0.0:
                self.warm_up.done(now)
                publisher = self.poke
                if publisher is not None:
                    payload = self._poke_pending = self._poke_payload()
                else:
                    self._rehearse()
                    now = clock()  # the rehearsal took time: deadlines may have come meanwhile
                    if self.transport is not None:
                        self._send(self.node.tick(now))
                warm_in_s = self.warm_up.seconds_until(now)  # the next one
            deadline = self.node.next_deadline_s()
            if exit_at_s is not None:
                deadline = exit_at_s if deadline is None else min(deadline, exit_at_s)
            timeout = 0.5 if deadline is None else max(0.0, min(0.5, deadline - now))
            if warm_in_s is not None:
                timeout = min(timeout, warm_in_s)
            reply_timeout_s = self.node.settings.reply_timeout_s
            if reply_timeout_s is not None:
                watch_s = self.warm_up.deadline_watch_s(now, reply_timeout_s)
                if watch_s is not None:
                    timeout = min(timeout, max(0.0, watch_s - now))
            self.sleeping_until_s = now + timeout
        if publisher is not None:
            publisher.put(payload)  # outside the lock, which the poke's own callback takes
            timeout = max(0.0, self.sleeping_until_s - clock())  # the put took time too
        return timeout

    def _poke_payload(self) -> bytes:
        return self._poke_tag + self.warm_up.last_step.to_bytes(8, "little", signed=True)

    def on_poke(self, raw: bytes) -> None:
        """A poke on our warm-up key, on Zenoh's thread: rehearse if it is the one
        in flight and the inputs it came before have not come first."""
        with self.lock:
            if raw[:8] != self._poke_tag or len(raw) != 16:
                self.node.counters.rejected += 1
                self._say("rejected input: a warm-up poke this agent did not send")
                return
            if (raw != self._poke_pending or raw != self._poke_payload() or self.node.busy
                    or not self.warm_up.lead_s > 0.0):
                self.pokes_overtaken += 1  # inputs came first, or a step is in hand: a rehearsal would only delay it
                return
            self._poke_pending = None
            self._rehearse()

    def _rehearse(self) -> None:
        raw = self.warm_up.sensors_raw
        assert raw is not None  # planned only once a Sensors came
        try:
            outcome = rehearse_step(self.node, raw)
        except Exception as exc:  # a rehearsal must never cost the real step: stop rehearsing
            self.warm_up.lead_s = 0.0
            self._say(f"warm-up rehearsal failed, no more warm-ups: {type(exc).__name__}: {exc}")
            return
        if outcome is not None:
            self.warm_up.count += 1

    def _send(self, out: list[Send]) -> None:
        assert self.transport is not None
        for s in out:
            self.transport.send(s)
            if s.channel == ESTIMATE:
                self.node.estimate_sent(s.msg.step, time.monotonic(), time.time())
        for line in self.node.log:
            self._say(f"rejected input: {line}")
        self.node.log.clear()
        if self.node.done_step >= self._next_rss_step:
            self.rss_samples.append((self.node.done_step, rss_mb()))
            if len(self.rss_samples) > 64:
                self.rss_samples = self.rss_samples[::2]
            self._next_rss_step = self.node.done_step + 1000

    def _say(self, text: str) -> None:
        print(f"agent {self.node.me}: {text}", file=self.log, flush=True)


def open_poke(loop: AgentLoop, keys: Keys, endpoint: str) -> Any | None:
    """A second Zenoh session of this process, a client of our own session at
    ``endpoint``, and on it ``loop.poke``: what it publishes comes back to our
    subscriber over loopback, on Zenoh's thread, as an input would. Returns the
    session to close, or None (logged) if it cannot connect: then the main
    thread rehearses."""
    import zenoh

    try:  # within half a second: the agent's own session listens there already
        session = open_session(ZenohOptions("client", (), (endpoint,), extra={"connect/timeout_ms": 500}))
    except NetError as exc:
        loop._say(f"warm-up: no session to poke our own ({exc}); rehearsing on the main thread")
        return None
    # A lost poke only skips one rehearsal: never wait for room.
    loop.poke = session.declare_publisher(keys.warm_up(loop.node.me), congestion_control=zenoh.CongestionControl.DROP,
                                          express=False)
    return session


def run_agent(
    settings: AgentSettings,
    session_opener: Any,
    keys: Keys,
    report_path: Path | None = None,
    stop: threading.Event | None = None,
    log: TextIO = sys.stderr,
    exit_with_parent: bool = False,
    warm_up_lead_s: float = DEFAULT_WARM_UP_LEAD_S,
    warm_up_endpoint: str | None = None,
) -> dict[str, Any]:
    """Run until ``stop`` is set (or SIGTERM/SIGINT, or the simhub leaves); return the counters.

    ``warm_up_endpoint``: where our own session listens on loopback
    (``swarmloc.net.self_endpoint``), for the warm-up's pokes; None: the main
    thread rehearses.
    """
    stop = stop or threading.Event()
    node = AgentNode(settings)
    lead_s = warm_up_lead_for(settings, warm_up_lead_s)
    loop = AgentLoop(node, log, lead_s)
    poke_to = warm_up_endpoint if lead_s > 0.0 else None
    me = settings.robot_id
    started = time.monotonic()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        loop.wake.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    with session_opener() as session:
        # Before the transport: once its token is out, the team may start, and the
        # main thread must be free for deadlines.
        poke_session = open_poke(loop, keys, poke_to) if poke_to is not None else None
        loop.attach(ZenohAgentTransport(session, keys, settings, loop.process,
                                        on_poke=loop.on_poke if poke_session is not None else None))
        loop._say(f"up, waiting for {len(settings.team) - 1} teammates and the simhub")
        parent = os.getppid()
        try:
            while not stop.is_set():
                if loop.exit_at_s is not None and time.monotonic() >= loop.exit_at_s:
                    break
                if exit_with_parent and os.getppid() != parent:
                    loop._say("the launcher is gone: exiting")
                    break
                loop.wake.wait(loop.tick_and_plan_sleep(loop.exit_at_s))
                loop.wake.clear()
        finally:
            with loop.lock:
                transport = loop.transport
                loop.transport = None
                loop.poke = None
            if poke_session is not None:
                poke_session.close()
        transport.close()
    report = agent_report(node, transport.counters, time.monotonic() - started, loop.rss_samples, loop.warm_up.count,
                          "off" if lead_s == 0.0 else "zenoh" if poke_session is not None else "main",
                          loop.pokes_overtaken)
    text = (f"agent {me}: done at step {node.done_step}: fused {report['fused']}, gated {report['gated']}, "
            f"skipped {report['skipped']}, rejected {report['rejected']}; inter-agent messages out "
            f"{report['inter_agent_messages_out']} ({report['inter_agent_bytes_out']} B), in "
            f"{report['inter_agent_messages_in']}; rss {report['rss_mb']:.1f} MB")
    print(text, file=log, flush=True)
    if report_path is not None:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=2) + "\n")
    return report


INTER_AGENT_CHANNELS = (ANCHOR, REQUEST, REPLY)
INTER_AGENT_LEAVES = ("anchor", "request", "reply")


def agent_report(node: AgentNode, t: TransportCounters, wall_s: float, rss_samples: list,
                 warm_ups: int = 0, warm_up_thread: str = "off", warm_up_pokes_late: int = 0) -> dict[str, Any]:
    """``warm_ups``: rehearsals run; ``warm_up_thread``: where they are planned,
    "zenoh" or "main" (the thread), or "off"; ``warm_up_pokes_late``: pokes
    that came after the inputs they were for (no rehearsal then)."""
    c = node.counters
    times = os.times()
    return {
        "robot": node.me,
        "done_step": node.done_step,
        **asdict(c),
        "skipped": c.skipped,
        "undecodable": t.undecodable,
        "msgs_out": dict(t.msgs_out),
        "bytes_out": dict(t.bytes_out),
        "msgs_in": dict(t.msgs_in),
        "bytes_in": dict(t.bytes_in),
        "inter_agent_messages_out": sum(t.msgs_out[k] for k in INTER_AGENT_CHANNELS),
        "inter_agent_bytes_out": sum(t.bytes_out[k] for k in INTER_AGENT_CHANNELS),
        "inter_agent_messages_in": sum(t.msgs_in[k] for k in INTER_AGENT_LEAVES),
        "wall_s": wall_s,
        "cpu_s": times.user + times.system,
        "rss_mb": rss_mb(),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
        "rss_samples": rss_samples,
        "latency_histogram": node.latency.counts,
        "latency_ms": node.latency.summary_ms(),
        "e2e_latency_histogram": node.e2e_latency.counts,
        "e2e_latency_ms": node.e2e_latency.summary_ms(),
        "e2e_corrected_latency_histogram": node.e2e_corrected_latency.counts,
        "e2e_corrected_latency_ms": node.e2e_corrected_latency.summary_ms(),
        "warm_ups": warm_ups,
        "warm_up_thread": warm_up_thread,
        "warm_up_pokes_late": warm_up_pokes_late,
    }
