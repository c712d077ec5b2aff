"""The agent process: one AgentNode behind a Zenoh transport.

Zenoh runs subscriber callbacks on its own thread (``protocol.session``);
each handles its message under one lock, which the main thread also takes
for real-time deadlines, so the agent logic stays single-threaded and
deterministic. Publishers are declared once.

Bad input (undecodable bytes, an invalid message, a misaddressed one) is
logged in one line, counted, and dropped; the agent carries on. So is an
input whose handling raised, which is a defect of ours (``rejections.FAILED``).
"""

from __future__ import annotations

import json
import os
import resource
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from agent.node import ANCHOR, ESTIMATE, INTER_AGENT_CHANNELS, READY, REPLY, REQUEST, AgentNode, AgentSettings, Send
from agent.faults import FaultSettings, FaultyLink
from agent.fusion import RELAY
from agent.timed import DUTY, TimedAgentNode, TimedSettings
from protocol.ids import SIMHUB
from protocol.keys import Keys, Leaf
from protocol.messages import End, Message, ProtocolError, WrongSender, decode
from protocol import rejections as rj
from protocol.rejections import Rejections
from protocol.session import declare_publisher, direct

# Subscriber kinds the agent accepts on each of its keys.
_MSG, _ALIVE, _LOST, _SIMHUB_UP, _SIMHUB_GONE, _OBSERVER = "msg", "alive", "lost", "simhub-up", "simhub-gone", "observer"
# After the simhub ends the run, finish the step in hand, then exit.
_LINGER_S = 0.5
# A simhub that vanished without ending the run (we were paused, or the
# network failed) is waited for this long before the agent gives up.
REJOIN_S = 60.0
# A simhub's token may go before its End reaches us (another key, through a router): the agent says it waits
# for a simhub gone without an End only once it has been so for this long.
_END_GRACE_S = 1.0
# So many inputs whose handling raised, and the agent gives up, exit code 1: its state is no longer to be
# trusted, and a supervisor (``swarm --restart``) may start it again from its last belief.
MAX_FAILURES = 100
# The main thread's longest sleep: how soon it sees a stop or a lost launcher.
_MAX_SLEEP_S = 0.5
# How often an agent with a status file rewrites it.
STATUS_EVERY_S = 2.0
# How often an agent that persists its belief writes it (one small file, fsynced).
PERSIST_EVERY_S = 1.0


