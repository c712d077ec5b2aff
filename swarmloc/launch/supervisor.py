"""Child processes of the launcher: each in its own process group, stopped by group."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    reaped: bool = False  # stopped and its group cleaned: never signal its ids again

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").strip().splitlines()[-lines:])
        except OSError:
            return ""

    def how_it_ended(self) -> str:
        """'exit code N' or the signal's name, once it has ended."""
        code = self.popen.returncode
        return signal_name(code) if code is not None and code < 0 else f"exit code {code}"


def signal_name(code: int) -> str:
    """The name of the signal that ended a process with return code ``code`` (< 0)."""
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def spawn(name: str, argv: list[str], logs: Path, env: dict[str, str]) -> Child:
    """``swarmloc <argv>`` in a new process group, its output in ``logs/<name>.log``."""
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{name}.log"
    with log_path.open("w") as log:
        popen = subprocess.Popen(
            [sys.executable, "-m", "swarmloc.cli", *argv],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env=env,
        )
    return Child(name, popen, log_path)


def wait_for_token(session: Any, key: str, timeout_s: float, stop: Any = lambda: False) -> bool:
    """Wait until a liveliness token on ``key`` is seen (False: not within ``timeout_s``, or ``stop()``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop():
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return True
        time.sleep(0.05)
    return False


def signal_group(child: Child, sig: int) -> None:
    try:
        os.killpg(child.popen.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_children(children: list[Child], grace_s: float = 5.0) -> None:
    """SIGTERM each process group, then SIGKILL what is left after ``grace_s``."""
    for c in children:
        if c.popen.poll() is None:
            c.expected_exit = True
            signal_group(c, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        if c.popen.returncode is not None and c.reaped:
            continue
        try:
            c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            signal_group(c, signal.SIGKILL)
            c.popen.wait()
        # The group may hold grandchildren; make sure nothing outlives us.
        signal_group(c, signal.SIGKILL)
        c.reaped = True
