"""The agent process: one AgentNode behind a Zenoh transport.

Zenoh runs subscriber callbacks on its own threads; they only decode and
queue. One loop thread owns the node, so the agent logic stays
single-threaded and deterministic. Publishers are declared once.

Bad input (undecodable bytes, an invalid message, a misaddressed one) is
logged in one line, counted, and dropped; the agent carries on.
"""

from __future__ import annotations

import json
import os
import queue
import resource
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from agent.node import ANCHOR, ESTIMATE, READY, REPLY, REQUEST, AgentNode, AgentSettings, Send
from protocol.keys import Keys
from protocol.messages import ProtocolError, decode

# Subscriber kinds the agent accepts on each of its keys.
_MSG, _ALIVE, _LOST, _STOP = "msg", "alive", "lost", "stop"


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

    def __init__(self, session: Any, keys: Keys, settings: AgentSettings, inbox: "queue.SimpleQueue") -> None:
        import zenoh

        self.counters = TransportCounters()
        me = settings.robot_id
        self._inbox = inbox
        block = zenoh.CongestionControl.BLOCK
        pub = lambda key, **kw: session.declare_publisher(key, congestion_control=block, express=True, **kw)  # noqa: E731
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
        self._subs = [
            session.declare_subscriber(key, self._on_sample)
            for key in (keys.prior(me), keys.odom(me), keys.detection(me),
                        keys.belief_request(me), keys.belief_reply(me), keys.anchor)
        ]
        self._keys = keys
        self._alive_sub = session.liveliness().declare_subscriber(keys.all_alive_agents, self._on_alive, history=True)
        # Declared last: whoever sees this token also sees our subscribers.
        self._token = session.liveliness().declare_token(keys.alive_agent(me))

    def _on_sample(self, sample: Any) -> None:
        self._inbox.put((_MSG, str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            robot = self._keys.robot_of(str(sample.key_expr))
        except ValueError:
            return
        self._inbox.put((_LOST if sample.kind == zenoh.SampleKind.DELETE else _ALIVE, robot, b""))

    def decode(self, key: str, raw: bytes):
        leaf = key.rsplit("/", 1)[-1]
        self.counters.msgs_in[leaf] += 1
        self.counters.bytes_in[leaf] += len(raw)
        try:
            return decode(raw)
        except ProtocolError as exc:
            self.counters.undecodable += 1
            raise ProtocolError(f"on {key}: {exc}") from None

    def send(self, s: Send) -> None:
        raw = s.msg.encode()
        self._pubs[(s.channel, s.to)].put(raw)
        self.counters.msgs_out[s.channel] += 1
        self.counters.bytes_out[s.channel] += len(raw)

    def close(self) -> None:
        self._token.undeclare()


def run_agent(
    settings: AgentSettings,
    session_opener: Any,
    keys: Keys,
    report_path: Path | None = None,
    stop: threading.Event | None = None,
    log: TextIO = sys.stderr,
) -> dict[str, Any]:
    """Run until ``stop`` is set (or SIGTERM/SIGINT); return the counters."""
    stop = stop or threading.Event()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    node = AgentNode(settings)
    me = settings.robot_id
    started = time.monotonic()
    rss_samples: list[tuple[int, float]] = []
    next_rss_step = 0

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()
        inbox.put((_STOP, "", b""))

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    with session_opener() as session:
        transport = ZenohAgentTransport(session, keys, settings, inbox)
        print(f"agent {me}: up, waiting for {len(settings.team) - 1} teammates and the simhub", file=log, flush=True)
        while not stop.is_set():
            deadline = node.next_deadline_s()
            timeout = 0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic()))
            try:
                kind, key, raw = inbox.get(timeout=timeout)
            except queue.Empty:
                out = node.tick(time.monotonic())
            else:
                now = time.monotonic()
                if kind == _STOP:
                    break
                if kind == _ALIVE:
                    out = node.peer_alive(key, now)
                elif kind == _LOST:
                    out = node.peer_lost(key, now)
                    if key != me and key in node.team_set:
                        print(f"agent {me}: teammate {key} is gone; skipping its detections", file=log, flush=True)
                else:
                    try:
                        msg = transport.decode(key, raw)
                    except ProtocolError as exc:
                        node.counters.rejected += 1
                        print(f"agent {me}: dropped a bad message {exc}", file=log, flush=True)
                        continue
                    out = node.handle(msg, now)
                if deadline is not None:
                    out += node.tick(now)
            for s in out:
                transport.send(s)
            for line in node.log:
                print(f"agent {me}: rejected input: {line}", file=log, flush=True)
            node.log.clear()
            if node.done_step >= next_rss_step:
                rss_samples.append((node.done_step, rss_mb()))
                if len(rss_samples) > 64:
                    rss_samples = rss_samples[::2]
                next_rss_step = node.done_step + 1000
        transport.close()
    report = agent_report(node, transport.counters, time.monotonic() - started, rss_samples)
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


def agent_report(node: AgentNode, t: TransportCounters, wall_s: float, rss_samples: list) -> dict[str, Any]:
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
    }