def replace_file(path: Path, text: str, durable: bool = False) -> None:
    """Replace ``path`` with ``text`` whole, never half-written (a temporary file,
    renamed); ``durable``: fsynced first, so that a crash leaves the old file or the new."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)


def rss_mb() -> float:
    """Current resident set size of this process, in MB."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def peak_rss_mb() -> float:
    """The largest resident set size of this process's own program, in MB. Not
    getrusage's ru_maxrss, which Linux carries through the exec from the fork: a
    child of the launcher would report the launcher's memory as its own."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024 / 1e6
    except (OSError, ValueError, IndexError):
        pass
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

    def __init__(self, session: Any, keys: Keys, settings: AgentSettings | TimedSettings, sink: Any,
                 faults: FaultSettings | None = None) -> None:
        import zenoh

        self.counters = TransportCounters()
        # Faults injected on what we send teammates (``agent.faults``), if asked for.
        self.link: FaultyLink[Send] | None = FaultyLink(faults) if faults is not None and faults.active else None
        self._keys = keys
        me = settings.robot_id
        self._sink = sink  # sink(kind, key, raw), called on Zenoh's thread
        pub = lambda key, **kw: declare_publisher(session, key, **kw)  # noqa: E731
        self._pubs: dict[tuple[str, str | None], Any] = {
            (ESTIMATE, None): pub(keys.estimate(me)),
            (READY, None): pub(keys.ready(me)),
            (DUTY, None): pub(keys.duty(me)),
            # Our own anchor needs no loopback delivery.
            (ANCHOR, None): pub(keys.anchor(me), allowed_destination=zenoh.Locality.REMOTE),
        }
        for other in settings.team:
            if other != me:
                self._pubs[(REQUEST, other)] = pub(keys.belief_request(other, me))
                self._pubs[(REPLY, other)] = pub(keys.belief_reply(other, me))
        # One subscriber per input; each callback knows its own leaf. Keys that
        # name their sender (teammates' messages) are checked against it.
        inputs = {leaf: keys.robot(me, leaf) for leaf in (Leaf.PRIOR, Leaf.SENSORS, Leaf.ODOM, Leaf.DETECTION)}
        self._subs = [session.declare_subscriber(key, direct(self._on_sample_of(leaf)))
                      for leaf, key in inputs.items()]
        self._subs += [session.declare_subscriber(keys.to_robot(me, leaf), direct(self._on_teammate_sample_of(leaf)))
                       for leaf in Leaf.FROM_SENDER]
        self._subs.append(session.declare_subscriber(keys.all_anchors, direct(self._on_anchor)))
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

    def _on_teammate_sample_of(self, leaf: str) -> Any:
        sink = self._sink

        def on_sample(sample: Any) -> None:
            sink(_MSG, leaf, sample.payload.to_bytes(), str(sample.key_expr))
        return on_sample

    def _on_anchor(self, sample: Any) -> None:
        self._sink(_MSG, ANCHOR, sample.payload.to_bytes(), str(sample.key_expr))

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

    def decode(self, leaf: str, raw: bytes, key: str | None = None) -> Message:
        """Count and decode a message that came on our input ``leaf`` (e.g. ``sensors``);
        ``key``: a teammate's key, which names the sender the message must name too."""
        self.counters.msgs_in[leaf] += 1
        self.counters.bytes_in[leaf] += len(raw)
        try:
            msg = decode(raw)
            if key is not None:
                self._keys.check_sender(key, msg)
        except ProtocolError as exc:  # the same class again: it carries the kind of refusal
            if not isinstance(exc, WrongSender):
                self.counters.undecodable += 1
            raise type(exc)(f"on {leaf}: {exc}") from None
        return msg

    def send(self, s: Send, now_s: float = 0.0) -> None:
        """Publish ``s``; a message to teammates goes through the injected faults, if any."""
        if self.link is not None and s.channel in INTER_AGENT_CHANNELS:
            for m in self.link.offer(s, now_s):
                self._publish(m)
            return
        self._publish(s)

    def send_due(self, now_s: float) -> None:
        """The held messages whose time has come (injected delays)."""
        if self.link is not None:
            for m in self.link.due(now_s):
                self._publish(m)

    def next_due_s(self) -> float | None:
        return None if self.link is None else self.link.next_due_s()

    def _publish(self, s: Send) -> None:
        raw = s.msg.encode()
        self._pubs[(s.channel, s.to)].put(raw)
        self.counters.msgs_out[s.channel] += 1
        self.counters.bytes_out[s.channel] += len(raw)

    def close(self) -> None:
        self._token.undeclare()


