"""Zenoh sessions as every swarmloc process opens them: safe configs, free ports.

Defaults (security): multicast scouting off, explicit endpoints on
127.0.0.1 only. Listening anywhere else needs ``--allow-remote``. Gossip
stays on: over the explicit links it lets peers that share one endpoint
find and connect to each other, without any multicast.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.security import IDENTITY_KEY, check_certificate_holder, check_identity

MODES = ("peer", "client", "router")
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
DEFAULT_ROUTER_PORT = 7447


class NetError(ValueError):
    """A bad endpoint, mode or Zenoh config file."""


@dataclass(frozen=True)
class ZenohOptions:
    mode: str | None = "peer"  # None: the config file's mode
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    allow_remote: bool = False
    extra: dict[str, Any] = field(default_factory=dict)  # raw key -> JSON value, for tests and tuning
    # Who opens the session (a robot's id, simhub, viewer, launcher, router) and its team, if known: a config
    # file that names another holder is refused (``protocol.security.check_identity``).
    holder: str | None = None
    team: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise NetError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        for ep in self.listen + self.connect:
            endpoint_host_port(ep)
        if not self.allow_remote:
            for ep in self.listen:
                host, _ = endpoint_host_port(ep)
                if host not in LOOPBACK_HOSTS:
                    raise NetError(f"refusing to listen on {ep}: not loopback (add --allow-remote to listen there)")


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """Split 'tcp/127.0.0.1:7447' into ('127.0.0.1', 7447); raise NetError if malformed."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws"):
        raise NetError(f"bad endpoint {endpoint!r}: use e.g. tcp/127.0.0.1:7447")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise NetError(f"bad endpoint {endpoint!r}: use e.g. tcp/127.0.0.1:7447")
    return host, int(port)


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (Zenoh cannot report the one it bound)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_ports(n: int) -> list[int]:
    """n distinct free ports, held together while they are chosen."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def wait_for_port(endpoint: str, timeout_s: float) -> bool:
    """Wait until something accepts TCP connections at ``endpoint``."""
    host, port = endpoint_host_port(endpoint)
    host = host.strip("[]")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.02)
    return False


def default_listen(mode: str | None) -> tuple[str, ...]:
    """Where a session listens unless told: a free loopback port (a client listens nowhere)."""
    return () if mode == "client" else (loopback(0),)


def config_entries(opts: ZenohOptions) -> dict[str, Any]:
    """The settings (key path -> value) swarmloc gives a session: safe defaults,
    then the flags. Without a config file, all of them; with one, the flags only."""
    entries: dict[str, Any] = {"scouting/multicast/enabled": False}  # whatever a file says
    if opts.config_file is None:
        entries |= {
            "scouting/gossip/enabled": True,
            "scouting/delay": 0,
            # Retry unreachable endpoints soon: the other processes start at about the same time.
            "connect/retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2},
        }
        if not opts.listen:
            entries["listen/endpoints"] = list(default_listen(opts.mode))
        if opts.mode == "client":
            entries["connect/timeout_ms"] = 10000
    if opts.mode is not None:
        entries["mode"] = opts.mode
    if opts.listen:
        entries["listen/endpoints"] = list(opts.listen)
    if opts.connect:
        entries["connect/endpoints"] = list(opts.connect)
    return entries | opts.extra


def nested(entries: dict[str, Any]) -> dict[str, Any]:
    """Key paths as the nested objects of a config file: {"a/b": 1} -> {"a": {"b": 1}}."""
    out: dict[str, Any] = {}
    for path, value in entries.items():
        *parents, last = path.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return out


def write_config_file(opts: ZenohOptions, path: Path) -> Path:
    """Write ``opts`` (no config file of their own) as a Zenoh config file that
    gives the same session: for processes started by hand or by compose."""
    assert opts.config_file is None
    path.write_text(json.dumps(nested(config_entries(opts)), indent=2) + "\n")
    return path


def zenoh_error_text(exc: BaseException) -> str:
    """Zenoh's error in one line for a user: without the Rust source it was raised
    at, and a config parser's excerpt reduced to its position and complaint."""
    text = re.sub(r" at /\S+\.rs:\d+\.?\s*$", "", str(exc).strip())
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    position = next((ln[3:].strip() for ln in lines if ln.startswith("-->")), None)
    complaint = next((ln[1:].strip() for ln in lines if ln.startswith("=")), None)
    if position is not None and complaint is not None:
        return f"at line:column {position}: {complaint}"
    return " ".join(lines)


