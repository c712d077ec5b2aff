"""The small benchmarks run and report what they measure: a real hop between two
processes, the cost of a message, the safety of skipping by sight, what the
relay rule sends and keeps."""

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
    assert {x["op"] for x in result["results"]} >= {"decode Sensors", "decode Belief", "predict (RobotFilter)",
                                                     "rank and sight rule, 2 sightings"}
    assert all(x["warm_us"] > 0 and x["after_sleep_us"] > 0 for x in result["results"])
    bad = subprocess.run([sys.executable, str(script), "--gap-ms", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr


def test_sight_benchmark_counts_refusals_seen_coming_and_no_lost_grant():
    script = SCRIPT.parent / "bench_sight.py"
    r = subprocess.run([sys.executable, str(script), "--seeds", "1", "--steps", "200", "--p", "0.5"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    (row,) = result["results"]
    assert row["granted"] > 0 and row["refused"] > 0
    assert 50.0 < row["refused_unasked_pct"] <= 100.0
    assert row["granted_lost"] == 0 and row["max_granted_gap_sigma"] < result["margin_sigma"]
    bad = subprocess.run([sys.executable, str(script), "--p", "2"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr


def test_relay_benchmark_measures_what_the_rule_sends_and_keeps():
    script = SCRIPT.parent / "bench_relay.py"
    r = subprocess.run([sys.executable, str(script), "--seeds", "1", "--steps", "150", "--p", "0.5"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (row,) = json.loads(r.stdout.strip().splitlines()[-1])["rows"]
    # A message carries at least one step's odometry (three float64s, 27 bytes); the inputs held since the
    # checkpoint are never negative and, with meetings at p = 0.5, do not reach back to the start.
    assert 27 < row["bytes_median"] <= row["bytes_p99"] <= row["bytes_max"]
    assert 0 <= row["lag_median"] <= row["lag_max"] < 150
    assert row["cpu_ratio"] > 0 and row["c_ekf_cpu_s"] > 0
    bad = subprocess.run([sys.executable, str(script), "--p", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr and bad.stderr.count("\n") == 1


def test_relay_benchmark_on_a_log_measures_the_agents_messages():
    from tests.test_mrclam import DATASET6

    script = SCRIPT.parent / "bench_relay.py"
    r = subprocess.run([sys.executable, str(script), "--log", str(DATASET6), "--until-s", "30"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout.strip().splitlines()[-1])
    # A Seen and an Answer, each with its header, belief and holdings: some 300 bytes before any input.
    assert 300 < row["bytes_median"] <= row["bytes_p99"] <= row["bytes_max"] and row["detections"] > 10
    assert 0 <= row["in_parts"] <= row["parts_beyond_one"] and row["in_parts"] < row["detections"]
    assert row["relay_cpu_s"] > 0 and row["c_ekf_cpu_s"] > 0
    bad = subprocess.run([sys.executable, str(script), "--log", "no/such/log"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr and bad.stderr.count("\n") == 1
