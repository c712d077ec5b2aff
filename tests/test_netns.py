"""Several hosts on one machine: the router and each agent in a network namespace of its own.

Each agent's namespace is joined to the router's by a veth pair with
addresses of its own (10.77.<i>.1 on the router's side, 10.77.<i>.2 on the
agent's); every link is mutual TLS with the team's certificates. Mid-run,
one agent's link goes down for 5 s and comes back: the run must finish,
with every estimate of every agent, the cut one's included.

Needs root and iproute2 (``scripts/test`` installs it); skipped, saying
why, only where namespaces cannot be made.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.session import free_port
from tests.conftest import SWARMLOC
from tests.netns import ip, namespaces_possible, run_in

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = ("r1", "r2", "r3")
STEPS = 600  # 30 s at 20 Hz
CUT = "r2"
CUT_AT_S, CUT_FOR_S = 8.0, 5.0


@pytest.fixture
def hosts():
    why = namespaces_possible()
    if why is not None:
        pytest.skip(why)
    tag = f"swl{os.getpid() % 100000}"
    router = f"{tag}-router"
    names = {r: f"{tag}-{r}" for r in ROBOTS}
    made: list[str] = []
    try:
        ip("netns", "add", router)
        made.append(router)
        ip("-n", router, "link", "set", "lo", "up")
        for i, r in enumerate(ROBOTS, start=1):
            ns = names[r]
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
            # One veth pair per agent: "<tag>r<i>" in the router's namespace, "eth0" in the agent's.
            ip("link", "add", f"{tag}v{i}", "netns", router, "type", "veth", "peer", "name", "eth0", "netns", ns)
            ip("-n", router, "addr", "add", f"10.77.{i}.1/24", "dev", f"{tag}v{i}")
            ip("-n", ns, "addr", "add", f"10.77.{i}.2/24", "dev", "eth0")
            ip("-n", router, "link", "set", f"{tag}v{i}", "up")
            ip("-n", ns, "link", "set", "eth0", "up")
        yield {"tag": tag, "router": router, "agents": names}
    finally:
        for ns in made:
            ip("netns", "del", ns, check=False)


def test_a_real_time_team_across_namespaces_survives_a_five_second_cut(hosts, tmp_path):
    port = free_port()
    sec = tmp_path / "security"
    r = subprocess.run([*SWARMLOC, "certs", "--out", str(sec), "--robot-ids", ",".join(ROBOTS), "--router",
                        f"tls/127.0.0.1:{port}", "--allow-remote",
                        *[a for i in range(1, len(ROBOTS) + 1) for a in ("--host", f"10.77.{i}.1")]],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    procs: list[subprocess.Popen] = []
    common = ["--robots", str(len(ROBOTS)), "--seed", "3"]
    try:
        procs.append(run_in(hosts["router"], [*SWARMLOC, "router", "--allow-remote", "--zenoh-config",
                                           str(sec / "router.json5")], tmp_path / "router.log"))
        times = tmp_path / "times.json"
        procs.append(run_in(hosts["router"], [sys.executable, str(ROOT / "tests" / "estimate_times.py"),
                                           str(sec / "launcher.json5"), str(times), "75", ",".join(ROBOTS),
                                           str(STEPS - 1)], tmp_path / "times.log"))
        agents = {}
        for i, rid in enumerate(ROBOTS, start=1):
            agents[rid] = run_in(hosts["agents"][rid], [
                *SWARMLOC, "agent", "--id", rid, *common, "--reply-timeout-s", "0.025",
                "--zenoh-config", str(sec / f"{rid}.json5"), "--connect", f"tls/10.77.{i}.1:{port}",
                "--report", str(tmp_path / f"{rid}.json")], tmp_path / f"agent-{rid}.log")
        procs += agents.values()
        simhub = run_in(hosts["router"], [*SWARMLOC, "simhub", *common, "--steps", str(STEPS), "--realtime",
                                       "--observers", "launcher",
                                       "--startup-timeout-s", "120", "--zenoh-config", str(sec / "simhub.json5"),
                                       "--report", str(tmp_path / "simhub.json")], tmp_path / "simhub.log")
        procs.append(simhub)
        deadline = time.monotonic() + 120
        while "running" not in (tmp_path / "simhub.log").read_text():
            assert simhub.poll() is None and time.monotonic() < deadline, (tmp_path / "simhub.log").read_text()
            time.sleep(0.05)
        started = time.time()
        time.sleep(CUT_AT_S)
        link = f"{hosts['tag']}v{ROBOTS.index(CUT) + 1}"
        ip("-n", hosts["router"], "link", "set", link, "down")
        cut_s = time.time()
        time.sleep(CUT_FOR_S)
        ip("-n", hosts["router"], "link", "set", link, "up")
        restored_s = time.time()
        simhub.wait(timeout=120)
        assert simhub.returncode == 0, (tmp_path / "simhub.log").read_text()
        for rid, a in agents.items():
            a.wait(timeout=60)
            assert a.returncode == 0, (tmp_path / f"agent-{rid}.log").read_text()
            report = json.loads((tmp_path / f"{rid}.json").read_text())
            assert report["done_step"] == STEPS - 1, rid  # every step taken, the cut agent's too
        procs[1].wait(timeout=90)
        arrivals = json.loads(times.read_text())
        cut_steps = {k for k, _ in arrivals[CUT]}
        assert cut_steps == set(range(STEPS))  # no estimate of the cut agent was lost
        # During the cut nothing of r2's arrived; after it, its backlog came through.
        during = [t for _, t in arrivals[CUT] if cut_s + 0.5 < t < restored_s]
        assert during == []
        after = sorted(t for _, t in arrivals[CUT] if t >= restored_s)
        assert after, "nothing came from the cut agent after its link was restored"
        # Written for docs/benchmarks.md: how long the cut agent's estimates took to be current again.
        lag = [(t, t - (started + (k + 1) * 0.05)) for k, t in arrivals[CUT]]
        recovered = next((t for t, late in sorted(lag) if t > restored_s and late < 0.2), None)
        (tmp_path / "partition.json").write_text(json.dumps({"cut_s": CUT_FOR_S, "recovered_after_restore_s":
                                                             None if recovered is None else recovered - restored_s}))
        print(f"partition: the cut agent was current again {recovered - restored_s:.2f} s after the link came back"
              if recovered else "partition: the cut agent never caught up within the run")
    finally:
        for p in procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(timeout=10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    os.killpg(p.pid, signal.SIGKILL)