def zenoh_config(opts: ZenohOptions):
    """A zenoh.Config: the file if given, then the flags; safe defaults otherwise."""
    import zenoh

    if opts.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(opts.config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's text
            raise NetError(f"cannot load zenoh config {opts.config_file}: {zenoh_error_text(exc)}") from None
        if opts.holder is not None:
            check_identity(_setting(conf, IDENTITY_KEY), opts.holder, opts.team, opts.config_file)
        tls = _setting(conf, "transport/link/tls")
        _check_tls_files(tls, opts.config_file)
        if opts.holder is not None:
            check_certificate_holder(tls, opts.holder, opts.config_file)
    else:
        conf = zenoh.Config()
    for key, value in config_entries(opts).items():
        conf.insert_json5(key, json.dumps(value))
    if not opts.allow_remote:
        _check_listen_loopback(conf)
    return conf


def _setting(conf: Any, key: str) -> Any:
    """One setting of a zenoh.Config as JSON values, or None."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # zenoh raises ZError for a key it does not hold
        return None


# The files Zenoh's TLS link reads, by their setting's name.
_TLS_FILES = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
              "connect_private_key")


def _check_tls_files(tls: Any, config_file: Path) -> None:
    """NetError if a TLS file the config names is not there. Zenoh reads it only as a link opens, and then says
    only that it could not connect, after its whole timeout."""
    for name in _TLS_FILES:
        path = tls.get(name) if isinstance(tls, dict) else None
        if path and not Path(path).is_file():
            where = "" if Path(path).is_absolute() else f" (read from the folder this process runs in, {Path.cwd()})"
            raise NetError(f"{config_file} names {name} {path}, which is not there{where}")


def _endpoints(conf: Any, kind: str) -> list[str]:
    """The endpoints a config listens on or connects to (``kind``: listen, connect), of every mode if it gives
    them per mode."""
    found = _setting(conf, f"{kind}/endpoints")
    if isinstance(found, dict):  # per-mode values
        return [str(e) for v in found.values() if v for e in (v if isinstance(v, list) else [v])]
    return [str(e) for e in found or []]


def _check_listen_loopback(conf: Any) -> None:
    """Refuse a config (from a file, or zenoh's defaults) that listens beyond loopback."""
    for ep in _endpoints(conf, "listen"):
        try:
            host, _ = endpoint_host_port(ep)
        except NetError:
            continue  # not tcp/udp (e.g. unixsock): nothing reachable from outside
        if host not in LOOPBACK_HOSTS:
            raise NetError(f"refusing to listen on {ep}: not loopback (add --allow-remote to listen there)")


# Zenoh's runtime pools (the ZENOH_RUNTIME variable; an explicit setting wins).
# A team on a laptop runs many small processes on few cores, and every hand-off
# between Zenoh's threads costs a wake-up on the critical path of a step.
#
# ONE_THREAD_RUNTIME hands every pool over to the single rx thread: a message
# published from a subscriber callback is written by that same thread once the
# callback returns, with no wake-up of a tx thread. Two rules follow, and the
# agents keep both: publishers are not ``express`` (an express message needs a
# free batch of its own, and the only thread that frees batches is the one
# waiting), and no callback calls a blocking Zenoh API (get, declare, close).
# A receiver that stops reading for seconds then stalls the sender until
# Zenoh closes that link, where a tx thread would only have queued.
# Measured in paired real-time runs (N = 5, 3 each): against SMALL_RUNTIME the
# p50 latency went from 4.5 to 3.8 ms and the team's CPU per step by a sixth.
ONE_THREAD_RUNTIME = ("(rx: (worker_threads: 1), tx: (handover: rx), app: (handover: rx), "
                      "acc: (handover: rx), net: (handover: rx))")
# One worker per pool, for the router: it forwards on its receiving thread into
# other links' queues, so a slow receiver must not stop its sending thread.
SMALL_RUNTIME = ("(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
                 "rx: (worker_threads: 1), net: (worker_threads: 1))")


def open_session(opts: ZenohOptions, runtime: str = ONE_THREAD_RUNTIME):
    """A Zenoh session. ``runtime`` applies to the first session of the process
    only, and only if ZENOH_RUNTIME is not set; it does not leak into the
    environment of processes started later."""
    import zenoh

    ours = "ZENOH_RUNTIME" not in os.environ
    if ours:
        os.environ["ZENOH_RUNTIME"] = runtime  # read by Zenoh when its runtime starts
    conf = None
    try:
        conf = zenoh_config(opts)
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        mode = opts.mode or (_setting(conf, "mode") if conf is not None else None) or "peer"
        where = ", ".join(_endpoints(conf, "connect") if conf is not None else opts.connect) or "none"
        raise NetError(f"cannot open a zenoh {mode} session (connect: {where}): {zenoh_error_text(exc)}") from None
    finally:
        if ours:
            del os.environ["ZENOH_RUNTIME"]


def declare_publisher(session: Any, key: str, **kw: Any) -> Any:
    """A publisher as swarmloc's processes need it: lossless (BLOCK) and not
    express, the rule of ONE_THREAD_RUNTIME. What one callback or one step
    publishes then leaves in one write per link."""
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=False, **kw)


# Samples a queued subscriber may hold before Zenoh's thread waits for the
# reader: minutes of a large team's estimates. A reader drains far more often.
QUEUE_CAPACITY = 1 << 16


class QueuedSubscriber:
    """Samples kept by Zenoh, in Rust, until ``drain`` hands them to ``fn``.

    For processes off the critical path of a step (the launcher, the real-time
    simhub's late count): a sample costs no Python, and no GIL, when it
    arrives in the middle of the agents' burst of traffic, and is handled
    when the process next looks, between bursts. A ``direct`` callback would
    run there and then, on one of the cores the agents need (on 2 cores,
    about 0.1 ms lower median and 0.4 ms lower p99 latency in paired runs of
    the launcher and the simhub together).
    """

    def __init__(self, session: Any, key: str, fn: Any = None, capacity: int = QUEUE_CAPACITY) -> None:
        import zenoh

        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._fn = fn
        self._closed = False
        self.errors = 0  # samples ``fn`` raised on: counted and skipped, as Zenoh does for callbacks
        self.last_error = ""

    def take(self) -> Any | None:
        """The next waiting sample, or None; None once undeclared."""
        return None if self._closed else self._sub.try_recv()

    def drain(self, limit: int | None = None) -> int:
        """Hand every waiting sample (at most ``limit``) to ``fn``; return how many.
        Nothing once undeclared."""
        n = 0
        while not self._closed and (limit is None or n < limit) and (sample := self._sub.try_recv()) is not None:
            try:
                self._fn(sample)
            except Exception as exc:  # one bad sample must not stop the reader's loop
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            n += 1
        return n

    def undeclare(self, drain: bool = True) -> None:
        """Drain what is left (unless told not to, in a hurry), then stop the subscription."""
        if drain:
            self.drain()
        self._closed = True
        self._sub.undeclare()


def direct(fn: Any) -> Any:
    """A subscriber callback run on Zenoh's own thread, with no hand-off to a
    Python thread of its own. The callbacks of swarmloc's processes only
    decode, update their state under a lock and publish (never a blocking
    Zenoh call), so they are safe there."""
    import zenoh

    return zenoh.handlers.Callback(fn, indirect=False)
