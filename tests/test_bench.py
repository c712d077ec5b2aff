"""The hop benchmark measures real messages between two real processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_hop.py"


def test_hop_benchmark_times_real_messages_between_two_processes():
    r = subprocess.run([sys.executable, str(SCRIPT), "--rates", "200", "--n", "60"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    (hop,) = result["results"]
    assert hop["rate_hz"] == 200 and hop["n"] >= 60
    # A loopback hop takes more than nothing and far less than the 5 ms period.
    assert 0.0 < hop["p50_ms"] <= hop["p90_ms"] < 5.0


def test_decode_benchmark_times_each_message_warm_and_after_a_sleep():
    script = SCRIPT.parent / "bench_decode.py"
    r = subprocess.run([sys.executable, str(script), "--n", "5", "--gap-ms", "5"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert {x["op"] for x in result["results"]} >= {"decode Sensors", "decode Belief"}
    assert all(x["warm_us"] > 0 and x["after_sleep_us"] > 0 for x in result["results"])
    bad = subprocess.run([sys.executable, str(script), "--gap-ms", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