class AgentLoop:
    """Feeds one node from Zenoh callbacks, under a lock, and sends what it returns.

    Messages are handled on Zenoh's thread as they arrive. The main thread
    only wakes for real-time deadlines and for stop.
    """

    def __init__(self, node: AgentNode | TimedAgentNode, log: TextIO) -> None:
        self.node = node
        self.log = log
        # Re-entrant: Zenoh may call back on the declaring thread itself.
        self.lock = threading.RLock()
        self.wake = threading.Event()
        self.transport: ZenohAgentTransport | None = None
        self._early: list[tuple[str, str, bytes]] = []  # events before the transport was set up
        self.rss_samples: list[tuple[int, float]] = []
        self._next_rss_step = 0
        self.sleeping_until_s = float("inf")  # when the main thread wakes next
        self.simhub_seen = False
        self.exit_at_s: float | None = None  # set when the run ends, or the simhub is lost
        self.waiting_for_simhub = False  # lost without an End: it may come back
        self._gone_unsaid_since_s: float | None = None  # lost, and not said yet (``_END_GRACE_S``)
        self.rejections = Rejections(self._say)
        self.status_path: Path | None = None  # rewritten every STATUS_EVERY_S while running
        self._next_status_s = 0.0
        self.persist_path: Path | None = None  # the belief, for a restart, every PERSIST_EVERY_S
        self._next_persist_s = 0.0
        self._started_s = time.monotonic()

    def process(self, kind: str, key: str, raw: bytes, full_key: str | None = None) -> None:
        """One event from Zenoh: ``key`` is the input leaf of a message, or the robot or observer of a token;
        ``full_key`` the key of a teammate's message, which names its sender."""
        node = self.node
        with self.lock:
            transport = self.transport
            if transport is None:
                self._early.append((kind, key, raw, full_key))
                return
            now = time.monotonic()
            if kind in (_SIMHUB_UP, _SIMHUB_GONE):
                if kind == _SIMHUB_UP:
                    self.simhub_seen = True
                    if self.waiting_for_simhub:
                        self.waiting_for_simhub = False
                        self.exit_at_s = None
                        self._say("the simhub is back: rejoining" if self._gone_unsaid_since_s is None else
                                  "the simhub was gone for a moment without ending the run (a pause, or the "
                                  "network), and is back: rejoining")
                        self._gone_unsaid_since_s = None
                        self._send(node.rejoin())
                elif self.simhub_seen and self.exit_at_s is None:
                    self.waiting_for_simhub = True
                    self.exit_at_s = now + REJOIN_S
                    self._gone_unsaid_since_s = now
                    self.wake.set()
                return
            if kind == _OBSERVER:
                out = self._guarded(node.observer_alive, key, now)
            elif kind == _ALIVE:
                out = self._guarded(node.peer_alive, key, now)
            elif kind == _LOST:
                out = self._guarded(node.peer_lost, key, now)
                if key != node.me and key in node.team_set:
                    self._say(f"teammate {key} is gone; skipping its detections")
            else:
                try:
                    msg = transport.decode(key, raw, full_key)
                except ProtocolError as exc:
                    node.counters.rejected += 1
                    self.rejections.note(exc.kind, f"a message {exc}", now)
                    return
                if isinstance(msg, End) and msg.sender == SIMHUB:
                    self._say(f"the simhub ended the run after {msg.inputs} inputs: finishing and exiting")
                    self.waiting_for_simhub = False
                    self._gone_unsaid_since_s = None
                    # A step in hand may wait a reply timeout for what it misses.
                    self.exit_at_s = now + (_LINGER_S + (node.settings.reply_timeout_s or 0.0) if node.busy else 0.0)
                    self.wake.set()
                    return
                out = self._guarded(node.handle, msg, now)
            self._send(out or [])
            deadline = self._next_wake_s()
            if deadline is not None and deadline < self.sleeping_until_s:
                self.wake.set()  # only when the main thread would sleep past it

    def attach(self, transport: ZenohAgentTransport) -> None:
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
        with self.lock:
            now = time.monotonic() if now_s is None else now_s
            if self._gone_unsaid_since_s is not None and now >= self._gone_unsaid_since_s + _END_GRACE_S:
                self._gone_unsaid_since_s = None
                self._say(f"the simhub is gone without ending the run (a pause, or the network): "
                          f"waiting up to {REJOIN_S:g} s for it")
            due: list[Send] | None = []
            if self.transport is not None:
                due = self._guarded(self.node.tick, now)
                self._send(due or [])
                self.transport.send_due(now)
                if self.status_path is not None and now >= self._next_status_s:
                    self._next_status_s = now + STATUS_EVERY_S
                    self._write_status(now)
                # After a failure the belief may be half-updated: a restart resumes from the last one before it.
                if self.persist_path is not None and now >= self._next_persist_s and not self.node.counters.failed:
                    snap = self.node.snapshot() if isinstance(self.node, AgentNode) else None
                    if snap is not None:  # else: a step in hand, try again at the next wake-up
                        replace_file(self.persist_path, json.dumps(snap) + "\n", durable=True)
                        self._next_persist_s = now + PERSIST_EVERY_S
            deadline = self._next_wake_s()
            if self._gone_unsaid_since_s is not None:
                said_at = self._gone_unsaid_since_s + _END_GRACE_S
                deadline = said_at if deadline is None else min(deadline, said_at)
            if exit_at_s is not None:
                deadline = exit_at_s if deadline is None else min(deadline, exit_at_s)
            timeout = _MAX_SLEEP_S if deadline is None else max(0.0, min(_MAX_SLEEP_S, deadline - now))
            if due is None:
                timeout = _MAX_SLEEP_S  # the deadline that raised is still due: not again at once
            self.sleeping_until_s = now + timeout
        return timeout

    @property
    def gave_up(self) -> bool:
        """MAX_FAILURES inputs failed: the agent exits with code 1."""
        return self.node.counters.failed >= MAX_FAILURES

    def _guarded(self, handler: Callable[..., list[Send]], *args: Any) -> list[Send] | None:
        """``handler(*args)``, or None if it raised: that is a defect of the agent, not of its input, said (once
        per interval, with where it arose) and counted; the agent carries on with its next input, and after
        MAX_FAILURES of them gives up. What the handler had changed or was to send before it raised is as it was
        then: changed, and not sent."""
        try:
            return handler(*args)
        except Exception as exc:  # noqa: BLE001 -- one bad input must not end a robot's localization
            self.node.counters.failed += 1
            subject = args[0]  # the input: a message, the robot or observer of a token, or the clock
            what = (f"a {subject.KIND} from {subject.sender!r}" if isinstance(subject, Message) else
                    f"{handler.__name__}({subject!r})")
            frame = traceback.extract_tb(exc.__traceback__)[-1]
            now = time.monotonic()
            self.rejections.note(rj.FAILED, f"{what} raised {type(exc).__name__}: {exc} (at "
                                            f"{Path(frame.filename).name}:{frame.lineno})", now)
            if self.node.counters.failed == MAX_FAILURES:
                self._say(f"{MAX_FAILURES} inputs failed (a defect of the agent's, said above): its state is not to "
                          "be trusted, so it exits")
                self.exit_at_s = now
                self.wake.set()
            return None

    def _next_wake_s(self) -> float | None:
        """The earliest of the node's deadline and the next held message's release."""
        times = [t for t in (self.node.next_deadline_s(),
                             self.transport.next_due_s() if self.transport is not None else None) if t is not None]
        return min(times) if times else None

    def _send(self, out: list[Send]) -> None:
        assert self.transport is not None
        now = time.monotonic()
        for s in out:
            self.transport.send(s, now)
            if s.channel == ESTIMATE:
                self.node.estimate_sent(s.msg.step, time.monotonic(), time.time())
        if self.node.log:
            for kind, text in self.node.log:
                self.rejections.note(kind, text, now)
            self.node.log.clear()
        for line in self.node.warnings:
            self._say(f"warning: {line}")
        self.node.warnings.clear()
        if self.node.done_step >= self._next_rss_step:
            self.rss_samples.append((self.node.done_step, rss_mb()))
            if len(self.rss_samples) > 64:
                self.rss_samples = self.rss_samples[::2]
            self._next_rss_step = self.node.done_step + 1000

    def _say(self, text: str) -> None:
        print(f"agent {self.node.me}: {text}", file=self.log, flush=True)

    def _write_status(self, now_s: float) -> None:
        """This agent's state for whoever watches it (``scripts/soak.py``): replaced whole, never half-written."""
        assert self.status_path is not None
        times = os.times()
        status = {"robot": self.node.me, "wall_s": now_s - self._started_s, "cpu_s": times.user + times.system,
                  "rss_mb": rss_mb(), "done_step": self.node.done_step, "queues": self.node.queue_lengths(),
                  "refused": self.rejections.total}
        replace_file(self.status_path, json.dumps(status) + "\n")


