"""What both simhubs share: their options, their errors, and the start-up.

Start-up (``docs/protocol.md``, "Start-up"): wait for every agent's token
and every observer's, then publish each agent's Prior, again every 0.25 s
to those that have not said Ready. Messages published before a link is up
are lost; this handshake makes sure none is. The simulator's simhub
(``simhub.process``) and a log's (``simhub.logplay``) build on it.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, TextIO

from protocol.keys import Keys
from protocol.messages import ProtocolError
from protocol.rejections import Rejections
from simhub.config import DEFAULT_BARRIER_TIMEOUT_S, DEFAULT_STARTUP_TIMEOUT_S, LOCKSTEP, REALTIME

PRIOR_RESEND_S = 0.25


class SimhubError(RuntimeError):
    """The run cannot go on (agents never came up, or all went silent)."""


@dataclass(frozen=True)
class SimhubOptions:
    mode: str = LOCKSTEP
    speed: float = 1.0
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    barrier_timeout_s: float = DEFAULT_BARRIER_TIMEOUT_S
    exit_with_parent: bool = False
    observers: tuple[str, ...] = ()  # tokens to see before the first input, so truth reaches them
    # A simhub started again (``swarm --restart``): steps up to this one went out
    # before the last one died, and the agents, still running, keep their state.
    resume_after_step: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in (LOCKSTEP, REALTIME):
            raise ValueError(f"mode must be {LOCKSTEP} or {REALTIME}")
        if not self.speed > 0:
            raise ValueError("speed must be > 0")
        if self.resume_after_step is not None and self.resume_after_step < 0:
            raise ValueError("resume_after_step must be >= 0")


class Hub:
    """Presence of a team's agents and observers, as Zenoh callbacks report it.

    Callbacks update the sets below under ``_lock`` (on Zenoh's thread) and
    set ``_changed``; the simhub's loop waits on it (``_drain``).
    """

    def __init__(self, keys: Keys, team: tuple[str, ...], options: SimhubOptions, log: TextIO = sys.stderr) -> None:
        self.keys = keys
        self.team = team
        self.opt = options
        self.log = log
        self._lock = threading.RLock()
        self._changed = threading.Event()
        self.alive: set[str] = set()
        self.gone: set[str] = set()  # tokens that disappeared: dead for good
        self.observers_seen: set[str] = set()
        self.ready: set[str] = set()
        self._parent = os.getppid()
        self.rejections = Rejections(self._say)

    def _say(self, text: str) -> None:
        print(f"simhub: {text}", file=self.log, flush=True)

    def refuse(self, exc: ProtocolError, key: str) -> None:
        """A bad message on ``key``: counted by kind, said at most once per kind per interval."""
        self.rejections.note(exc.kind, f"a message on {key}: {exc}", time.monotonic())

    def _on_observer(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.DELETE:
            with self._lock:
                self.observers_seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
            self._changed.set()

    def _drain(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for news from the callbacks."""
        if timeout_s > 0:
            self._changed.wait(timeout_s)
        self._changed.clear()
        if self.opt.exit_with_parent and os.getppid() != self._parent:
            raise SimhubError("the launcher is gone")

    def wait_for_tokens(self, observers: bool = True) -> float:
        """Wait for every agent's token, and every observer's unless told not to;
        return the start-up's deadline."""
        deadline = time.monotonic() + self.opt.startup_timeout_s
        team = set(self.team)
        while True:
            with self._lock:
                missing = sorted(team - self.alive) + (sorted(set(self.opt.observers) - self.observers_seen)
                                                       if observers else [])
            if not missing:
                return deadline
            if time.monotonic() > deadline:
                raise SimhubError(f"agents {missing} did not come up within {self.opt.startup_timeout_s:g} s")
            self._drain(0.05)

    def start_up(self, priors: Mapping[str, bytes], publish_prior: Callable[[str, bytes], None]) -> None:
        """Wait for every agent and observer, then hand out the priors until every agent is Ready."""
        deadline = self.wait_for_tokens()
        team = set(self.team)
        next_send = 0.0
        while True:
            with self._lock:
                missing = sorted(team - self.ready)
                gone = sorted(self.gone)
            if not missing:
                break
            if gone:
                raise SimhubError(f"agents {gone} left before the run started")
            now = time.monotonic()
            if now > deadline:
                raise SimhubError(f"agents {missing} never became ready within {self.opt.startup_timeout_s:g} s")
            if now >= next_send:
                for robot in missing:
                    publish_prior(robot, priors[robot])
                next_send = now + PRIOR_RESEND_S
            self._drain(0.02)
