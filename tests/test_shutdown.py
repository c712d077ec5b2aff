"""Shutdown: SIGTERM with a viewer is no failure; a SIGKILLed launcher leaves nothing running.

How long a shutdown takes is measured by scripts/bench_shutdown.py, not asserted here.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from tests.conftest import wait_for_step


def _wait_started(out: Path) -> dict:
    """The run's record, once it is past step 40."""
    wait_for_step(out, 40)
    return json.loads((out / "run.json").read_text())


def _gone(pids: list[int], timeout_s: float = 20.0) -> list[int]:
    """The pids still running after ``timeout_s`` (a zombie counts as gone)."""
    deadline = time.monotonic() + timeout_s
    left = pids
    while left and time.monotonic() < deadline:
        left = [p for p in left if _running(p)]
        time.sleep(0.05)
    return left


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_a_run_with_a_viewer_and_records_no_failure(runs, tmp_path, sig, code):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", "3", "--steps", "100000", "--realtime", "--rerun", "save")
    pids = list(_wait_started(out)["processes"].values())
    p.send_signal(sig)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == code, stderr
    assert "did not finish" not in stderr and "failed" not in stderr, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["failures"] == []
    assert _gone(pids) == []
    assert (out / "recording.rrd").stat().st_size > 0  # the viewer finished its recording


def test_a_sigkilled_launcher_leaves_no_child_and_no_open_port(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", "3", "--steps", "100000", "--realtime", "--router", "--rerun", "serve")
    run = _wait_started(out)
    pids = list(run["processes"].values())
    assert "rerun-web-viewer" in run["processes"] and "router" in run["processes"]
    port = int(run["rerun_web_viewer"].split(":")[2].split("/")[0])
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert _gone(pids) == []
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_fifty_agents_in_real_time_lose_no_estimate_at_the_end(runs, tmp_path):
    """On 2 cores, 50 agents fall behind the wall clock; the simhub waits for
    their last estimates before it leaves, so a healthy run keeps them all."""
    out = tmp_path / "run"
    r = runs.run(out, "--robots", "50", "--router", "--realtime", "--steps", "200", "--p", "0.1",
                 "--startup-timeout-s", "240", timeout=600)
    assert r.returncode == 0, r.stderr
    assert "missing" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == []
    for rid in (f"r{i}" for i in range(1, 51)):
        assert json.loads((out / "agents" / f"{rid}.json").read_text())["done_step"] == 199


def test_a_dead_router_is_said_at_once_and_the_run_exits_1(runs, tmp_path):
    """Before, the simhub dropped every agent and 'finished' alone, exit 0."""
    out = tmp_path / "run"
    p = runs.start(out, "--robots", "3", "--steps", "100000", "--realtime", "--router")
    run = _wait_started(out)
    pids = list(run["processes"].values())
    os.kill(run["processes"]["router"], signal.SIGKILL)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, stderr
    assert "the router died (SIGKILL); stopping the run" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert any("the router died" in f for f in summary["failures"])
    assert _gone(pids) == []