def timed_node(settings: TimedSettings) -> TimedAgentNode:
    """The time-stamped agent of the settings' rule: the relay rule's keeps the team's filter (on
    numpy, imported only for it)."""
    if settings.fusion == RELAY:
        from agent.relaynode import RelayAgentNode

        return RelayAgentNode(settings)
    return TimedAgentNode(settings)


def run_agent(
    settings: AgentSettings | TimedSettings,
    session_opener: Any,
    keys: Keys,
    report_path: Path | None = None,
    stop: threading.Event | None = None,
    log: TextIO = sys.stderr,
    exit_with_parent: bool = False,
    faults: FaultSettings | None = None,
    status_path: Path | None = None,
    persist_path: Path | None = None,
    resume_path: Path | None = None,
) -> dict[str, Any]:
    """Run until ``stop`` is set (or SIGTERM/SIGINT, or the simhub leaves); return the counters.
    ``faults``: injected on what the agent sends its teammates (``agent.faults``)."""
    stop = stop or threading.Event()
    node: AgentNode | TimedAgentNode = (timed_node(settings) if isinstance(settings, TimedSettings)
                                        else AgentNode(settings))
    loop = AgentLoop(node, log)
    if resume_path is not None and isinstance(node, AgentNode):
        try:
            node.resume(json.loads(resume_path.read_text()))
            loop._say(f"resumed from its belief after step {node.done_step} ({resume_path})")
        except (OSError, ValueError) as exc:
            loop._say(f"cannot resume from {resume_path} ({exc}): waiting for a prior instead")
    loop.persist_path = persist_path
    if status_path is not None:
        status_path.parent.mkdir(parents=True, exist_ok=True)
        loop.status_path = status_path
    me = settings.robot_id
    started = time.monotonic()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        loop.wake.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    with session_opener() as session:
        loop.attach(ZenohAgentTransport(session, keys, settings, loop.process, faults))
        source = ("its prior on its inputs key (from a replay, or the robot's bridge)"
                  if isinstance(settings, TimedSettings) else "the simhub")
        loop._say(f"up, waiting for {len(settings.team) - 1} teammates and {source}")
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
        assert transport is not None
        transport.close()
    if loop.rejections.total:
        loop._say(f"refused in all: {loop.rejections.summary()}")
    report = agent_report(node, transport.counters, time.monotonic() - started, loop.rss_samples,
                          dict(loop.rejections.counts))
    report["gave_up"] = loop.gave_up
    if transport.link is not None:
        report["injected_faults"] = asdict(transport.link.counters)
    text = (f"agent {me}: done at step {node.done_step}: fused {report['fused']}, gated {report['gated']}, "
            f"skipped {report['skipped']}, rejected {report['rejected']}; inter-agent messages out "
            f"{report['inter_agent_messages_out']} ({report['inter_agent_bytes_out']} B), in "
            f"{report['inter_agent_messages_in']}; rss {report['rss_mb']:.1f} MB")
    print(text, file=log, flush=True)
    if report_path is not None:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=2) + "\n")
    return report


