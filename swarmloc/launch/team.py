"""Steps every launcher takes: a router, a viewer (and its live web server), the end.

``swarmloc.launch.swarm`` (the simulator) and ``swarmloc.launch.logswarm`` (a
replayed log) start the same kinds of children the same way.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol.session import wait_for_port
from swarmloc.launch import children as argv_of
from swarmloc.launch.supervisor import Child, spawn, stop_children, wait_for_token
from swarmloc.launch.topology import Topology
from swarmloc.viz.viewer import no_viewer_at, rerun_viewer_answers

# The viewer may take as long as it needs to finish its recording, as long as it
# gets on: it fails only when its status file shows no progress for this long.
VIEWER_STALL_S = 15.0
SERVE_INFO = "live-viewer.json"  # in the run folder: the URL and pid of the live web viewer
VIEWER_STATUS = "viewer-status.json"  # in the run folder: what the viewer has logged, rewritten every second
# After Ctrl-C or SIGTERM: how long the children have to finish (the viewer
# its recording) before SIGKILL, so the launcher is gone within 3 s.
INTERRUPT_GRACE_S = 2.0


class LaunchError(RuntimeError):
    """The run could not be set up."""


def start_router(topology: Topology, logs: Path, env: dict[str, str], name: str = "router") -> Child | None:
    """The Zenoh router, with --router: up and listening, or LaunchError."""
    router = topology.router
    if router is None:
        return None
    child = spawn(name, argv_of.router_argv(router), logs, env)
    endpoint = topology.router_listen[0]
    if not wait_for_port(endpoint, 10.0):
        raise LaunchError(f"the router did not listen on {endpoint} within 10 s")
    return child


def router_failure(router: Child | None) -> str | None:
    """What to say if the router has died: without it nobody hears anybody, so the run stops."""
    if router is None or router.popen.poll() is None:
        return None
    router.expected_exit = True
    return f"the router died ({router.how_it_ended()}); stopping the run. Last log lines:\n{router.tail()}"


def live_sink(rerun: str, connect_url: str) -> str | None:
    """Where the viewer streams live besides its recording: a native viewer's
    URL (``connect``); with ``serve`` the viewer serves its own web viewer, so
    that it stops it when it goes, even when the launcher dies first. A native
    viewer that does not answer is said on the console: the run goes on, and
    is recorded."""
    if rerun != "connect":
        return None
    if not rerun_viewer_answers(connect_url):
        print(f"swarm: {no_viewer_at(connect_url)}: the run goes on, recorded to recording.rrd only",
              file=sys.stderr, flush=True)
    return connect_url


def note_live_server(info: Path, record: dict[str, Any]) -> int | None:
    """``--rerun serve``: the web viewer the viewer process started (its info file),
    printed and recorded in ``run.json``. Returns its pid, or None if it wrote none."""
    try:
        data = json.loads(info.read_text())
    except (OSError, ValueError):
        return None
    record["processes"]["rerun-web-viewer"] = data["pid"]
    record["rerun_web_viewer"] = data["url"]
    print(f"swarm: live web viewer on 127.0.0.1 only: open {data['url']}", file=sys.stderr, flush=True)
    return int(data["pid"])


def start_viewer(session: Any, prefix_token: str, argv: list[str], logs: Path, env: dict[str, str],
                 interrupted: Callable[[], bool] = lambda: False) -> Child:
    """The viewer process, once its token shows it subscribed (or we are interrupted); else LaunchError.
    It keeps ``logs/../VIEWER_STATUS`` up to date, which ``finish_viewer`` watches."""
    viewer = spawn("viewer", [*argv, "--status", str(logs.parent / VIEWER_STATUS)], logs, env)
    if not wait_for_token(session, prefix_token, 30.0, interrupted) and not interrupted():
        raise LaunchError(f"the viewer did not come up within 30 s; see {viewer.log_path}")
    return viewer


def _viewer_progress(status: Path) -> tuple[str, float]:
    """What the viewer's status file says (its whole text, to tell progress), and
    how long its current phase may take without news (0: the usual stall limit)."""
    try:
        text = status.read_text()
        return text, float(json.loads(text).get("phase_limit_s", 0.0))
    except (OSError, ValueError, AttributeError):
        return "", 0.0


def wait_while_progressing(status: Path, finished: Callable[[], bool], stall_s: float = VIEWER_STALL_S,
                           interrupted: Callable[[], bool] = lambda: False) -> bool:
    """Wait until ``finished()``, however long, as long as the viewer's status file
    keeps changing: False once it has not for ``stall_s`` (or longer, in a phase
    that says it may), or on ``interrupted()``."""
    seen, limit_s = _viewer_progress(status)
    deadline = time.monotonic() + max(stall_s, limit_s)
    while not finished():
        now = time.monotonic()
        if interrupted() or now > deadline:
            return False
        text, limit_s = _viewer_progress(status)
        if text != seen:
            seen, deadline = text, now + max(stall_s, limit_s)
        time.sleep(0.05)
    return True


def finish_viewer(viewer: Child | None, failures: list[str], stall_s: float = VIEWER_STALL_S,
                  interrupted: Callable[[], bool] = lambda: False) -> None:
    """Let the viewer finish its recording (it leaves a moment after the simhub),
    however long that takes while it gets on (``wait_while_progressing``). If
    we are interrupted meanwhile, stop it at once, which is no failure."""
    if viewer is None:
        return
    status = viewer.log_path.parent.parent / VIEWER_STATUS
    if not wait_while_progressing(status, lambda: viewer.popen.poll() is not None, stall_s, interrupted):
        if interrupted():
            stop_at_once([viewer])
            return
        failures.append(f"the viewer made no progress with its recording for {stall_s:g} s or more")
        stop_children([viewer])
        return
    if viewer.popen.returncode != 0:
        failures.append(f"the viewer failed ({viewer.how_it_ended()}); see {viewer.log_path}")


def stop_at_once(children: list[Child]) -> None:
    """Interrupted: every child is told to stop together, and killed after the grace."""
    stop_children(children, grace_s=INTERRUPT_GRACE_S)


def stop_live_sink(pid: int | None) -> None:
    """The web viewer's process group, if the viewer did not stop it itself."""
    if pid is not None:
        try:
            os.killpg(pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            pass
