"""The soak script for one minute: 20 agents in real time, RSS and queues flat, no crash; and an agent's
peak memory, as its report gives it.

The 10-minute figure is in docs/benchmarks.md (``scripts/soak.py --duration-s 600``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_twenty_agents_for_a_minute_stay_flat(tmp_path):
    out = tmp_path / "soak"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--duration-s", "60", "--robots", "20",
                        "--out", str(out)], capture_output=True, text=True, timeout=400)
    soak = json.loads((out / "soak.json").read_text())
    team = soak["team"]
    assert r.returncode == 0, r.stdout + r.stderr
    assert team["exit_code"] == 0 and team["agents"] == 20 and team["flat"] is True
    assert team["rss_growth_max_mb"] < 5.0
    assert all(a["samples"] >= 6 for a in soak["agents"].values())  # sampled through the whole minute
    assert json.loads((out / "summary.json").read_text())["failures"] == []


def test_an_agents_peak_memory_is_its_own_not_its_launchers():
    """A process started by one that holds 300 MB reports its own peak: Linux's
    getrusage counts the parent's pages at the fork as the child's."""
    big = bytearray(300_000_000)
    big[::4096] = b"\x01" * len(big[::4096])  # resident, page by page
    code = "from agent.process import peak_rss_mb, rss_mb; print(rss_mb(), peak_rss_mb())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    del big
    assert r.returncode == 0, r.stderr
    now, peak = map(float, r.stdout.split())
    assert now <= peak < 100.0, (peak, now)