def agent_report(node: AgentNode | TimedAgentNode, t: TransportCounters, wall_s: float,
                 rss_samples: list, refused: dict[str, int] | None = None) -> dict[str, Any]:
    """Everything an agent counted, for its report file and the run's summary."""
    c = node.counters
    times = os.times()
    report = {
        "robot": node.me,
        "done_step": node.done_step,
        **asdict(c),
        "skipped": c.skipped,
        "undecodable": t.undecodable,
        "refused_by_kind": refused or {},
        "msgs_out": dict(t.msgs_out),
        "bytes_out": dict(t.bytes_out),
        "msgs_in": dict(t.msgs_in),
        "bytes_in": dict(t.bytes_in),
        "inter_agent_messages_out": sum(t.msgs_out[k] for k in INTER_AGENT_CHANNELS),
        "inter_agent_bytes_out": sum(t.bytes_out[k] for k in INTER_AGENT_CHANNELS),
        "inter_agent_messages_in": sum(t.msgs_in[k] for k in INTER_AGENT_CHANNELS),
        "wall_s": wall_s,
        "cpu_s": times.user + times.system,
        "rss_mb": rss_mb(),
        "max_rss_mb": peak_rss_mb(),
        "rss_samples": rss_samples,
    }
    if isinstance(node, TimedAgentNode):
        return report
    return report | {
        "latency_histogram": node.latency.counts,
        "latency_ms": node.latency.summary_ms(),
        "e2e_latency_histogram": node.e2e_latency.counts,
        "e2e_latency_ms": node.e2e_latency.summary_ms(),
        "e2e_corrected_latency_histogram": node.e2e_corrected_latency.counts,
        "e2e_corrected_latency_ms": node.e2e_corrected_latency.summary_ms(),
    }
