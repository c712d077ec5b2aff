"""Shared fixtures: small, seeded scenarios."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from simhub.config import ScenarioConfig
from simhub.scenario import simulate


@pytest.fixture(scope="session")
def paper_config() -> ScenarioConfig:
    return ScenarioConfig()


@pytest.fixture(scope="session")
def short_scenario():
    """300 steps (3 stationary periods) of the paper scenario at p = 0.5."""
    return simulate(dataclasses.replace(ScenarioConfig(), steps=300, p=0.5), seed=7)


SWARMLOC = [str(Path(sys.executable).with_name("swarmloc"))]


class Runs:
    """Starts swarm commands and cleans up every process they started. A run draws
    no plots unless asked to (``plots=True``): they cost the launcher 1.6 s of CPU."""

    def __init__(self) -> None:
        self.launchers: list[subprocess.Popen] = []
        self.folders: list[Path] = []

    def start(self, out: Path, *args: str, plots: bool = False) -> subprocess.Popen:
        p = subprocess.Popen(
            [*SWARMLOC, "swarm", "--out", str(out), "--quiet", *(() if plots else ("--no-plots",)), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        self.launchers.append(p)
        self.folders.append(out)
        return p

    def run(self, out: Path, *args: str, timeout: float = 120, plots: bool = False) -> subprocess.CompletedProcess:
        p = self.start(out, *args, plots=plots)
        stdout, stderr = p.communicate(timeout=timeout)
        return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)

    def cleanup(self) -> None:
        for p in self.launchers:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for out in self.folders:
            try:
                pids = json.loads((out / "run.json").read_text())["processes"].values()
            except (OSError, ValueError, KeyError):
                continue
            for pid in pids:
                try:
                    os.killpg(pid, signal.SIGKILL)  # each child leads its own group
                except (ProcessLookupError, PermissionError):
                    pass


@pytest.fixture
def runs():
    r = Runs()
    yield r
    r.cleanup()


# The viewer under load: 20 robots in lockstep with a recording, 1500 steps.
# One run, read back by tests/test_viewer.py and shown by tests/test_browser.py.
LARGE_RECORDING = ("--robots", "20", "--steps", "1500", "--seed", "3", "--p", "0.2", "--lockstep",
                   "--rerun", "save")


@pytest.fixture(scope="session")
def large_recording(tmp_path_factory):
    """The run folder of LARGE_RECORDING, and the launcher's exit code and stderr."""
    r = Runs()
    out = tmp_path_factory.mktemp("large") / "run"
    try:
        done = r.run(out, *LARGE_RECORDING, timeout=900)
    finally:
        r.cleanup()
    return out, done


def wait_for_step(out: Path, step: int, timeout_s: float = 90.0) -> None:
    """Wait until a running swarm's status.json says it is past ``step``."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "status.json").read_text())["step"] > step:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"the run did not reach step {step} within {timeout_s:g} s")
